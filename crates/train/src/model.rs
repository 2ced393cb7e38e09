//! The model: a small context encoder (task text and the current camera frame, in the VLM's
//! place) and a flow-matching DiT action expert with AdaLN timestep conditioning.
//!
//! - Context: the task's UTF-8 bytes (embedded, learned positions) and the current frame of the
//!   dataset's primary camera (`image_size` square RGB in patches of `patch`, each patch a linear
//!   embedding plus a learned position: the VLM's vision tower, scaled down and trained end to
//!   end), through `context_depth` bidirectional pre-LN blocks; text padding is masked as a key.
//!   For `lpi`/`lwpi` the action description's bytes follow in the same pass as a prefix-LM:
//!   description queries see the context and earlier description bytes, context queries never
//!   see the description, so the context the expert reads is the same with or without it. The
//!   language loss is next-byte cross-entropy through the tied byte embedding: the paper's
//!   autoregressive VLM head, scaled down.
//! - Expert: DiT block i attends over `[context block i's keys and values ; its own]`: the
//!   paper's layer-wise KV-cache sharing (appendix, "Key-Value Cache Sharing"), layers aligned
//!   from the first (with `detach_action_kv`, VLAFlow's stop-gradient ablation, read detached:
//!   the action and latent losses then never reach the context). Latent tokens (`wpi`/`lwpi`,
//!   and the "action-only + current V-JEPA" control: an MLP of the current V-JEPA latents plus
//!   positions) see the context and each other, never the action tokens; action tokens see
//!   everything. AdaLN: the continuous time through a 256-frequency sinusoid (max period
//!   10,000) and an MLP gives shift, scale and gate for attention and MLP of every block. Action tokens embed the noisy chunk together with the
//!   discrete time `floor(1000 t)` (VLAFlow's action encoder), plus learned positions.
//! - Heads: an action decoder MLP (ReLU, VLAFlow's) to 14 values per step; for `wpi`/`lwpi` a latent
//!   decoder MLP from the latent tokens to the future latent tokens.
//!
//! Only what a paradigm trains exists: without the language head nothing reads the context
//! encoder's output past the last shared layer's keys and values, so that block has no attention
//! output or MLP (its query rows are computed and unused) and there is no final norm.

use candle_core::{Device, Result, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::nn::{
    attention, layer_norm, log_softmax, sincos, Group, LayerNorm, Linear, Mlp, Params, BLOCKED,
};

/// The four training paradigms of VLAFlow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Paradigm {
    /// MindPI: the action loss only.
    Pi,
    /// MindLPI: + the action description (autoregressive cross-entropy).
    Lpi,
    /// MindWPI: + the future latent (MSE).
    Wpi,
    /// MindLWPI: both.
    Lwpi,
}

impl Paradigm {
    /// The names [`Paradigm::parse`] takes.
    pub const NAMES: &'static [&'static str] = &["pi", "lpi", "wpi", "lwpi"];

    pub fn parse(s: &str) -> std::result::Result<Paradigm, String> {
        match s {
            "pi" => Ok(Paradigm::Pi),
            "lpi" => Ok(Paradigm::Lpi),
            "wpi" => Ok(Paradigm::Wpi),
            "lwpi" => Ok(Paradigm::Lwpi),
            _ => Err(format!("unknown paradigm '{s}': use pi, lpi, wpi or lwpi")),
        }
    }

    pub fn language(self) -> bool {
        matches!(self, Paradigm::Lpi | Paradigm::Lwpi)
    }

    pub fn latent(self) -> bool {
        matches!(self, Paradigm::Wpi | Paradigm::Lwpi)
    }

    pub fn name(self) -> &'static str {
        match self {
            Paradigm::Pi => "pi",
            Paradigm::Lpi => "lpi",
            Paradigm::Wpi => "wpi",
            Paradigm::Lwpi => "lwpi",
        }
    }
}

/// Action chunk length (VLAFlow's T = 16) and width (the 14-D space), the corpus's.
pub use corpus::space::{ACTION_DIM, CHUNK};
/// Byte vocabulary: 256 byte values, then padding, begin and end.
pub const PAD: u32 = 256;
pub const BOS: u32 = 257;
pub const EOS: u32 = 258;
pub const VOCAB: usize = 259;

