//! `oxemix build`: a mixture manifest in, a corpus of LeRobot v3.0 datasets out.
//!
//! The build runs in two stages, so that it can run in parallel, be killed and resumed, and be
//! spread over machines while its output stays the same:
//!
//! 1. **Prepare** (parallel over every episode of every dataset): read the episode, map it into
//!    the 14-D space and encode its cameras, into `OUT/.oxemix/parts/<dataset>/<episode>/`. Its
//!    `part.json` is written last and is the journal entry: a part with it is finished, one
//!    without it is redone. An episode that fails becomes a part that records why (the
//!    quarantine), unless `--strict`.
//! 2. **Assemble** (per dataset): the parts in episode order go through the LeRobot writer, which
//!    copies their video packets into the dataset's MP4 files without re-encoding. The dataset
//!    directory counts as done once its `meta/info.json` exists; a half-assembled one is
//!    removed and assembled again. Then the dataset's parts are deleted.
//!
//! `OUT/oxemix.json`, the corpus manifest, is written last; then the work directory goes.
//! Every episode is encoded on its own and assembled in source order, so the output does not
//! depend on `--jobs`, on interruptions, or (see [`crate::merge`]) on `--shard`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use ingest::lerobot::LeRobotDataset;
use ingest::rlds::tfrecord::TfRecordReader;
use ingest::rlds::RldsDataset;
use ingest::{Column, Dtype, Episode, Values};
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use video::FrameRate;

use ingest::files::{WriterLock, LOCK_FILE};

use crate::lerobot_writer::{
    encode_cameras, write_atomic, CameraStats, DatasetSpec, EncodedCamera, LeRobotWriter,
    WriteError, WriterOptions,
};
use crate::manifest::SourceKind;
use crate::mapping::{map_episode, map_rlds_episode, ACTION_NAMES};
use crate::mixture::{sampling_probabilities, Mixture, MixtureDataset};
use crate::stats::{ChannelCounts, DatasetAccumulators, Moments, NumericAccumulator};

/// The name of a dataset's accumulator of valid (mask 1) action values, per slot.
pub const VALID_ACTION: &str = "action@valid";
/// A dataset's quarantine list: one JSON object per skipped episode.
pub const QUARANTINE_PATH: &str = "meta/oxemix_quarantine.jsonl";
/// The corpus manifest at the root of a corpus.
pub const CORPUS_MANIFEST: &str = "oxemix.json";
const WORK_DIR: &str = ".oxemix";
/// Gripper slots (left, right): binary, left out of normalisation.
pub const GRIPPER_SLOTS: [usize; 2] = [6, 13];

#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    Manifest(#[from] crate::manifest::ManifestError),
    #[error(transparent)]
    Rlds(#[from] ingest::rlds::RldsError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Read(#[from] ingest::lerobot::ReadError),
    #[error("{}: {reason}", .path.display())]
    File { path: PathBuf, reason: String },
    /// An episode failed under `--strict`.
    #[error("{origin}: {reason} (--strict stops at the first bad episode)")]
    Strict { origin: String, reason: String },
    #[error("{0}")]
    Plan(String),
    #[error(transparent)]
    Files(#[from] ingest::files::FilesError),
    /// The machine failed, not the data: nothing was quarantined for it.
    #[error("{context}{error}\n  the machine failed, not the data (a full disk, no memory or a failing device): nothing was quarantined; free space or memory, then run the same command with --resume")]
    Resource {
        context: String,
        error: Box<BuildError>,
    },
}

impl BuildError {
    /// Whether the machine failed (a full disk, no memory, a failing device) rather than the data;
    /// see [`ingest::files::is_resource_errno`].
    pub fn is_resource(&self) -> bool {
        match self {
            BuildError::Write(w) => w.is_resource(),
            BuildError::Files(ingest::files::FilesError::Io { source, .. }) => {
                ingest::files::is_resource_error(source)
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

fn files_io(path: &Path, source: std::io::Error) -> BuildError {
    BuildError::Files(ingest::files::FilesError::Io {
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

#[derive(Debug, Clone)]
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
    pub writer: WriterOptions,
    /// Overrides the mixture's alpha.
    pub alpha: Option<f64>,
    pub global_quantiles: GlobalQuantiles,
    /// Draw progress bars (on stderr).
    pub progress: bool,
}

/// One dataset of a finished build.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetSummary {
    pub name: String,
    pub episodes: u64,
    pub frames: u64,
    pub quarantined: u64,
    pub fps: FrameRate,
    pub hours: f64,
}

/// What a build did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildSummary {
    pub output: String,
    pub mixture: String,
    pub shard: Shard,
    pub datasets: Vec<DatasetSummary>,
    pub episodes: u64,
    pub frames: u64,
    pub quarantined: u64,
    /// Episodes prepared by this run (the rest were already done before a resume).
    pub prepared_now: u64,
    pub seconds: f64,
    pub frames_per_second: f64,
}

/// One source dataset, opened, with its share of episodes.
struct Source<'a> {
    entry: &'a MixtureDataset,
    kind: SourceData,
    range: (u64, u64),
    /// The names of `observation.state`: the manifest's, else (LeRobot sources) the source's own.
    state_names: Option<Vec<String>>,
}

enum SourceData {
    Rlds {
        rlds: RldsDataset,
        /// (file, first episode index, episodes) per shard file.
        files: Vec<(PathBuf, u64, u64)>,
        /// The features the manifest reads: the only ones decoded.
        keys: std::collections::BTreeSet<String>,
    },
    LeRobot {
        /// Which build opened it: the key of the workers' own handles (see [`read_lerobot`]).
        generation: u64,
        version: String,
        name: String,
        /// Where info.json disagreed with the data (the data was believed).
        notes: Vec<String>,
    },
    Mcap {
        /// The episodes in file-name order: a recording, and with episode markers the log-time
        /// span `[from, to)` of one of its episodes.
        files: Vec<crate::mcap_source::McapEpisode>,
    },
}

/// Builds started in this process, so workers' cached LeRobot handles of an earlier build are
/// never reused for a later one.
static GENERATION: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Each worker's open LeRobot datasets (a handle keeps its video files open and is not
    /// shareable between threads), by (build generation, source index).
    static LEROBOT_HANDLES: std::cell::RefCell<BTreeMap<(u64, usize), LeRobotDataset>> =
        const { std::cell::RefCell::new(BTreeMap::new()) };
}

/// An episode to prepare: its record's bytes, or why it could not be read.
enum Work {
    Record {
        source: usize,
        episode: u64,
        file: PathBuf,
        offset: u64,
        index_in_file: usize,
        bytes: Vec<u8>,
    },
    /// Episode `episode` (with `through`, episodes `episode..through`: the rest of a file that
    /// cannot be read, one quarantine entry for them all) cannot be read.
    Unreadable {
        source: usize,
        episode: u64,
        through: Option<u64>,
        origin: String,
        reason: String,
    },
    /// An episode of a LeRobot source, read by the worker.
    LeRobot { source: usize, episode: u64 },
    /// A recording of an MCAP source, read by the worker.
    Mcap { source: usize, episode: u64 },
}

impl Work {
    fn place(&self) -> (usize, u64) {
        match self {
            Work::Record {
                source, episode, ..
            }
            | Work::Unreadable {
                source, episode, ..
            }
            | Work::LeRobot { source, episode }
            | Work::Mcap { source, episode } => (*source, *episode),
        }
    }
}

fn part_dir(parts: &Path, dataset: &str, episode: u64) -> PathBuf {
    parts.join(dataset).join(format!("{episode:010}"))
}

/// The part of a run of unreadable episodes `from..through` (one quarantine entry).
fn range_dir(parts: &Path, dataset: &str, from: u64, through: u64) -> PathBuf {
    parts
        .join(dataset)
        .join(format!("{from:010}-{through:010}"))
}

/// The finished runs of unreadable episodes of a dataset's parts, as `(from, through)`.
fn finished_ranges(parts: &Path, dataset: &str) -> Vec<(u64, u64)> {
    let dir = parts.join(dataset);
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut out: Vec<(u64, u64)> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let (a, b) = name.split_once('-')?;
            let range = (a.parse().ok()?, b.parse().ok()?);
            e.path().join("part.json").is_file().then_some(range)
        })
        .collect();
    out.sort_unstable();
    out
}

/// The records of one shard file that fall in `range` and are not prepared yet, in order; after
/// a break in the file's framing, every episode it should still have held is unreadable.
struct FileWork<'a> {
    source: usize,
    file: &'a Path,
    first: u64,
    count: u64,
    lo: u64,
    hi: u64,
    done: &'a (dyn Fn(u64) -> bool + Sync),
    reader: Option<std::iter::Enumerate<TfRecordReader<BufReader<File>>>>,
    next: u64,
    /// Set once the file can yield no more records: the episodes left, all unreadable.
    rest: Option<std::vec::IntoIter<Work>>,
}

