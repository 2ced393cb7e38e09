//! `oxemix bench write`: the LeRobot writer's speed on DROID-shaped synthetic episodes, split into
//! the codec's share (the same frames through the encoder alone) and everything else (parquet,
//! statistics, I/O). `bench/run.sh` puts it beside lerobot's Python writer and the `ffmpeg`
//! command on the same raw frames.

pub mod synthetic;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use video::Mp4Writer;

use lerobot::writer::{DatasetSpec, LeRobotWriter, WriterOptions};
use synthetic::SyntheticSpec;

/// Process CPU time (user + system, every thread) in seconds.
pub use crate::corpus::cpu_seconds;

#[derive(Debug, Clone, Serialize)]
pub struct Phase {
    pub wall_s: f64,
    pub cpu_s: f64,
    /// Dataset frames (each with every camera) per wall-clock second.
    pub frames_per_s: f64,
    /// Dataset frames per CPU-second: the per-core rate.
    pub frames_per_cpu_s: f64,
}

impl Phase {
    fn new(frames: u64, wall_s: f64, cpu_s: f64) -> Phase {
        Phase {
            wall_s,
            cpu_s,
            frames_per_s: frames as f64 / wall_s.max(1e-9),
            frames_per_cpu_s: frames as f64 / cpu_s.max(1e-9),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct WriteBench {
    pub episodes: usize,
    pub frames: u64,
    pub cameras: usize,
    pub height: u32,
    pub width: u32,
    pub fps: video::FrameRate,
    pub codec: String,
    /// The whole writer: parquet, statistics, video, metadata.
    pub oxemix: Phase,
    /// The same frames through the encoder alone (one MP4 per camera).
    pub codec_only: Phase,
    /// The writer's work besides the codec on its own: the same episodes without cameras
    /// (parquet, numeric statistics, metadata) plus the camera statistics over every pixel.
    pub non_codec_only: Phase,
    /// non_codec_only.cpu_s / oxemix.cpu_s: the share of the writer's CPU time not spent encoding.
    pub non_codec_share: f64,
}

/// Options of `oxemix bench write`.
#[derive(Debug, Clone)]
pub struct WriteBenchOptions {
    pub episodes: usize,
    pub spec: SyntheticSpec,
    pub fps: video::FrameRate,
    pub writer: WriterOptions,
    pub out: PathBuf,
    /// Also dump the raw RGB frames here (one file per camera) for the Python and ffmpeg runs.
    pub raw: Option<PathBuf>,
}

pub fn write_bench(opts: &WriteBenchOptions) -> anyhow::Result<WriteBench> {
    let episodes: Vec<_> = (0..opts.episodes)
        .map(|e| synthetic::episode(&opts.spec, e))
        .collect();
    let frames: u64 = episodes.iter().map(|e| e.length as u64).sum();
    if let Some(raw) = &opts.raw {
        dump_raw(raw, &opts.spec, &episodes, opts.fps)?;
    }
    let dataset = opts.out.join("dataset");
    if dataset.exists() {
        std::fs::remove_dir_all(&dataset)?;
    }
    let spec = DatasetSpec::from_episode(&episodes[0], opts.fps, Some("synthetic".into()));

    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    let mut w = LeRobotWriter::create(&dataset, spec, opts.writer.clone())?;
    for ep in &episodes {
        w.write_episode(ep)?;
    }
    w.finish()?;
    let oxemix = Phase::new(frames, t0.elapsed().as_secs_f64(), cpu_seconds() - cpu0);

    let codec_dir = opts.out.join("codec_only");
    std::fs::create_dir_all(&codec_dir)?;
    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    for (c, key) in opts.spec.cameras.iter().enumerate() {
        let path = codec_dir.join(format!("cam{c}.mp4"));
        let mut mp4 = Mp4Writer::create(
            &path,
            opts.spec.width,
            opts.spec.height,
            opts.fps,
            &opts.writer.encoder,
        )?;
        for ep in &episodes {
            let cam = &ep.images[key];
            for t in 0..ep.length {
                mp4.push_rgb(cam.frame(t))?;
            }
        }
        mp4.finish()?;
    }
    let codec_only = Phase::new(frames, t0.elapsed().as_secs_f64(), cpu_seconds() - cpu0);

    let bare: Vec<lerobot::Episode> = episodes
        .iter()
        .map(|e| lerobot::Episode {
            images: Default::default(),
            ..e.clone()
        })
        .collect();
    let bare_dir = opts.out.join("non_codec");
    if bare_dir.exists() {
        std::fs::remove_dir_all(&bare_dir)?;
    }
    let bare_spec = DatasetSpec::from_episode(&bare[0], opts.fps, Some("synthetic".into()));
    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    let mut w = LeRobotWriter::create(&bare_dir, bare_spec, opts.writer.clone())?;
    for ep in &bare {
        w.write_episode(ep)?;
    }
    w.finish()?;
    let mut pixels = lerobot::stats::ChannelCounts::default();
    for ep in &episodes {
        for cam in ep.images.values() {
            pixels.merge(&lerobot::stats::ChannelCounts::of(&cam.pixels, ep.length));
        }
    }
    std::hint::black_box(pixels.stats());
    let non_codec_only = Phase::new(frames, t0.elapsed().as_secs_f64(), cpu_seconds() - cpu0);
    Ok(WriteBench {
        episodes: opts.episodes,
        frames,
        cameras: opts.spec.cameras.len(),
        height: opts.spec.height,
        width: opts.spec.width,
        fps: opts.fps,
        codec: opts.writer.encoder.codec.stream_name().into(),
        non_codec_share: non_codec_only.cpu_s / oxemix.cpu_s.max(1e-9),
        oxemix,
        codec_only,
        non_codec_only,
    })
}

fn dump_raw(
    dir: &Path,
    spec: &SyntheticSpec,
    episodes: &[lerobot::Episode],
    fps: video::FrameRate,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    for (c, key) in spec.cameras.iter().enumerate() {
        let mut f =
            std::io::BufWriter::new(std::fs::File::create(dir.join(format!("cam{c}.rgb")))?);
        for ep in episodes {
            f.write_all(&ep.images[key].pixels)?;
        }
        f.flush()?;
    }
    let lengths: Vec<usize> = episodes.iter().map(|e| e.length).collect();
    let meta = serde_json::json!({
        "cameras": spec.cameras, "height": spec.height, "width": spec.width, "fps": fps,
        "episode_lengths": lengths, "state_dim": spec.state_dim,
    });
    std::fs::write(dir.join("meta.json"), serde_json::to_string_pretty(&meta)?)?;
    // The numeric features too, so the Python writer stores the same values.
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("numeric.f32"))?);
    for ep in episodes {
        for key in ["observation.state", "action", "mask.action"] {
            if let lerobot::Values::F32(v) = &ep.numeric[key].values {
                for x in v {
                    f.write_all(&x.to_le_bytes())?;
                }
            }
        }
    }
    f.flush()?;
    Ok(())
}

#[derive(Debug, Clone, Serialize)]
pub struct ReadBench {
    pub dataset: String,
    pub threads: usize,
    pub shards: usize,
    pub episodes: u64,
    pub steps: u64,
    pub images: u64,
    pub errors: u64,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub episodes_per_s: f64,
    /// Steps (frames) per CPU-second: the per-core rate.
    pub steps_per_cpu_s: f64,
    pub steps_per_s: f64,
}

/// Reads and fully decodes (every feature, every image to RGB) a TFDS/RLDS split with `threads`
/// workers, shards in parallel.
pub fn read_rlds_bench(dir: &Path, split: &str, threads: usize) -> anyhow::Result<ReadBench> {
    let ds = ingest::rlds::RldsDataset::open(dir)?;
    let shards = ds.shards(split)?.len();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    let per_episode = pool.install(|| {
        ds.par_map_split(split, |ep| -> (u64, u64, u64) {
            let Ok(ep) = ep else { return (0, 0, 1) };
            let mut images = 0;
            for t in ep.values.values() {
                if let ingest::rlds::TfData::Bytes(list) = &t.data {
                    for b in list {
                        if b.starts_with(&[0xff, 0xd8, 0xff]) || b.starts_with(b"\x89PNG") {
                            let decoded = ingest::rlds::decode_image(b)
                                .map(|(_, _, px)| px.len())
                                .unwrap_or(0);
                            std::hint::black_box(decoded);
                            images += 1;
                        }
                    }
                }
            }
            (ep.steps as u64, images, 0)
        })
    })?;
    let wall_s = t0.elapsed().as_secs_f64();
    let cpu_s = cpu_seconds() - cpu0;
    let episodes = per_episode.iter().filter(|e| e.2 == 0).count() as u64;
    let steps: u64 = per_episode.iter().map(|e| e.0).sum();
    Ok(ReadBench {
        dataset: dir.display().to_string(),
        threads,
        shards,
        episodes,
        steps,
        images: per_episode.iter().map(|e| e.1).sum(),
        errors: per_episode.iter().map(|e| e.2).sum(),
        wall_s,
        cpu_s,
        episodes_per_s: episodes as f64 / wall_s.max(1e-9),
        steps_per_s: steps as f64 / wall_s.max(1e-9),
        steps_per_cpu_s: steps as f64 / cpu_s.max(1e-9),
    })
}

/// What reading a source took.
#[derive(Debug, Clone, Serialize)]
pub struct SourceReadBench {
    pub source: String,
    pub episodes: u64,
    pub frames: u64,
    /// Camera frames decoded (LeRobot) or messages decoded (MCAP).
    pub decoded: u64,
    pub bytes: u64,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub per_s: f64,
    pub per_cpu_s: f64,
}

/// Reads every episode of a LeRobot dataset, parquet rows and every camera frame decoded to RGB,
/// on one thread (the floor is the video decoder's speed).
pub fn read_lerobot_bench(dir: &Path) -> anyhow::Result<SourceReadBench> {
    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    let ds = lerobot::LeRobotDataset::open(dir)?;
    let (mut frames, mut decoded, mut bytes) = (0u64, 0u64, 0u64);
    for i in 0..ds.num_episodes() {
        let ep = ds.read_episode(i)?;
        frames += ep.length as u64;
        for cam in ep.images.values() {
            decoded += cam.frames() as u64;
            bytes += cam.pixels.len() as u64;
        }
    }
    let (wall_s, cpu_s) = (t0.elapsed().as_secs_f64(), cpu_seconds() - cpu0);
    Ok(SourceReadBench {
        source: dir.display().to_string(),
        episodes: ds.num_episodes() as u64,
        frames,
        decoded,
        bytes,
        wall_s,
        cpu_s,
        per_s: decoded as f64 / wall_s.max(1e-9),
        per_cpu_s: decoded as f64 / cpu_s.max(1e-9),
    })
}

/// Reads and CDR-decodes every supported message of MCAP files, `repeat` times over.
pub fn read_mcap_bench(files: &[PathBuf], repeat: usize) -> anyhow::Result<SourceReadBench> {
    let (cpu0, t0) = (cpu_seconds(), Instant::now());
    let (mut decoded, mut bytes) = (0u64, 0u64);
    for _ in 0..repeat.max(1) {
        for f in files {
            decoded += ingest::mcap::read_messages(f)?.len() as u64;
            bytes += std::fs::metadata(f)?.len();
        }
    }
    let (wall_s, cpu_s) = (t0.elapsed().as_secs_f64(), cpu_seconds() - cpu0);
    Ok(SourceReadBench {
        source: files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(" "),
        episodes: (files.len() * repeat.max(1)) as u64,
        frames: 0,
        decoded,
        bytes,
        wall_s,
        cpu_s,
        per_s: decoded as f64 / wall_s.max(1e-9),
        per_cpu_s: decoded as f64 / cpu_s.max(1e-9),
    })
}

/// What `oxemix bench train` measures: full training steps (forward, backward, clipping, AdamW)
/// of a model on one fixed random batch, the same as `bench/train_torch.py` does in PyTorch.
#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    pub config: train::ModelConfig,
    pub parameters: usize,
    pub batch: usize,
    pub replicas: usize,
    pub steps: usize,
    pub threads: usize,
    pub wall_s: f64,
    pub cpu_s: f64,
    pub steps_per_s: f64,
    pub samples_per_s: f64,
    pub first_loss: f64,
    pub last_loss: f64,
}

