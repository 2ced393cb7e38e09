//! `oxemix export`: a built corpus in the layouts other trainers read. `--to lerobot-v2.1` writes
//! every dataset in LeRobot's v2.1 layout ([`lerobot::v21`]: one file per episode, the MP4s cut
//! by copying packets); `--to openpi-stats` writes openpi's `norm_stats.json` per normalisation
//! group from the corpus's own statistics ([`corpus::openpi`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use corpus::norm::NormMode;
use corpus::openpi::{NormStatsAsset, NORM_STATS_FILE};
use corpus::{CorpusManifest, CORPUS_MANIFEST};
use lerobot::files::{create_dir_durably, write_atomic, EntryName};
use lerobot::v21::{write_v21, V21Summary};
use lerobot::LeRobotDataset;
use serde::Serialize;
use serde_json::json;

use super::progress::{Report, Start};
use super::{io_err, BuildError};

/// The record an export leaves in its output, written last: a directory without it is an export
/// that did not finish.
pub const EXPORT_RECORD: &str = "export.json";

/// One dataset as exported to v2.1.
#[derive(Debug, Clone, Serialize)]
pub struct ExportedDataset {
    pub name: String,
    pub path: String,
    #[serde(flatten)]
    pub written: V21Summary,
}

/// What `export --to lerobot-v2.1` did.
#[derive(Debug, Clone, Serialize)]
pub struct V21ExportSummary {
    pub to: &'static str,
    pub source: String,
    pub output: String,
    pub datasets: Vec<ExportedDataset>,
    pub episodes: u64,
    pub frames: u64,
    pub seconds: f64,
}

fn refuse_non_empty(out: &Path) -> Result<(), BuildError> {
    if out.exists() {
        let mut entries = std::fs::read_dir(out).map_err(|e| io_err(out, e))?;
        if entries.next().is_some() {
            return Err(io_err(
                out,
                "is not empty; export into a new or empty directory (an export that did not finish lacks export.json, or for one dataset meta/info.json: remove it and export again)",
            ));
        }
    }
    Ok(())
}

