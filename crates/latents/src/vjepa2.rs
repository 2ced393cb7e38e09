//! The V-JEPA 2 video encoder (Assran et al. 2025) in candle, loaded from HuggingFace
//! `VJEPA2Model` safetensors by their own names; the predictor's weights are never read.
//!
//! What it computes, as `transformers`' `VJEPA2Encoder` does:
//! - tubelet embedding: a Conv3d with kernel = stride = (2, 16, 16), done as a reshape and one
//!   matmul (candle has no Conv3d); a clip shorter than the tubelet is repeated to fill it, so a
//!   single frame gives (H/16)(W/16) tokens, frame-major, then row, then column;
//! - pre-norm blocks: `x + attn(ln1(x))`, `x + mlp(ln2(x))`, LayerNorm eps from the config
//!   (1e-6), exact (erf) GELU, attention scale head_dim^-1/2;
//! - 3-D RoPE on queries and keys: the head dimension split into temporal | height | width |
//!   untouched parts of `2 ((head_dim / 3) / 2)` each, with upstream's quirk kept (the sin/cos
//!   tables are tiled `[f0..fk, f0..fk]` while the rotation partner is the interleaved pair, so
//!   the two elements of a pair turn by different angles); token positions come from the
//!   configured square grid `crop_size / patch_size`, as upstream computes them, even for inputs
//!   of another size;
//! - the final LayerNorm.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{LayerNorm, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// A load or inference failure, naming the file or tensor.
#[derive(Debug, thiserror::Error)]
pub enum LatentsError {
    #[error("{path}: {reason}")]
    Load { path: String, reason: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Input(String),
}

/// The largest `config.json` read (HuggingFace's are about 1 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// Bounds on a configuration's sizes, each far above any released V-JEPA 2 encoder's (ViT-g/384:
/// width 1408, 40 layers, 22 heads, MLP ratio 48/11, crop 384, patch 16, tubelet 2).
pub const MAX_WIDTH: usize = 16384;
pub const MAX_LAYERS: usize = 1024;
pub const MAX_HEADS: usize = 1024;
pub const MAX_CROP: usize = 4096;
pub const MAX_TUBELET: usize = 64;
pub const MAX_CHANNELS: usize = 16;
pub const MAX_MLP_RATIO: f64 = 64.0;

/// The weights of [`Encoder::seeded`], made on request by name.
struct Seeded {
    seed: u64,
}

impl Seeded {
    fn values(&self, name: &str, shape: &candle_core::Shape) -> Vec<f32> {
        // FNV-1a of the name, mixed with the seed: a stream per tensor, whatever the order.
        let mut state = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
        }) ^ self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let mut next = move || {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        };
        let dims = shape.dims();
        let n = shape.elem_count();
        let (offset, scale) = if name.ends_with(".bias") {
            (0.0, 0.02)
        } else if name.contains("norm") {
            (1.0, 0.1)
        } else {
            let fan_in = n / dims.first().copied().unwrap_or(1).max(1);
            (0.0, (3.0 / fan_in.max(1) as f32).sqrt())
        };
        (0..n)
            .map(|_| {
                // A uniform draw in [-1, 1) that is exact in f32: a 24-bit integer over 2^23.
                let u = (next() >> 40) as f32 / (1u32 << 23) as f32 - 1.0;
                offset + u * scale
            })
            .collect()
    }
}

impl candle_nn::var_builder::SimpleBackend for Seeded {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        Tensor::from_vec(self.values(name, &s), s, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(dev)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::Msg(format!(
            "seeded weights: {name} has no shape to make it in"
        )))
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The encoder's configuration, with HuggingFace `config.json`'s field names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    #[serde(default = "default_patch")]
    pub patch_size: usize,
    #[serde(default = "default_tubelet")]
    pub tubelet_size: usize,
    #[serde(default = "default_crop")]
    pub crop_size: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_in_chans")]
    pub in_chans: usize,
}

fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_patch() -> usize {
    16
}
fn default_tubelet() -> usize {
    2
}
fn default_crop() -> usize {
    256
}
fn default_eps() -> f64 {
    1e-6
}
fn default_in_chans() -> usize {
    3
}

