//! `oxemix inspect PATH`: what a source holds (`oxemix::manifest::inspect`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

/// Show what a source holds: a TFDS/RLDS directory's feature tree, splits, shards and first
/// episode; a LeRobot dataset's features; an MCAP recording's (a .mcap file or a rosbag2
/// directory) topics, or a directory of recordings.
#[derive(Args)]
pub(crate) struct InspectArgs {
    /// A TFDS dataset version directory (with features.json), a LeRobot dataset directory, an
    /// MCAP recording (.mcap, or a rosbag2 directory with metadata.yaml) or a directory of them;
    /// or its URL (gs://, s3://, hf://datasets/..., https://), of which only the metadata and
    /// what is shown are fetched.
    path: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: InspectArgs) -> anyhow::Result<ExitCode> {
    let InspectArgs { path, json } = args;
    let local = super::local_source(&path, false)?;
    let mut report = oxemix::manifest::inspect::inspect(&local)?;
    if local != path {
        // Named by the URL it was read from, not the cache's stand-in directory.
        report["path"] = serde_json::json!(path.to_string_lossy());
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", oxemix::manifest::inspect::render(&report));
    }
    Ok(ExitCode::SUCCESS)
}
