//! `oxemix latents`: V-JEPA 2 latents of one camera written beside each dataset of a corpus
//! (`oxemix::annotate::latents`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

/// Precompute V-JEPA 2 latents of one camera of every frame, and the frame `--offset` ahead,
/// beside each dataset of a corpus (<dataset>/latents/: safetensors shards + index.parquet).
#[derive(Args)]
pub(crate) struct LatentsArgs {
    /// The corpus directory (with oxemix.json), built and verbalized or not.
    #[arg(long)]
    corpus: PathBuf,
    /// HuggingFace VJEPA2Model safetensors (e.g. facebook/vjepa2-vitl-fpc64-256's
    /// model.safetensors); its config.json beside it is used unless --model names a preset.
    #[arg(long)]
    weights: PathBuf,
    /// vitl, vith, vitg or vitg-384 (default: config.json beside the weights, else vitl).
    #[arg(long)]
    model: Option<String>,
    /// The future frame each latent is paired with: this many frames ahead (VLAFlow: 8).
    #[arg(long, default_value_t = 8)]
    offset: usize,
    /// The camera role (primary, secondary, wrist, ...).
    #[arg(long, default_value = "primary")]
    view: String,
    /// Encode every N-th frame of each episode.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// none, avg4 (every 4 adjacent tokens averaged: 256 -> 64) or avg16.
    #[arg(long, default_value = "none", value_parser = super::choice(oxemix::annotate::latents::Pool::NAMES, oxemix::annotate::latents::Pool::parse))]
    pool: oxemix::annotate::latents::Pool,
    /// bf16, f16 or f32 (compute and storage).
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// Frames encoded at once.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// cpu or cuda:N (cuda needs a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// robot (largest centred square, V-JEPA 2-AC's), eval (short side, centre crop, no
    /// antialiasing) or hf (transformers' VJEPA2VideoProcessor: antialiased short-side resize,
    /// centre crop; what VLAFlow's latent extractor runs).
    #[arg(long, default_value = "robot")]
    preprocess: String,
    /// Rows per safetensors shard.
    #[arg(long, default_value_t = 4096)]
    shard_rows: usize,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary as JSON (and no progress unless --progress asks for it).
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: LatentsArgs) -> anyhow::Result<ExitCode> {
    let LatentsArgs {
        corpus,
        weights,
        model,
        offset,
        view,
        stride,
        pool,
        dtype,
        batch,
        device,
        preprocess,
        shard_rows,
        progress,
        json,
    } = args;
    let report = progress.report(json)?;
    let config = match model {
        Some(m) => latents::Config::preset(&m)
            .with_context(|| format!("unknown --model '{m}' (vitl, vith, vitg, vitg-384)"))?,
        None => {
            let c = weights.with_file_name("config.json");
            if c.is_file() {
                latents::Config::from_json_file(&c)?
            } else {
                latents::Config::vit_large()
            }
        }
    };
    let device = super::train::parse_device(&device)?;
    let opts = oxemix::annotate::latents::LatentsOptions {
        corpus,
        weights,
        config,
        offset,
        view,
        stride,
        pool,
        dtype: oxemix::annotate::latents::parse_dtype(&dtype).map_err(anyhow::Error::msg)?,
        batch,
        device,
        pipeline: match preprocess.as_str() {
            "robot" => latents::preprocess::Pipeline::Robot,
            "eval" => latents::preprocess::Pipeline::Eval,
            "hf" => latents::preprocess::Pipeline::Hf,
            p => anyhow::bail!("--preprocess '{p}': use robot, eval or hf"),
        },
        shard_rows,
        report,
    };
    let s = oxemix::annotate::latents::latents_corpus(&opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        println!(
            "latents for {}: {} frames encoded, {:.1} MB, in {:.1} s ({:.1} frames/s)",
            s.corpus,
            s.encoded,
            s.bytes as f64 / 1e6,
            s.seconds,
            s.frames_per_second
        );
        for d in &s.datasets {
            println!(
                "  {:<28} {:>9} frames {:>9} encoded{}",
                d.name,
                d.frames,
                d.encoded,
                if d.unchanged { "  (unchanged)" } else { "" }
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
