//! `gpu-bench prepare`: what a GPU machine cannot make itself (it has no FFmpeg, and its time is
//! short), made here: the frames, decoded from AV1 by the corpus's own reader, and the CPU
//! results of the seeded encoders on the first two of them.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};
use video::{EncoderConfig, FrameRate, Mp4Reader, Mp4Writer};

use crate::models::{EncoderModel, SEED};

const FPS: u32 = 15;
/// The synthetic clip's size: wider than tall, as robot cameras are, so the pre-processing
/// crops as it does on real frames.
const WIDTH: u32 = 320;
const HEIGHT: u32 = 240;

pub fn run(
    out: &Path,
    frames: usize,
    models: &[EncoderModel],
    video: Option<&Path>,
) -> anyhow::Result<Value> {
    if frames < 2 {
        bail!("--frames must be at least 2 (the parity cases encode the first two)");
    }
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    let (source, decoded, h, w) = match video {
        Some(path) => {
            let (f, h, w) = decode(path, frames)?;
            (path.display().to_string(), f, h, w)
        }
        None => {
            let path = out.join("synthetic.mp4");
            synthesize(&path, frames)?;
            let decoded = decode(&path, frames);
            std::fs::remove_file(&path).with_context(|| format!("{}", path.display()))?;
            let (f, h, w) = decoded?;
            (
                format!("synthetic {WIDTH}x{HEIGHT} AV1 (LeRobot's encoder settings), {FPS} fps"),
                f,
                h,
                w,
            )
        }
    };
    let n = decoded.len() / (h * w * 3);
    let tensor = Tensor::from_vec(decoded, (n, h, w, 3), &Device::Cpu)?;
    let path = out.join("frames.safetensors");
    candle_core::safetensors::save(
        &HashMap::from([("frames".to_string(), tensor.clone())]),
        &path,
    )
    .with_context(|| format!("{}", path.display()))?;

    let mut cases = serde_json::Map::new();
    for &model in models {
        let start = Instant::now();
        let config = model.config();
        let s = config.crop_size;
        let rgb: Vec<u8> = tensor.narrow(0, 0, 2)?.flatten_all()?.to_vec1()?;
        let x: Vec<f32> = rgb
            .chunks(h * w * 3)
            .flat_map(|f| {
                latents::preprocess::preprocess(f, h, w, s, latents::preprocess::Pipeline::Robot)
            })
            .collect();
        let x = Tensor::from_vec(x, (2, 1, 3, s, s), &Device::Cpu)?;
        let enc = latents::Encoder::seeded(config, SEED, DType::F32, &Device::Cpu)?;
        let y = enc.forward(&x)?;
        let path = out.join(format!("parity-{}.safetensors", model.name()));
        candle_core::safetensors::save(
            &HashMap::from([
                ("pixel_values_videos".to_string(), x),
                ("last_hidden_state".to_string(), y.clone()),
            ]),
            &path,
        )
        .with_context(|| format!("{}", path.display()))?;
        cases.insert(
            model.name().into(),
            json!({ "output": y.dims(), "cpu_seconds_to_make": start.elapsed().as_secs_f64() }),
        );
    }
    let report = json!({
        "stage": "prepare", "gpu_bench": env!("CARGO_PKG_VERSION"), "seed": SEED,
        "source": source, "frames": n, "height": h, "width": w, "parity_cases": cases,
    });
    let path = out.join("inputs.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("{}", path.display()))?;
    Ok(report)
}

/// A clip of moving colour gradients and a bright square, so that frames differ and the encoder
/// sees edges.
fn synthesize(path: &Path, frames: usize) -> anyhow::Result<()> {
    let rate = FrameRate::whole(FPS).context("frame rate")?;
    let mut writer = Mp4Writer::create(path, WIDTH, HEIGHT, rate, &EncoderConfig::default())?;
    let (w, h) = (WIDTH as usize, HEIGHT as usize);
    for t in 0..frames {
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let p = (y * w + x) * 3;
                let square = (x + 4 * t) % w < 48 && (y + 2 * t) % h < 48;
                rgb[p] = ((x + 3 * t) % 256) as u8;
                rgb[p + 1] = ((y + 5 * t) % 256) as u8;
                rgb[p + 2] = if square {
                    255
                } else {
                    ((x + y) / 3 % 256) as u8
                };
            }
        }
        writer.push_rgb(&rgb)?;
    }
    writer.finish()?;
    Ok(())
}

/// The first `frames` frames of `path`, as one RGB24 buffer, and their height and width.
fn decode(path: &Path, frames: usize) -> anyhow::Result<(Vec<u8>, usize, usize)> {
    let mut reader = Mp4Reader::open(path)?;
    let info = reader.info().clone();
    let (h, w) = (info.height as usize, info.width as usize);
    let until = frames as f64 / info.fps.max(1e-3) + 1.0;
    let decoded = reader.decode_range_at_most(0.0, until, frames + 64)?;
    if decoded.len() < 2 {
        bail!(
            "{}: {} frames decoded; need at least 2",
            path.display(),
            decoded.len()
        );
    }
    Ok((
        decoded
            .into_iter()
            .take(frames)
            .flat_map(|f| f.rgb)
            .collect(),
        h,
        w,
    ))
}