impl Config {
    fn base(hidden: usize, layers: usize, heads: usize, mlp_ratio: f64, crop: usize) -> Config {
        Config {
            hidden_size: hidden,
            num_hidden_layers: layers,
            num_attention_heads: heads,
            mlp_ratio,
            patch_size: 16,
            tubelet_size: 2,
            crop_size: crop,
            layer_norm_eps: 1e-6,
            in_chans: 3,
        }
    }

    /// ViT-L/16, 256 px (facebook/vjepa2-vitl-fpc64-256).
    pub fn vit_large() -> Config {
        Config::base(1024, 24, 16, 4.0, 256)
    }
    /// ViT-H/16, 256 px (facebook/vjepa2-vith-fpc64-256).
    pub fn vit_huge() -> Config {
        Config::base(1280, 32, 16, 4.0, 256)
    }
    /// ViT-g/16, 256 px (facebook/vjepa2-vitg-fpc64-256): 22 heads, MLP 48/11 wide.
    pub fn vit_giant() -> Config {
        Config::base(1408, 40, 22, 48.0 / 11.0, 256)
    }
    /// ViT-g/16, 384 px (facebook/vjepa2-vitg-fpc64-384).
    pub fn vit_giant_384() -> Config {
        Config::base(1408, 40, 22, 48.0 / 11.0, 384)
    }

    /// A preset by name: vitl, vith, vitg, vitg-384.
    pub fn preset(name: &str) -> Option<Config> {
        Some(match name {
            "vitl" => Config::vit_large(),
            "vith" => Config::vit_huge(),
            "vitg" => Config::vit_giant(),
            "vitg-384" => Config::vit_giant_384(),
            _ => return None,
        })
    }

