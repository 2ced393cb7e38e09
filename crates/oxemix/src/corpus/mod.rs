//! The corpus: the `oxemix.json` model every stage shares, and the stages that make a corpus.
//!
//! - here: the corpus model: its files (`oxemix.json`, each dataset's quarantine list and
//!   valid-action statistics), the datasets it lists (names validated, `listed_datasets`), its
//!   lock (`lock_corpus`), its corpus-wide statistics and sampling, shards, and [`BuildError`];
//! - [`build`]: `oxemix build`, a mixture in, a corpus out, in two stages: `prepare` (read, map
//!   and encode every episode into journaled parts) and `assemble` (parts into datasets), reading
//!   every kind of source through one seam, `sources::EpisodeSource`;
//! - [`merge`]: shard corpora into one; [`convert`]: one LeRobot dataset re-written;
//!   [`report`]: what a corpus is made of.
//!
//! Reads sources through the manifests (`crate::manifest`) and writes only below the output
//! directory the user named, through `lerobot::files` (atomic, durable, confined); imports no
//! annotation pass.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lerobot::files::{WriterLock, LOCK_FILE};
use lerobot::stats::{DatasetAccumulators, Moments, NumericAccumulator};
use lerobot::writer::{write_atomic, DatasetSpec, EncodedCamera, WriteError};
use lerobot::Episode;
use serde::Serialize;
use serde_json::{json, Value};
use video::FrameRate;

use crate::manifest::mixture::{sampling_probabilities, MixtureDataset};
use corpus::lists::{self, ListedEpisode};
use corpus::manifest::{ActionStats, CorpusStats, DatasetEntry, Sampling, Totals};
use corpus::space::ACTION_NAMES;
pub use corpus::{CorpusManifest, ListedDataset};

mod assemble;
pub mod build;
pub mod convert;
pub mod export;
pub mod merge;
pub mod plan;
mod prepare;
pub mod progress;
pub mod push;
pub mod report;
mod sources;

pub use corpus::manifest::{VideoCounts, CORPUS_MANIFEST};
pub use corpus::space::{FILTERED_PATH, GRIPPER_SLOTS, QUARANTINE_PATH, VALID_ACTION};

#[derive(Debug, Clone)]
/// What `oxemix build` is asked to do ([`build::build`]); shared by its stages.
pub struct BuildOptions {
    pub mixture: PathBuf,
    /// A named sub-mixture of the file.
    pub select: Option<String>,
    pub data_root: Option<PathBuf>,
    pub out: PathBuf,
    pub shard: Shard,
    /// Continue an interrupted build in `out` (otherwise `out` must be new or empty).
    pub resume: bool,
    /// Stop at the first bad episode instead of quarantining it.
    pub strict: bool,
    pub writer: lerobot::writer::WriterOptions,
    /// Overrides the mixture's alpha.
    pub alpha: Option<f64>,
    pub global_quantiles: GlobalQuantiles,
    /// How rotations derived from consecutive poses are expressed, in every manifest that
    /// derives them; `None`: as the mixture says (`rotation = ...`), else each manifest's own.
    pub rotation: Option<crate::manifest::RotationDifference>,
    /// Write OpenVLA's padding constants (each manifest's `padded`) as valid values instead of
    /// masking the slots they fill.
    pub openvla_padding: bool,
    /// Re-encode every camera, even a LeRobot source's whose packets could be copied as they are.
    pub reencode: bool,
    /// Where the build reports its progress, quarantined episodes and notices (it prints
    /// nothing itself).
    pub report: progress::Report,
}

/// What a source manifest says of a dataset written through it, as its `meta/oxemix.json`
/// records it (build and convert): the tool, the source as `source` describes it, the
/// manifest, the dataset's name and transform, its units and cameras; the rest for the caller.
pub(crate) fn manifest_provenance(
    m: &crate::manifest::SourceManifest,
    manifest: &Path,
    source: Value,
) -> corpus::provenance::Provenance {
    corpus::provenance::Provenance {
        tool: format!("oxemix {}", env!("CARGO_PKG_VERSION")),
        source,
        manifest: manifest.display().to_string(),
        manifest_hash: None,
        dataset: m.name.clone(),
        reproduces: m.reproduces.clone(),
        physical_units: m.physical_units,
        cameras: m
            .cameras
            .iter()
            .map(|(r, k)| (format!("observation.images.{r}"), k.key.clone()))
            .collect(),
        state: None,
        action: None,
        skipped: None,
        video: None,
        verbalize: None,
        other: Default::default(),
    }
}

