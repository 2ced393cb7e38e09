//! What a training step consumes, independent of where it comes from: a [`Sample`] on the host,
//! the [`Source`] that gives them, and [`make_batch`], which tokenises, patchifies and draws the
//! flow-matching noise. Kept apart from [`crate::data`] (the corpus reader) so that the model and
//! its optimiser build without the corpus's readers (the `corpus` feature), as the GPU bench does.

use crate::model::{
    description_tokens, patchify, text_tokens, Batch, ModelConfig, ACTION_DIM, CHUNK,
};
use crate::rng::{flow_time, Rng};

/// One training or evaluation sample, on the host.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Which of the source's [`Source::datasets`] it comes from.
    pub dataset: usize,
    pub task: String,
    /// The current frame: `image_size` x `image_size` RGB, row-major.
    pub image: Vec<u8>,
    /// (latent_tokens * latent_dim) values, as the model reads them; empty for a source opened
    /// without latents.
    pub z_cur: Vec<f32>,
    pub z_fut: Option<Vec<f32>>,
    /// (CHUNK * ACTION_DIM) normalised actions and their 0/1 mask.
    pub actions: Vec<f32>,
    pub mask: Vec<f32>,
    pub description: String,
}

/// Where samples come from. Implementations must be deterministic: the same `rng` state gives
/// the same sample.
pub trait Source: Send + Sync {
    /// (tokens, width) of one frame's latent as samples carry it; `None` for a source without
    /// latents.
    fn latent_shape(&self) -> Option<(usize, usize)>;
    /// The side of the square images samples carry.
    fn image_size(&self) -> usize;
    /// The datasets samples name by position.
    fn datasets(&self) -> Vec<String>;
    fn train_sample(&self, rng: &mut Rng) -> Result<Sample, String>;
    /// The held-out samples, in a fixed order.
    fn eval_samples(&self) -> Result<Vec<Sample>, String>;
}

/// Builds the host batch of `samples`, each replicated `replicas` times with its own flow time
/// and noise drawn from `noise`.
pub fn make_batch(
    cfg: &ModelConfig,
    samples: &[Sample],
    replicas: usize,
    noise: &mut Rng,
) -> Batch {
    let b = samples.len();
    let zn = cfg.latent_tokens * cfg.latent_dim;
    let (latents, future) = (cfg.reads_latents(), cfg.paradigm.latent());
    let mut batch = Batch {
        b,
        replicas,
        text: Vec::with_capacity(b * cfg.text_len),
        image: Vec::with_capacity(b * cfg.image_tokens() * cfg.patch_dim()),
        z_cur: Vec::with_capacity(if latents { b * zn } else { 0 }),
        z_fut: Vec::with_capacity(if future { b * zn } else { 0 }),
        has_future: Vec::with_capacity(b),
        actions: Vec::with_capacity(b * CHUNK * ACTION_DIM),
        mask: Vec::with_capacity(b * CHUNK * ACTION_DIM),
        description: Vec::with_capacity(b * cfg.description_len),
        t: Vec::with_capacity(b * replicas),
        noise: Vec::with_capacity(b * replicas * CHUNK * ACTION_DIM),
    };
    for s in samples {
        text_tokens(&s.task, cfg.text_len, &mut batch.text);
        patchify(&s.image, cfg.image_size, cfg.patch, &mut batch.image);
        if latents {
            batch.z_cur.extend_from_slice(&s.z_cur);
        }
        match &s.z_fut {
            Some(z) if future => {
                batch.z_fut.extend_from_slice(z);
                batch.has_future.push(1.0);
            }
            _ => {
                if future {
                    batch.z_fut.extend(std::iter::repeat_n(0.0, zn));
                }
                batch.has_future.push(0.0);
            }
        }
        batch.actions.extend_from_slice(&s.actions);
        batch.mask.extend_from_slice(&s.mask);
        description_tokens(&s.description, cfg.description_len, &mut batch.description);
    }
    for _ in 0..b * replicas {
        batch.t.push(flow_time(noise) as f32);
        batch
            .noise
            .extend((0..CHUNK * ACTION_DIM).map(|_| noise.normal() as f32));
    }
    batch
}