impl<'a> FileWork<'a> {
    fn new(
        source: usize,
        (file, first, count): &'a (PathBuf, u64, u64),
        range: (u64, u64),
        done: &'a (dyn Fn(u64) -> bool + Sync),
    ) -> FileWork<'a> {
        let (lo, hi) = (range.0.max(*first), range.1.min(first + count));
        let mut w = FileWork {
            source,
            file,
            first: *first,
            count: *count,
            lo,
            hi,
            done,
            reader: None,
            next: *first,
            rest: None,
        };
        if lo < hi {
            match File::open(file) {
                Ok(f) => {
                    w.reader =
                        Some(TfRecordReader::new(BufReader::with_capacity(1 << 20, f)).enumerate())
                }
                Err(e) => w.give_up(lo, format!("cannot open: {e}")),
            }
        } else {
            w.rest = Some(Vec::new().into_iter());
        }
        w
    }

    /// Everything from `from` on cannot be read: one work item per run of episodes not yet done
    /// (one quarantine entry each, however many episodes the metadata declared).
    fn give_up(&mut self, from: u64, reason: String) {
        let mut rest: Vec<Work> = Vec::new();
        let mut e = from.max(self.lo);
        while e < self.hi {
            if (self.done)(e) {
                e += 1;
                continue;
            }
            let start = e;
            while e < self.hi && !(self.done)(e) {
                e += 1;
            }
            rest.push(Work::Unreadable {
                source: self.source,
                episode: start,
                through: Some(e),
                origin: self.file.display().to_string(),
                reason: reason.clone(),
            });
        }
        self.rest = Some(rest.into_iter());
    }
}

impl Iterator for FileWork<'_> {
    type Item = Work;

    fn next(&mut self) -> Option<Work> {
        loop {
            if let Some(rest) = self.rest.as_mut() {
                return rest.next();
            }
            if self.next >= self.hi {
                return None;
            }
            let Some((i, rec)) = self.reader.as_mut().and_then(|r| r.next()) else {
                let reason = format!(
                    "declared {}, found {}: the file ends after {} records; dataset_info.json lists {}",
                    self.count,
                    self.next - self.first,
                    self.next - self.first,
                    self.count
                );
                self.give_up(self.next, reason);
                continue;
            };
            let e = self.next;
            self.next += 1;
            if e < self.lo || (self.done)(e) {
                continue;
            }
            return Some(match rec {
                Ok(r) => Work::Record {
                    source: self.source,
                    episode: e,
                    file: self.file.to_path_buf(),
                    offset: r.offset,
                    index_in_file: i,
                    bytes: r.data,
                },
                Err(err) if err.recoverable() => Work::Unreadable {
                    source: self.source,
                    episode: e,
                    through: None,
                    origin: format!("{} (episode {i} of the file)", self.file.display()),
                    reason: err.to_string(),
                },
                Err(err) => {
                    let reason = format!("record {i}: {err}; the rest of the file is unreadable");
                    self.give_up(e, reason);
                    continue;
                }
            });
        }
    }
}

