//! `oxemix init SOURCE`: a source manifest to start from (`oxemix::manifest::init`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

/// Write a source manifest for a dataset from what it holds: its keys, shapes, names, frame rate
/// and cameras filled in, the action's mapping into the 14-D space guessed and marked CHECK. It
/// parses and fits the dataset as written; edit it, then build it through a mixture.
#[derive(Args)]
pub(crate) struct InitArgs {
    /// A TFDS dataset version directory (with features.json), a LeRobot dataset directory, or a
    /// directory of MCAP recordings; or its URL (gs://, s3://, hf://datasets/..., https://).
    source: PathBuf,
    /// Write the manifest here (a new file) instead of printing it.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub(crate) fn run(args: InitArgs) -> anyhow::Result<ExitCode> {
    let local = super::local_source(&args.source, false)?;
    let text = oxemix::manifest::init::skeleton(&local)?;
    match &args.out {
        None => print!("{text}"),
        Some(out) => {
            // A manifest someone already edited is never replaced.
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(out)
                .with_context(|| format!("{}: cannot create it (does it exist?)", out.display()))?;
            std::io::Write::write_all(&mut f, text.as_bytes())
                .with_context(|| out.display().to_string())?;
            eprintln!(
                "wrote {}: check the lines marked CHECK, then build it through a mixture (docs/MANIFESTS.md)",
                out.display()
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
