//! The layers, written from candle's differentiable tensor ops only.
//!
//! candle's fused `softmax_last_dim`, `layer_norm`, `rms_norm`, `sdpa` and rope kernels (and
//! `LayerNorm::forward`/`RmsNorm::forward`, which route into them) pass no gradient and raise no
//! error. Nothing here uses them: softmax and layer norm are spelled out, and
//! `every_parameter_gets_a_gradient` (tests/gradients.rs) checks the result.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor, Var, D};

use crate::rng::Rng;

/// Which optimiser group a parameter belongs to (each has its own learning rate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Group {
    /// The text encoder and the visual projection: the VLM's place in the paper.
    Context,
    /// The DiT action expert with its encoders and decoders.
    Expert,
}

/// Every trainable tensor by name, created with seeded values (never candle's generator).
pub struct Params {
    pub vars: BTreeMap<String, (Group, Var)>,
    rng: Rng,
    device: Device,
}

impl Params {
    pub fn new(seed: u64, device: &Device) -> Params {
        Params {
            vars: BTreeMap::new(),
            rng: Rng::new(seed),
            device: device.clone(),
        }
    }

    fn add(
        &mut self,
        name: &str,
        group: Group,
        shape: &[usize],
        mut f: impl FnMut(&mut Rng) -> f32,
    ) -> Result<Tensor> {
        assert!(!self.vars.contains_key(name), "parameter {name} made twice");
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| f(&mut self.rng)).collect();
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, &self.device)?)?;
        let t = var.as_tensor().clone();
        self.vars.insert(name.to_string(), (group, var));
        Ok(t)
    }

    /// Normal(0, std).
    pub fn normal(
        &mut self,
        name: &str,
        group: Group,
        shape: &[usize],
        std: f64,
    ) -> Result<Tensor> {
        self.add(name, group, shape, |r| (r.normal() * std) as f32)
    }

    /// Uniform(-a, a).
    pub fn uniform(&mut self, name: &str, group: Group, shape: &[usize], a: f64) -> Result<Tensor> {
        self.add(name, group, shape, |r| {
            ((r.uniform() * 2.0 - 1.0) * a) as f32
        })
    }

    pub fn constant(
        &mut self,
        name: &str,
        group: Group,
        shape: &[usize],
        v: f32,
    ) -> Result<Tensor> {
        self.add(name, group, shape, |_| v)
    }

    /// All parameters as name -> tensor (what a checkpoint holds).
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, (_, v))| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Overwrites every parameter from `loaded`, which must hold exactly these names and shapes.
    pub fn load(
        &self,
        loaded: &std::collections::HashMap<String, Tensor>,
        what: &str,
    ) -> std::result::Result<(), String> {
        for (name, (_, var)) in &self.vars {
            let t = loaded
                .get(name)
                .ok_or_else(|| format!("{what}: no tensor '{name}', which this model needs"))?;
            if t.dims() != var.dims() {
                return Err(format!(
                    "{what}: '{name}' is {:?}, the model needs {:?}",
                    t.dims(),
                    var.dims()
                ));
            }
            var.set(&t.to_dtype(DType::F32).map_err(|e| e.to_string())?)
                .map_err(|e| format!("{what}: '{name}': {e}"))?;
        }
        if let Some(extra) = loaded.keys().find(|k| !self.vars.contains_key(*k)) {
            return Err(format!(
                "{what}: tensor '{extra}' is not a parameter of this model"
            ));
        }
        Ok(())
    }

    /// Sets every parameter from `loaded`, which may hold more (a checkpoint of a model with
    /// heads this one drops): returns those extra names, sorted. A parameter `loaded` lacks, or
    /// holds in another shape, is an error naming it.
    pub fn load_subset(
        &self,
        loaded: &std::collections::HashMap<String, Tensor>,
        what: &str,
    ) -> std::result::Result<Vec<String>, String> {
        let mut dropped: Vec<String> = loaded
            .keys()
            .filter(|k| !self.vars.contains_key(*k))
            .cloned()
            .collect();
        dropped.sort();
        let kept: std::collections::HashMap<String, Tensor> = loaded
            .iter()
            .filter(|(k, _)| self.vars.contains_key(*k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        self.load(&kept, what)?;
        Ok(dropped)
    }

    pub fn count(&self) -> usize {
        self.vars.values().map(|(_, v)| v.elem_count()).sum()
    }
}

/// y = x W^T + b, over the last dimension of x of any rank.
pub struct Linear {
    w: Tensor,
    b: Option<Tensor>,
}

impl Linear {
    /// Xavier-uniform weights, zero bias.
    pub fn new(
        p: &mut Params,
        name: &str,
        group: Group,
        fan_in: usize,
        fan_out: usize,
        bias: bool,
    ) -> Result<Linear> {
        let a = (6.0 / (fan_in + fan_out) as f64).sqrt();
        let w = p.uniform(&format!("{name}.weight"), group, &[fan_out, fan_in], a)?;
        let b = if bias {
            Some(p.constant(&format!("{name}.bias"), group, &[fan_out], 0.0)?)
        } else {
            None
        };
        Ok(Linear { w, b })
    }

    /// Normal(0, std) weights, zero bias (the AdaLN modulation: small, not zero, so every
    /// layer it gates gets a gradient from the first step).
    pub fn small(
        p: &mut Params,
        name: &str,
        group: Group,
        fan_in: usize,
        fan_out: usize,
        std: f64,
    ) -> Result<Linear> {
        let w = p.normal(&format!("{name}.weight"), group, &[fan_out, fan_in], std)?;
        let b = Some(p.constant(&format!("{name}.bias"), group, &[fan_out], 0.0)?);
        Ok(Linear { w, b })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let last = dims[dims.len() - 1];
        let rows = x.elem_count() / last;
        let y = x.reshape((rows, last))?.matmul(&self.w.t()?)?;
        let y = match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        *out.last_mut().expect("rank >= 1") = self.w.dim(0)?;
        y.reshape(out)
    }
}

/// Layer norm over the last dimension, eps 1e-6; with a learned scale and shift or without
/// (the DiT blocks, whose AdaLN supplies them).
pub struct LayerNorm {
    affine: Option<(Tensor, Tensor)>,
}

impl LayerNorm {
    pub fn new(p: &mut Params, name: &str, group: Group, dim: usize) -> Result<LayerNorm> {
        let w = p.constant(&format!("{name}.weight"), group, &[dim], 1.0)?;
        let b = p.constant(&format!("{name}.bias"), group, &[dim], 0.0)?;
        Ok(LayerNorm {
            affine: Some((w, b)),
        })
    }

    pub fn plain() -> LayerNorm {
        LayerNorm { affine: None }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = layer_norm(x)?;
        match &self.affine {
            Some((w, b)) => y.broadcast_mul(w)?.broadcast_add(b),
            None => Ok(y),
        }
    }
}

/// (x - mean) / sqrt(var + 1e-6) over the last dimension: the fused kernel on CPU, the
/// differentiable composition elsewhere.
pub fn layer_norm(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        return x.contiguous()?.apply_op1(crate::fused::Norm);
    }
    layer_norm_composed(x)
}