/// The CPU time this process has used so far, user and system, every thread, in seconds (0
/// where the OS does not say): what the benchmarks and `build --plan --estimate` measure with.
pub fn cpu_seconds() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut r: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut r) } != 0 {
        return 0.0;
    }
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 / 1e6;
    t(r.ru_utime) + t(r.ru_stime)
}

/// The work directory of a corpus: build's parts and plan, and the writers' lock file.
pub(crate) const WORK_DIR: &str = ".oxemix";

#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    Manifest(#[from] crate::manifest::ManifestError),
    #[error(transparent)]
    Rlds(#[from] ingest::rlds::RldsError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Read(#[from] lerobot::ReadError),
    /// A video read or written outside the LeRobot reader and writer (`oxemix view`); names its
    /// file.
    #[error(transparent)]
    Video(#[from] video::VideoError),
    #[error("{}: {reason}", .path.display())]
    File { path: PathBuf, reason: String },
    /// An episode failed under `--strict`.
    #[error("{origin}: {reason} (--strict stops at the first bad episode)")]
    Strict { origin: String, reason: String },
    #[error("{0}")]
    Plan(String),
    #[error(transparent)]
    Files(#[from] lerobot::files::FilesError),
    #[error(transparent)]
    Corpus(#[from] corpus::CorpusError),
    /// The machine failed, not the data: nothing was quarantined for it.
    #[error("{context}{error}\n  the machine failed, not the data (a full disk, no memory, too many open files, a failing device or a permission): nothing was quarantined; fix that, then run the same command with --resume")]
    Resource {
        context: String,
        error: Box<BuildError>,
    },
}

impl BuildError {
    /// Whether the machine failed (a full disk, no memory, a failing device) rather than the data;
    /// see [`lerobot::files::is_resource_errno`].
    pub fn is_resource(&self) -> bool {
        match self {
            BuildError::Write(w) => w.is_resource(),
            BuildError::Files(lerobot::files::FilesError::Io { source, .. }) => {
                lerobot::files::is_resource_error(source)
            }
            BuildError::Resource { .. } => true,
            _ => false,
        }
    }

    /// The error, said to be the machine's when it is, so the user frees space and resumes
    /// instead of looking for bad data.
    pub(crate) fn blame_resources(self) -> BuildError {
        match self {
            e @ BuildError::Resource { .. } => e,
            e if e.is_resource() => BuildError::Resource {
                context: String::new(),
                error: Box::new(e),
            },
            e => e,
        }
    }
}

pub(crate) fn files_io(path: &Path, source: std::io::Error) -> BuildError {
    BuildError::Files(lerobot::files::FilesError::Io {
        path: path.to_path_buf(),
        source,
    })
}

pub(crate) fn io_err(path: &Path, e: impl ToString) -> BuildError {
    BuildError::File {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// This machine's part of a many-machine build: shard `index` of `count` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Parses `i/n`.
    pub fn parse(s: &str) -> Result<Shard, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("'{s}' is not i/n"))?;
        let (index, count): (u64, u64) = (
            i.trim()
                .parse()
                .map_err(|_| format!("'{i}' is not a number"))?,
            n.trim()
                .parse()
                .map_err(|_| format!("'{n}' is not a number"))?,
        );
        if count == 0 || index >= count {
            return Err(format!("shard {index}/{count}: need 0 <= i < n"));
        }
        Ok(Shard { index, count })
    }

    /// This shard's episodes of a dataset of `total`: a contiguous range, so the shards' outputs
    /// joined in shard order hold the episodes in source order.
    pub fn range(&self, total: u64) -> (u64, u64) {
        let at = |i: u64| ((total as u128 * i as u128) / self.count as u128) as u64;
        (at(self.index), at(self.index + 1))
    }
}

/// How the corpus-wide q01/q99 of each action slot are taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GlobalQuantiles {
    /// Quantiles of every valid value of the mixture, from the merged per-dataset histograms.
    Merged,
    /// VLAFlow's: the minimum of the datasets' q01 and the maximum of their q99 (not quantiles
    /// of anything; offered for reproducing VLAFlow).
    MinMaxOfDatasets,
}

/// One dataset of a finished build.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetSummary {
    pub name: String,
    pub episodes: u64,
    pub frames: u64,
    pub quarantined: u64,
    /// Episodes the mixture's filters left out, per reason.
    pub filtered: BTreeMap<String, u64>,
    /// Episodes whose video was copied from the source, and encoded.
    pub video: VideoCounts,
    pub fps: FrameRate,
    pub hours: f64,
}

