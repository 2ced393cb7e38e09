//! `oxemix merge`: the shard corpora of one build joined into one (`oxemix::corpus::merge`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use super::{pool, print_datasets};

/// Join the corpora of the shards of one build into one corpus, without re-encoding video. Each
/// dataset is written with the settings its shards were built with (codec, crf, GOP, file
/// sizes), which must agree.
#[derive(Args)]
pub(crate) struct MergeArgs {
    /// The shard corpora (any order; every shard exactly once).
    #[arg(required = true)]
    corpora: Vec<PathBuf>,
    /// The merged corpus directory (new or empty).
    #[arg(long)]
    out: PathBuf,
    /// Datasets merged at once (default: all cores). The output does not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: MergeArgs) -> anyhow::Result<ExitCode> {
    let MergeArgs {
        corpora,
        out,
        jobs,
        progress,
        json,
    } = args;
    let report = progress.report(json)?;
    let summary = pool(jobs)?.install(|| oxemix::corpus::merge::merge(&corpora, &out, &report))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "merged {} into {} in {:.1} s: {}, {}",
            match summary.inputs.len() {
                1 => "1 corpus".to_string(),
                n => format!("{n} corpora"),
            },
            summary.output,
            summary.seconds,
            super::count(summary.episodes, "episode"),
            super::count(summary.frames, "frame")
        );
        print_datasets(&summary.datasets);
    }
    Ok(ExitCode::SUCCESS)
}
