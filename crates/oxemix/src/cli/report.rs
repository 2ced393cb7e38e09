//! `oxemix report`: what a corpus is made of, as tables and pictures (`oxemix::corpus::report`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use corpus::norm::NormMode;
use oxemix::corpus::report::charts;

/// Show what a corpus is made of: hours and trajectories per dataset and group as markdown
/// (printed, and written to DIR/report.md) and HTML (DIR/report.html), what was filtered and
/// quarantined, and pictures as SVG and PNG: the composition (report.composition.*), episode
/// lengths per dataset (report.episode_lengths.*) and every action slot's distribution after the
/// trainer's normalisation (report.actions.*).
#[derive(Args)]
pub(crate) struct ReportArgs {
    /// A corpus directory (with oxemix.json).
    corpus: PathBuf,
    /// Where to write report.md, report.html and the pictures (default: the corpus directory).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The normalisation the action histograms show, as `oxemix train --normalization` takes it:
    /// dataset, embodiment or corpus.
    #[arg(long, default_value = "dataset", value_parser = super::choice(NormMode::NAMES, NormMode::parse))]
    normalization: NormMode,
    /// Print the report as JSON (the pictures are written all the same).
    #[arg(long)]
    json: bool,
}

pub(crate) fn run(args: ReportArgs) -> anyhow::Result<ExitCode> {
    let ReportArgs {
        corpus,
        out,
        normalization,
        json,
    } = args;
    let report = oxemix::corpus::report::report(&corpus)?;
    let dir = out.unwrap_or_else(|| corpus.clone());
    std::fs::create_dir_all(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    // The pictures have a row per dataset: past a bound they would be neither readable nor
    // small (20,000 datasets made a 960,228-pixel-high picture), so such a corpus gets tables.
    let n = report.datasets.len();
    let (md, pictures, drawn) = if n > charts::MAX_DRAWN_DATASETS {
        eprintln!(
            "oxemix report: {n} datasets; the pictures draw at most {}, so the report has the tables only",
            charts::MAX_DRAWN_DATASETS
        );
        (report.markdown(&[]), Vec::new(), &charts::PICTURES[..0])
    } else {
        // The tables and the composition need only oxemix.json; the other pictures read each
        // dataset's episodes and statistics, and a corpus without them still gets the rest.
        let samples = match charts::read_samples(&corpus, normalization) {
            Ok(s) => Some(s),
            Err(e) => {
                eprintln!("oxemix report: drawing the composition only: {e}");
                None
            }
        };
        let drawn = if samples.is_some() {
            &charts::PICTURES[..]
        } else {
            &charts::PICTURES[..1]
        };
        let md = report.markdown(drawn);
        let pictures = charts::write_all(&report, samples.as_deref(), normalization, &dir)?;
        (md, pictures, drawn)
    };
    let html = dir.join("report.html");
    lerobot::writer::write_atomic(&dir.join("report.md"), md.as_bytes())?;
    lerobot::writer::write_atomic(&html, report.html(drawn).as_bytes())?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{md}");
        println!("\nreport: {}", html.display());
        for p in pictures {
            println!("picture: {}", p.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}