/// The on-disk form of a prepared episode's numeric and string data (`part.json` describes it,
/// `data.bin` holds the numbers as little-endian bytes, so they come back bit for bit).
fn write_part(
    dir: &Path,
    episode: u64,
    ep: &Episode,
    cameras: &[EncodedCamera],
) -> Result<(), BuildError> {
    let mut bin = Vec::new();
    let mut numeric = serde_json::Map::new();
    for (key, col) in &ep.numeric {
        let start = bin.len();
        match &col.values {
            Values::F32(v) => v
                .iter()
                .for_each(|x| bin.extend_from_slice(&x.to_le_bytes())),
            Values::F64(v) => v
                .iter()
                .for_each(|x| bin.extend_from_slice(&x.to_le_bytes())),
            Values::I64(v) => v
                .iter()
                .for_each(|x| bin.extend_from_slice(&x.to_le_bytes())),
            Values::I32(v) => v
                .iter()
                .for_each(|x| bin.extend_from_slice(&x.to_le_bytes())),
            Values::Bool(v) => bin.extend(v.iter().map(|&b| b as u8)),
        }
        numeric.insert(
            key.clone(),
            json!({"dtype": col.values.dtype().name(), "shape": col.shape, "start": start, "end": bin.len()}),
        );
    }
    let data = dir.join("data.bin");
    File::create(&data)
        .and_then(|mut f| f.write_all(&bin).and_then(|_| f.sync_all()))
        .map_err(|e| files_io(&data, e))?;
    let cams: Vec<Value> = cameras
        .iter()
        .map(|c| {
            let counts = match &c.stats {
                CameraStats::Counts(c) => c.to_json(),
                CameraStats::Episode(_) => Value::Null,
            };
            json!({"key": c.key, "frames": c.piece.frames, "codec": c.codec.stream_name(),
                   "height": c.height, "width": c.width, "counts": counts})
        })
        .collect();
    let part = json!({
        "episode": episode, "status": "ok", "origin": ep.origin, "length": ep.length,
        "tasks": ep.tasks, "frame_tasks": ep.frame_tasks, "numeric": numeric,
        "strings": ep.strings, "cameras": cams,
    });
    write_atomic(&dir.join("part.json"), part.to_string().as_bytes())?;
    Ok(())
}

fn write_quarantined(
    out: &Path,
    dir: &Path,
    (episode, through): (u64, Option<u64>),
    origin: &str,
    reason: &str,
) -> Result<(), BuildError> {
    ingest::files::remove_dir_within(out, dir)?;
    let mut part =
        json!({"episode": episode, "status": "quarantined", "origin": origin, "reason": reason});
    if let Some(t) = through {
        part["through"] = json!(t);
    }
    write_atomic(&dir.join("part.json"), part.to_string().as_bytes())?;
    Ok(())
}

/// A finished part, read back.
enum Part {
    Ok {
        episode: Episode,
        cameras: Vec<EncodedCamera>,
    },
    Quarantined(Value),
}

fn read_part(dir: &Path) -> Result<Part, BuildError> {
    let pj = dir.join("part.json");
    let text = std::fs::read_to_string(&pj).map_err(|e| io_err(&pj, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| io_err(&pj, e))?;
    let bad = |what: &str| io_err(&pj, format!("{what} is malformed"));
    if v["status"] == "quarantined" {
        let mut q = json!({"episode": v["episode"], "origin": v["origin"], "reason": v["reason"]});
        if let Some(t) = v.get("through") {
            q["through"] = t.clone();
        }
        return Ok(Part::Quarantined(q));
    }
    let data = dir.join("data.bin");
    let bin = std::fs::read(&data).map_err(|e| io_err(&data, e))?;
    let length = v["length"].as_u64().ok_or_else(|| bad("length"))? as usize;
    let mut ep = Episode {
        origin: v["origin"].as_str().unwrap_or_default().to_string(),
        length,
        tasks: serde_json::from_value(v["tasks"].clone()).map_err(|_| bad("tasks"))?,
        frame_tasks: serde_json::from_value(v["frame_tasks"].clone())
            .map_err(|_| bad("frame_tasks"))?,
        strings: serde_json::from_value(v["strings"].clone()).map_err(|_| bad("strings"))?,
        ..Episode::default()
    };
    for (key, d) in v["numeric"].as_object().ok_or_else(|| bad("numeric"))? {
        let (s, e) = (
            d["start"].as_u64().ok_or_else(|| bad(key))? as usize,
            d["end"].as_u64().ok_or_else(|| bad(key))? as usize,
        );
        let bytes = bin.get(s..e).ok_or_else(|| bad(key))?;
        let shape: Vec<usize> = serde_json::from_value(d["shape"].clone()).map_err(|_| bad(key))?;
        let dtype = d["dtype"]
            .as_str()
            .and_then(Dtype::parse)
            .ok_or_else(|| bad(key))?;
        let values = match dtype {
            Dtype::Float32 => Values::F32(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                    .collect(),
            ),
            Dtype::Float64 => Values::F64(
                bytes
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect(),
            ),
            Dtype::Int64 => Values::I64(
                bytes
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect(),
            ),
            Dtype::Int32 => Values::I32(
                bytes
                    .chunks_exact(4)
                    .map(|b| i32::from_le_bytes(b.try_into().expect("4 bytes")))
                    .collect(),
            ),
            Dtype::Bool => Values::Bool(bytes.iter().map(|&b| b != 0).collect()),
        };
        ep.numeric.insert(key.clone(), Column::new(shape, values));
    }
    let mut cameras = Vec::new();
    for c in v["cameras"].as_array().ok_or_else(|| bad("cameras"))? {
        let key = c["key"]
            .as_str()
            .ok_or_else(|| bad("camera key"))?
            .to_string();
        let codec = c["codec"]
            .as_str()
            .and_then(|s| s.parse::<video::Codec>().ok())
            .ok_or_else(|| bad("camera codec"))?;
        let counts = ChannelCounts::from_json(&c["counts"]).ok_or_else(|| bad("camera counts"))?;
        cameras.push(EncodedCamera {
            piece: video::Piece {
                path: dir.join(format!("{key}.mp4")),
                from_frame: 0,
                frames: c["frames"].as_u64().ok_or_else(|| bad("camera frames"))?,
            },
            key,
            codec,
            height: c["height"].as_u64().ok_or_else(|| bad("camera height"))? as u32,
            width: c["width"].as_u64().ok_or_else(|| bad("camera width"))? as u32,
            stats: CameraStats::Counts(Box::new(counts)),
        });
    }
    Ok(Part::Ok {
        episode: ep,
        cameras,
    })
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
        spec.features.push(crate::lerobot_writer::video_feature(
            &c.key, c.height, c.width,
        ));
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

/// The provenance a mapped dataset carries in `meta/oxemix.json` (the same on every shard).
fn provenance(entry: &MixtureDataset, data: &SourceData) -> Value {
    let m = &entry.manifest;
    let source = match data {
        SourceData::Rlds { rlds, .. } => {
            json!({"format": "rlds", "path": entry.data.display().to_string(),
            "name": rlds.info.name, "version": rlds.info.version, "split": entry.split})
        }
        SourceData::LeRobot {
            version,
            name,
            notes,
            ..
        } => json!({"format": "lerobot",
            "path": entry.data.display().to_string(), "name": name, "version": version,
            "notes": notes}),
        SourceData::Mcap { files } => json!({"format": "mcap",
            "path": entry.data.display().to_string(), "episodes": files.len(),
            "marker": entry.manifest.marker, "clock": entry.manifest.clock,
            "resampling": format!("zero-order hold onto {} fps; a topic more than {} frames behind refuses the episode",
                entry.manifest.fps, crate::mcap_source::GAP_FRAMES)}),
    };
    let manifest_sha = std::fs::read(&entry.manifest_path)
        .map(|b| format!("sha256:{:x}", Sha256::digest(&b)))
        .unwrap_or_default();
    json!({
        "tool": format!("oxemix {}", env!("CARGO_PKG_VERSION")),
        "source": source,
        "manifest": entry.manifest_path.display().to_string(),
        "manifest_hash": manifest_sha,
        "dataset": m.name,
        "reproduces": m.reproduces,
        "physical_units": m.physical_units,
        "cameras": m.cameras.iter().map(|(r, k)| (format!("observation.images.{r}"), k.key.clone())).collect::<BTreeMap<_, _>>(),
        "state": m.state.iter().map(|k| k.key.clone()).collect::<Vec<_>>(),
        "action": {"names": ACTION_NAMES, "mask": "mask.action", "gripper_slots": GRIPPER_SLOTS},
    })
}

/// A finished dataset of the corpus: counts and the accumulators for corpus-wide statistics.
pub(crate) struct Assembled {
    pub episodes: u64,
    pub frames: u64,
    pub quarantined: u64,
    pub valid_action: Option<NumericAccumulator>,
}

/// Reads what a finished dataset directory says about itself.
pub(crate) fn read_assembled(root: &Path) -> Result<Assembled, BuildError> {
    let info = ingest::lerobot::read_info(root)?;
    let acc = DatasetAccumulators::load(root).map_err(|e| io_err(root, e))?;
    let qpath = root.join(QUARANTINE_PATH);
    let quarantined = match std::fs::read_to_string(&qpath) {
        Ok(t) => quarantined_episodes(&t),
        Err(_) => 0,
    };
    Ok(Assembled {
        episodes: info.total_episodes,
        frames: info.total_frames,
        quarantined,
        valid_action: acc.numeric.get(VALID_ACTION).cloned(),
    })
}

/// How many episodes a quarantine list covers: one per line, or `through - episode` for a line
/// that stands for a run of unreadable episodes.
pub(crate) fn quarantined_episodes(text: &str) -> u64 {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap_or(Value::Null);
            match (v["episode"].as_u64(), v["through"].as_u64()) {
                (Some(a), Some(b)) if b > a => b - a,
                _ => 1,
            }
        })
        .sum()
}

