//! The `oxemix` command line: parses the arguments and hands each subcommand to its file under
//! `cli/`, which makes one library call and prints its summary.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cli;

/// The heading of the options every subcommand takes, apart from its own in `--help`.
const GLOBAL: &str = "Global options (every command)";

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
    #[arg(long, global = true, env = "OXEMIX_CACHE_DIR", value_name = "DIR", help_heading = GLOBAL)]
    cache_dir: Option<std::path::PathBuf>,
    /// The bound on the cache's size (bytes, or with K, M, G, T); the least recently used
    /// objects go first.
    #[arg(long, global = true, default_value = "200G", value_parser = cli::parse_size, value_name = "SIZE", help_heading = GLOBAL)]
    cache_size: u64,
    /// More log on stderr: -v says what each stage does, -vv each file read and fetched, -vvv
    /// everything (the HTTP and object-store libraries too). RUST_LOG, when set, decides instead
    /// (e.g. RUST_LOG=store=debug).
    #[arg(short, long, global = true, action = clap::ArgAction::Count, help_heading = GLOBAL)]
    verbose: u8,
    /// Only errors on stderr: no warnings, and no progress unless --progress asks for it.
    #[arg(short, long, global = true, conflicts_with = "verbose", help_heading = GLOBAL)]
    quiet: bool,
}

