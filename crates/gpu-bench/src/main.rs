//! `gpu-bench`: the figures a GPU machine is lent for, measured by one binary that travels there
//! (docs/GPU.md). Each subcommand prints one JSON object on stdout; `bench/gpu.sh` runs them in
//! turn, each time-boxed, and keeps what each printed.
//!
//! - `prepare` (here, with FFmpeg): the frames the GPU run encodes, decoded from AV1 here, and
//!   the CPU results its parity check compares with.
//! - `parity`: the encoder on the device against transformers' outputs (the test fixtures) and
//!   against this machine's CPU results on the same seeded weights.
//! - `encoder`: V-JEPA 2 forward throughput, random weights, per dtype and batch.
//! - `latents`: `oxemix latents`'s path over the carried frames: pre-processing on the host,
//!   copies to and from the device, the encoder, AvgPool-k4.
//! - `train`: training steps per second of the default model on a fixed batch.

mod models;
#[cfg(feature = "decode")]
mod prepare;
#[cfg(feature = "cuda")]
mod unused_kernels;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use clap::{Parser, Subcommand};
use serde_json::{json, Value};

use models::{EncoderModel, TrainModel, SEED};

#[derive(Parser)]
#[command(
    name = "gpu-bench",
    version,
    about = "oxemix's GPU bench (docs/GPU.md)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Makes the inputs a GPU run carries: frames decoded here and the CPU results of the
    /// seeded encoders on them (needs the `decode` feature: FFmpeg).
    Prepare {
        /// Where to write frames.safetensors, parity-*.safetensors and inputs.json.
        #[arg(long)]
        out: PathBuf,
        /// Frames to keep.
        #[arg(long, default_value_t = 32)]
        frames: usize,
        /// The seeded encoders whose CPU results to make (ViT-L takes about 12 s on 2 cores).
        #[arg(long, value_delimiter = ',', default_value = "tiny,vitl")]
        model: Vec<EncoderModel>,
        /// An MP4 to decode; default: a synthetic 320x240 clip encoded here in AV1 (the
        /// corpus's codec) and decoded back.
        #[arg(long)]
        video: Option<PathBuf>,
    },
    /// The encoder on --device against transformers (tests/fixtures/latents) and against the
    /// CPU results `prepare` made; exits 1 if any case is outside its bound.
    Parity {
        #[arg(long)]
        inputs: PathBuf,
        /// The transformers reference cases (tests/fixtures/latents).
        #[arg(long)]
        fixtures: PathBuf,
        #[arg(long, default_value = "cuda:0")]
        device: String,
        /// The seeded case's model: vitl on a GPU, tiny on CPU.
        #[arg(long, default_value = "vitl")]
        model: EncoderModel,
    },
    /// Forward throughput of the encoder with random weights.
    Encoder {
        #[arg(long, default_value = "cuda:0")]
        device: String,
        #[arg(long, default_value = "vitl")]
        model: EncoderModel,
        #[arg(long, value_delimiter = ',', default_value = "bf16,f32")]
        dtype: Vec<String>,
        #[arg(long, value_delimiter = ',', default_value = "1,8,32,64")]
        batch: Vec<usize>,
        /// Seconds of timed forwards per (dtype, batch), after one warm-up.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// The card's dense bf16 matrix rate in TFLOP/s, to report the fraction reached.
        #[arg(long)]
        peak_tflops: Option<f64>,
    },
    /// `oxemix latents`'s path over the carried frames, end to end.
    Latents {
        #[arg(long)]
        inputs: PathBuf,
        #[arg(long, default_value = "cuda:0")]
        device: String,
        #[arg(long, default_value = "vitl")]
        model: EncoderModel,
        #[arg(long, default_value = "bf16")]
        dtype: String,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Passes over the frames (the first is a warm-up and not timed).
        #[arg(long, default_value_t = 5)]
        passes: usize,
    },
    /// Training steps per second on one fixed batch (as `oxemix bench train`).
    Train {
        #[arg(long, default_value = "cuda:0")]
        device: String,
        /// default: `oxemix train`'s default lwpi model; tiny: about 70,000 parameters.
        #[arg(long, default_value = "default")]
        model: TrainModel,
        #[arg(long, default_value_t = 8)]
        batch: usize,
        #[arg(long, default_value_t = 4)]
        replicas: usize,
        #[arg(long, default_value_t = 20)]
        steps: usize,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli.command) {
        Ok((report, ok)) => {
            println!(
                "{}",
                serde_json::to_string_pretty(&report).unwrap_or_default()
            );
            if ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            }
        }
        Err(e) => {
            eprintln!("gpu-bench: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// The report and whether the run passed (parity's bounds; true elsewhere).
fn run(command: Command) -> anyhow::Result<(Value, bool)> {
    match command {
        Command::Prepare {
            out,
            frames,
            model,
            video,
        } => prepare_inputs(&out, frames, &model, video.as_deref()).map(|v| (v, true)),
        Command::Parity {
            inputs,
            fixtures,
            device,
            model,
        } => parity(&inputs, &fixtures, &device, model),
        Command::Encoder {
            device,
            model,
            dtype,
            batch,
            seconds,
            peak_tflops,
        } => encoder(&device, model, &dtype, &batch, seconds, peak_tflops).map(|v| (v, true)),
        Command::Latents {
            inputs,
            device,
            model,
            dtype,
            batch,
            passes,
        } => latents_end_to_end(&inputs, &device, model, &dtype, batch, passes).map(|v| (v, true)),
        Command::Train {
            device,
            model,
            batch,
            replicas,
            steps,
        } => train_steps(&device, model, batch, replicas, steps).map(|v| (v, true)),
    }
}

#[cfg(feature = "decode")]
fn prepare_inputs(
    out: &Path,
    frames: usize,
    models: &[EncoderModel],
    video: Option<&Path>,
) -> anyhow::Result<Value> {
    prepare::run(out, frames, models, video)
}

#[cfg(not(feature = "decode"))]
fn prepare_inputs(
    _: &Path,
    _: usize,
    _: &[EncoderModel],
    _: Option<&Path>,
) -> anyhow::Result<Value> {
    bail!("this gpu-bench was built without the `decode` feature (FFmpeg): run `prepare` with the one scripts/build-gpu-bench builds for this machine")
}

fn device(name: &str) -> anyhow::Result<Device> {
    if name == "cpu" {
        return Ok(Device::Cpu);
    }
    let n: usize = name
        .strip_prefix("cuda:")
        .and_then(|n| n.parse().ok())
        .with_context(|| format!("--device '{name}': use cpu or cuda:N"))?;
    Device::new_cuda(n).with_context(|| {
        format!("--device {name} (is this gpu-bench built with --features cuda, and is a driver loaded?)")
    })
}

fn dtype(name: &str) -> anyhow::Result<DType> {
    match name {
        "f32" => Ok(DType::F32),
        "bf16" => Ok(DType::BF16),
        "f16" => Ok(DType::F16),
        _ => bail!("unknown dtype '{name}': use f32, bf16 or f16"),
    }
}

/// What every report starts with: the stage, the device and this binary.
fn header(stage: &str, device: &str) -> Value {
    json!({
        "stage": stage,
        "device": device,
        "gpu_bench": env!("CARGO_PKG_VERSION"),
        "cuda_feature": cfg!(feature = "cuda"),
        "host_threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
    })
}

fn merge(mut a: Value, b: Value) -> Value {
    if let (Some(a), Value::Object(b)) = (a.as_object_mut(), b) {
        a.extend(b);
    }
    a
}

/// ||a - b|| / ||b|| over every element, in f64 on the host.
fn relative_error(a: &Tensor, b: &Tensor) -> anyhow::Result<f64> {
    let a: Vec<f32> = a.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let b: Vec<f32> = b.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    if a.len() != b.len() {
        bail!("{} values against {}", a.len(), b.len());
    }
    let (mut diff, mut norm) = (0f64, 0f64);
    for (x, y) in a.iter().zip(&b) {
        diff += (*x as f64 - *y as f64).powi(2);
        norm += (*y as f64).powi(2);
    }
    Ok((diff / norm.max(f64::MIN_POSITIVE)).sqrt())
}

/// The bound of each dtype's relative error against an f32 reference. bf16 keeps 8 significant
/// bits (a relative step of 2^-8, 3.9e-3, per rounding); over a deep encoder the errors add up
/// to a few times that, measured at 5e-3 to 1.5e-2 on CPU for the cases here (docs/GPU.md), so
/// the bound is 5e-2. f16 keeps 11 bits.
fn bound(dtype: DType) -> f64 {
    match dtype {
        DType::F32 => 1e-4,
        DType::F16 => 1e-2,
        _ => 5e-2,
    }
}

fn parity(
    inputs: &Path,
    fixtures: &Path,
    device_name: &str,
    model: EncoderModel,
) -> anyhow::Result<(Value, bool)> {
    let dev = device(device_name)?;
    let mut cases = Vec::new();
    let mut ok = true;
    let mut check = |name: &str,
                     reference: &str,
                     dt: DType,
                     enc: &latents::Encoder,
                     x: &Tensor,
                     want: &Tensor|
     -> anyhow::Result<()> {
        let start = Instant::now();
        let y = enc.forward(&x.to_device(&dev)?)?.to_device(&Device::Cpu)?;
        if y.dims() != want.dims() {
            bail!("{name}: output {:?}, reference {:?}", y.dims(), want.dims());
        }
        let e = relative_error(&y, want)?;
        let pass = e < bound(dt);
        ok &= pass;
        cases.push(json!({
            "case": name, "reference": reference, "dtype": format!("{dt:?}").to_lowercase(),
            "relative_error": e, "bound": bound(dt), "pass": pass,
            "seconds": start.elapsed().as_secs_f64(),
        }));
        Ok(())
    };
    for name in ["two_tubelets", "single_frame_non_square", "three_tubelets"] {
        let dir = fixtures.join(name);
        let config = latents::Config::from_json_file(&dir.join("config.json"))?;
        let io = candle_core::safetensors::load(dir.join("io.safetensors"), &Device::Cpu)
            .with_context(|| format!("{}", dir.join("io.safetensors").display()))?;
        let (x, want) = (
            io.get("pixel_values_videos")
                .context("io.safetensors: no pixel_values_videos")?,
            io.get("last_hidden_state")
                .context("io.safetensors: no last_hidden_state")?,
        );
        for dt in [DType::F32, DType::BF16] {
            let enc =
                latents::Encoder::load(config.clone(), &dir.join("model.safetensors"), dt, &dev)?;
            check(
                name,
                "transformers VJEPA2Model, CPU, f32",
                dt,
                &enc,
                x,
                want,
            )?;
        }
    }
    let path = inputs.join(format!("parity-{}.safetensors", model.name()));
    let io = candle_core::safetensors::load(&path, &Device::Cpu)
        .with_context(|| format!("{} (made by gpu-bench prepare)", path.display()))?;
    let (x, want) = (
        io.get("pixel_values_videos")
            .with_context(|| format!("{}: no pixel_values_videos", path.display()))?,
        io.get("last_hidden_state")
            .with_context(|| format!("{}: no last_hidden_state", path.display()))?,
    );
    for dt in [DType::F32, DType::BF16] {
        let enc = latents::Encoder::seeded(model.config(), SEED, dt, &dev)?;
        let name = format!("seeded_{}", model.name());
        check(
            &name,
            "oxemix on the preparing machine's CPU, f32",
            dt,
            &enc,
            x,
            want,
        )?;
    }
    let report = merge(
        header("parity", device_name),
        json!({ "cases": cases, "pass": ok }),
    );
    Ok((report, ok))
}

fn encoder(
    device_name: &str,
    model: EncoderModel,
    dtypes: &[String],
    batches: &[usize],
    seconds: f64,
    peak_tflops: Option<f64>,
) -> anyhow::Result<Value> {
    let dev = device(device_name)?;
    let config = model.config();
    let flops = config.forward_flops(1);
    let s = config.crop_size;
    let mut rows = Vec::new();
    for name in dtypes {
        let dt = dtype(name)?;
        let enc = latents::Encoder::seeded(config.clone(), SEED, dt, &dev)?;
        for &b in batches {
            let timed = || -> anyhow::Result<(usize, f64)> {
                let x = Tensor::randn(0f32, 1f32, (b, 1, 3, s, s), &dev)?;
                enc.forward(&x)?;
                dev.synchronize()?;
                let start = Instant::now();
                let mut iters = 0;
                while iters < 2 || start.elapsed().as_secs_f64() < seconds {
                    enc.forward(&x)?;
                    dev.synchronize()?;
                    iters += 1;
                }
                Ok((iters, start.elapsed().as_secs_f64()))
            };
            match timed() {
                Ok((iters, wall)) => {
                    let fps = (iters * b) as f64 / wall;
                    let tflops = fps * flops / 1e12;
                    rows.push(json!({
                        "dtype": name, "batch": b, "iterations": iters, "wall_s": wall,
                        "frames_per_s": fps, "tflops": tflops,
                        "fraction_of_bf16_peak": peak_tflops.map(|p| tflops / p),
                    }));
                }
                // Out of memory at a batch is a figure too: the next batch is still tried.
                Err(e) => {
                    rows.push(json!({ "dtype": name, "batch": b, "error": format!("{e:#}") }))
                }
            }
        }
    }
    Ok(merge(
        header("encoder", device_name),
        json!({
            "implementation": "oxemix (candle)",
            "model": model.name(), "hidden": config.hidden_size, "layers": config.num_hidden_layers,
            "crop": s, "tokens_per_frame": (s / config.patch_size).pow(2),
            "gflop_per_frame": flops / 1e9, "peak_bf16_tflops": peak_tflops, "runs": rows,
        }),
    ))
}

fn latents_end_to_end(
    inputs: &Path,
    device_name: &str,
    model: EncoderModel,
    dtype_name: &str,
    batch: usize,
    passes: usize,
) -> anyhow::Result<Value> {
    let dev = device(device_name)?;
    let dt = dtype(dtype_name)?;
    let config = model.config();
    let s = config.crop_size;
    let path = inputs.join("frames.safetensors");
    let frames = candle_core::safetensors::load(&path, &Device::Cpu)
        .with_context(|| format!("{} (made by gpu-bench prepare)", path.display()))?;
    let frames = frames
        .get("frames")
        .with_context(|| format!("{}: no tensor 'frames'", path.display()))?;
    let (n, h, w, c) = frames.dims4()?;
    if c != 3 || n == 0 || batch == 0 {
        bail!(
            "{}: frames are {n}x{h}x{w}x{c}; want N x H x W x 3, N > 0",
            path.display()
        );
    }
    let rgb: Vec<u8> = frames.flatten_all()?.to_vec1()?;
    let enc = latents::Encoder::seeded(config.clone(), SEED, dt, &dev)?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (mut pre_s, mut device_s, mut timed_frames, mut out_shape) = (0f64, 0f64, 0usize, vec![]);
    let wall = Instant::now();
    for pass in 0..passes.max(2) {
        if pass == 1 {
            (pre_s, device_s, timed_frames) = (0.0, 0.0, 0);
        }
        for first in (0..n).step_by(batch) {
            let count = batch.min(n - first);
            let t0 = Instant::now();
            let x = preprocess_batch(&rgb, (first, count), (h, w), s, threads);
            let t1 = Instant::now();
            let x = Tensor::from_vec(x, (count, 1, 3, s, s), &Device::Cpu)?.to_device(&dev)?;
            let y = latents::avg_pool_tokens(&enc.forward(&x)?, 4)?;
            let y = y.to_dtype(dt)?.to_device(&Device::Cpu)?;
            out_shape = y.dims().to_vec();
            pre_s += (t1 - t0).as_secs_f64();
            device_s += t1.elapsed().as_secs_f64();
            timed_frames += count;
        }
    }
    let timed_wall = pre_s + device_s;
    Ok(merge(
        header("latents", device_name),
        json!({
            "model": model.name(), "dtype": dtype_name, "batch": batch, "pool": "avg4",
            "frames": n, "frame_size": [h, w], "crop": s, "output_per_batch": out_shape,
            "timed_passes": passes.max(2) - 1, "timed_frames": timed_frames,
            "preprocess_s": pre_s, "device_s": device_s,
            "frames_per_s": timed_frames as f64 / timed_wall.max(1e-9),
            "preprocess_share": pre_s / timed_wall.max(1e-9),
            "total_wall_s": wall.elapsed().as_secs_f64(),
            "preprocess_threads": threads,
        }),
    ))
}

/// `count` frames from `first`, each pre-processed as `oxemix latents --preprocess robot` does,
/// on `threads` threads (as its decoder threads do), into one (count, 3, s, s) buffer.
fn preprocess_batch(
    rgb: &[u8],
    (first, count): (usize, usize),
    (h, w): (usize, usize),
    s: usize,
    threads: usize,
) -> Vec<f32> {
    let frame = h * w * 3;
    let mut out = vec![0f32; count * 3 * s * s];
    let per = count.div_ceil(threads.max(1)).max(1);
    std::thread::scope(|scope| {
        for (k, chunk) in out.chunks_mut(per * 3 * s * s).enumerate() {
            scope.spawn(move || {
                for (j, dst) in chunk.chunks_mut(3 * s * s).enumerate() {
                    let i = first + k * per + j;
                    let x = latents::preprocess::preprocess(
                        &rgb[i * frame..(i + 1) * frame],
                        h,
                        w,
                        s,
                        latents::preprocess::Pipeline::Robot,
                    );
                    dst.copy_from_slice(&x);
                }
            });
        }
    });
    out
}

fn train_steps(
    device_name: &str,
    model: TrainModel,
    batch: usize,
    replicas: usize,
    steps: usize,
) -> anyhow::Result<Value> {
    let dev = device(device_name)?;
    let cfg = model.config();
    let r = train::batch::fixed_batch_steps(&cfg, batch, replicas, steps, &dev, || 0.0)
        .map_err(anyhow::Error::msg)?;
    let wall = r.wall_s;
    Ok(merge(
        header("train", device_name),
        json!({
            "implementation": "oxemix (candle)", "model": model.name(),
            "parameters": r.parameters, "config": cfg, "batch": batch, "replicas": replicas,
            "steps": steps, "wall_s": wall, "steps_per_s": steps as f64 / wall,
            "samples_per_s": (steps * batch) as f64 / wall,
            "first_loss": r.first_loss, "last_loss": r.last_loss,
        }),
    ))
}