/// The same from differentiable primitive ops (the reference the fused kernel is tested on).
pub fn layer_norm_composed(x: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + 1e-6)?.sqrt()?)
}

/// Softmax over the last dimension, from differentiable ops (the max is a constant shift).
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// log-softmax over the last dimension.
pub fn log_softmax(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let xs = x.broadcast_sub(&m)?;
    xs.broadcast_sub(&xs.exp()?.sum_keepdim(D::Minus1)?.log()?)
}

/// Multi-head attention of `q` (B, Lq, d) over `k`, `v` (B, Lk, d) with an additive mask
/// broadcastable to (B, heads, Lq, Lk).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: &Tensor,
    heads: usize,
) -> Result<Tensor> {
    let (b, lq, d) = q.dims3()?;
    let lk = k.dim(1)?;
    let hd = d / heads;
    let split = |x: &Tensor, l: usize| x.reshape((b, l, heads, hd))?.transpose(1, 2)?.contiguous();
    let (q, k, v) = (split(q, lq)?, split(k, lk)?, split(v, lk)?);
    let scale = 1.0 / (hd as f64).sqrt();
    let scores = q.matmul(&k.transpose(2, 3)?.contiguous()?)?;
    let p = if q.device().is_cpu() {
        let mask = mask.broadcast_as((b, 1, lq, lk))?.contiguous()?;
        scores.apply_op2(
            &mask,
            crate::fused::MaskedSoftmax {
                scale: scale as f32,
            },
        )?
    } else {
        softmax(&(scores * scale)?.broadcast_add(mask)?)?
    };
    p.matmul(&v)?.transpose(1, 2)?.reshape((b, lq, d))
}

