//! `oxemix export`: a corpus in another trainer's layout (`oxemix::corpus::export`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use corpus::norm::NormMode;

use super::{count, pool};

/// Write a corpus in the layout another trainer reads: `lerobot-v2.1` (lerobot 0.3.x, openpi,
/// Isaac-GR00T: one parquet file and one MP4 per camera for each episode, the video packets
/// copied) or `openpi-stats` (openpi's norm_stats.json for each normalisation group, from the
/// corpus's own statistics).
#[derive(Args)]
pub(crate) struct ExportArgs {
    /// The corpus (its directory, with oxemix.json); for --to lerobot-v2.1 also a single
    /// LeRobot v3.0 dataset.
    source: PathBuf,
    /// The layout to write.
    #[arg(long, value_parser = ["lerobot-v2.1", "openpi-stats"])]
    to: String,
    /// Where: for lerobot-v2.1 a new or empty directory (one v2.1 dataset per corpus dataset
    /// under it); for openpi-stats an openpi assets directory (OUT/<asset_id>/norm_stats.json).
    #[arg(long)]
    out: PathBuf,
    /// openpi-stats: which datasets share statistics, as `oxemix train --normalization` groups
    /// them: dataset (one asset per dataset), embodiment (one per embodiment tag, VLAFlow's
    /// merge) or corpus (one asset, "corpus").
    #[arg(long, default_value = "dataset", value_parser = super::choice(NormMode::NAMES, NormMode::parse))]
    normalization: NormMode,
    /// Datasets exported at once (default: all cores). The output does not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: ExportArgs) -> anyhow::Result<ExitCode> {
    let ExportArgs {
        source,
        to,
        out,
        normalization,
        jobs,
        progress,
        json,
    } = args;
    if to == "openpi-stats" {
        let summary = oxemix::corpus::export::export_openpi_stats(&source, &out, normalization)?;
        if json {
            println!("{}", serde_json::to_string_pretty(&summary)?);
            return Ok(ExitCode::SUCCESS);
        }
        println!(
            "wrote openpi norm stats for {} (normalisation per {}) into {}",
            count(summary.assets.len() as u64, "asset"),
            serde_json::to_value(normalization)?
                .as_str()
                .unwrap_or_default(),
            summary.output
        );
        for a in &summary.assets {
            println!(
                "  {:<28} {:>9} frames of {}; actions q01/q99 hold {}{}; state {}",
                a.asset_id,
                a.frames,
                count(a.datasets.len() as u64, "dataset"),
                a.actions_range,
                if a.unfilled_slots.is_empty() {
                    String::new()
                } else {
                    format!(", slots {:?} unfilled (identity)", a.unfilled_slots)
                },
                match (&a.state_width, &a.state_left_out) {
                    (Some(w), _) => format!("{w}-D"),
                    (None, Some(why)) => format!("left out: {why}"),
                    (None, None) => "left out".into(),
                }
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    let report = progress.report(json)?;
    let summary =
        pool(jobs)?.install(|| oxemix::corpus::export::export_v21(&source, &out, &report))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "exported {} to LeRobot v2.1 in {} in {:.1} s: {}, {}",
        summary.source,
        summary.output,
        summary.seconds,
        count(summary.episodes, "episode"),
        count(summary.frames, "frame")
    );
    for d in &summary.datasets {
        println!(
            "  {:<28} {:>7} {:>9}; video copied for {}, re-encoded for {}",
            d.name,
            count(d.written.episodes, "episode"),
            count(d.written.frames, "frame"),
            d.written.videos_copied,
            d.written.videos_reencoded
        );
        for why in &d.written.reencoded {
            println!("      re-encoded: {why}");
        }
    }
    Ok(ExitCode::SUCCESS)
}
