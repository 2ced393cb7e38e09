//! The `oxemix` command line: parses the arguments and hands each subcommand to its file under
//! `cli/`, which makes one library call and prints its summary.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(
    name = "oxemix",
    version,
    about = "Builds VLA pre-training corpora in the LeRobot v3.0 format"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Where remote sources (gs://, s3://, hf://, https://) are cached, verified
    /// [default: $XDG_CACHE_HOME/oxemix, else ~/.cache/oxemix].
    #[arg(long, global = true, env = "OXEMIX_CACHE_DIR", value_name = "DIR")]
    cache_dir: Option<std::path::PathBuf>,
    /// The bound on the cache's size (bytes, or with K, M, G, T); the least recently used
    /// objects go first.
    #[arg(long, global = true, default_value = "200G", value_parser = cli::parse_size, value_name = "SIZE")]
    cache_size: u64,
}

#[derive(Subcommand)]
enum Command {
    /// Check LeRobot v3.0 datasets against every rule lerobot's loader relies on.
    Validate(cli::validate::ValidateArgs),
    /// Convert a LeRobot v2.1/v3.0 dataset, or an RLDS dataset through a source manifest, into a
    /// new LeRobot v3.0 dataset.
    Convert(cli::convert::ConvertArgs),
    /// Show what a source holds: a TFDS/RLDS directory's feature tree, splits, shards and first
    /// episode, or a LeRobot dataset's features.
    Inspect(cli::inspect::InspectArgs),
    /// Build a corpus from a mixture manifest: every source read, mapped into the 14-D action
    /// space and written as one LeRobot v3.0 dataset per source, plus the corpus manifest
    /// oxemix.json with the sampling probabilities and corpus-wide statistics.
    Build(cli::build::BuildArgs),
    /// Join the corpora of the shards of one build into one corpus, without re-encoding video.
    Merge(cli::merge::MergeArgs),
    /// Copy a mixture's remote sources (--data-root gs://, s3://, hf://) to a local data root,
    /// in parallel, verified, resumable.
    Fetch(cli::fetch::FetchArgs),
    /// Add LAP-style descriptions of each frame's 16-step action chunk to every dataset of a
    /// corpus (annotation.action_text in cm and degrees, annotation.action_int as 1000-bin
    /// integers), or, with --parse, turn a description back into numbers.
    Verbalize(cli::verbalize::VerbalizeArgs),
    /// Precompute V-JEPA 2 latents of one camera of every frame, and the frame `--offset` ahead,
    /// beside each dataset of a corpus (<dataset>/latents/: safetensors shards + index.parquet).
    Latents(cli::latents::LatentsArgs),
    /// Train the slim flow-matching action expert on a corpus with latents, in one of VLAFlow's
    /// four paradigms (pi, lpi, wpi, lwpi); or evaluate a run (--eval RUN).
    Train(cli::train::TrainArgs),
    /// Show what a corpus is made of: hours and trajectories per dataset and group, as markdown
    /// (printed and written to DIR/report.md) and an SVG bar chart (DIR/report.svg), and what
    /// was quarantined.
    Report(cli::report::ReportArgs),
    /// Benchmarks.
    Bench(cli::bench::BenchArgs),
}

fn main() -> ExitCode {
    // Before any thread: the codecs' environment is set once, here, and never again.
    video::init_process();
    let cli = Cli::parse();
    store::configure(cli.cache_dir.clone(), Some(cli.cache_size));
    let result = match cli.command {
        Command::Validate(args) => cli::validate::run(args),
        Command::Convert(args) => cli::convert::run(args),
        Command::Inspect(args) => cli::inspect::run(args),
        Command::Build(args) => cli::build::run(args),
        Command::Merge(args) => cli::merge::run(args),
        Command::Fetch(args) => cli::fetch::run(args),
        Command::Verbalize(args) => cli::verbalize::run(args),
        Command::Latents(args) => cli::latents::run(args),
        Command::Train(args) => cli::train::run(args),
        Command::Report(args) => cli::report::run(args),
        Command::Bench(args) => cli::bench::run(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