/// The spec of a mapped dataset: the features of its first episode, cameras from its encoded
/// cameras, the 14-D action's slot names and the manifest's state names.
pub(crate) fn spec_for(
    ep: &Episode,
    cameras: &[EncodedCamera],
    fps: FrameRate,
    robot_type: Option<String>,
    state_names: Option<&Vec<String>>,
) -> DatasetSpec {
    let mut spec = DatasetSpec::from_episode(ep, fps, robot_type);
    for c in cameras {
        spec.features
            .push(lerobot::writer::video_feature(&c.key, c.height, c.width));
    }
    spec.set_names("action", json!(ACTION_NAMES));
    spec.set_names("mask.action", json!(ACTION_NAMES));
    if let Some(names) = state_names {
        spec.set_names("observation.state", json!(names));
    }
    spec
}

/// Adds an episode's valid (mask 1) action values, slot by slot, to `acc`.
pub(crate) fn add_valid_actions(acc: &mut NumericAccumulator, ep: &Episode) {
    let (Some(action), Some(mask)) = (ep.numeric.get("action"), ep.numeric.get("mask.action"))
    else {
        return;
    };
    let w = action.width();
    if w == 0 || mask.width() != w {
        return;
    }
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); w];
    for f in 0..ep.length {
        for (d, col) in columns.iter_mut().enumerate() {
            let i = f * w + d;
            if mask.values.get_f64(i) != 0.0 {
                col.push(action.values.get_f64(i));
            }
        }
    }
    let moments: Vec<Moments> = columns.iter().map(|c| Moments::of(c)).collect();
    acc.add_episode(&moments, &columns);
}

/// A finished dataset of the corpus: counts and the accumulators for corpus-wide statistics.
pub(crate) struct Assembled {
    pub episodes: u64,
    pub frames: u64,
    pub quarantined: u64,
    /// Episodes left out by the mixture's filters, per reason.
    pub filtered: BTreeMap<String, u64>,
    pub video: VideoCounts,
    pub valid_action: Option<NumericAccumulator>,
}

/// Reads what a finished dataset directory says about itself.
pub(crate) fn read_assembled(root: &Path) -> Result<Assembled, BuildError> {
    let info = lerobot::read_info(root)?;
    let acc = DatasetAccumulators::load(root).map_err(|e| io_err(root, e))?;
    let quarantined = lists::quarantined_episodes(&lists::read_quarantine(root)?);
    let filtered = lists::filtered_counts(&lists::read_filtered(root)?);
    let video = corpus::provenance::Provenance::read(root)
        .ok()
        .and_then(|p| p.video)
        .unwrap_or_default();
    Ok(Assembled {
        episodes: info.total_episodes,
        frames: info.total_frames,
        quarantined,
        filtered,
        video,
        valid_action: acc.numeric.get(VALID_ACTION).cloned(),
    })
}

/// Writes a dataset's filtered list (nothing when no episode was filtered).
pub(crate) fn write_filtered_file(root: &Path, lines: &[ListedEpisode]) -> Result<(), BuildError> {
    if !lines.is_empty() {
        write_atomic(&root.join(FILTERED_PATH), lists::to_text(lines).as_bytes())?;
    }
    Ok(())
}

/// Writes a dataset's quarantine list (nothing when no episode was quarantined), its runs of
/// unreadable episodes joined where a shard boundary cut them.
pub(crate) fn write_quarantine_file(
    root: &Path,
    lines: &[ListedEpisode],
) -> Result<(), BuildError> {
    if !lines.is_empty() {
        let text = lists::to_text(&lists::coalesce_runs(lines.to_vec()));
        write_atomic(&root.join(QUARANTINE_PATH), text.as_bytes())?;
    }
    Ok(())
}