    /// Reads a HuggingFace `config.json` and checks it (see [`Config::check`]); an error names
    /// the file.
    pub fn from_json_file(path: &std::path::Path) -> Result<Config, LatentsError> {
        let err = |reason: String| LatentsError::Load {
            path: path.display().to_string(),
            reason,
        };
        let len = std::fs::metadata(path)
            .map_err(|e| err(e.to_string()))?
            .len();
        if len > MAX_CONFIG_BYTES {
            return Err(err(format!(
                "{len} bytes; a model config is at most {MAX_CONFIG_BYTES}"
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let config: Config =
            serde_json::from_str(&text).map_err(|e| err(format!("not a V-JEPA 2 config: {e}")))?;
        config.check().map_err(err)?;
        Ok(config)
    }

    /// Refuses a configuration no V-JEPA 2 encoder has and that would divide by zero or size
    /// an allocation from a claim: every size at least 1 and at most the bounds below (far
    /// above ViT-g/384's), the heads dividing the width with room for the three RoPE segments,
    /// the crop a whole number of patches.
    pub fn check(&self) -> Result<(), String> {
        let bounded = |name: &str, v: usize, max: usize| {
            if v == 0 || v > max {
                Err(format!("{name} is {v}; it must be between 1 and {max}"))
            } else {
                Ok(())
            }
        };
        bounded("hidden_size", self.hidden_size, MAX_WIDTH)?;
        bounded("num_hidden_layers", self.num_hidden_layers, MAX_LAYERS)?;
        bounded("num_attention_heads", self.num_attention_heads, MAX_HEADS)?;
        bounded("patch_size", self.patch_size, MAX_CROP)?;
        bounded("tubelet_size", self.tubelet_size, MAX_TUBELET)?;
        bounded("crop_size", self.crop_size, MAX_CROP)?;
        bounded("in_chans", self.in_chans, MAX_CHANNELS)?;
        if !(self.mlp_ratio.is_finite() && self.mlp_ratio > 0.0 && self.mlp_ratio <= MAX_MLP_RATIO)
            || self.mlp_hidden() == 0
        {
            return Err(format!(
                "mlp_ratio is {}; it must be above 0 and at most {MAX_MLP_RATIO}",
                self.mlp_ratio
            ));
        }
        if !(self.layer_norm_eps.is_finite() && self.layer_norm_eps > 0.0) {
            return Err(format!(
                "layer_norm_eps is {}; it must be finite and above 0",
                self.layer_norm_eps
            ));
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return Err(format!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.rope_segment() == 0 {
            return Err(format!(
                "a head of {} dimensions leaves no room for the three RoPE segments (6 at least)",
                self.head_dim()
            ));
        }
        if !self.crop_size.is_multiple_of(self.patch_size) {
            return Err(format!(
                "crop_size {} is not a whole number of {}-pixel patches",
                self.crop_size, self.patch_size
            ));
        }
        Ok(())
    }

    /// Floating-point operations of one forward pass over one clip of `tubelets` tubelets at
    /// the crop size (a multiply-add counts two): the tubelet embedding, each block's four
    /// projections, its MLP and its two attention products. ViT-L at 256 px, one tubelet (one
    /// frame repeated): about 162 GFLOP. Norms, softmax and RoPE are left out (under 1%).
    pub fn forward_flops(&self, tubelets: usize) -> f64 {
        let grid = (self.crop_size / self.patch_size.max(1)) as f64;
        let n = grid * grid * tubelets as f64;
        let d = self.hidden_size as f64;
        let h = self.mlp_hidden() as f64;
        let patch = (self.in_chans * self.tubelet_size * self.patch_size * self.patch_size) as f64;
        let block = 2.0 * n * d * (4.0 * d + 2.0 * h) + 4.0 * n * n * d;
        2.0 * n * d * patch + self.num_hidden_layers as f64 * block
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// The MLP's hidden width, `int(hidden * mlp_ratio)` as upstream truncates it.
    pub fn mlp_hidden(&self) -> usize {
        (self.hidden_size as f64 * self.mlp_ratio) as usize
    }

    /// The width of each RoPE segment (temporal, height, width).
    pub fn rope_segment(&self) -> usize {
        2 * ((self.head_dim() / 3) / 2)
    }
}

struct Block {
    norm1: LayerNorm,
    query: Linear,
    key: Linear,
    value: Linear,
    proj: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// The V-JEPA 2 encoder.
pub struct Encoder {
    pub config: Config,
    /// The Conv3d kernel as a (hidden, C * tubelet * patch * patch) matrix.
    patch_weight: Tensor,
    patch_bias: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    device: Device,
    dtype: DType,
}

fn load_err(what: &str, e: candle_core::Error) -> LatentsError {
    LatentsError::Load {
        path: what.to_string(),
        reason: e.to_string(),
    }
}

impl Encoder {
    /// Builds the encoder from a VarBuilder over HuggingFace `VJEPA2Model` tensors; a missing or
    /// misshapen tensor is an error naming it.
    pub fn new(config: Config, vb: VarBuilder) -> Result<Encoder, LatentsError> {
        let c = &config;
        c.check().map_err(LatentsError::Input)?;
        let d = c.hidden_size;
        let enc = vb.pp("encoder");
        let get = |vb: &VarBuilder, shape: &[usize], name: &str| -> Result<Tensor, LatentsError> {
            vb.get(shape, name)
                .map_err(|e| load_err(&format!("{}.{name}", vb.prefix()), e))
        };
        let pe = enc.pp("embeddings").pp("patch_embeddings").pp("proj");
        let kernel = [d, c.in_chans, c.tubelet_size, c.patch_size, c.patch_size];
        let patch_weight =
            get(&pe, &kernel, "weight")?.reshape((d, kernel[1..].iter().product::<usize>()))?;
        let patch_bias = get(&pe, &[d], "bias")?;
        let ln = |vb: &VarBuilder, name: &str| -> Result<LayerNorm, LatentsError> {
            let vb = vb.pp(name);
            Ok(LayerNorm::new(
                get(&vb, &[d], "weight")?,
                get(&vb, &[d], "bias")?,
                c.layer_norm_eps,
            ))
        };
        let linear =
            |vb: &VarBuilder, name: &str, out: usize, inp: usize| -> Result<Linear, LatentsError> {
                let vb = vb.pp(name);
                Ok(Linear::new(
                    get(&vb, &[out, inp], "weight")?,
                    Some(get(&vb, &[out], "bias")?),
                ))
            };
        let mut blocks = Vec::with_capacity(c.num_hidden_layers);
        for i in 0..c.num_hidden_layers {
            let b = enc.pp("layer").pp(i.to_string());
            let a = b.pp("attention");
            let m = b.pp("mlp");
            blocks.push(Block {
                norm1: ln(&b, "norm1")?,
                query: linear(&a, "query", d, d)?,
                key: linear(&a, "key", d, d)?,
                value: linear(&a, "value", d, d)?,
                proj: linear(&a, "proj", d, d)?,
                norm2: ln(&b, "norm2")?,
                fc1: linear(&m, "fc1", c.mlp_hidden(), d)?,
                fc2: linear(&m, "fc2", d, c.mlp_hidden())?,
            });
        }
        let norm = ln(&enc, "layernorm")?;
        Ok(Encoder {
            config,
            patch_weight,
            patch_bias,
            blocks,
            norm,
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    /// An encoder with random weights that are the same on every machine and device: each
    /// tensor's values come from a splitmix64 stream keyed by `seed` and the tensor's name, as
    /// uniform draws made exact in f32 (24-bit integers scaled by powers of two, then one
    /// correctly rounded multiply), so a GPU run and a CPU run here build identical models
    /// without carrying the weights. Matrices are scaled by sqrt(3 / fan_in) (unit variance in
    /// and out), layer-norm gains are 1 +- 0.1 and biases +- 0.02. For benchmarks and
    /// cross-device parity; the values mean nothing.
    pub fn seeded(
        config: Config,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Encoder, LatentsError> {
        let vb = VarBuilder::from_backend(Box::new(Seeded { seed }), dtype, device.clone());
        Encoder::new(config, vb)
    }

    /// Loads `model.safetensors`-style weights in `dtype` on `device`.
    pub fn load(
        config: Config,
        weights: &std::path::Path,
        dtype: DType,
        device: &Device,
    ) -> Result<Encoder, LatentsError> {
        if !weights.is_file() {
            return Err(LatentsError::Load {
                path: weights.display().to_string(),
                reason: "no such file".into(),
            });
        }
        // SAFETY: the file is memory-mapped read-only; it must not change while the encoder
        // lives, which a weights file does not.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], dtype, device) }
            .map_err(|e| LatentsError::Load {
                path: weights.display().to_string(),
                reason: e.to_string(),
            })?;
        Encoder::new(config, vb).map_err(|e| match e {
            LatentsError::Load { path, reason } => LatentsError::Load {
                path: format!("{}: tensor {path}", weights.display()),
                reason,
            },
            e => e,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Tokens of a (B, T, C, H, W) clip: (B, N, C * tubelet * patch * patch) patches.
    fn patchify(&self, x: &Tensor) -> Result<Tensor, LatentsError> {
        let c = &self.config;
        let (b, t, ch, h, w) = x.dims5()?;
        let (p, tb) = (c.patch_size, c.tubelet_size);
        if ch != c.in_chans || !h.is_multiple_of(p) || !w.is_multiple_of(p) {
            return Err(LatentsError::Input(format!(
                "input is {ch}x{h}x{w}; the encoder takes {} channels and sides that are multiples of {p}",
                c.in_chans
            )));
        }
        // Fewer frames than a tubelet: repeat them along time, as upstream does.
        let x = if t < tb {
            Tensor::cat(&vec![x.clone(); tb.div_ceil(t)], 1)?.narrow(1, 0, tb)?
        } else {
            x.clone()
        };
        let t = x.dim(1)?;
        if !t.is_multiple_of(tb) {
            return Err(LatentsError::Input(format!(
                "{t} frames is not a multiple of the tubelet size {tb}"
            )));
        }
        let (tt, hp, wp) = (t / tb, h / p, w / p);
        // (B, T, C, H, W) -> (B, T/2, 2, C, Hp, p, Wp, p) -> (B, T/2, Hp, Wp, C, 2, p, p)
        let x = x
            .reshape(&[b, tt, tb, ch, hp, p, wp, p][..])?
            .permute([0, 1, 4, 6, 3, 2, 5, 7])?
            .contiguous()?
            .reshape((b, tt * hp * wp, ch * tb * p * p))?;
        Ok(x)
    }

    /// The (N, head_dim) cos and sin tables of the 3-D RoPE for `n` tokens.
    fn rope_tables(&self, n: usize) -> Result<(Tensor, Tensor), LatentsError> {
        let c = &self.config;
        let hd = c.head_dim();
        let seg = c.rope_segment();
        let grid = c.crop_size / c.patch_size;
        let per_frame = grid * grid;
        let mut cos = vec![1f32; n * hd];
        let mut sin = vec![0f32; n * hd];
        let half = seg / 2;
        // Upstream computes omega and the angles in the activations' dtype; f32 here (the
        // tables are cast to the model's dtype below).
        let omega: Vec<f32> = (0..half)
            .map(|k| 1.0 / 10000f32.powf(k as f32 / half as f32))
            .collect();
        for i in 0..n {
            let frame = i / per_frame;
            let height = (i - frame * per_frame) / grid;
            let width = i - frame * per_frame - height * grid;
            for (s, pos) in [frame, height, width].into_iter().enumerate() {
                for j in 0..seg {
                    let angle = pos as f32 * omega[j % half];
                    cos[i * hd + s * seg + j] = angle.cos();
                    sin[i * hd + s * seg + j] = angle.sin();
                }
            }
        }
        let cos = Tensor::from_vec(cos, (n, hd), &self.device)?.to_dtype(self.dtype)?;
        let sin = Tensor::from_vec(sin, (n, hd), &self.device)?.to_dtype(self.dtype)?;
        Ok((cos, sin))
    }

    /// `x * cos + pairs(x) * sin` with pairs (x0, x1) -> (-x1, x0); x is (B, heads, N, hd).
    fn rotate(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor, LatentsError> {
        let (b, h, n, hd) = x.dims4()?;
        let pairs = x.reshape((b, h, n, hd / 2, 2))?;
        let x0 = pairs.narrow(4, 0, 1)?;
        let x1 = pairs.narrow(4, 1, 1)?;
        let y = Tensor::cat(&[&x1.neg()?, &x0], 4)?.reshape((b, h, n, hd))?;
        Ok((x.broadcast_mul(cos)? + y.broadcast_mul(sin)?)?)
    }

    /// Encodes a (B, T, C, H, W) clip of normalised pixels into (B, N, hidden) latents.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor, LatentsError> {
        let c = &self.config;
        let x = self.patchify(&pixels.to_dtype(self.dtype)?)?;
        let mut x = x
            .broadcast_matmul(&self.patch_weight.t()?)?
            .broadcast_add(&self.patch_bias)?;
        let (b, n, d) = x.dims3()?;
        let (heads, hd) = (c.num_attention_heads, c.head_dim());
        let (cos, sin) = self.rope_tables(n)?;
        let scale = (hd as f64).powf(-0.5);
        for blk in &self.blocks {
            let h = blk.norm1.forward(&x)?;
            let split = |t: Tensor| -> candle_core::Result<Tensor> {
                t.reshape((b, n, heads, hd))?.transpose(1, 2)?.contiguous()
            };
            let q = Self::rotate(&split(blk.query.forward(&h)?)?, &cos, &sin)?;
            let k = Self::rotate(&split(blk.key.forward(&h)?)?, &cos, &sin)?;
            let v = split(blk.value.forward(&h)?)?;
            let scores = (q.matmul(&k.t()?)? * scale)?;
            // Softmax in f32 whatever the model's dtype, as upstream does.
            let probs = candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?
                .to_dtype(self.dtype)?;
            let ctx = probs
                .matmul(&v)?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b, n, d))?;
            x = (x + blk.proj.forward(&ctx)?)?;
            let h = blk.norm2.forward(&x)?;
            let h = blk.fc2.forward(&blk.fc1.forward(&h)?.gelu_erf()?)?;
            x = (x + h)?;
        }
        Ok(self.norm.forward(&x)?)
    }
}

/// Averages every `k` adjacent tokens of (B, N, D) latents along N (VLAFlow's AvgPool-k4 with
/// k = 4: 256 tokens become 64; tokens are in row-major order, so these are 1x4 patch groups).
pub fn avg_pool_tokens(x: &Tensor, k: usize) -> Result<Tensor, LatentsError> {
    let (b, n, d) = x.dims3()?;
    if k == 0 || !n.is_multiple_of(k) {
        return Err(LatentsError::Input(format!(
            "{n} tokens do not pool by {k}"
        )));
    }
    Ok(x.reshape((b, n / k, k, d))?.mean(D::Minus2)?)
}
