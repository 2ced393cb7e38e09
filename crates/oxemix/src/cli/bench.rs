//! `oxemix bench ...`: the benchmarks (`oxemix::bench`), each printing its figures or JSON.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};

use oxemix::bench::synthetic::SyntheticSpec;
use oxemix::bench::{write_bench, WriteBenchOptions};

use super::Encoding;

/// The benchmarks.
#[derive(Args)]
pub(crate) struct BenchArgs {
    #[command(subcommand)]
    which: BenchCommand,
}

#[derive(Subcommand)]
pub(crate) enum BenchCommand {
    /// Read every episode of a LeRobot dataset, every camera frame decoded (one thread).
    ReadLerobot {
        /// The LeRobot dataset directory (v2.1 or v3.0).
        dir: PathBuf,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Read and CDR-decode every supported message of MCAP files.
    ReadMcap {
        /// The MCAP files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Read the files this many times over.
        #[arg(long, default_value_t = 1)]
        repeat: usize,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Time the V-JEPA 2 encoder on random single-frame inputs (frames/s), for comparing with
    /// transformers (bench/latents_cpu.py) on the same weights.
    Latents {
        /// HuggingFace VJEPA2Model safetensors with its config.json beside it.
        #[arg(long)]
        weights: PathBuf,
        /// Frames a batch.
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// Timed batches (after one warm-up batch).
        #[arg(long, default_value_t = 3)]
        iters: usize,
        /// bf16, f16 or f32.
        #[arg(long, default_value = "f32")]
        dtype: String,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Time full training steps (forward, backward, clipping, AdamW) of the trainer's model on a
    /// fixed random batch, for comparing with the same model in PyTorch (bench/train_torch.py);
    /// with --corpus, on real samples: the data loader alone (frames decoded, latents read,
    /// actions normalised) on one thread and on every core, then training steps fed by the
    /// loader threads beside the same steps on one fixed batch.
    Train {
        /// Draw real samples from this built corpus (latents needed for wpi, lwpi and
        /// --current-latent; their shape replaces --latent-tokens/--latent-dim).
        #[arg(long, requires = "out")]
        corpus: Option<PathBuf>,
        /// With --corpus: the directory (new or empty) the timed training run writes to.
        #[arg(long)]
        out: Option<PathBuf>,
        /// pi, lpi, wpi or lwpi.
        #[arg(long, default_value = "lwpi", value_parser = super::choice(train::Paradigm::NAMES, train::Paradigm::parse))]
        paradigm: train::Paradigm,
        /// The "action-only + current V-JEPA" control (pi or lpi reading the latents).
        #[arg(long)]
        current_latent: bool,
        #[command(flatten)]
        size: super::train::ModelSize,
        /// Latent tokens and width a frame (64 x 1024: ViT-L with AvgPool-k4).
        #[arg(long, default_value_t = 64)]
        latent_tokens: usize,
        /// The latent width (see --latent-tokens).
        #[arg(long, default_value_t = 1024)]
        latent_dim: usize,
        /// Samples a step.
        #[arg(long, default_value_t = 8)]
        batch: usize,
        /// Replicas of each sample (each with its own t and noise).
        #[arg(long, default_value_t = 4)]
        replicas: usize,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Leave glibc's allocator settings alone (see train::tune_allocator).
        #[arg(long)]
        plain_allocator: bool,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Read and fully decode a TFDS/RLDS split (every feature, every image), shards in parallel.
    ReadRlds {
        /// The TFDS dataset version directory, or its URL (gs://, s3://, hf://, https://).
        dir: PathBuf,
        /// The split to read.
        #[arg(long, default_value = "train")]
        split: String,
        /// Worker threads (default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write N DROID-shaped episodes (three 180x320 cameras by default) and time the writer
    /// against the codec alone.
    Write {
        /// Episodes written.
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        /// Frames per episode.
        #[arg(long, default_value_t = 120)]
        frames: usize,
        /// Cameras an episode.
        #[arg(long, default_value_t = 3)]
        cameras: usize,
        /// Camera height in pixels.
        #[arg(long, default_value_t = 180)]
        height: u32,
        /// Camera width in pixels.
        #[arg(long, default_value_t = 320)]
        width: u32,
        /// Frames a second.
        #[arg(long, default_value_t = 15)]
        fps: u32,
        /// Working directory for the outputs.
        #[arg(long)]
        out: PathBuf,
        /// Also dump the raw frames here, for bench/run.sh's Python and ffmpeg runs.
        #[arg(long)]
        raw: Option<PathBuf>,
        #[command(flatten)]
        encoding: Encoding,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub(crate) fn run(args: BenchArgs) -> anyhow::Result<ExitCode> {
    match args.which {
        BenchCommand::ReadLerobot { dir, json } => {
            let r = oxemix::bench::read_lerobot_bench(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{}: {} episodes, {} frames, {} camera frames decoded in {:.2} s wall, {:.2} s cpu: \
                     {:.0} camera frames/s, {:.0} per cpu-s",
                    r.source, r.episodes, r.frames, r.decoded, r.wall_s, r.cpu_s, r.per_s, r.per_cpu_s
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::ReadMcap {
            files,
            repeat,
            json,
        } => {
            let r = oxemix::bench::read_mcap_bench(&files, repeat)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} files, {} messages decoded, {:.1} MB in {:.2} s wall, {:.2} s cpu: {:.0} messages/s, {:.1} MB/s",
                    r.episodes,
                    r.decoded,
                    r.bytes as f64 / 1e6,
                    r.wall_s,
                    r.cpu_s,
                    r.per_s,
                    r.bytes as f64 / 1e6 / r.wall_s.max(1e-9)
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Latents {
            weights,
            batch,
            iters,
            dtype,
            json,
        } => {
            let c = weights.with_file_name("config.json");
            let config = latents::Config::from_json_file(&c)?;
            let dtype =
                oxemix::annotate::latents::parse_dtype(&dtype).map_err(anyhow::Error::msg)?;
            let dev = candle_core::Device::Cpu;
            let enc = latents::Encoder::load(config.clone(), &weights, dtype, &dev)?;
            let s = config.crop_size;
            let x = candle_core::Tensor::randn(0f32, 1f32, (batch, 1, 3, s, s), &dev)?;
            enc.forward(&x)?;
            let (t0, c0) = (std::time::Instant::now(), oxemix::bench::cpu_seconds());
            for _ in 0..iters {
                enc.forward(&x)?;
            }
            let (wall, cpu) = (
                t0.elapsed().as_secs_f64(),
                oxemix::bench::cpu_seconds() - c0,
            );
            let frames = (batch * iters) as f64;
            let r = serde_json::json!({
                "hidden": config.hidden_size, "layers": config.num_hidden_layers, "crop": s,
                "tokens_per_frame": (s / config.patch_size).pow(2), "batch": batch, "frames": frames,
                "threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
                "wall_s": wall, "cpu_s": cpu, "frames_per_s": frames / wall, "frames_per_cpu_s": frames / cpu,
            });
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{r}");
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Train {
            corpus: Some(corpus),
            out,
            paradigm,
            current_latent,
            size,
            batch,
            replicas,
            steps,
            json,
            ..
        } => {
            let out = out.context("--corpus needs --out")?;
            let model = |latent| size.config(paradigm, current_latent, latent);
            let r =
                oxemix::bench::train_corpus_bench(&corpus, &out, &model, batch, replicas, steps)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} ({} parameters), batch {} x {} replicas: loader {:.1} samples/s alone on one thread, {:.1} on {}; training {:.2} samples/s on real samples, {:.2} on one fixed batch",
                    r.corpus, r.parameters, r.batch, r.replicas, r.loader_samples_per_s, r.loader_threads_samples_per_s, r.threads, r.real_samples_per_s, r.fixed_samples_per_s
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Train {
            corpus: None,
            out: _,
            paradigm,
            current_latent,
            size,
            latent_tokens,
            latent_dim,
            batch,
            replicas,
            steps,
            plain_allocator,
            json,
        } => {
            let cfg = size.config(paradigm, current_latent, (latent_tokens, latent_dim));
            let r = oxemix::bench::train_bench(cfg, batch, replicas, steps, plain_allocator)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} parameters, batch {} x {} replicas: {:.3} steps/s, {:.2} samples/s ({} steps, {:.2} s wall, {:.2} CPU-s, {} threads)",
                    r.parameters, r.batch, r.replicas, r.steps_per_s, r.samples_per_s, r.steps, r.wall_s, r.cpu_s, r.threads
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::ReadRlds {
            dir,
            split,
            jobs,
            json,
        } => {
            let threads =
                jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            // A URL is read through the cache: the download is part of the time.
            let local = super::local_source(&dir, false)?;
            let mut r = oxemix::bench::read_rlds_bench(&local, &split, threads)?;
            // Named by its URL, not the cache's stand-in directory.
            r.dataset = dir.display().to_string();
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{}: {} episodes, {} steps, {} images from {} shards on {} threads: {:.2} s wall, {:.2} s cpu, \
                     {:.1} episodes/s, {:.0} steps/s, {:.0} steps/cpu-s ({} errors)",
                    r.dataset, r.episodes, r.steps, r.images, r.shards, r.threads, r.wall_s, r.cpu_s,
                    r.episodes_per_s, r.steps_per_s, r.steps_per_cpu_s, r.errors
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Write {
            episodes,
            frames,
            cameras,
            height,
            width,
            fps,
            out,
            raw,
            encoding,
            json,
        } => {
            let mut spec = SyntheticSpec::droid_like(frames);
            spec.cameras.truncate(cameras.max(1));
            while spec.cameras.len() < cameras {
                spec.cameras
                    .push(format!("observation.images.extra_{}", spec.cameras.len()));
            }
            spec.height = height;
            spec.width = width;
            let result = write_bench(&WriteBenchOptions {
                episodes,
                spec,
                fps: video::FrameRate::whole(fps).context("--fps must be at least 1")?,
                writer: encoding.options(),
                out,
                raw,
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&result)?);
            } else {
                println!(
                    "{} episodes, {} frames of {} cameras {}x{} ({}):",
                    result.episodes,
                    result.frames,
                    result.cameras,
                    result.height,
                    result.width,
                    result.codec
                );
                for (name, p) in [
                    ("oxemix writer", &result.oxemix),
                    ("codec alone", &result.codec_only),
                    ("all but codec", &result.non_codec_only),
                ] {
                    println!(
                        "  {name:<14} {:>7.2} s wall {:>7.2} s cpu {:>8.1} frames/s {:>8.1} frames/cpu-s",
                        p.wall_s, p.cpu_s, p.frames_per_s, p.frames_per_cpu_s
                    );
                }
                println!(
                    "  non-codec share of the writer's CPU time: {:.1}%",
                    result.non_codec_share * 100.0
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