/// Corpus-wide statistics of the valid action values of every dataset.
pub(crate) fn global_action_stats(
    datasets: &[Assembled],
    method: GlobalQuantiles,
) -> Option<ActionStats> {
    let mut merged = NumericAccumulator::default();
    let mut per_dataset_q = Vec::new();
    for d in datasets {
        if let Some(acc) = &d.valid_action {
            merged.merge(acc);
            per_dataset_q.push(acc);
        }
    }
    if merged.moments.is_empty() {
        return None;
    }
    let slots = merged.moments.len();
    let quantile = |acc: &NumericAccumulator, d: usize, q: f64| {
        let m = &acc.moments[d];
        if m.count == 0 {
            f64::NAN
        } else {
            acc.histograms[d].quantile(q, m.min, m.max)
        }
    };
    let (q01, q99): (Vec<f64>, Vec<f64>) = (0..slots)
        .map(|d| match method {
            GlobalQuantiles::Merged => (quantile(&merged, d, 0.01), quantile(&merged, d, 0.99)),
            GlobalQuantiles::MinMaxOfDatasets => {
                let lo = per_dataset_q
                    .iter()
                    .map(|a| quantile(a, d, 0.01))
                    .filter(|v| v.is_finite())
                    .fold(f64::INFINITY, f64::min);
                let hi = per_dataset_q
                    .iter()
                    .map(|a| quantile(a, d, 0.99))
                    .filter(|v| v.is_finite())
                    .fold(f64::NEG_INFINITY, f64::max);
                (lo, hi)
            }
        })
        .unzip();
    let m = &merged.moments;
    let counted = |f: fn(&Moments) -> f64| -> Vec<f64> {
        m.iter()
            .map(|m| if m.count > 0 { f(m) } else { f64::NAN })
            .collect()
    };
    Some(ActionStats {
        names: ACTION_NAMES.iter().map(|s| s.to_string()).collect(),
        over: "frames whose mask.action slot is 1".into(),
        quantile_method: json!(method),
        quantile_error_bound:
            "merged: within 6.2e-5 of each slot's range of the exact (numpy linear) quantile".into(),
        count: m.iter().map(|m| m.count).collect(),
        min: m.iter().map(|m| m.min).collect(),
        max: m.iter().map(|m| m.max).collect(),
        mean: counted(|m| m.mean),
        std: counted(|m| m.std()),
        q01,
        q99,
        binary_slots: GRIPPER_SLOTS.to_vec(),
        normalization:
            "a_n = 2 (a - q01) / (q99 - q01 + 1e-6) - 1; binary_slots are left as they are".into(),
    })
}

/// What the corpus manifest says about a dataset besides its counts.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub(crate) struct DatasetRow {
    pub name: String,
    #[serde(default)]
    pub group: String,
    pub source: String,
    pub manifest: String,
    pub units: String,
    pub robot_type: Option<String>,
    /// The embodiment tag (the mixture entry's, else the manifest's robot type).
    #[serde(default)]
    pub embodiment: Option<String>,
    pub weight: f64,
    pub fps: FrameRate,
    /// The episode filters applied to it (the mixture's and its entry's).
    #[serde(default)]
    pub filters: crate::manifest::filter::EpisodeFilters,
    /// The statistics the per-embodiment normalisation takes for it (absent: its group's).
    #[serde(default)]
    pub stats_kind: Option<corpus::norm::StatsKind>,
    /// What each of its 14 action slots holds (its manifest's).
    #[serde(default)]
    pub action: Option<Vec<corpus::slots::SlotSemantics>>,
}

impl DatasetRow {
    fn of(m: &MixtureDataset) -> DatasetRow {
        DatasetRow {
            name: m.name.clone(),
            group: m.group.clone(),
            source: m.source.clone(),
            manifest: m.manifest_path.display().to_string(),
            units: if m.manifest.physical_units {
                "physical"
            } else {
                "not physical"
            }
            .into(),
            robot_type: m.manifest.robot_type.clone(),
            embodiment: Some(m.embodiment.clone()),
            weight: m.weight,
            filters: m.filters.clone(),
            fps: m.manifest.fps,
            stats_kind: Some(m.stats_kind),
            action: Some(m.manifest.slot_semantics()),
        }
    }
}

/// What the corpus manifest says about the mixture as a whole.
#[derive(Debug, Clone)]
pub(crate) struct CorpusHead {
    pub mixture: String,
    pub manifest: String,
    pub manifest_hash: String,
    pub alpha: f64,
    pub method: GlobalQuantiles,
    pub rotation: crate::manifest::RotationDifference,
    /// OpenVLA's padding constants written as valid values (`--openvla-padding`).
    pub padding_valid: bool,
    pub filters: crate::manifest::filter::EpisodeFilters,
}