/// The model's shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub paradigm: Paradigm,
    /// Width of the expert's tokens and of every attention (the context's keys and values the
    /// expert reads are this wide).
    pub dim: usize,
    /// Width of the context encoder's tokens (its embeddings, norms and MLPs).
    pub context_dim: usize,
    pub heads: usize,
    /// DiT blocks of the action expert.
    pub depth: usize,
    /// Blocks of the context encoder: at least `depth` (expert block i reads context block i).
    pub context_depth: usize,
    pub mlp_ratio: usize,
    /// The current frame's side in pixels (square RGB) and the patch side.
    pub image_size: usize,
    pub patch: usize,
    /// The "action-only + current V-JEPA" control: `pi`/`lpi` with the current latents as the
    /// expert's prefix (as `wpi` has them) and no future-latent head.
    #[serde(default)]
    pub current_latent: bool,
    /// Latent tokens per frame and their width, as the model reads them (after the trainer's
    /// pooling); unused by paradigms that read no latents.
    pub latent_tokens: usize,
    pub latent_dim: usize,
    /// Task bytes kept (longer tasks are cut).
    pub text_len: usize,
    /// Description positions (BOS + bytes; longer descriptions are cut).
    pub description_len: usize,
    /// The longest description (bytes), in the form the run learns, of the corpus it was
    /// started on: the record beside `description_len`, which [`description_len_for`] derives
    /// from it unless given. Absent for older runs and other sources.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub longest_description: Option<usize>,
    /// VLAFlow's `detach_action_kv` (the paper's stop-gradient ablation): the expert reads the
    /// context's keys and values detached, so the action and latent losses train the expert
    /// alone and the context learns from the language loss only.
    #[serde(default)]
    pub detach_action_kv: bool,
    /// Where the V-JEPA latents the expert reads came from (models that read them, on a corpus
    /// whose `latents/meta.json` says): a model fed other latents reads something else.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latent_source: Option<LatentSource>,
}

/// How a corpus's V-JEPA latents were made, as its `latents/meta.json` records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LatentSource {
    /// The encoder weights' hash (`weights_hash`, `sha256:...`).
    pub weights_hash: String,
    /// The camera encoded (`view`, e.g. `observation.images.primary`).
    pub camera: String,
    /// Frames from a latent to its future (`offset`).
    pub offset: u64,
}

impl std::fmt::Display for LatentSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "offset {}, camera {}, weights {}",
            self.offset, self.camera, self.weights_hash
        )
    }
}

/// Bounds on a model configuration (a run's `config.json` is read back from disk): each far
/// above what this trainer is for, so that no claim sizes an allocation before it is checked.
pub const MAX_WIDTH: usize = 16384;
pub const MAX_HEADS: usize = 1024;
pub const MAX_DEPTH: usize = 1024;
pub const MAX_MLP_RATIO: usize = 64;
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Task bytes, description positions and latent tokens a sequence may have.
pub const MAX_SEQUENCE: usize = 65536;
/// At most this many parameters (by [`ModelConfig::minimum_parameters`]; 8 GiB of f32).
pub const MAX_PARAMETERS: u64 = 1 << 31;

impl ModelConfig {
    /// The default model (what `oxemix train` builds when no size is given): a 256-wide expert
    /// of 6 DiT blocks with 8 heads, a 128-wide context of as many blocks, MLPs 4 times their
    /// width, a 64 px image in 8 px patches, 64 task bytes and 128 description positions.
    pub fn default_size(
        paradigm: Paradigm,
        current_latent: bool,
        (latent_tokens, latent_dim): (usize, usize),
    ) -> ModelConfig {
        ModelConfig {
            paradigm,
            dim: 256,
            context_dim: 128,
            heads: 8,
            depth: 6,
            context_depth: 6,
            mlp_ratio: 4,
            image_size: 64,
            patch: 8,
            current_latent,
            latent_tokens,
            latent_dim,
            text_len: 64,
            description_len: 128,
            longest_description: None,
            detach_action_kv: false,
            latent_source: None,
        }
    }

    /// A lower bound on the parameters a model of this configuration has: the expert blocks'
    /// MLPs, the context blocks' query-key-value projections the expert reads, the byte
    /// embedding, the image patch projection and the text and image position tables, which
    /// every paradigm builds. A checkpoint smaller than these in f32 cannot hold the model (see
    /// `train::run::load_run`). Saturates instead of overflowing.
    pub fn minimum_parameters(&self) -> u64 {
        let [d, dc, depth, mlp, patch] = [
            self.dim,
            self.context_dim,
            self.depth,
            self.mlp_ratio,
            self.patch,
        ]
        .map(|v| v as u64);
        let block = (2 * mlp)
            .saturating_mul(d)
            .saturating_mul(d)
            .saturating_add(3u64.saturating_mul(dc).saturating_mul(d));
        let side = (self.image_size / self.patch.max(1)) as u64;
        let rows = (self.text_len as u64)
            .saturating_add(side.saturating_mul(side))
            .saturating_add(VOCAB as u64)
            .saturating_add(3u64.saturating_mul(patch).saturating_mul(patch));
        depth
            .saturating_mul(block)
            .saturating_add(rows.saturating_mul(dc))
    }

