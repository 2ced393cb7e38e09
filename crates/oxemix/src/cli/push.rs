//! `oxemix push`: a corpus copied to an object store (`oxemix::corpus::push`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use store::push::{PushOptions, DEFAULT_PART_SIZE};

use super::count;

/// Copy a built corpus (or one LeRobot dataset) to an object store or the Hub,
/// s3://BUCKET/PREFIX, gs://BUCKET/PREFIX or hf://datasets/ORG/NAME[@REVISION][/PREFIX]: --jobs
/// files at a time, large files in parts (to the Hub in commits of at most 96 files), every object
/// checked against the store's checksum after the upload, oxemix.json last. Run again after a
/// failure or a kill, it sends only what is not there verified.
#[derive(Args)]
pub(crate) struct PushArgs {
    /// The corpus directory (with oxemix.json), or a LeRobot dataset (with meta/info.json).
    corpus: PathBuf,
    /// Where: s3://BUCKET/PREFIX, gs://BUCKET/PREFIX or hf://datasets/ORG/NAME[@REVISION][/PREFIX]
    /// (credentials and endpoints from the standard environment: AWS_*, GOOGLE_*,
    /// STORAGE_EMULATOR_HOST, HF_TOKEN, HF_ENDPOINT).
    dest: String,
    /// Files sent at once.
    #[arg(long, default_value_t = 8)]
    jobs: usize,
    /// Files above this size are sent in parts of it (S3: at least 5M; GCS: a multiple of
    /// 256K; the Hub chooses its own parts).
    #[arg(long, default_value = "64M", value_parser = super::parse_size)]
    part_size: u64,
    /// List what would be sent and send nothing.
    #[arg(long)]
    dry_run: bool,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: PushArgs) -> anyhow::Result<ExitCode> {
    let report = args.progress.report(args.json)?;
    let opts = PushOptions {
        jobs: args.jobs.max(1),
        part_size: if args.part_size == 0 {
            DEFAULT_PART_SIZE
        } else {
            args.part_size
        },
        dry_run: args.dry_run,
        ..PushOptions::default()
    };
    let summary = oxemix::corpus::push::push(&args.corpus, &args.dest, opts, &report)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(ExitCode::SUCCESS);
    }
    if summary.dry_run {
        for rel in &summary.to_send {
            println!("would send {rel}");
        }
        println!(
            "{}: would send {} ({} bytes, {} of them replacing other content); {} already there and verified",
            summary.destination,
            count(summary.sent, "file"),
            summary.sent_bytes,
            summary.replaced,
            summary.already_there
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "pushed {} to {} in {:.1} s: sent {} ({} bytes), {} already there and verified; every object checked against the store's checksum",
        args.corpus.display(),
        summary.destination,
        summary.seconds,
        count(summary.sent, "file"),
        summary.sent_bytes,
        summary.already_there
    );
    if summary.resent > 0 {
        println!(
            "  {} did not verify after the first upload and were sent again",
            count(summary.resent, "file")
        );
    }
    Ok(ExitCode::SUCCESS)
}