/// Joins two adjacent lines that stand for one run of unreadable episodes of one file (a run a
/// shard boundary cut in two), so merged shards list what one build lists.
pub(crate) fn coalesce_runs(lines: Vec<Value>) -> Vec<Value> {
    let mut out: Vec<Value> = Vec::with_capacity(lines.len());
    let end = |v: &Value| {
        v["through"]
            .as_u64()
            .or(v["episode"].as_u64().map(|e| e + 1))
    };
    for l in lines {
        if let Some(prev) = out.last_mut() {
            let run = |v: &Value| v.get("through").is_some();
            let same = prev["origin"] == l["origin"] && run(prev) && run(&l);
            if same && prev["reason"] == l["reason"] && end(prev) == l["episode"].as_u64() {
                prev["through"] = l["through"].clone();
                continue;
            }
        }
        out.push(l);
    }
    out
}

pub(crate) fn write_quarantine_file(root: &Path, lines: &[Value]) -> Result<(), BuildError> {
    if lines.is_empty() {
        return Ok(());
    }
    let mut text = String::new();
    for l in &coalesce_runs(lines.to_vec()) {
        text.push_str(&l.to_string());
        text.push('\n');
    }
    write_atomic(&root.join(QUARANTINE_PATH), text.as_bytes())?;
    Ok(())
}

fn assemble(
    source: &Source<'_>,
    parts: &Path,
    out: &Path,
    options: &WriterOptions,
) -> Result<Assembled, BuildError> {
    let entry = source.entry;
    let root = out.join(&entry.name);
    if root.join("meta/info.json").is_file() {
        return read_assembled(&root);
    }
    ingest::files::remove_dir_within(out, &root)?;
    let m = &entry.manifest;
    let mut writer: Option<LeRobotWriter> = None;
    let mut quarantine = Vec::new();
    let mut quarantined = 0u64;
    let mut valid = NumericAccumulator::default();
    let ranges = finished_ranges(parts, &entry.name);
    let mut e = source.range.0;
    while e < source.range.1 {
        let (dir, next) = match ranges.iter().find(|&&(a, _)| a == e) {
            Some(&(a, b)) => (range_dir(parts, &entry.name, a, b), b),
            None => (part_dir(parts, &entry.name, e), e + 1),
        };
        let this = e;
        e = next;
        match read_part(&dir)? {
            Part::Quarantined(q) => {
                quarantined += next - this;
                quarantine.push(q);
            }
            Part::Ok { episode, cameras } => {
                // An episode that does not fit the features its dataset's first episode set is
                // skipped, not fatal (its shapes differ from every other episode's).
                if let Some(w) = &writer {
                    if let Err(err) = w.conform(&episode, &cameras) {
                        quarantined += 1;
                        quarantine.push(json!({"episode": this, "status": "quarantined",
                            "origin": episode.origin, "reason": format!("{err} (the dataset's features are those of its first episode)")}));
                        continue;
                    }
                }
                if writer.is_none() {
                    let spec = spec_for(
                        &episode,
                        &cameras,
                        m.fps,
                        m.robot_type.clone(),
                        source.state_names.as_ref(),
                    );
                    writer = Some(LeRobotWriter::create(&root, spec, options.clone())?);
                }
                add_valid_actions(&mut valid, &episode);
                writer
                    .as_mut()
                    .expect("created above")
                    .append_episode(&episode, &cameras)?;
            }
        }
    }
    let Some(mut writer) = writer else {
        return Ok(Assembled {
            episodes: 0,
            frames: 0,
            quarantined,
            valid_action: None,
        });
    };
    write_quarantine_file(&root, &quarantine)?;
    writer.set_provenance(provenance(entry, &source.kind));
    writer.set_extra_accumulator(VALID_ACTION, valid.clone());
    let info = writer.finish()?;
    ingest::files::remove_dir_within(out, &parts.join(&entry.name))?;
    Ok(Assembled {
        episodes: info.total_episodes,
        frames: info.total_frames,
        quarantined,
        valid_action: Some(valid),
    })
}