/// The log on stderr (`tracing`): RUST_LOG when it is set, else our crates at the level -v/-q
/// ask for and the libraries beneath them at warnings (errors with -q) until -vvv.
fn init_logging(verbose: u8, quiet: bool) {
    use tracing_subscriber::EnvFilter;
    let filter = match std::env::var("RUST_LOG") {
        Ok(v) if !v.trim().is_empty() => EnvFilter::new(v),
        _ => {
            let level = match (quiet, verbose) {
                (true, _) => "error",
                (_, 0) => "warn",
                (_, 1) => "info",
                (_, 2) => "debug",
                _ => "trace",
            };
            let others = match (quiet, verbose) {
                (true, _) => "error",
                (_, 0..=2) => "warn",
                _ => "debug",
            };
            let ours = [
                "oxemix", "manifest", "corpus", "store", "ingest", "lerobot", "video", "latents",
                "train",
            ];
            let directives: Vec<String> = std::iter::once(others.to_string())
                .chain(ours.iter().map(|c| format!("{c}={level}")))
                .collect();
            EnvFilter::new(directives.join(","))
        }
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

// Parsed once per process: the size of its largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Check LeRobot v3.0 datasets against every rule lerobot's loader relies on.
    Validate(cli::validate::ValidateArgs),
    /// Convert a LeRobot v2.1/v3.0 dataset, or an RLDS dataset through a source manifest, into a
    /// new LeRobot v3.0 dataset.
    Convert(cli::convert::ConvertArgs),
    /// Show what a source holds: a TFDS/RLDS directory's feature tree, splits, shards and first
    /// episode; a LeRobot dataset's features; an MCAP recording's (a .mcap file or a rosbag2
    /// directory) topics, or a directory of recordings.
    Inspect(cli::inspect::InspectArgs),
    /// Write a source manifest for a dataset from what it holds (keys, shapes, names, frame
    /// rate, cameras), the action's mapping guessed and marked CHECK.
    Init(cli::init::InitArgs),
    /// Build a corpus from a mixture manifest: every source read, mapped into the 14-D action
    /// space and written as one LeRobot v3.0 dataset per source, plus the corpus manifest
    /// oxemix.json with the sampling probabilities and corpus-wide statistics.
    Build(cli::build::BuildArgs),
    /// Join the corpora of the shards of one build into one corpus, without re-encoding video,
    /// with the encoding and file settings the shards were built with.
    Merge(cli::merge::MergeArgs),
    /// Write a corpus in the layout another trainer reads: LeRobot v2.1 (lerobot 0.3.x, openpi,
    /// Isaac-GR00T), video packets copied; or openpi's norm_stats.json per normalisation group.
    Export(cli::export::ExportArgs),
    /// Copy a built corpus to an object store or the Hub (s3://, gs://, hf://datasets/): files
    /// in parallel, large ones in parts, each verified against the store's checksum, resumable
    /// after a kill.
    Push(cli::push::PushArgs),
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
    /// Train the slim flow-matching action expert on a corpus, in one of VLAFlow's four
    /// paradigms (pi, lpi, wpi, lwpi; wpi and lwpi need `oxemix latents` first, lpi and lwpi
    /// `oxemix verbalize`); or evaluate a run (--eval RUN).
    Train(cli::train::TrainArgs),
    /// Show what a corpus is made of: hours and trajectories per dataset and group as markdown
    /// and HTML (report.md, report.html), what was quarantined, and pictures of the composition,
    /// the episode lengths and the normalised actions (report.*.svg and .png).
    Report(cli::report::ReportArgs),
    /// Write one episode as an MP4 to watch: the camera, the task and action description, and
    /// the 14-D action slot by slot with its mask.
    View(cli::view::ViewArgs),
    /// Benchmarks.
    Bench(cli::bench::BenchArgs),
    /// Print the shell completion script for SHELL to stdout (for bash:
    /// `oxemix completions bash > ~/.local/share/bash-completion/completions/oxemix`).
    Completions {
        /// The shell the script is for.
        shell: clap_complete::Shell,
    },
    /// Write the man pages, oxemix.1 and one per subcommand (oxemix-build.1, ...), into DIR
    /// (read one with `man -l DIR/oxemix.1`).
    Man {
        /// The directory to write them into (created if missing).
        dir: std::path::PathBuf,
    },
}

/// The shell completion script and the man pages come from the argument definitions themselves.
fn generated(command: &Command) -> Option<anyhow::Result<ExitCode>> {
    use clap::CommandFactory;
    match command {
        Command::Completions { shell } => {
            let mut cmd = Cli::command();
            clap_complete::generate(*shell, &mut cmd, "oxemix", &mut std::io::stdout());
            Some(Ok(ExitCode::SUCCESS))
        }
        Command::Man { dir } => Some((|| {
            std::fs::create_dir_all(dir)?;
            clap_mangen::generate_to(Cli::command(), dir)?;
            println!("man pages written to {}", dir.display());
            Ok(ExitCode::SUCCESS)
        })()),
        _ => None,
    }
}

/// The exit code of a command line oxemix cannot run (an unknown flag, a missing or malformed
/// value): sysexits' EX_USAGE. 0 is success, 1 a check that found problems (validate) or a run
/// that finished with failures it lists (fetch), 2 an error.
const EXIT_USAGE: u8 = 64;

fn main() -> ExitCode {
    // Before any thread: the codecs' environment is set once, here, and never again.
    video::init_process();
    // A closed pipe (`oxemix inspect DIR --json | head -1`) ends oxemix quietly, as it ends other
    // Unix tools, rather than as a panic in `println!`. Sockets are not affected: the standard
    // library sends on them with MSG_NOSIGNAL.
    // SAFETY: restoring a signal's default disposition, before any other thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version are answers (exit 0); a usage error has its own code, apart
        // from a command that ran and failed (2).
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { EXIT_USAGE } else { 0 });
        }
    };
    init_logging(cli.verbose, cli.quiet);
    cli::set_quiet(cli.quiet);
    tracing::debug!("oxemix {}", env!("CARGO_PKG_VERSION"));
    store::configure(cli.cache_dir.clone(), Some(cli.cache_size));
    let result = match generated(&cli.command) {
        Some(r) => r,
        None => run(cli.command),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Validate(args) => cli::validate::run(args),
        Command::Convert(args) => cli::convert::run(args),
        Command::Inspect(args) => cli::inspect::run(args),
        Command::Init(args) => cli::init::run(args),
        Command::Build(args) => cli::build::run(args),
        Command::Merge(args) => cli::merge::run(args),
        Command::Export(args) => cli::export::run(args),
        Command::Push(args) => cli::push::run(args),
        Command::Fetch(args) => cli::fetch::run(args),
        Command::Verbalize(args) => cli::verbalize::run(args),
        Command::Latents(args) => cli::latents::run(args),
        Command::Train(args) => cli::train::run(args),
        Command::Report(args) => cli::report::run(args),
        Command::View(args) => cli::view::run(args),
        Command::Bench(args) => cli::bench::run(args),
        Command::Completions { .. } | Command::Man { .. } => unreachable!("handled by generated"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// Every argument of every subcommand says what it is for in `--help`, the man pages and
    /// the completions.
    #[test]
    fn every_argument_has_help() {
        fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
            for a in cmd.get_arguments() {
                let id = a.get_id().as_str();
                if id == "help" || id == "version" {
                    continue;
                }
                if a.get_help().is_none() && a.get_long_help().is_none() {
                    missing.push(format!("{path} {id}"));
                }
            }
            for sub in cmd.get_subcommands() {
                if sub.get_name() == "help" {
                    continue;
                }
                walk(sub, &format!("{path} {}", sub.get_name()), missing);
            }
        }
        let mut missing = Vec::new();
        walk(&Cli::command(), "oxemix", &mut missing);
        assert!(
            missing.is_empty(),
            "arguments without help:\n{}",
            missing.join("\n")
        );
    }
}