/// The fixed random batch the trainer benchmarks step on (`oxemix bench train`, `gpu-bench
/// train`): text of 30 bytes, a 60-byte description, uniform random pixels, normal latents,
/// uniform actions with the right arm valid.
pub fn synthetic_batch(cfg: &ModelConfig, b: usize, replicas: usize) -> Batch {
    let mut r = Rng::new(1);
    let samples: Vec<Sample> = (0..b)
        .map(|_| {
            let mut mask = vec![0f32; 16 * 14];
            for k in 0..16 {
                mask[k * 14 + 7..k * 14 + 14]
                    .iter_mut()
                    .for_each(|m| *m = 1.0);
            }
            let word = |r: &mut Rng, n: usize| -> String {
                (0..n).map(|_| (b'a' + r.below(26) as u8) as char).collect()
            };
            Sample {
                dataset: 0,
                task: word(&mut r, 30),
                image: (0..cfg.image_size * cfg.image_size * 3)
                    .map(|_| r.below(256) as u8)
                    .collect(),
                z_cur: (0..cfg.latent_tokens * cfg.latent_dim)
                    .map(|_| r.normal() as f32)
                    .collect(),
                z_fut: Some(
                    (0..cfg.latent_tokens * cfg.latent_dim)
                        .map(|_| r.normal() as f32)
                        .collect(),
                ),
                actions: (0..16 * 14)
                    .map(|_| r.uniform() as f32 * 2.0 - 1.0)
                    .collect(),
                mask,
                description: word(&mut r, 60),
            }
        })
        .collect();
    make_batch(cfg, &samples, replicas, &mut Rng::new(2))
}

/// What [`fixed_batch_steps`] measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedBatchSteps {
    pub parameters: usize,
    pub first_loss: f64,
    pub last_loss: f64,
    /// Seconds of the timed steps, wall-clock and CPU (as `cpu_seconds` reads it).
    pub wall_s: f64,
    pub cpu_s: f64,
}

/// The optimiser every trainer benchmark steps with: AdamW at a constant 1e-4, betas (0.9,
/// 0.95), clipping at 1.0, for `steps` timed steps after one warm-up.
pub fn benchmark_optim(steps: usize) -> crate::optim::OptimConfig {
    crate::optim::OptimConfig {
        lr_context: 1e-4,
        lr_expert: 1e-4,
        min_lr: 1e-4,
        warmup: 0,
        steps: steps as u64 + 1,
        beta1: 0.9,
        beta2: 0.95,
        eps: 1e-8,
        weight_decay: 1e-8,
        clip_norm: 1.0,
    }
}

/// The trainer benchmarks' measurement (`oxemix bench train`, `gpu-bench train`): a new model
/// of `cfg` on `device` takes one untimed warm-up step and then `steps` timed full training
/// steps (forward, backward, AdamW at a constant 1e-4, betas (0.9, 0.95), clipping at 1.0, the
/// pre-training loss weights) on [`synthetic_batch`]. `cpu_seconds` reads the process's CPU
/// time; the device is synchronised before each reading of the clocks.
pub fn fixed_batch_steps(
    cfg: &ModelConfig,
    batch: usize,
    replicas: usize,
    steps: usize,
    device: &candle_core::Device,
    cpu_seconds: impl Fn() -> f64,
) -> Result<FixedBatchSteps, String> {
    let e = |e: candle_core::Error| e.to_string();
    let model = crate::Model::new(cfg.clone(), 0, device)?;
    let mut opt = crate::optim::AdamW::new(&model.params, benchmark_optim(steps)).map_err(e)?;
    let b = synthetic_batch(cfg, batch, replicas);
    let weights = crate::Stage::Pretrain.weights();
    let mut step = || -> candle_core::Result<f64> {
        let l = model.losses(&b, weights)?;
        let g = l.total.backward()?;
        opt.step(&g)?;
        Ok(l.total.to_scalar::<f32>()? as f64)
    };
    let first_loss = step().map_err(e)?;
    device.synchronize().map_err(e)?;
    let (t0, c0) = (std::time::Instant::now(), cpu_seconds());
    let mut last_loss = first_loss;
    for _ in 0..steps {
        last_loss = step().map_err(e)?;
    }
    device.synchronize().map_err(e)?;
    Ok(FixedBatchSteps {
        parameters: model.params.count(),
        first_loss,
        last_loss,
        wall_s: t0.elapsed().as_secs_f64(),
        cpu_s: cpu_seconds() - c0,
    })
}
