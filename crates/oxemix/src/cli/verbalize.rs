//! `oxemix verbalize`: action descriptions added to a corpus
//! (`oxemix::annotate::verbalize_corpus`), or with `--parse` a description turned back into numbers.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use super::pool;

/// Add LAP-style descriptions of each frame's 16-step action chunk to every dataset of a
/// corpus (annotation.action_text in cm and degrees, annotation.action_int as 1000-bin
/// integers), or, with --parse, turn a description back into numbers.
#[derive(Args)]
pub(crate) struct VerbalizeArgs {
    /// The corpus directory (with oxemix.json).
    #[arg(long, required_unless_present = "parse")]
    corpus: Option<PathBuf>,
    /// Parse a description (either form) and print its numbers as JSON.
    #[arg(long, conflicts_with = "corpus")]
    parse: Option<String>,
    /// 1000 (uniform bins) or 1001 (LAP's and VLAFlow's rounding to 1001 levels).
    #[arg(long, default_value_t = 1000)]
    int_levels: u32,
    /// Round rotations to multiples of this many degrees (the paper: 5; LAP: 10).
    #[arg(long, default_value_t = 5.0)]
    rot_step: f64,
    /// Describe both arms ("Left arm: ... Right arm: ...") where the left arm has data.
    #[arg(long)]
    bimanual: bool,
    /// The integer form's normalisation, the trainer's --normalization: dataset (each
    /// dataset's own q01/q99, the default), embodiment (VLAFlow's per-tag merge) or corpus (the
    /// corpus-wide q01/q99). The text form is clipped with the corpus-wide q01/q99 whatever this
    /// says.
    #[arg(long, default_value = "dataset", value_parser = super::choice(corpus::norm::NormMode::NAMES, corpus::norm::NormMode::parse))]
    stats: corpus::norm::NormMode,
    /// Worker threads (default: all cores). The output does not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary (or the parsed numbers) as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: VerbalizeArgs) -> anyhow::Result<ExitCode> {
    match args {
        VerbalizeArgs {
            parse: Some(text),
            int_levels,
            ..
        } => {
            let t = text.trim();
            let out = if !t.is_empty() && t.chars().all(|c| c.is_ascii_digit() || c.is_whitespace())
            {
                serde_json::json!({"form": "int", "levels": int_levels,
                    "normalized": oxemix::annotate::verbalize::parse_int(t, int_levels)?})
            } else {
                let (left, right) = oxemix::annotate::verbalize::parse_text(t)?;
                serde_json::json!({"form": "text", "left": left, "right": right})
            };
            println!("{}", serde_json::to_string_pretty(&out)?);
            Ok(ExitCode::SUCCESS)
        }
        VerbalizeArgs {
            corpus,
            int_levels,
            rot_step,
            bimanual,
            stats,
            jobs,
            progress,
            json,
            ..
        } => {
            let corpus = corpus.context("--corpus or --parse is required")?;
            let report = progress.report(json)?;
            let opts = oxemix::annotate::verbalize::Options {
                int_levels,
                rot_step,
                bimanual,
                stats,
            };
            let summary = pool(jobs)?.install(|| {
                oxemix::annotate::verbalize_corpus::verbalize_corpus(&corpus, &opts, &report)
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "verbalized {}: {} frames in {:.2} s ({:.0} descriptions/s)",
                    summary.corpus,
                    summary.frames,
                    summary.seconds,
                    summary.descriptions_per_second
                );
                for d in &summary.datasets {
                    println!(
                        "  {:<28} {:>9} frames  {}",
                        d.name,
                        d.frames,
                        match (d.unchanged, d.text) {
                            (true, _) => "unchanged (already verbalized with these options)",
                            (false, true) => "text and integers",
                            (false, false) => "integers only (actions not physical)",
                        }
                    );
                }
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