/// Corpus-wide statistics of the valid action values of every dataset.
pub(crate) fn global_action_stats(datasets: &[Assembled], method: GlobalQuantiles) -> Value {
    let mut merged = NumericAccumulator::default();
    let mut per_dataset_q = Vec::new();
    for d in datasets {
        if let Some(acc) = &d.valid_action {
            merged.merge(acc);
            per_dataset_q.push(acc);
        }
    }
    if merged.moments.is_empty() {
        return Value::Null;
    }
    let opt = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
    let slots = merged.moments.len();
    let quantile = |acc: &NumericAccumulator, d: usize, q: f64| {
        let m = &acc.moments[d];
        if m.count == 0 {
            f64::NAN
        } else {
            acc.histograms[d].quantile(q, m.min, m.max)
        }
    };
    let (q01, q99): (Vec<Value>, Vec<Value>) = (0..slots)
        .map(|d| match method {
            GlobalQuantiles::Merged => (
                opt(quantile(&merged, d, 0.01)),
                opt(quantile(&merged, d, 0.99)),
            ),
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
                (opt(lo), opt(hi))
            }
        })
        .unzip();
    let m = &merged.moments;
    json!({
        "names": ACTION_NAMES,
        "over": "frames whose mask.action slot is 1",
        "quantile_method": method,
        "quantile_error_bound": "merged: within 6.2e-5 of each slot's range of the exact (numpy linear) quantile",
        "count": m.iter().map(|m| m.count).collect::<Vec<_>>(),
        "min": m.iter().map(|m| opt(m.min)).collect::<Vec<_>>(),
        "max": m.iter().map(|m| opt(m.max)).collect::<Vec<_>>(),
        "mean": m.iter().map(|m| if m.count > 0 { opt(m.mean) } else { Value::Null }).collect::<Vec<_>>(),
        "std": m.iter().map(|m| if m.count > 0 { opt(m.std()) } else { Value::Null }).collect::<Vec<_>>(),
        "q01": q01,
        "q99": q99,
        "binary_slots": GRIPPER_SLOTS,
        "normalization": "a_n = 2 (a - q01) / (q99 - q01 + 1e-6) - 1; binary_slots are left as they are",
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
    pub weight: f64,
    pub fps: FrameRate,
}

impl DatasetRow {
    fn of(m: &MixtureDataset) -> DatasetRow {
        DatasetRow {
            name: m.name.clone(),
            group: m.group.clone(),
            source: m.data.display().to_string(),
            manifest: m.manifest_path.display().to_string(),
            units: if m.manifest.physical_units {
                "physical"
            } else {
                "not physical"
            }
            .into(),
            robot_type: m.manifest.robot_type.clone(),
            weight: m.weight,
            fps: m.manifest.fps,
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
}

/// The corpus manifest (`oxemix.json`).
pub(crate) fn corpus_manifest(
    head: &CorpusHead,
    rows: &[DatasetRow],
    datasets: &[Assembled],
    shard: Option<Shard>,
) -> Value {
    let weights: Vec<f64> = rows.iter().map(|r| r.weight).collect();
    let frames: Vec<u64> = datasets.iter().map(|a| a.frames).collect();
    let p = sampling_probabilities(&weights, &frames, head.alpha);
    let mut total_frames = 0;
    let mut total_episodes = 0;
    let mut total_hours = 0.0;
    let list: Vec<Value> = rows
        .iter()
        .zip(datasets)
        .zip(&p)
        .map(|((r, a), p)| {
            let hours = a.frames as f64 / r.fps.as_f64() / 3600.0;
            total_frames += a.frames;
            total_episodes += a.episodes;
            total_hours += hours;
            json!({
                "name": r.name,
                "group": r.group,
                "path": if a.episodes > 0 { json!(r.name) } else { Value::Null },
                "source": r.source,
                "manifest": r.manifest,
                "units": r.units,
                "robot_type": r.robot_type,
                "weight": r.weight,
                "episodes": a.episodes,
                "frames": a.frames,
                "quarantined": a.quarantined,
                "fps": r.fps,
                "hours": hours,
                "probability": p,
            })
        })
        .collect();
    let mut v = json!({
        "format": "oxemix-corpus/1",
        "tool": format!("oxemix {}", env!("CARGO_PKG_VERSION")),
        "mixture": head.mixture,
        "manifest": head.manifest,
        "manifest_hash": head.manifest_hash,
        "sampling": {"alpha": head.alpha, "rule": "p_i proportional to (weight_i * frames_i)^alpha; within a dataset, episodes in proportion to their length"},
        "datasets": list,
        "totals": {"episodes": total_episodes, "frames": total_frames, "hours": total_hours},
        "stats": {"action": global_action_stats(datasets, head.method)},
    });
    if let Some(s) = shard {
        v["shard"] = json!(s);
    }
    v
}

/// One dataset listed in a corpus manifest, its name and directory validated: `oxemix.json` is
/// read back from disk, so a name in it is never trusted to be a plain directory entry.
pub(crate) struct ListedDataset {
    pub name: String,
    /// `CORPUS/<path>`; `None` for a dataset with no episodes (the manifest's `path: null`).
    pub root: Option<PathBuf>,
    pub entry: Value,
}

/// The datasets of the corpus manifest `manifest` of `corpus`, in order. A name or path that is
/// not a plain directory entry ([`ingest::files::EntryName`]) is an error naming the entry.
pub(crate) fn listed_datasets(
    corpus: &Path,
    manifest: &Value,
) -> Result<Vec<ListedDataset>, BuildError> {
    let path = corpus.join(CORPUS_MANIFEST);
    let list = manifest["datasets"]
        .as_array()
        .ok_or_else(|| io_err(&path, "no 'datasets' list"))?;
    list.iter()
        .enumerate()
        .map(|(i, d)| {
            let bad = |reason: String| io_err(&path, format!("datasets[{i}]: {reason}"));
            let name = d["name"].as_str().ok_or_else(|| bad("no 'name'".into()))?;
            ingest::files::EntryName::new(name).map_err(|e| bad(format!("'name': {e}")))?;
            let root = match &d["path"] {
                Value::Null => None,
                Value::String(p) => {
                    let p = ingest::files::EntryName::new(p)
                        .map_err(|e| bad(format!("'path': {e}")))?;
                    Some(corpus.join(p.as_str()))
                }
                other => return Err(bad(format!("'path' is {other}, not a string"))),
            };
            Ok(ListedDataset {
                name: name.to_string(),
                root,
                entry: d.clone(),
            })
        })
        .collect()
}

/// One writer at a time on a corpus: `verbalize`, `latents` and `merge` hold the lock file that
/// `build` holds in its work directory (`CORPUS/.oxemix/.oxemix.lock`) while they write, and
/// refuse to start while another process holds it. Releasing it leaves the corpus's files as
/// they were.
pub(crate) fn lock_corpus(corpus: &Path, what: &str) -> Result<WriterLock, BuildError> {
    Ok(WriterLock::acquire(
        &corpus.join(WORK_DIR).join(LOCK_FILE),
        what,
    )?)
}

/// What a work directory was started for; a resume must match it.
fn plan_key(mixture: &Mixture, opts: &BuildOptions) -> Value {
    let enc = &opts.writer.encoder;
    json!({
        "tool": format!("oxemix {}", env!("CARGO_PKG_VERSION")),
        "manifest_hash": mixture.hash,
        "mixture": mixture.name,
        "shard": opts.shard,
        "encoder": {"codec": enc.codec.stream_name(), "gop": enc.gop, "crf": enc.crf, "preset": enc.preset, "x264_preset": enc.x264_preset},
        "data_files_size_in_mb": opts.writer.data_files_size_in_mb,
        "video_files_size_in_mb": opts.writer.video_files_size_in_mb,
        "chunks_size": opts.writer.chunks_size,
    })
}

fn open_sources<'a>(mixture: &'a Mixture, shard: Shard) -> Result<Vec<Source<'a>>, BuildError> {
    let mut sources = Vec::new();
    let generation = GENERATION.fetch_add(1, Ordering::Relaxed);
    for entry in &mixture.datasets {
        let mut state_names = entry.manifest.state_names.clone();
        let (kind, total) = match entry.manifest.source {
            SourceKind::Rlds => open_rlds(entry)?,
            SourceKind::Mcap => {
                let recordings =
                    crate::mcap_source::episode_files(&entry.data).map_err(BuildError::Plan)?;
                let leaves = crate::mcap_source::leaves_for(&recordings[0], &entry.manifest)
                    .map_err(BuildError::Plan)?;
                entry.manifest.check_against(&leaves)?;
                let files = crate::mcap_source::episodes_for(recordings, &entry.manifest)
                    .map_err(BuildError::Plan)?;
                let total = files.len() as u64;
                (SourceData::Mcap { files }, total)
            }
            SourceKind::LeRobot => {
                let ds = LeRobotDataset::open(&entry.data)?;
                entry
                    .manifest
                    .check_against(&crate::lerobot_source::leaves(&ds))?;
                if ds.fps() != entry.manifest.fps {
                    return Err(BuildError::Plan(format!(
                        "{}: the dataset runs at {} fps but {} says {} (give its mixture entry `fps = {}`)",
                        entry.data.display(),
                        ds.fps(),
                        entry.manifest_path.display(),
                        entry.manifest.fps,
                        ds.fps()
                    )));
                }
                if state_names.is_none() {
                    state_names = crate::lerobot_source::state_names(&ds.features, &entry.manifest);
                }
                let total = ds.num_episodes() as u64;
                for note in &ds.shape_notes {
                    eprintln!("{}: {note}", entry.data.display());
                }
                let kind = SourceData::LeRobot {
                    generation,
                    notes: ds.shape_notes.clone(),
                    version: ds.info.codebase_version.clone(),
                    name: entry
                        .data
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                };
                (kind, total)
            }
        };
        sources.push(Source {
            entry,
            kind,
            range: shard.range(total),
            state_names,
        });
    }
    Ok(sources)
}

fn open_rlds(entry: &MixtureDataset) -> Result<(SourceData, u64), BuildError> {
    let rlds = RldsDataset::open(&entry.data)?;
    entry.manifest.check_against(&rlds.leaves)?;
    let split = rlds
        .info
        .splits
        .iter()
        .find(|s| s.name == entry.split)
        .ok_or_else(|| {
            BuildError::Plan(format!(
                "{}: no split '{}'",
                entry.data.display(),
                entry.split
            ))
        })?
        .clone();
    if split.shard_lengths.is_empty() {
        return Err(io_err(
            &entry.data.join("dataset_info.json"),
            format!(
                "split '{}' lists no shardLengths, so its episodes cannot be counted",
                entry.split
            ),
        ));
    }
    let paths = rlds.shards(&entry.split)?;
    let info_path = entry.data.join("dataset_info.json");
    let mut files = Vec::new();
    let mut first: u64 = 0;
    for (p, &n) in paths.into_iter().zip(&split.shard_lengths) {
        // A declared count is believed only as far as the file could hold it.
        if let Ok(meta) = std::fs::metadata(&p) {
            let most = ingest::rlds::tfrecord::max_records_in(meta.len());
            if n > most {
                return Err(io_err(
                    &info_path,
                    format!(
                        "split '{}': shardLengths declares {n} records for {}, whose {} bytes hold at most {most}",
                        entry.split,
                        p.display(),
                        meta.len()
                    ),
                ));
            }
        }
        files.push((p, first, n));
        first = first.checked_add(n).ok_or_else(|| {
            io_err(
                &info_path,
                format!("split '{}': shardLengths overflow", entry.split),
            )
        })?;
    }
    let keys = entry
        .manifest
        .key_refs()
        .into_iter()
        .map(|k| k.key.clone())
        .collect();
    Ok((SourceData::Rlds { rlds, files, keys }, first))
}

/// Reads and maps episode `e` of LeRobot source `s`, with this worker's own handle.
fn read_lerobot(src: &Source<'_>, s: usize, generation: u64, e: u64) -> Result<Episode, String> {
    let read = LEROBOT_HANDLES.with(|cell| {
        let mut handles = cell.borrow_mut();
        handles.retain(|(g, _), _| *g == generation);
        if let std::collections::btree_map::Entry::Vacant(v) = handles.entry((generation, s)) {
            v.insert(LeRobotDataset::open(&src.entry.data).map_err(|err| err.to_string())?);
        }
        handles[&(generation, s)]
            .read_episode(e as usize)
            .map_err(|err| err.to_string())
    })?;
    let (input, decoded) = crate::lerobot_source::mapper_input(read, &src.entry.data, e as usize);
    map_episode(&src.entry.manifest, &input, &decoded).map_err(|err| err.reason)
}

fn bar_style() -> ProgressStyle {
    ProgressStyle::with_template(
        "{prefix:>22} [{bar:30}] {pos}/{len} episodes, {msg} {elapsed} ETA {eta}",
    )
    .expect("static template")
    .progress_chars("=> ")
}

/// Builds (or, with `resume`, finishes building) the corpus a mixture manifest describes.
pub fn build(opts: &BuildOptions) -> Result<BuildSummary, BuildError> {
    let start = Instant::now();
    let mixture = Mixture::load(
        &opts.mixture,
        opts.select.as_deref(),
        opts.data_root.as_deref(),
    )?;
    let alpha = opts.alpha.unwrap_or(mixture.alpha);
    let out = &opts.out;
    let work = out.join(WORK_DIR);
    let parts = work.join("parts");
    let key = plan_key(&mixture, opts);
    let plan_path = work.join("build.json");
    if out.join(CORPUS_MANIFEST).is_file() {
        if opts.resume {
            return finished_summary(out, opts.shard, start);
        }
        return Err(io_err(out, "already holds a finished corpus (oxemix.json)"));
    }
    let lock = lock_corpus(out, "this corpus (a build)")?;
    if out.join(CORPUS_MANIFEST).is_file() {
        // Another build finished while this one waited to start.
        lock.release()?;
        if opts.resume {
            return finished_summary(out, opts.shard, start);
        }
        return Err(io_err(out, "already holds a finished corpus (oxemix.json)"));
    }
    let entries: Vec<std::ffi::OsString> = match std::fs::read_dir(out) {
        Ok(rd) => rd
            .map(|e| e.map(|e| e.file_name()))
            .collect::<Result<_, _>>()
            .map_err(|e| io_err(out, e))?,
        Err(_) => Vec::new(),
    };
    // A build killed before its plan was written left at most an empty work directory.
    let fresh =
        entries.is_empty() || (entries == [WORK_DIR] && !plan_path.exists() && !parts.exists());
    if !fresh {
        if !opts.resume {
            return Err(io_err(
                out,
                "is not empty; pass --resume to continue a build there",
            ));
        }
        let text = std::fs::read_to_string(&plan_path)
            .map_err(|e| io_err(&plan_path, format!("cannot resume: {e}")))?;
        let was: Value = serde_json::from_str(&text).map_err(|e| io_err(&plan_path, e))?;
        if was != key {
            return Err(io_err(
                &plan_path,
                format!("cannot resume: the build there was started with other settings\n  there: {was}\n  now:   {key}"),
            ));
        }
    } else {
        write_atomic(&plan_path, key.to_string().as_bytes())?;
    }
    let sources = open_sources(&mixture, opts.shard)?;

    let multi = MultiProgress::with_draw_target(if opts.progress {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    });
    let bars: Vec<ProgressBar> = sources
        .iter()
        .map(|s| {
            let b = multi.add(ProgressBar::new(s.range.1 - s.range.0));
            b.set_style(bar_style());
            b.set_prefix(s.entry.name.clone());
            b
        })
        .collect();
    let overall = multi.add(ProgressBar::new(
        sources.iter().map(|s| s.range.1 - s.range.0).sum(),
    ));
    overall.set_style(bar_style());
    overall.set_prefix("all (prepare)");

    // Stage 1: prepare every episode not yet prepared, in parallel.
    let ranges: BTreeMap<&str, Vec<(u64, u64)>> = sources
        .iter()
        .map(|s| {
            (
                s.entry.name.as_str(),
                finished_ranges(&parts, &s.entry.name),
            )
        })
        .collect();
    let done = |name: &str, e: u64| {
        part_dir(&parts, name, e).join("part.json").is_file()
            || ranges
                .get(name)
                .is_some_and(|r| r.iter().any(|&(a, b)| a <= e && e < b))
    };
    for (s, src) in sources.iter().enumerate() {
        let already = (src.range.0..src.range.1)
            .filter(|&e| done(&src.entry.name, e))
            .count() as u64;
        bars[s].inc(already);
        overall.inc(already);
    }
    let frames_now = AtomicU64::new(0);
    let prepared_now = AtomicU64::new(0);
    let done_in: Vec<Box<dyn Fn(u64) -> bool + Sync>> = sources
        .iter()
        .map(|src| {
            let name = src.entry.name.clone();
            let done = &done;
            Box::new(move |e| done(&name, e)) as Box<dyn Fn(u64) -> bool + Sync>
        })
        .collect();
    let work_items = sources.iter().enumerate().flat_map(|(s, src)| {
        let done = done_in[s].as_ref();
        let items: Box<dyn Iterator<Item = Work> + Send + '_> = match &src.kind {
            SourceData::Rlds { files, .. } => Box::new(
                files
                    .iter()
                    .flat_map(move |f| FileWork::new(s, f, src.range, done)),
            ),
            SourceData::LeRobot { .. } => Box::new(
                (src.range.0..src.range.1)
                    .filter(move |&e| !done(e))
                    .map(move |episode| Work::LeRobot { source: s, episode }),
            ),
            SourceData::Mcap { .. } => Box::new(
                (src.range.0..src.range.1)
                    .filter(move |&e| !done(e))
                    .map(move |episode| Work::Mcap { source: s, episode }),
            ),
        };
        items
    });
    let prepare = |item: Work| -> Result<(), BuildError> {
        let (s, e) = item.place();
        let src = &sources[s];
        let through = match &item {
            Work::Unreadable { through, .. } => *through,
            _ => None,
        };
        let dir = match through {
            Some(t) if t > e + 1 => range_dir(&parts, &src.entry.name, e, t),
            _ => part_dir(&parts, &src.entry.name, e),
        };
        ingest::files::remove_dir_within(out, &dir)?;
        ingest::files::create_dir_durably(&dir)?;
        type Outcome = Result<u64, (String, String)>;
        let finish =
            |mapped: Result<Episode, String>, origin: String| -> Result<Outcome, BuildError> {
                let ep = match mapped {
                    Err(reason) => return Ok(Err((origin, reason))),
                    Ok(ep) => ep,
                };
                if let Err(err) = ep.check() {
                    return Ok(Err((origin, err.reason)));
                }
                match encode_cameras(&ep, &dir, src.entry.manifest.fps, &opts.writer.encoder) {
                    // A full disk or no memory is not the episode's fault: stop, keep nothing.
                    Err(error) if error.is_resource() => {
                        let _ = ingest::files::remove_dir_within(out, &dir);
                        Err(BuildError::Resource {
                            context: format!("{origin}: "),
                            error: Box::new(BuildError::Write(error)),
                        })
                    }
                    Err(err) => Ok(Err((origin, err.to_string()))),
                    Ok(cameras) => {
                        write_part(&dir, e, &ep, &cameras)?;
                        Ok(Ok(ep.length as u64))
                    }
                }
            };
        let outcome: Outcome = match item {
            Work::Unreadable { origin, reason, .. } => Err((origin, reason)),
            Work::Mcap { .. } => {
                let SourceData::Mcap { files } = &src.kind else {
                    unreachable!("MCAP work comes from MCAP sources")
                };
                let episode = &files[e as usize];
                let mapped = crate::mcap_source::mapper_input(
                    episode,
                    e as usize,
                    src.entry.manifest.fps,
                    src.entry.manifest.clock.as_deref(),
                )
                .and_then(|(input, decoded)| {
                    map_episode(&src.entry.manifest, &input, &decoded).map_err(|err| err.reason)
                });
                finish(mapped, episode.to_string())?
            }
            Work::LeRobot { .. } => {
                let SourceData::LeRobot { generation, .. } = &src.kind else {
                    unreachable!("LeRobot work comes from LeRobot sources")
                };
                let origin = format!("{} episode {e}", src.entry.data.display());
                finish(read_lerobot(src, s, *generation, e), origin)?
            }
            Work::Record {
                file,
                offset,
                index_in_file,
                bytes,
                ..
            } => {
                let origin = format!(
                    "{}: byte {offset} (episode {index_in_file} of the file)",
                    file.display()
                );
                let SourceData::Rlds { rlds, keys, .. } = &src.kind else {
                    unreachable!("records come from RLDS sources")
                };
                let mapped = rlds
                    .decode_record_only(&file, offset, index_in_file, &bytes, &|k| keys.contains(k))
                    .map_err(|err| err.to_string())
                    .and_then(|rec| {
                        map_rlds_episode(&src.entry.manifest, &rec).map_err(|err| err.to_string())
                    });
                drop(bytes);
                finish(mapped, origin)?
            }
        };
        match outcome {
            Ok(frames) => {
                let total = frames_now.fetch_add(frames, Ordering::Relaxed) + frames;
                let rate = total as f64 / start.elapsed().as_secs_f64().max(1e-9);
                overall.set_message(format!("{rate:.0} frames/s"));
            }
            Err((origin, reason)) => {
                if opts.strict {
                    let _ = ingest::files::remove_dir_within(out, &dir);
                    return Err(BuildError::Strict { origin, reason });
                }
                multi.suspend(|| eprintln!("quarantined {origin}: {reason}"));
                write_quarantined(out, &dir, (e, through), &origin, &reason)?;
            }
        }
        prepared_now.fetch_add(1, Ordering::Relaxed);
        bars[s].inc(1);
        overall.inc(1);
        Ok(())
    };
    work_items
        .par_bridge()
        .try_for_each(prepare)
        .map_err(BuildError::blame_resources)?;

    // Stage 2: assemble each dataset from its parts, in episode order.
    overall.set_prefix("all (assemble)");
    let assembled: Vec<Assembled> = sources
        .par_iter()
        .enumerate()
        .map(|(s, src)| {
            bars[s].set_message("assembling");
            let a = assemble(src, &parts, out, &opts.writer);
            bars[s].finish_with_message("done");
            a
        })
        .collect::<Result<_, _>>()
        .map_err(BuildError::blame_resources)?;
    overall.finish_and_clear();
    for b in &bars {
        b.finish_and_clear();
    }

    let rows: Vec<DatasetRow> = sources.iter().map(|s| DatasetRow::of(s.entry)).collect();
    let head = CorpusHead {
        mixture: mixture.name.clone(),
        manifest: mixture.path.display().to_string(),
        manifest_hash: mixture.hash.clone(),
        alpha,
        method: opts.global_quantiles,
    };
    let shard = (opts.shard.count > 1).then_some(opts.shard);
    let manifest = corpus_manifest(&head, &rows, &assembled, shard);
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| io_err(out, e))?;
    write_atomic(&out.join(CORPUS_MANIFEST), text.as_bytes())
        .map_err(|e| BuildError::from(e).blame_resources())?;
    ingest::files::remove_dir_within(out, &work)?;
    ingest::files::sync_dir(out)?;
    lock.release()?;

    let seconds = start.elapsed().as_secs_f64();
    let datasets = dataset_summaries(&rows, &assembled);
    let frames: u64 = datasets.iter().map(|d| d.frames).sum();
    let now = frames_now.load(Ordering::Relaxed);
    Ok(BuildSummary {
        output: out.display().to_string(),
        mixture: mixture.name.clone(),
        shard: opts.shard,
        episodes: datasets.iter().map(|d| d.episodes).sum(),
        quarantined: datasets.iter().map(|d| d.quarantined).sum(),
        frames,
        datasets,
        prepared_now: prepared_now.load(Ordering::Relaxed),
        seconds,
        frames_per_second: now as f64 / seconds.max(1e-9),
    })
}