    pub fn check(&self) -> std::result::Result<(), String> {
        for (name, v, max) in [
            ("dim", self.dim, MAX_WIDTH),
            ("context_dim", self.context_dim, MAX_WIDTH),
            ("heads", self.heads, MAX_HEADS),
            ("depth", self.depth, MAX_DEPTH),
            ("context_depth", self.context_depth, MAX_DEPTH),
            ("mlp_ratio", self.mlp_ratio, MAX_MLP_RATIO),
            ("image_size", self.image_size, MAX_IMAGE_SIDE),
            ("patch", self.patch, MAX_IMAGE_SIDE),
            ("latent_tokens", self.latent_tokens, MAX_SEQUENCE),
            ("latent_dim", self.latent_dim, MAX_WIDTH),
            ("text_len", self.text_len, MAX_SEQUENCE),
            ("description_len", self.description_len, MAX_SEQUENCE),
        ] {
            if v > max {
                return Err(format!("{name} is {v}; at most {max}"));
            }
        }
        if self.dim == 0 || self.heads == 0 || !self.dim.is_multiple_of(self.heads) {
            return Err(format!(
                "dim {} must be a positive multiple of heads {}",
                self.dim, self.heads
            ));
        }
        if self.context_dim == 0 {
            return Err("the context width must be positive".into());
        }
        if !self.dim.is_multiple_of(2) {
            return Err(format!(
                "dim {} must be even (sinusoidal embeddings)",
                self.dim
            ));
        }
        if self.depth == 0 || self.context_depth == 0 || self.mlp_ratio == 0 {
            return Err("depth, context depth and MLP ratio must be at least 1".into());
        }
        if self.context_depth < self.depth {
            return Err(format!(
                "the context encoder has {} blocks and the expert {}: expert block i reads context block i, so the context needs at least as many",
                self.context_depth, self.depth
            ));
        }
        if self.patch == 0 || self.image_size == 0 || !self.image_size.is_multiple_of(self.patch) {
            return Err(format!(
                "the image side {} must be a positive multiple of the patch side {}",
                self.image_size, self.patch
            ));
        }
        if self.current_latent && self.paradigm.latent() {
            return Err(format!(
                "--current-latent is the control for pi and lpi; {} reads the current latents already",
                self.paradigm.name()
            ));
        }
        if self.latent_tokens == 0
            || self.latent_dim == 0
            || self.text_len == 0
            || self.description_len < 2
        {
            return Err(
                "latent tokens/width, text length must be positive, description length at least 2"
                    .into(),
            );
        }
        let n = self.minimum_parameters();
        if n > MAX_PARAMETERS {
            return Err(format!(
                "a model of this configuration has at least {n} parameters; at most {MAX_PARAMETERS}"
            ));
        }
        Ok(())
    }

    /// Whether the expert reads the current V-JEPA latents (its prefix).
    pub fn reads_latents(&self) -> bool {
        self.paradigm.latent() || self.current_latent
    }

    fn expert_latents(&self) -> usize {
        if self.reads_latents() {
            self.latent_tokens
        } else {
            0
        }
    }

    /// Image tokens of the context.
    pub fn image_tokens(&self) -> usize {
        (self.image_size / self.patch).pow(2)
    }

    /// Values of one patch (RGB).
    pub fn patch_dim(&self) -> usize {
        3 * self.patch * self.patch
    }
}

/// One batch on the host: `b` samples, each replicated `replicas` times for the flow loss.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub b: usize,
    pub replicas: usize,
    /// (b, text_len) byte tokens, PAD after the text.
    pub text: Vec<u32>,
    /// (b, image_tokens, patch_dim) the current frame's patches, pixels scaled to [-1, 1]
    /// ([`patchify`]).
    pub image: Vec<f32>,
    /// (b, latent_tokens, latent_dim) current latents (models that read them; empty otherwise).
    pub z_cur: Vec<f32>,
    /// (b, latent_tokens, latent_dim) future latents (zeros where there is none; empty for
    /// models without the latent head).
    pub z_fut: Vec<f32>,
    /// (b) 1 where the future latent exists.
    pub has_future: Vec<f32>,
    /// (b, CHUNK, ACTION_DIM) normalised actions and their mask (0 past the episode's end).
    pub actions: Vec<f32>,
    pub mask: Vec<f32>,
    /// (b, description_len) BOS + description bytes, PAD after (language paradigms).
    pub description: Vec<u32>,
    /// (b * replicas) flow times and (b * replicas, CHUNK, ACTION_DIM) noise.
    pub t: Vec<f32>,
    pub noise: Vec<f32>,
}

/// The losses of one forward pass.
pub struct Losses {
    pub total: Tensor,
    pub action: Tensor,
    pub latent: Option<Tensor>,
    pub language: Option<Tensor>,
}

/// Loss weights: L = action * L_act + latent * L_lat + language * L_lang.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    #[serde(default = "one")]
    pub action: f64,
    pub latent: f64,
    pub language: f64,
}

fn one() -> f64 {
    1.0
}

/// A context block; the last shared one of a model without the language head is keys and
/// values only (`rest` is `None`).
struct ContextBlock {
    norm1: LayerNorm,
    qkv: Linear,
    rest: Option<ContextRest>,
}

struct ContextRest {
    proj: Linear,
    norm2: LayerNorm,
    mlp: Mlp,
}

struct DitBlock {
    modulation: Linear,
    q: Linear,
    kv: Linear,
    proj: Linear,
    mlp: Mlp,
}

/// The whole model.
pub struct Model {
    pub config: ModelConfig,
    pub params: Params,
    device: Device,
    byte_embed: Tensor,
    text_pos: Tensor,
    desc_pos: Option<Tensor>,
    image_in: Linear,
    image_pos: Tensor,
    context: Vec<ContextBlock>,
    context_norm: Option<LayerNorm>,
    time_mlp: Mlp,
    action_in: Linear,
    action_mix: Mlp,
    action_pos: Tensor,
    latent_in: Option<(Mlp, Tensor)>,
    blocks: Vec<DitBlock>,
    final_modulation: Linear,
    action_out: Mlp,
    latent_out: Option<Mlp>,
}

