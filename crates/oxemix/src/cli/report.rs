//! `oxemix report`: what a corpus is made of, as markdown and an SVG chart (`oxemix::corpus::report`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

/// Show what a corpus is made of: hours and trajectories per dataset and group, as markdown
/// (printed and written to DIR/report.md) and an SVG bar chart (DIR/report.svg), and what
/// was quarantined.
#[derive(Args)]
pub(crate) struct ReportArgs {
    /// A corpus directory (with oxemix.json).
    corpus: PathBuf,
    /// Where to write the chart (default: CORPUS/report.svg).
    #[arg(long)]
    svg: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: ReportArgs) -> anyhow::Result<ExitCode> {
    let ReportArgs { corpus, svg, json } = args;
    let report = oxemix::corpus::report::report(&corpus)?;
    let md = report.markdown();
    let svg = svg.unwrap_or_else(|| corpus.join("report.svg"));
    lerobot::writer::write_atomic(&svg, report.svg().as_bytes())?;
    lerobot::writer::write_atomic(&corpus.join("report.md"), md.as_bytes())?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{md}");
        println!("\nchart: {}", svg.display());
    }
    Ok(ExitCode::SUCCESS)
}