/// The summary of a build that had already finished (a `--resume` with nothing left to do).
fn finished_summary(out: &Path, shard: Shard, start: Instant) -> Result<BuildSummary, BuildError> {
    let path = out.join(CORPUS_MANIFEST);
    let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| io_err(&path, e))?;
    let bad = || io_err(&path, "not an oxemix corpus manifest");
    let mut datasets = Vec::new();
    for d in v["datasets"].as_array().ok_or_else(bad)? {
        datasets.push(DatasetSummary {
            name: d["name"].as_str().ok_or_else(bad)?.to_string(),
            episodes: d["episodes"].as_u64().ok_or_else(bad)?,
            frames: d["frames"].as_u64().ok_or_else(bad)?,
            quarantined: d["quarantined"].as_u64().unwrap_or(0),
            fps: d["fps"]
                .as_f64()
                .and_then(FrameRate::from_f64)
                .ok_or_else(bad)?,
            hours: d["hours"].as_f64().unwrap_or(0.0),
        });
    }
    Ok(BuildSummary {
        output: out.display().to_string(),
        mixture: v["mixture"].as_str().unwrap_or_default().to_string(),
        shard,
        episodes: datasets.iter().map(|d| d.episodes).sum(),
        frames: datasets.iter().map(|d| d.frames).sum(),
        quarantined: datasets.iter().map(|d| d.quarantined).sum(),
        datasets,
        prepared_now: 0,
        seconds: start.elapsed().as_secs_f64(),
        frames_per_second: 0.0,
    })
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