/// The corpus manifest (`oxemix.json`).
pub(crate) fn corpus_manifest(
    head: &CorpusHead,
    rows: &[DatasetRow],
    datasets: &[Assembled],
    shard: Option<Shard>,
) -> CorpusManifest {
    let weights: Vec<f64> = rows.iter().map(|r| r.weight).collect();
    let frames: Vec<u64> = datasets.iter().map(|a| a.frames).collect();
    let p = sampling_probabilities(&weights, &frames, head.alpha);
    let mut totals = Totals {
        episodes: 0,
        frames: 0,
        hours: 0.0,
    };
    let list: Vec<DatasetEntry> = rows
        .iter()
        .zip(datasets)
        .zip(&p)
        .map(|((r, a), p)| {
            let hours = a.frames as f64 / r.fps.as_f64() / 3600.0;
            totals.frames += a.frames;
            totals.episodes += a.episodes;
            totals.hours += hours;
            DatasetEntry {
                name: r.name.clone(),
                group: r.group.clone(),
                path: (a.episodes > 0).then(|| r.name.clone()),
                source: r.source.clone(),
                manifest: r.manifest.clone(),
                units: r.units.clone(),
                robot_type: r.robot_type.clone(),
                embodiment: r.embodiment.clone(),
                weight: r.weight,
                filters: json!(r.filters),
                episodes: a.episodes,
                frames: a.frames,
                quarantined: a.quarantined,
                filtered: a.filtered.clone(),
                video: a.video,
                fps: r.fps,
                hours,
                probability: *p,
                stats_kind: r.stats_kind,
                action: r.action.clone(),
            }
        })
        .collect();
    CorpusManifest {
        format: corpus::FORMAT.into(),
        tool: format!("oxemix {}", env!("CARGO_PKG_VERSION")),
        mixture: head.mixture.clone(),
        manifest: head.manifest.clone(),
        manifest_hash: head.manifest_hash.clone(),
        rotation_difference: json!(head.rotation),
        padding: if head.padding_valid { "valid" } else { "masked" }.into(),
        filters: json!(head.filters),
        sampling: Sampling {
            alpha: head.alpha,
            rule: "p_i proportional to (weight_i * frames_i)^alpha; within a dataset, episodes in proportion to their length".into(),
        },
        datasets: list,
        totals,
        stats: CorpusStats {
            action: global_action_stats(datasets, head.method),
        },
        shard: shard.map(|s| json!(s)),
        verbalize: None,
        other: Default::default(),
    }
}

/// The datasets of `corpus`'s manifest, in order, names and directories validated
/// ([`CorpusManifest::listed`]).
pub(crate) fn listed_datasets(
    corpus: &Path,
    manifest: &CorpusManifest,
) -> Result<Vec<ListedDataset>, BuildError> {
    Ok(manifest.listed(corpus)?)
}

/// One writer at a time on a corpus: `verbalize`, `latents` and `merge` hold the lock file that
/// `build` holds in its work directory (`CORPUS/.oxemix/.oxemix.lock`) while they write, and
/// refuse to start while another process holds it. Releasing it leaves the corpus's files as
/// they were.
pub(crate) fn lock_corpus(corpus: &Path, what: &str) -> Result<WriterLock, BuildError> {
    let path = corpus.join(WORK_DIR).join(LOCK_FILE);
    lerobot::files::check_within(corpus, &path)?;
    Ok(WriterLock::acquire(&path, what)?)
}

pub(crate) fn dataset_summaries(
    rows: &[DatasetRow],
    assembled: &[Assembled],
) -> Vec<DatasetSummary> {
    rows.iter()
        .zip(assembled)
        .map(|(r, a)| DatasetSummary {
            name: r.name.clone(),
            episodes: a.episodes,
            frames: a.frames,
            quarantined: a.quarantined,
            filtered: a.filtered.clone(),
            video: a.video,
            fps: r.fps,
            hours: a.frames as f64 / r.fps.as_f64() / 3600.0,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_every_dataset_into_contiguous_ranges_that_cover_it() {
        for total in [0u64, 1, 2, 7, 100] {
            for count in 1..5u64 {
                let mut next = 0;
                for index in 0..count {
                    let (lo, hi) = Shard { index, count }.range(total);
                    assert_eq!(lo, next);
                    assert!(hi >= lo);
                    next = hi;
                }
                assert_eq!(next, total);
            }
        }
        assert_eq!(Shard::parse("1/3"), Ok(Shard { index: 1, count: 3 }));
        assert!(Shard::parse("3/3").is_err());
        assert!(Shard::parse("x").is_err());
    }
}
