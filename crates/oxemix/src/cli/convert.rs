//! `oxemix convert`: a LeRobot v2.1/v3.0 dataset (or an RLDS one, through a source manifest)
//! rewritten as a new LeRobot v3.0 dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use super::Encoding;

/// Convert a LeRobot v2.1/v3.0 dataset, or an RLDS dataset through a source manifest, into a
/// new LeRobot v3.0 dataset.
#[derive(Args)]
pub(crate) struct ConvertArgs {
    /// The source: a LeRobot dataset directory, or a TFDS dataset version directory, or its URL
    /// (gs://, s3://, hf://datasets/..., https://; only the files read are fetched).
    source: PathBuf,
    /// The source manifest (manifests/*.toml), required for RLDS sources.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Leave out (and list) episodes that fail to read or map instead of stopping.
    #[arg(long)]
    skip_bad: bool,
    /// The output directory (must not exist or be empty).
    #[arg(long)]
    out: PathBuf,
    /// Convert only the first N episodes.
    #[arg(long)]
    episodes: Option<usize>,
    /// Re-encode every camera of a LeRobot source (by default AV1 or H.264 video starting on a
    /// keyframe is copied packet for packet, whatever --codec says).
    #[arg(long)]
    reencode: bool,
    #[command(flatten)]
    encoding: Encoding,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: ConvertArgs) -> anyhow::Result<ExitCode> {
    let report = args.progress.report(args.json)?;
    let args = ConvertArgs {
        source: super::local_source(&args.source, false)?,
        ..args
    };
    let rlds = args.source.join("features.json").is_file();
    if !rlds && !args.source.join("meta/info.json").is_file() {
        let mcap = ingest::mcap::rosbag2::is_rosbag2(&args.source)
            || args.source.extension().is_some_and(|e| e == "mcap")
            || oxemix::manifest::mcap_source::episode_files(&args.source).is_ok();
        anyhow::bail!(
            "{}: convert reads a LeRobot dataset (meta/info.json) or an RLDS dataset version directory (features.json){}",
            args.source.display(),
            if mcap {
                "; MCAP recordings become a dataset through a mixture: name them in a [[dataset]] entry with their source manifest and run `oxemix build` (docs/MANIFESTS.md)"
            } else {
                ""
            }
        );
    }
    if !rlds && args.manifest.is_some() {
        anyhow::bail!(
            "{}: --manifest maps an RLDS source; a LeRobot dataset is converted as it is (its own features, to LeRobot v3.0). To map it into the 14-D space, build it through a mixture with its source manifest (`oxemix build`, docs/MANIFESTS.md)",
            args.source.display()
        );
    }
    match args {
        ConvertArgs {
            source,
            manifest,
            skip_bad,
            out,
            episodes,
            encoding,
            json,
            ..
        } if source.join("features.json").is_file() => {
            let manifest = manifest.context("an RLDS source needs --manifest (see manifests/)")?;
            // The episodes are counted as they are read (TFRecords have no index).
            let stage = report.stage(convert_stage(0));
            let mut before = 0;
            let summary = oxemix::corpus::convert::convert_rlds(
                &source,
                &manifest,
                &out,
                encoding.options(),
                episodes,
                skip_bad,
                |done, f| {
                    stage.advance(None, (done as u64).saturating_sub(before), f);
                    before = done as u64;
                },
            )
            .with_context(|| format!("converting {}", source.display()))?;
            drop(stage);
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                for s in &summary.skipped {
                    eprintln!("skipped {}: {}", s.episode, s.reason);
                }
                println!(
                    "converted {} (RLDS, {}) -> {}: {} episodes, {} frames, {} skipped, in {:.1} s ({:.0} frames/s)",
                    summary.source,
                    summary.manifest,
                    summary.output,
                    summary.episodes,
                    summary.frames,
                    summary.skipped.len(),
                    summary.seconds,
                    summary.frames_per_second
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        ConvertArgs {
            source,
            out,
            episodes,
            reencode,
            skip_bad,
            encoding,
            json,
            ..
        } => {
            let total = lerobot::read_info(&source)
                .map(|i| episodes.map_or(i.total_episodes, |n| i.total_episodes.min(n as u64)))
                .unwrap_or(0);
            let stage = report.stage(convert_stage(total));
            let mut before = 0;
            let summary = oxemix::corpus::convert::convert(
                &source,
                &out,
                encoding.options(),
                episodes,
                reencode,
                skip_bad,
                |done, f| {
                    stage.advance(None, (done as u64).saturating_sub(before), f);
                    before = done as u64;
                },
            )
            .with_context(|| format!("converting {}", source.display()))?;
            drop(stage);
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                for s in &summary.skipped {
                    eprintln!("skipped {}: {}", s.episode, s.reason);
                }
                println!(
                    "converted {} ({}) -> {}: {} episodes ({} with their video copied, {} encoded), {} skipped, {} frames in {:.1} s ({:.0} frames/s)",
                    summary.source,
                    summary.source_version,
                    summary.output,
                    summary.episodes,
                    summary.video.copied,
                    summary.video.encoded,
                    summary.skipped.len(),
                    summary.frames,
                    summary.seconds,
                    summary.frames_per_second
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// The one stage of a convert: `total` episodes (0 where they are not known before reading).
fn convert_stage(total: u64) -> oxemix::corpus::progress::Start {
    oxemix::corpus::progress::Start {
        command: "convert",
        stage: "convert",
        unit: "episodes",
        total,
        done: 0,
        parts: Vec::new(),
    }
}
