//! `oxemix merge`: the shard corpora of one build joined into one (`oxemix::corpus::merge`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use super::{pool, print_datasets, Encoding};

/// Join the corpora of the shards of one build into one corpus, without re-encoding video.
#[derive(Args)]
pub(crate) struct MergeArgs {
    /// The shard corpora (any order; every shard exactly once).
    #[arg(required = true)]
    corpora: Vec<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    jobs: Option<usize>,
    #[command(flatten)]
    encoding: Encoding,
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: MergeArgs) -> anyhow::Result<ExitCode> {
    let MergeArgs {
        corpora,
        out,
        jobs,
        encoding,
        json,
    } = args;
    let summary = pool(jobs)?
        .install(|| oxemix::corpus::merge::merge(&corpora, &out, &encoding.options()))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "merged {} corpora into {} in {:.1} s: {} episodes, {} frames",
            summary.inputs.len(),
            summary.output,
            summary.seconds,
            summary.episodes,
            summary.frames
        );
        print_datasets(&summary.datasets);
    }
    Ok(ExitCode::SUCCESS)
}
