//! oxemix's slim trainer: a pi0-style flow-matching action expert that trains straight from a
//! built corpus, for VLAFlow's four paradigms (MindPI, MindLPI, MindWPI, MindLWPI), in candle.
//!
//! - [`model`]: the context encoder, the DiT action expert, the losses and Euler sampling.
//! - [`batch`]: what a step consumes ([`Sample`], [`Source`]) and the batches made of them.
//! - [`data`]: samples from a corpus (actions, masks, latents, descriptions).
//! - [`optim`]: AdamW with two learning-rate groups, warmup + cosine, gradient clipping.
//! - [`run`]: the training loop, checkpoints, resume, evaluation and the [`run::Policy`] API.
//! - [`nn`]: layers from differentiable ops only; [`rng`]: seeded host-side randomness.
//!
//! [`data`] and [`run`] read corpora (LeRobot parquet and video) and sit behind the default
//! `corpus` feature; without it the crate is the model, its optimiser and its batches alone,
//! with no FFmpeg (the GPU bench, `crates/gpu-bench`).

pub mod batch;
#[cfg(feature = "corpus")]
pub mod data;
mod fused;
pub mod model;
pub mod nn;
pub mod optim;
pub mod rng;
#[cfg(feature = "corpus")]
pub mod run;

pub use batch::{Sample, Source};
#[cfg(feature = "corpus")]
pub use data::{ChunkTiming, Corpus, CorpusOptions, Language, NormMode, Normalization};
pub use model::{LatentSource, Model, ModelConfig, Paradigm, Stage};
#[cfg(feature = "corpus")]
pub use run::{
    evaluate, train, EvalMetrics, Init, Observation, Policy, RunConfig, StepMetrics, TrainError,
};

/// Keeps freed tensor buffers in the process instead of handing them back to the kernel.
///
/// candle allocates a fresh buffer for every op and its gradient; with glibc's defaults most of
/// them are mmap'ed and unmapped again, so each step pays page faults, page zeroing and TLB
/// shootdowns between threads (a third of a step's time on the benchmark model). Raising the
/// mmap threshold to its maximum (32 MiB) and the trim threshold to 1 GiB made a training step
/// 1.3-1.5x faster (docs/PERFORMANCE.md). Call once, before training. No-op off glibc.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_TOP_PAD: i32 = -2;
        const M_MMAP_THRESHOLD: i32 = -3;
        // SAFETY: mallopt only changes glibc's allocation policy; any value is valid.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 32 << 20);
            mallopt(M_TRIM_THRESHOLD, 1 << 30);
            mallopt(M_TOP_PAD, 64 << 20);
        }
    }
}