/// `tune_allocator` is applied unless `plain_allocator` (to measure what it gains).
pub fn train_bench(
    cfg: train::ModelConfig,
    batch: usize,
    replicas: usize,
    steps: usize,
    plain_allocator: bool,
) -> anyhow::Result<TrainBench> {
    if !plain_allocator {
        train::tune_allocator();
    }
    let r = train::batch::fixed_batch_steps(
        &cfg,
        batch,
        replicas,
        steps,
        &candle_core::Device::Cpu,
        cpu_seconds,
    )
    .map_err(anyhow::Error::msg)?;
    let (wall_s, cpu_s) = (r.wall_s, r.cpu_s);
    Ok(TrainBench {
        parameters: r.parameters,
        config: cfg,
        batch,
        replicas,
        steps,
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        wall_s,
        cpu_s,
        steps_per_s: steps as f64 / wall_s,
        samples_per_s: (steps * batch) as f64 / wall_s,
        first_loss: r.first_loss,
        last_loss: r.last_loss,
    })
}

/// What `oxemix bench train --corpus` measures: the trainer's data path on real samples, and
/// whether it keeps a training step waiting.
#[derive(Debug, Clone, Serialize)]
pub struct TrainCorpusBench {
    pub corpus: String,
    pub config: train::ModelConfig,
    pub parameters: usize,
    pub batch: usize,
    pub replicas: usize,
    pub steps: usize,
    pub threads: usize,
    /// Batches made by `training_batch` alone, one after the other (frames decoded and scaled,
    /// latents read and pooled, actions normalised, tokens and noise).
    pub loader_samples_per_s: f64,
    /// The same on `threads` threads, each making every `threads`-th step's batch, as
    /// `oxemix train` makes them.
    pub loader_threads_samples_per_s: f64,
    /// Training steps fed by the loader thread, as `oxemix train` runs them (the first step
    /// left out).
    pub real_samples_per_s: f64,
    /// The same steps on one fixed batch.
    pub fixed_samples_per_s: f64,
}