/// Exports `source` to LeRobot v2.1 in `out` (new or empty): a corpus (`oxemix.json`) becomes
/// one v2.1 dataset per corpus dataset under `out/<name>`, with `out/export.json` listing them; a
/// single v3.0 dataset (`meta/info.json`) becomes one v2.1 dataset at `out`.
pub fn export_v21(
    source: &Path,
    out: &Path,
    report: &Report,
) -> Result<V21ExportSummary, BuildError> {
    use rayon::prelude::*;
    let start = Instant::now();
    refuse_non_empty(out)?;
    let single = source.join("meta/info.json").is_file();
    let (manifest, jobs): (Option<CorpusManifest>, Vec<(String, PathBuf, PathBuf)>) = if single {
        let name = source
            .file_name()
            .map_or("dataset".into(), |n| n.to_string_lossy().into_owned());
        (None, vec![(name, source.to_path_buf(), out.to_path_buf())])
    } else if source.join(CORPUS_MANIFEST).is_file() {
        let manifest = CorpusManifest::read(source)?;
        if manifest.datasets.iter().any(|d| d.name == EXPORT_RECORD) {
            return Err(io_err(
                &source.join(CORPUS_MANIFEST),
                format!(
                    "a dataset named {EXPORT_RECORD} would be overwritten by the export's record"
                ),
            ));
        }
        let jobs = manifest
            .listed(source)?
            .into_iter()
            .filter_map(|d| {
                let root = d.root?;
                let target = out.join(&d.name);
                Some((d.name, root, target))
            })
            .collect();
        (Some(manifest), jobs)
    } else {
        return Err(io_err(
            source,
            "is neither a corpus (no oxemix.json) nor a LeRobot dataset (no meta/info.json)",
        ));
    };
    // Each dataset is opened in the worker that writes it (an open dataset keeps its video
    // readers, one thread's); the bar's total comes from the info.json files, read first so that
    // a dataset that cannot be exported stops the export before anything is written.
    let mut total = 0u64;
    for (_, root, _) in &jobs {
        let info = lerobot::read_info(root)?;
        if info.codebase_version != lerobot::format::CODEBASE_VERSION {
            return Err(io_err(
                &root.join("meta/info.json"),
                format!(
                    "is a LeRobot {} dataset; only {} datasets are exported to v2.1",
                    info.codebase_version,
                    lerobot::format::CODEBASE_VERSION
                ),
            ));
        }
        total = total.saturating_add(info.total_episodes);
    }
    let bar = report.stage(Start {
        command: "export",
        stage: "export",
        unit: "episodes",
        total,
        done: 0,
        parts: Vec::new(),
    });
    create_dir_durably(out)?;
    let datasets: Vec<ExportedDataset> = jobs
        .par_iter()
        .map(|(name, root, target)| {
            let ds = LeRobotDataset::open(root)?;
            let written = write_v21(&ds, target, &|| bar.inc(1))?;
            Ok(ExportedDataset {
                name: name.clone(),
                path: target.display().to_string(),
                written,
            })
        })
        .collect::<Result<_, BuildError>>()?;
    drop(bar);
    if let Some(manifest) = &manifest {
        let record = json!({
            "format": "oxemix-export/1",
            "to": "lerobot-v2.1",
            "tool": format!("oxemix {}", env!("CARGO_PKG_VERSION")),
            "source": source.display().to_string(),
            "datasets": datasets.iter().map(|d| json!({
                "name": d.name,
                "episodes": d.written.episodes,
                "frames": d.written.frames,
                "videos_copied": d.written.videos_copied,
                "videos_reencoded": d.written.videos_reencoded,
            })).collect::<Vec<_>>(),
            "corpus": serde_json::to_value(manifest).map_err(|e| io_err(source, e))?,
        });
        let text = serde_json::to_vec_pretty(&record).map_err(|e| io_err(out, e))?;
        write_atomic(&out.join(EXPORT_RECORD), &text)?;
    }
    Ok(V21ExportSummary {
        to: "lerobot-v2.1",
        source: source.display().to_string(),
        output: out.display().to_string(),
        episodes: datasets.iter().map(|d| d.written.episodes).sum(),
        frames: datasets.iter().map(|d| d.written.frames).sum(),
        datasets,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// What `export --to openpi-stats` did.
#[derive(Debug, Clone, Serialize)]
pub struct OpenpiExportSummary {
    pub to: &'static str,
    pub source: String,
    pub output: String,
    pub normalization: NormMode,
    pub assets: Vec<NormStatsAsset>,
}

/// Writes openpi's `norm_stats.json` for every normalisation group of the corpus at `source`
/// under `mode` into `out/<asset_id>/` (other files in `out`, an openpi assets directory, are
/// left as they are), and `out/export.json` saying what each holds.
pub fn export_openpi_stats(
    source: &Path,
    out: &Path,
    mode: NormMode,
) -> Result<OpenpiExportSummary, BuildError> {
    let assets = corpus::openpi::norm_stats(source, mode).map_err(BuildError::Plan)?;
    create_dir_durably(out)?;
    for a in &assets {
        let name = EntryName::new(&a.asset_id).map_err(|e| {
            io_err(
                out,
                format!(
                    "normalisation group '{}' is not a directory name ({e}); give its datasets another embodiment tag",
                    a.asset_id
                ),
            )
        })?;
        let dir = out.join(name.as_str());
        create_dir_durably(&dir)?;
        let text = serde_json::to_vec_pretty(&a.json).map_err(|e| io_err(&dir, e))?;
        write_atomic(&dir.join(NORM_STATS_FILE), &text)?;
    }
    let summary = OpenpiExportSummary {
        to: "openpi-stats",
        source: source.display().to_string(),
        output: out.display().to_string(),
        normalization: mode,
        assets,
    };
    let mut record = serde_json::to_value(&summary).map_err(|e| io_err(out, e))?;
    record["format"] = json!("oxemix-export/1");
    let text = serde_json::to_vec_pretty(&record).map_err(|e| io_err(out, e))?;
    write_atomic(&out.join(EXPORT_RECORD), &text)?;
    Ok(summary)
}