/// The value that blocks an attention entry (finite, so a fully blocked row cannot make NaN).
pub const BLOCKED: f32 = -1e9;

/// Sinusoidal embedding of scalars `t` (N) into `dim` values: [cos(t f_i) | sin(t f_i)] with
/// f_i = max_period^(-i / (dim/2)).
pub fn sincos(t: &[f32], dim: usize, max_period: f64, device: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(t.len() * dim);
    for &x in t {
        let row: Vec<f32> = (0..half)
            .map(|i| (x as f64 * max_period.powf(-(i as f64) / half as f64)) as f32)
            .collect();
        out.extend(row.iter().map(|a| a.cos()));
        out.extend(row.iter().map(|a| a.sin()));
    }
    Tensor::from_vec(out, (t.len(), dim), device)
}

/// GELU (erf form) MLP: Linear -> GELU -> Linear.
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(
        p: &mut Params,
        name: &str,
        group: Group,
        dims: (usize, usize, usize),
    ) -> Result<Mlp> {
        Ok(Mlp {
            fc1: Linear::new(p, &format!("{name}.fc1"), group, dims.0, dims.1, true)?,
            fc2: Linear::new(p, &format!("{name}.fc2"), group, dims.1, dims.2, true)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu_erf()?)
    }

    /// The same with ReLU (the action decoder's activation).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.relu()?)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn softmax_and_layer_norm_match_their_definitions_and_pass_gradients() {
        let dev = Device::Cpu;
        let x =
            Var::from_tensor(&Tensor::new(&[[1.0f32, 2.0, 4.0], [0.5, -1.0, 3.0]], &dev).unwrap())
                .unwrap();
        let s = softmax(x.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        let e: Vec<f32> = [1.0f32, 2.0, 4.0].iter().map(|v| v.exp()).collect();
        let z: f32 = e.iter().sum();
        for i in 0..3 {
            assert!((s[0][i] - e[i] / z).abs() < 1e-6);
        }
        let ln = layer_norm(x.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        let m = 7.0f32 / 3.0;
        let var = ((1.0 - m).powi(2) + (2.0 - m).powi(2) + (4.0 - m).powi(2)) / 3.0;
        assert!((ln[0][2] - (4.0 - m) / (var + 1e-6).sqrt()).abs() < 1e-5);
        // A weighted sum so the gradients are not identically zero by symmetry.
        let w = Tensor::new(&[[1.0f32, -2.0, 0.5], [0.3, 0.2, -1.0]], &dev).unwrap();
        for y in [
            softmax(x.as_tensor()).unwrap(),
            layer_norm(x.as_tensor()).unwrap(),
            log_softmax(x.as_tensor()).unwrap(),
        ] {
            let g = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let g = g
                .get(x.as_tensor())
                .unwrap()
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(g > 1e-4, "no gradient through the op");
        }
    }
}