/// Times the data path of `oxemix train` on a corpus (see [`TrainCorpusBench`]).
/// `model` gives the model for the corpus's latent shape; the training run goes to `out` (a
/// new or empty directory).
pub fn train_corpus_bench(
    corpus: &Path,
    out: &Path,
    model: &dyn Fn((usize, usize)) -> train::ModelConfig,
    batch: usize,
    replicas: usize,
    steps: usize,
) -> anyhow::Result<TrainCorpusBench> {
    use anyhow::Context;
    use std::sync::Arc;
    use train::data::{training_batch, Corpus, CorpusOptions, Language, NormMode, Source};
    train::tune_allocator();
    let probe = model((1, 1));
    let (paradigm, current_latent) = (probe.paradigm, probe.current_latent);
    let opts = CorpusOptions {
        corpus: std::fs::canonicalize(corpus).with_context(|| format!("{}", corpus.display()))?,
        holdout: 0.0,
        eval_samples: 0,
        language: Language::Auto,
        seed: 0,
        image_size: probe.image_size,
        latents: paradigm.latent() || current_latent,
        latent_pool: if paradigm == train::Paradigm::Lwpi {
            4
        } else {
            1
        },
        normalization: NormMode::Dataset,
        chunk_timing: Default::default(),
    };
    let source = Corpus::open(opts.clone()).map_err(anyhow::Error::msg)?;
    let latent = source.latent_shape().unwrap_or((1, 1));
    let cfg = model(latent);
    cfg.check().map_err(anyhow::Error::msg)?;
    let t0 = Instant::now();
    for step in 0..steps as u64 {
        training_batch(&source, &cfg, batch, replicas, 0, step).map_err(anyhow::Error::msg)?;
    }
    let loader = (steps * batch) as f64 / t0.elapsed().as_secs_f64();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(8));
    let t0 = Instant::now();
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let made: Vec<_> = (0..threads as u64)
            .map(|j| {
                let (source, cfg) = (&source, &cfg);
                scope.spawn(move || -> Result<(), String> {
                    for step in (j..steps as u64).step_by(threads) {
                        training_batch(source, cfg, batch, replicas, 0, step)?;
                    }
                    Ok(())
                })
            })
            .collect();
        for m in made {
            m.join()
                .map_err(|_| anyhow::anyhow!("a loader thread panicked"))?
                .map_err(anyhow::Error::msg)?;
        }
        Ok(())
    })?;
    let loader_threads = (steps * batch) as f64 / t0.elapsed().as_secs_f64();
    let run_cfg = train::RunConfig {
        model: cfg.clone(),
        optim: train::batch::benchmark_optim(steps),
        stage: train::Stage::Pretrain,
        weights: train::Stage::Pretrain.weights(),
        batch,
        replicas,
        seed: 0,
        euler_steps: 4,
        eval_every: 0,
        save_every: 0,
        keep: 1,
        data: Some(opts),
        normalization: Some(source.normalization.clone()),
        init: None,
    };
    let mut per_step = Vec::new();
    let source: Arc<dyn Source> = Arc::new(source);
    let summary = train::run::train(
        out,
        &run_cfg,
        source,
        false,
        &candle_core::Device::Cpu,
        &mut |m| per_step.push(m.samples_per_s),
    )?;
    // Mean rate over the steps after the first: total samples over total time.
    let times: f64 = per_step[1..].iter().map(|r| batch as f64 / r).sum();
    let real = (per_step.len() - 1) as f64 * batch as f64 / times.max(1e-9);
    let fixed = train_bench(cfg.clone(), batch, replicas, steps, false)?;
    Ok(TrainCorpusBench {
        corpus: corpus.display().to_string(),
        config: cfg,
        parameters: summary.parameters,
        batch,
        replicas,
        steps,
        threads,
        loader_samples_per_s: loader,
        loader_threads_samples_per_s: loader_threads,
        real_samples_per_s: real,
        fixed_samples_per_s: fixed.samples_per_s,
    })
}
