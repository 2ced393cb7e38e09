//! `oxemix build`: a mixture manifest into a corpus (`oxemix::corpus::build`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use super::{parse_global_quantiles, pool, print_datasets, Encoding};

/// Build a corpus from a mixture manifest: every source read, mapped into the 14-D action
/// space and written as one LeRobot v3.0 dataset per source, plus the corpus manifest
/// oxemix.json with the sampling probabilities and corpus-wide statistics.
#[derive(Args)]
pub(crate) struct BuildArgs {
    /// The mixture manifest (manifests/oxemix.toml, manifests/sample.toml, ...).
    #[arg(long)]
    manifest: PathBuf,
    /// A named mixture of the file ([mixtures.NAME]) instead of its default one.
    #[arg(long)]
    mixture: Option<String>,
    /// Replaces {data_root} in the manifest's data paths.
    #[arg(long, env = "OXEMIX_DATA_ROOT")]
    data_root: Option<PathBuf>,
    /// The corpus directory (new or empty, unless --resume).
    #[arg(long, required_unless_present = "plan")]
    out: Option<PathBuf>,
    /// Resolve the mixture against the data root, check every manifest against its dataset's
    /// features and list the datasets per group (episodes, frames, hours, probabilities)
    /// without building anything.
    #[arg(long, conflicts_with_all = ["out", "resume"])]
    plan: bool,
    /// With --plan: read every RLDS record for exact frames (RLDS metadata counts only episodes).
    #[arg(long, requires = "plan")]
    count: bool,
    /// With --plan: prepare each dataset's first episodes (every camera encoded with the
    /// --codec settings) in a scratch directory made inside SCRATCH_DIR and removed after, and
    /// estimate each dataset's output bytes and CPU-hours on this machine from them.
    #[arg(long, requires = "plan", value_name = "SCRATCH_DIR")]
    estimate: Option<PathBuf>,
    /// Worker threads (default: all cores). The output does not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    /// Build only shard I of N (0-based, "I/N"); join the shards with `oxemix merge`.
    #[arg(long, value_parser = oxemix::corpus::Shard::parse)]
    shard: Option<oxemix::corpus::Shard>,
    /// Continue an interrupted build in --out.
    #[arg(long)]
    resume: bool,
    /// Stop at the first bad episode instead of quarantining it.
    #[arg(long)]
    strict: bool,
    /// Sampling exponent: p_i ~ (w_i * n_i)^alpha (default: the mixture's, else 1).
    #[arg(long)]
    alpha: Option<f64>,
    /// Corpus-wide q01/q99: merged (quantiles of all valid values) or min-max-of-datasets
    /// (VLAFlow's min of q01 / max of q99).
    #[arg(long, default_value = "merged", value_parser = super::choice(super::GLOBAL_QUANTILES, parse_global_quantiles))]
    global_quantiles: oxemix::corpus::GlobalQuantiles,
    /// Rotations derived from consecutive poses: relative (R_t^T R_{t+1}, physically exact) or
    /// euler-difference (the per-angle difference VLAFlow, OpenVLA's Bridge relabelling and
    /// GR00T compute, wrapped into (-pi, pi]), applied in every manifest that derives them;
    /// recorded in oxemix.json. Default: the mixture's `rotation` (euler-difference in
    /// manifests/oxemix.toml's VLAFlow mixtures), else relative.
    #[arg(long, value_parser = super::choice(&["relative", "euler-difference"], parse_rotation))]
    rotation: Option<oxemix::manifest::RotationDifference>,
    /// Write the constants OpenVLA pads a dataset's missing slots with (each manifest's
    /// `padded`: jaco_play's zero rotation, berkeley_cable_routing's zero gripper,
    /// language_table's z, rotation and open gripper) as valid values (mask 1), as OpenVLA
    /// trains on them. By default those slots are masked: the data records nothing there.
    #[arg(long)]
    openvla_padding: bool,
    /// Re-encode every camera. By default a LeRobot source's AV1 or H.264 video (yuv420p, at the
    /// output rate, each episode starting on a keyframe) is copied packet for packet, whatever
    /// --codec says, and declared as it is.
    #[arg(long)]
    reencode: bool,
    #[command(flatten)]
    encoding: Encoding,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary as JSON (and no progress unless --progress asks for it).
    #[arg(long)]
    json: bool,
}

fn parse_rotation(s: &str) -> Result<oxemix::manifest::RotationDifference, String> {
    match s {
        "relative" => Ok(oxemix::manifest::RotationDifference::Relative),
        "euler-difference" => Ok(oxemix::manifest::RotationDifference::EulerDifference),
        _ => Err(format!("'{s}': relative or euler-difference")),
    }
}

pub(crate) fn run(args: BuildArgs) -> anyhow::Result<ExitCode> {
    let BuildArgs {
        manifest,
        mixture,
        data_root,
        out,
        plan,
        count,
        estimate,
        jobs,
        shard,
        resume,
        strict,
        alpha,
        global_quantiles,
        rotation,
        openvla_padding,
        reencode,
        encoding,
        progress,
        json,
    } = args;
    let report = progress.report(json)?;
    let shard = shard.unwrap_or(oxemix::corpus::Shard::WHOLE);
    if plan {
        let mut plan = pool(jobs)?.install(|| {
            oxemix::corpus::plan::plan(
                &manifest,
                mixture.as_deref(),
                data_root.as_deref(),
                shard,
                alpha,
                count,
                &report,
            )
        })?;
        if let Some(scratch) = &estimate {
            std::fs::create_dir_all(scratch).with_context(|| scratch.display().to_string())?;
            // One episode at a time: the CPU time measured is the process's.
            pool(Some(1))?.install(|| {
                oxemix::corpus::plan::estimate(
                    &mut plan,
                    &manifest,
                    mixture.as_deref(),
                    data_root.as_deref(),
                    &encoding.options(),
                    scratch,
                )
            })?;
        }
        if json {
            println!("{}", serde_json::to_string_pretty(&plan)?);
        } else {
            print!("{}", oxemix::corpus::plan::render(&plan));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let Some(out) = out else {
        anyhow::bail!("--out is required");
    };
    let opts = oxemix::corpus::build::BuildOptions {
        mixture: manifest,
        select: mixture,
        data_root,
        out,
        shard,
        resume,
        strict,
        writer: encoding.options(),
        alpha,
        global_quantiles,
        rotation,
        openvla_padding,
        reencode,
        report,
    };
    let summary = pool(jobs)?.install(|| oxemix::corpus::build::build(&opts))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "built {} (mixture {}{}) in {:.1} s: {}, {}, {} quarantined{}; \
             {} prepared by this run at {:.0} frames/s",
            summary.output,
            summary.mixture,
            super::shard_text(summary.shard),
            summary.seconds,
            super::count(summary.episodes, "episode"),
            super::count(summary.frames, "frame"),
            summary.quarantined,
            super::filtered_text(&summary.filtered),
            super::count(summary.prepared_now, "episode"),
            summary.frames_per_second
        );
        print_datasets(&summary.datasets);
    }
    Ok(ExitCode::SUCCESS)
}