/// The context the expert reads: the keys and values of the context positions at every shared
/// layer, (b, context_len, dim) each, and the additive key mask (b, 1, 1, context_len) that hides
/// text padding.
pub struct Context {
    pub layers: Vec<(Tensor, Tensor)>,
    pub key_mask: Tensor,
    /// (b, description_len, context_dim) description states (language paradigms, when given).
    pub description: Option<Tensor>,
}

fn ids(v: &[u32], shape: (usize, usize), dev: &Device) -> Result<Tensor> {
    Tensor::from_vec(v.to_vec(), shape, dev)
}

/// AdaLN modulation: LN(x) * (1 + scale) + shift, with per-row (n, 1, d) scale and shift.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    layer_norm(x)?
        .broadcast_mul(&(scale + 1.0)?)?
        .broadcast_add(shift)
}

/// Appends the patches of a `size` x `size` RGB image (row-major, 3 bytes a pixel) in patches of
/// `patch`: tokens row-major over the patch grid, each patch's values in (row, column, channel)
/// order, pixels scaled to [-1, 1] (`v / 127.5 - 1`).
pub fn patchify(rgb: &[u8], size: usize, patch: usize, out: &mut Vec<f32>) {
    let grid = size / patch;
    for py in 0..grid {
        for px in 0..grid {
            for y in 0..patch {
                let row = (py * patch + y) * size + px * patch;
                for &v in &rgb[row * 3..(row + patch) * 3] {
                    out.push(v as f32 / 127.5 - 1.0);
                }
            }
        }
    }
}

impl Model {
    pub fn new(
        config: ModelConfig,
        seed: u64,
        device: &Device,
    ) -> std::result::Result<Model, String> {
        config.check()?;
        Model::build(config, seed, device).map_err(|e| e.to_string())
    }

    fn build(config: ModelConfig, seed: u64, device: &Device) -> Result<Model> {
        let mut p = Params::new(seed, device);
        let d = config.dim;
        let hidden = d * config.mlp_ratio;
        // The context's own width; its attention runs at the expert's width `d` (the keys and
        // values the expert shares), as the paper aligns the expert's heads with the VLM's.
        let dc = config.context_dim;
        let context_hidden = dc * config.mlp_ratio;
        let (c, e) = (Group::Context, Group::Expert);
        let language = config.paradigm.language();
        let byte_embed = p.normal("context.byte_embed", c, &[VOCAB, dc], 0.02)?;
        let text_pos = p.normal("context.text_pos", c, &[config.text_len, dc], 0.02)?;
        let desc_pos = if language {
            Some(p.normal(
                "context.description_pos",
                c,
                &[config.description_len, dc],
                0.02,
            )?)
        } else {
            None
        };
        let image_in = Linear::new(&mut p, "context.image_in", c, config.patch_dim(), dc, true)?;
        let image_pos = p.normal("context.image_pos", c, &[config.image_tokens(), dc], 0.02)?;
        // Without the language head, blocks past the last shared one would train nothing.
        let blocks_kept = if language {
            config.context_depth
        } else {
            config.depth
        };
        let mut context = Vec::new();
        for i in 0..blocks_kept {
            let n = format!("context.block{i}");
            let norm1 = LayerNorm::new(&mut p, &format!("{n}.norm1"), c, dc)?;
            let qkv = Linear::new(&mut p, &format!("{n}.qkv"), c, dc, 3 * d, true)?;
            let rest = if language || i + 1 < blocks_kept {
                Some(ContextRest {
                    proj: Linear::new(&mut p, &format!("{n}.proj"), c, d, dc, true)?,
                    norm2: LayerNorm::new(&mut p, &format!("{n}.norm2"), c, dc)?,
                    mlp: Mlp::new(&mut p, &format!("{n}.mlp"), c, (dc, context_hidden, dc))?,
                })
            } else {
                None
            };
            context.push(ContextBlock { norm1, qkv, rest });
        }
        let context_norm = if language {
            Some(LayerNorm::new(&mut p, "context.norm", c, dc)?)
        } else {
            None
        };
        let time_mlp = Mlp::new(&mut p, "expert.time_mlp", e, (256, d, d))?;
        let action_in = Linear::new(&mut p, "expert.action_in", e, ACTION_DIM, d, true)?;
        let action_mix = Mlp::new(&mut p, "expert.action_mix", e, (2 * d, d, d))?;
        let action_pos = p.normal("expert.action_pos", e, &[CHUNK, d], 0.02)?;
        let latent_in = if config.reads_latents() {
            let mlp = Mlp::new(&mut p, "expert.latent_in", e, (config.latent_dim, d, d))?;
            let pos = p.normal("expert.latent_pos", e, &[config.latent_tokens, d], 0.02)?;
            Some((mlp, pos))
        } else {
            None
        };
        let mut blocks = Vec::new();
        for i in 0..config.depth {
            let n = format!("expert.block{i}");
            blocks.push(DitBlock {
                modulation: Linear::small(&mut p, &format!("{n}.adaln"), e, d, 6 * d, 0.02)?,
                q: Linear::new(&mut p, &format!("{n}.q"), e, d, d, true)?,
                kv: Linear::new(&mut p, &format!("{n}.kv"), e, d, 2 * d, true)?,
                proj: Linear::new(&mut p, &format!("{n}.proj"), e, d, d, true)?,
                mlp: Mlp::new(&mut p, &format!("{n}.mlp"), e, (d, hidden, d))?,
            });
        }
        let final_modulation = Linear::small(&mut p, "expert.final_adaln", e, d, 2 * d, 0.02)?;
        let action_out = Mlp::new(&mut p, "expert.action_out", e, (d, d.max(64), ACTION_DIM))?;
        let latent_out = if config.paradigm.latent() {
            Some(Mlp::new(
                &mut p,
                "expert.latent_out",
                e,
                (d, d.max(64), config.latent_dim),
            )?)
        } else {
            None
        };
        Ok(Model {
            config,
            params: p,
            device: device.clone(),
            byte_embed,
            text_pos,
            desc_pos,
            image_in,
            image_pos,
            context,
            context_norm,
            time_mlp,
            action_in,
            action_mix,
            action_pos,
            latent_in,
            blocks,
            final_modulation,
            action_out,
            latent_out,
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Encodes the context of `b` samples (their task bytes and image patches); with
    /// `description` (b, description_len) tokens the description states too, in the same
    /// prefix-LM pass.
    pub fn encode_context(
        &self,
        b: usize,
        text: &[u32],
        image: &[f32],
        description: Option<&[u32]>,
    ) -> Result<Context> {
        let cfg = &self.config;
        let dev = &self.device;
        let (lt, ni, d, dc) = (cfg.text_len, cfg.image_tokens(), cfg.dim, cfg.context_dim);
        let lc = lt + ni;
        let text_ids = ids(text, (b, lt), dev)?;
        let text_emb = self
            .byte_embed
            .index_select(&text_ids.flatten_all()?, 0)?
            .reshape((b, lt, dc))?;
        let text_emb = text_emb.broadcast_add(&self.text_pos)?;
        let patches = Tensor::from_vec(image.to_vec(), (b, ni, cfg.patch_dim()), dev)?;
        let vis = self
            .image_in
            .forward(&patches)?
            .broadcast_add(&self.image_pos)?;
        let mut parts = vec![text_emb, vis];
        let (description, desc_pos) = match (description, &self.desc_pos) {
            (Some(d), Some(p)) => (Some(d), Some(p)),
            _ => (None, None),
        };
        let ld = description.map_or(0, |_| cfg.description_len);
        if let (Some(desc), Some(desc_pos)) = (description, desc_pos) {
            let desc_ids = ids(desc, (b, ld), dev)?;
            let emb = self
                .byte_embed
                .index_select(&desc_ids.flatten_all()?, 0)?
                .reshape((b, ld, dc))?;
            parts.push(emb.broadcast_add(desc_pos)?);
        }
        let mut x = Tensor::cat(&parts, 1)?;
        // Key mask: text padding never attends; context rows never see the description;
        // description rows see the context and description bytes up to their own position.
        let l = lc + ld;
        let mut mask = vec![0f32; b * l * l];
        for s in 0..b {
            for q in 0..l {
                for k in 0..l {
                    let blocked =
                        (k < lt && text[s * lt + k] == PAD) || (k >= lc && (q < lc || k > q));
                    if blocked {
                        mask[(s * l + q) * l + k] = BLOCKED;
                    }
                }
            }
        }
        let mask = Tensor::from_vec(mask, (b, 1, l, l), dev)?;
        let mut layers = Vec::new();
        for (i, blk) in self.context.iter().enumerate() {
            let h = blk.norm1.forward(&x)?;
            let qkv = blk.qkv.forward(&h)?;
            let k = qkv.narrow(D::Minus1, d, d)?;
            let v = qkv.narrow(D::Minus1, 2 * d, d)?;
            if i < cfg.depth {
                layers.push((k.narrow(1, 0, lc)?, v.narrow(1, 0, lc)?));
            }
            let Some(rest) = &blk.rest else { break };
            let q = qkv.narrow(D::Minus1, 0, d)?;
            x = (&x
                + rest
                    .proj
                    .forward(&attention(&q, &k, &v, &mask, cfg.heads)?)?)?;
            x = (&x + rest.mlp.forward(&rest.norm2.forward(&x)?)?)?;
        }
        let mut key_mask = vec![0f32; b * lc];
        for s in 0..b {
            for k in 0..lt {
                if text[s * lt + k] == PAD {
                    key_mask[s * lc + k] = BLOCKED;
                }
            }
        }
        let description = match &self.context_norm {
            Some(norm) if ld > 0 => Some(norm.forward(&x.narrow(1, lc, ld)?)?),
            _ => None,
        };
        Ok(Context {
            layers,
            key_mask: Tensor::from_vec(key_mask, (b, 1, 1, lc), dev)?,
            description,
        })
    }

    /// Writes the action description for one sample (language paradigms): greedy next-byte
    /// decoding from BOS until EOS or `description_len - 1` bytes. Training never needs it (the
    /// paper generates no text at inference either); it shows what the language head learned.
    pub fn describe(&self, text: &[u32], image: &[f32]) -> Result<String> {
        let ld = self.config.description_len;
        if !self.config.paradigm.language() {
            candle_core::bail!(
                "the {} paradigm has no language head",
                self.config.paradigm.name()
            );
        }
        let mut out: Vec<u8> = Vec::new();
        while out.len() + 1 < ld {
            let mut desc = vec![BOS];
            desc.extend(out.iter().map(|&b| b as u32));
            let pos = desc.len() - 1;
            desc.resize(ld, PAD);
            let ctx = self.encode_context(1, text, image, Some(&desc))?;
            let states = ctx
                .description
                .expect("a language paradigm encodes the description");
            let state = states.get(0)?.get(pos)?.unsqueeze(1)?;
            let logits = self
                .byte_embed
                .matmul(&state)?
                .squeeze(1)?
                .to_vec1::<f32>()?;
            let next = (0..VOCAB)
                .filter(|&v| v < 256 || v == EOS as usize)
                .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
                .unwrap_or(EOS as usize);
            if next == EOS as usize {
                break;
            }
            out.push(next as u8);
        }
        Ok(String::from_utf8_lossy(&out).into_owned())
    }

    /// The language loss of a batch alone (language paradigms; `None` otherwise): the context
    /// pass with the description, without the expert.
    pub fn language_loss_of(&self, batch: &Batch) -> Result<Option<Tensor>> {
        if !self.config.paradigm.language() {
            return Ok(None);
        }
        let ctx =
            self.encode_context(batch.b, &batch.text, &batch.image, Some(&batch.description))?;
        match &ctx.description {
            Some(states) => Ok(Some(self.language_loss(
                states,
                &batch.description,
                batch.b,
            )?)),
            None => Ok(None),
        }
    }

    /// Next-byte cross-entropy of the description, averaged over its real (non-PAD) targets.
    fn language_loss(&self, states: &Tensor, description: &[u32], b: usize) -> Result<Tensor> {
        let ld = self.config.description_len;
        let logits = states
            .reshape((b * ld, self.config.context_dim))?
            .matmul(&self.byte_embed.t()?)?;
        let logp = log_softmax(&logits)?;
        let mut targets = Vec::with_capacity(b * ld);
        let mut weight = Vec::with_capacity(b * ld);
        for s in 0..b {
            for target in language_targets(&description[s * ld..(s + 1) * ld]) {
                targets.push(if target == PAD { 0 } else { target });
                weight.push(if target == PAD { 0f32 } else { 1.0 });
            }
        }
        let n: f32 = weight.iter().sum();
        let targets = Tensor::from_vec(targets, (b * ld, 1), &self.device)?;
        let picked = logp.gather(&targets, 1)?.squeeze(1)?;
        let weight = Tensor::from_vec(weight, b * ld, &self.device)?;
        (picked * weight)?.sum_all()?.neg()? / n.max(1.0) as f64
    }

    /// The expert on `n = b * replicas` rows: noisy chunks `x_t` (n, CHUNK, ACTION_DIM) at times
    /// `t`, reading the context `ctx` and the current latents `z_cur` of the `b` samples (rows
    /// `i * replicas ..` belong to sample `i`). Returns the velocity (n, CHUNK, ACTION_DIM) and
    /// the future-latent prediction (latent paradigms).
    pub fn expert(
        &self,
        ctx: &Context,
        replicas: usize,
        z_cur: Option<&Tensor>,
        x_t: &Tensor,
        t: &[f32],
    ) -> Result<(Tensor, Option<Tensor>)> {
        let cfg = &self.config;
        let dev = &self.device;
        let n = t.len();
        let d = cfg.dim;
        let c = self
            .time_mlp
            .forward(&sincos(t, 256, 10_000.0, dev)?)?
            .silu()?;
        let t_discrete: Vec<f32> = t.iter().map(|t| (t * 1000.0).floor()).collect();
        let tb = sincos(&t_discrete, d, 10_000.0, dev)?
            .unsqueeze(1)?
            .broadcast_as((n, CHUNK, d))?;
        let a = Tensor::cat(&[self.action_in.forward(x_t)?, tb.contiguous()?], 2)?;
        let a = self
            .action_mix
            .forward(&a)?
            .silu()?
            .broadcast_add(&self.action_pos)?;
        let nl = cfg.expert_latents();
        let mut x = match (&self.latent_in, z_cur) {
            (Some((mlp, pos)), Some(z)) => {
                let z = self.replicate(&mlp.forward(z)?.broadcast_add(pos)?, replicas)?;
                Tensor::cat(&[z, a], 1)?
            }
            _ => a,
        };
        let le = nl + CHUNK;
        // Expert queries over [context ; expert tokens]: the context's padding stays hidden,
        // latent queries do not see action tokens, action queries see everything.
        let lc = ctx.key_mask.dim(3)?;
        let mut own = vec![0f32; le * le];
        for q in 0..nl {
            for k in nl..le {
                own[q * le + k] = BLOCKED;
            }
        }
        let own = Tensor::from_vec(own, (1, 1, le, le), dev)?.broadcast_as((n, 1, le, le))?;
        let ctx_mask = self
            .replicate(&ctx.key_mask, replicas)?
            .broadcast_as((n, 1, le, lc))?;
        let mask = Tensor::cat(&[ctx_mask.contiguous()?, own.contiguous()?], 3)?;
        for (blk, (k_ctx, v_ctx)) in self.blocks.iter().zip(&ctx.layers) {
            // `detach_action_kv`: no gradient from the expert into the context.
            let (k_ctx, v_ctx) = if cfg.detach_action_kv {
                (k_ctx.detach(), v_ctx.detach())
            } else {
                (k_ctx.clone(), v_ctx.clone())
            };
            let m = blk.modulation.forward(&c)?.unsqueeze(1)?;
            let chunk = |i: usize| m.narrow(2, i * d, d);
            let h = modulate(&x, &chunk(0)?, &chunk(1)?)?;
            // The context's keys and values are the same for every replica of a sample: made
            // once per sample by the context block, then repeated.
            let kv = blk.kv.forward(&h)?;
            let k = Tensor::cat(
                &[
                    &self.replicate(&k_ctx, replicas)?,
                    &kv.narrow(D::Minus1, 0, d)?,
                ],
                1,
            )?;
            let v = Tensor::cat(
                &[
                    &self.replicate(&v_ctx, replicas)?,
                    &kv.narrow(D::Minus1, d, d)?,
                ],
                1,
            )?;
            let att = attention(&blk.q.forward(&h)?, &k, &v, &mask, cfg.heads)?;
            x = (&x + blk.proj.forward(&att)?.broadcast_mul(&chunk(2)?)?)?;
            let h = modulate(&x, &chunk(3)?, &chunk(4)?)?;
            x = (&x + blk.mlp.forward(&h)?.broadcast_mul(&chunk(5)?)?)?;
        }
        let m = self.final_modulation.forward(&c)?.unsqueeze(1)?;
        let x = modulate(&x, &m.narrow(2, 0, d)?, &m.narrow(2, d, d)?)?;
        let v = self.action_out.forward_relu(&x.narrow(1, nl, CHUNK)?)?;
        let z = match &self.latent_out {
            Some(head) if nl > 0 => Some(head.forward(&x.narrow(1, 0, nl)?)?),
            _ => None,
        };
        Ok((v, z))
    }

    /// Rows `i * replicas .. (i + 1) * replicas` repeat sample `i`.
    fn replicate(&self, x: &Tensor, replicas: usize) -> Result<Tensor> {
        if replicas == 1 {
            return Ok(x.clone());
        }
        let b = x.dim(0)?;
        let idx: Vec<u32> = (0..b as u32)
            .flat_map(|i| std::iter::repeat_n(i, replicas))
            .collect();
        x.contiguous()?
            .index_select(&Tensor::from_vec(idx, b * replicas, &self.device)?, 0)
    }

    /// The current latents of a batch as the expert reads them (`None` for models without).
    fn current_latents(&self, b: usize, z_cur: &[f32]) -> Result<Option<Tensor>> {
        let cfg = &self.config;
        if !cfg.reads_latents() {
            return Ok(None);
        }
        let shape = (b, cfg.latent_tokens, cfg.latent_dim);
        if z_cur.len() != b * cfg.latent_tokens * cfg.latent_dim {
            candle_core::bail!(
                "the batch has {} current-latent values, the model reads {b} x {} x {}",
                z_cur.len(),
                cfg.latent_tokens,
                cfg.latent_dim
            );
        }
        Ok(Some(Tensor::from_vec(z_cur.to_vec(), shape, &self.device)?))
    }

    /// The training losses of a batch (the objective exactly as the paper).
    pub fn losses(&self, batch: &Batch, weights: Weights) -> Result<Losses> {
        let cfg = &self.config;
        let dev = &self.device;
        let (b, r) = (batch.b, batch.replicas);
        let n = b * r;
        let lang = cfg.paradigm.language() && weights.language > 0.0;
        let ctx = self.encode_context(
            b,
            &batch.text,
            &batch.image,
            lang.then_some(&batch.description[..]),
        )?;
        let language = match &ctx.description {
            Some(states) => Some(self.language_loss(states, &batch.description, b)?),
            None => None,
        };
        let shape = (b, CHUNK, ACTION_DIM);
        let a = self.replicate(&Tensor::from_vec(batch.actions.clone(), shape, dev)?, r)?;
        let mask = self.replicate(&Tensor::from_vec(batch.mask.clone(), shape, dev)?, r)?;
        let eps = Tensor::from_vec(batch.noise.clone(), (n, CHUNK, ACTION_DIM), dev)?;
        let t = Tensor::from_vec(batch.t.clone(), (n, 1, 1), dev)?;
        // x_t = (1 - t) eps + t a; the target velocity is a - eps.
        let x_t = (eps.broadcast_mul(&(1.0 - &t)?)? + a.broadcast_mul(&t)?)?;
        let target = (&a - &eps)?;
        let z_cur = self.current_latents(b, &batch.z_cur)?;
        let (v, z_pred) = self.expert(&ctx, r, z_cur.as_ref(), &x_t, &batch.t)?;
        let valid = mask.sum_all()?.to_scalar::<f32>()?;
        let action = ((v - target)?.sqr()? * &mask)?.sum_all()? / (valid.max(1.0) as f64);
        let action = action?;
        let latent = match z_pred {
            Some(z_pred) => {
                let z_shape = (b, cfg.latent_tokens, cfg.latent_dim);
                let fut =
                    self.replicate(&Tensor::from_vec(batch.z_fut.clone(), z_shape, dev)?, r)?;
                let has = self.replicate(
                    &Tensor::from_vec(batch.has_future.clone(), (b, 1, 1), dev)?,
                    r,
                )?;
                let count = batch.has_future.iter().sum::<f32>()
                    * (r * cfg.latent_tokens * cfg.latent_dim) as f32;
                let se = (z_pred - fut)?.sqr()?.broadcast_mul(&has)?.sum_all()?;
                Some((se / (count.max(1.0) as f64))?)
            }
            None => None,
        };
        let mut total = (&action * weights.action)?;
        if let Some(l) = &latent {
            total = (total + (l * weights.latent)?)?;
        }
        if let Some(l) = &language {
            total = (total + (l * weights.language)?)?;
        }
        Ok(Losses {
            total,
            action,
            latent,
            language,
        })
    }

    /// Actions for `b` samples by `steps` Euler steps from the given noise (b, CHUNK, ACTION_DIM):
    /// t = k / steps, x += v / steps. Returns the chunk and the last step's future-latent
    /// prediction (latent paradigms).
    pub fn sample(
        &self,
        batch: &Batch,
        noise: Vec<f32>,
        steps: usize,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let b = batch.b;
        let ctx = self.encode_context(b, &batch.text, &batch.image, None)?;
        let z = self.current_latents(b, &batch.z_cur)?;
        let mut x = Tensor::from_vec(noise, (b, CHUNK, ACTION_DIM), &self.device)?;
        let mut z_pred = None;
        for k in 0..steps {
            let t = vec![k as f32 / steps as f32; b];
            let (v, zp) = self.expert(&ctx, 1, z.as_ref(), &x, &t)?;
            x = (x + (v / steps as f64)?)?.detach();
            z_pred = zp.map(|z| z.detach());
        }
        Ok((x, z_pred))
    }
}

/// The bytes of `s` as tokens, cut to `len` and padded.
pub fn text_tokens(s: &str, len: usize, out: &mut Vec<u32>) {
    let bytes = s.as_bytes();
    out.extend(bytes.iter().take(len).map(|&c| c as u32));
    out.extend(std::iter::repeat_n(PAD, len.saturating_sub(bytes.len())));
}

/// What the language head learns at each position of one sample's description tokens (BOS,
/// bytes, PAD): the next token, EOS after the last byte, PAD (no target) from there on. A
/// description of n bytes has n + 1 targets, its bytes and EOS, on its n + 1 positions.
pub fn language_targets(tokens: &[u32]) -> Vec<u32> {
    (0..tokens.len())
        .map(|i| {
            let next = tokens.get(i + 1).copied().unwrap_or(PAD);
            match (tokens[i], next) {
                (PAD, _) => PAD,
                (_, PAD) => EOS,
                (_, next) => next,
            }
        })
        .collect()
}

/// The description positions that hold a description of `bytes` bytes whole: BOS and the
/// bytes (EOS is the last byte's target and takes no position), rounded up to a multiple of 64.
pub fn description_len_for(bytes: usize) -> usize {
    (bytes + 1).div_ceil(64) * 64
}

/// BOS and the bytes of `s`, cut to `len` positions and padded.
pub fn description_tokens(s: &str, len: usize, out: &mut Vec<u32>) {
    out.push(BOS);
    text_tokens(s, len - 1, out);
}
/// Pre-training or fine-tuning: the loss weights of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// lambda_lat 1 (1:1 with the action loss), lambda_lang 0.1.
    Pretrain,
    /// lambda_lat 0.1, no language loss, from a pre-trained run's weights.
    Finetune,
    /// The paper's "w/o PT" rows: the fine-tuning weights and schedule from random weights.
    FinetuneScratch,
}

impl Stage {
    /// The names [`Stage::parse`] takes.
    pub const NAMES: &'static [&'static str] = &["pretrain", "finetune", "finetune-scratch"];

    pub fn parse(s: &str) -> std::result::Result<Stage, String> {
        match s {
            "pretrain" => Ok(Stage::Pretrain),
            "finetune" => Ok(Stage::Finetune),
            "finetune-scratch" => Ok(Stage::FinetuneScratch),
            _ => Err(format!(
                "unknown stage '{s}': use pretrain, finetune or finetune-scratch"
            )),
        }
    }

    pub fn weights(self) -> Weights {
        match self {
            Stage::Pretrain => Weights {
                action: 1.0,
                latent: 1.0,
                language: 0.1,
            },
            Stage::Finetune | Stage::FinetuneScratch => Weights {
                action: 1.0,
                latent: 0.1,
                language: 0.0,
            },
        }
    }

    /// Whether the stage fine-tunes (its warmup is the fine-tuning schedule's).
    pub fn fine_tunes(self) -> bool {
        self != Stage::Pretrain
    }
}
