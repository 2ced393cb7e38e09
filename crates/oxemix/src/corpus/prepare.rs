//! Stage 1 of a build, prepare (parallel over every episode of every dataset): read the episode,
//! map it into the 14-D space and encode its cameras, into
//! `OUT/.oxemix/parts/<dataset>/<episode>/`. Its `part.json` is written last and is the journal
//! entry: a part with it is finished, one without it is redone. An episode that fails for its
//! data becomes a part that records why (the quarantine), unless `--strict`; a run of episodes a
//! shard cannot hold is one such part (`<from>-<through>/`). A failure of the machine (a full
//! disk, no memory) stops the build and is never recorded.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use indicatif::{MultiProgress, ProgressBar};
use ingest::rlds::tfrecord::TfRecordReader;
use ingest::rlds::RldsDataset;
use lerobot::writer::{
    copy_or_encode_cameras, encode_cameras, write_atomic, CameraStats, PreparedCamera,
};
use lerobot::{Episode, LeRobotDataset, Values};
use rayon::prelude::*;
use serde_json::{json, Value};

use super::{files_io, io_err, BuildError, BuildOptions, Shard};
use crate::manifest::filter::{success_of, verdict, EpisodeFilters, FilterReason};
use crate::manifest::mapping::map_episode;
use crate::manifest::mixture::{Mixture, MixtureDataset};
use crate::manifest::{SourceKind, SourceManifest};

/// One source dataset, opened, with its share of episodes.
pub(super) struct Source<'a> {
    pub entry: &'a MixtureDataset,
    /// The entry's manifest fitted to this dataset (its camera names, `KEY[name]` indices).
    pub manifest: SourceManifest,
    pub kind: SourceData,
    pub range: (u64, u64),
    /// The names of `observation.state`: the manifest's, else (LeRobot sources) the source's own.
    pub state_names: Option<Vec<String>>,
    /// The episode filters of the mixture and the dataset's entry.
    pub filters: EpisodeFilters,
}

pub(super) enum SourceData {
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
        /// Frames per episode, as the episode metadata gives them.
        lengths: Vec<u64>,
        /// The features its info.json declares.
        features: Vec<lerobot::format::Feature>,
    },
    Mcap {
        /// The episodes in file-name order: a recording, and with episode markers the log-time
        /// span `[from, to)` of one of its episodes.
        files: Vec<crate::manifest::mcap_source::McapEpisode>,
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
    /// The machine failed reading the source (an I/O error, not a bad byte): the build stops.
    MachineFailed {
        source: usize,
        episode: u64,
        error: BuildError,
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
            | Work::MachineFailed {
                source, episode, ..
            }
            | Work::LeRobot { source, episode }
            | Work::Mcap { source, episode } => (*source, *episode),
        }
    }
}

pub(super) fn part_dir(parts: &Path, dataset: &str, episode: u64) -> PathBuf {
    parts.join(dataset).join(format!("{episode:010}"))
}

/// The part of a run of unreadable episodes `from..through` (one quarantine entry).
pub(super) fn range_dir(parts: &Path, dataset: &str, from: u64, through: u64) -> PathBuf {
    parts
        .join(dataset)
        .join(format!("{from:010}-{through:010}"))
}

/// The finished runs of unreadable episodes of a dataset's parts, as `(from, through)`.
pub(super) fn finished_ranges(parts: &Path, dataset: &str) -> Vec<(u64, u64)> {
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

/// A shard file's bytes: the file, or its stream from a remote store.
type ShardBytes = Box<dyn std::io::Read + Send>;

/// The records of one shard file that fall in `range` and are not prepared yet, in order; after
/// a break in the file's framing, every episode it should still have held is unreadable.
struct FileWork<'a> {
    source: usize,
    file: &'a Path,
    /// The file as errors and the quarantine name it: below the dataset's source as provenance
    /// records it, so where the data lives does not change the output.
    label: String,
    first: u64,
    count: u64,
    lo: u64,
    hi: u64,
    done: &'a (dyn Fn(u64) -> bool + Sync),
    reader: Option<std::iter::Enumerate<TfRecordReader<BufReader<ShardBytes>>>>,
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
        dataset_source: &str,
    ) -> FileWork<'a> {
        let (lo, hi) = (range.0.max(*first), range.1.min(first + count));
        let mut w = FileWork {
            source,
            file,
            label: file_label(dataset_source, file),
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
            // A file the range covers is fetched whole (through the cache, verified against the
            // store's checksum); one the range ends in, or starts in, is read only as far as the
            // range (streamed when remote, each record checked by its CRCs). TFRecords have no
            // index, so the episodes before the range are read too.
            let whole = lo == *first && hi == first + count;
            tracing::debug!(
                "{}: episodes {lo} to {hi} ({})",
                w.label,
                if whole {
                    "the whole file"
                } else {
                    "part of the file"
                }
            );
            let opened: std::io::Result<ShardBytes> = if whole {
                store::ensure(file)
                    .and_then(|()| File::open(file))
                    .map(|f| Box::new(f) as ShardBytes)
            } else {
                store::open_partial(file)
            };
            match opened {
                Ok(f) => {
                    w.reader =
                        Some(TfRecordReader::new(BufReader::with_capacity(1 << 20, f)).enumerate())
                }
                Err(e) if lerobot::files::is_resource_error(&e) => {
                    w.rest = Some(
                        vec![Work::MachineFailed {
                            source,
                            episode: lo,
                            error: files_io(file, e),
                        }]
                        .into_iter(),
                    )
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
                origin: self.label.clone(),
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
                    origin: format!("{} (episode {i} of the file)", self.label),
                    reason: err.to_string(),
                },
                // A read the OS failed is the machine's fault, not the file's.
                Err(
                    err @ ingest::rlds::tfrecord::FramingError::Io {
                        errno: Some(errno), ..
                    },
                ) if lerobot::files::is_resource_errno(errno) => {
                    self.rest = Some(Vec::new().into_iter());
                    Work::MachineFailed {
                        source: self.source,
                        episode: e,
                        error: io_err(self.file, err),
                    }
                }
                Err(err) => {
                    let reason = format!("record {i}: {err}; the rest of the file is unreadable");
                    self.give_up(e, reason);
                    continue;
                }
            });
        }
    }
}

/// `file` of a dataset whose provenance is `dataset_source`, as messages name it.
fn file_label(dataset_source: &str, file: &Path) -> String {
    let name = file
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!("{}/{name}", dataset_source.trim_end_matches('/'))
}

/// The on-disk form of a prepared episode's numeric and string data (`part.json` describes it,
/// `data.bin` holds the numbers as little-endian bytes, so they come back bit for bit).
fn write_part(
    dir: &Path,
    episode: u64,
    ep: &Episode,
    cameras: &[PreparedCamera],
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
        .map(|p| {
            let c = &p.camera;
            let counts = match &c.stats {
                CameraStats::Counts(c) => c.to_json(),
                CameraStats::Episode(_) => Value::Null,
            };
            let mut v = json!({"key": c.key, "frames": c.piece.frames,
                "codec": c.codec.stream_name(), "height": c.height, "width": c.width,
                "counts": counts});
            match &p.reencoded {
                // Copied: the packets stay in the source file until the dataset is assembled.
                None => {
                    v["source"] = json!({"path": c.piece.path, "from_frame": c.piece.from_frame})
                }
                Some(why) => v["reencoded"] = json!(why),
            }
            v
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

/// Records that episode `episode` was left out by a filter: nothing of it is kept but why.
fn write_filtered(
    out: &Path,
    dir: &Path,
    episode: u64,
    origin: &str,
    reason: FilterReason,
) -> Result<(), BuildError> {
    lerobot::files::remove_dir_within(out, dir)?;
    let part = json!({"episode": episode, "status": "filtered", "origin": origin,
        "reason": reason.as_str()});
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
    lerobot::files::remove_dir_within(out, dir)?;
    let mut part =
        json!({"episode": episode, "status": "quarantined", "origin": origin, "reason": reason});
    if let Some(t) = through {
        part["through"] = json!(t);
    }
    write_atomic(&dir.join("part.json"), part.to_string().as_bytes())?;
    Ok(())
}

pub(super) fn open_sources<'a>(
    mixture: &'a Mixture,
    shard: Shard,
) -> Result<Vec<Source<'a>>, BuildError> {
    let mut sources = Vec::new();
    let generation = GENERATION.fetch_add(1, Ordering::Relaxed);
    for entry in &mixture.datasets {
        let (kind, total, manifest) = match entry.manifest.source {
            SourceKind::Rlds => open_rlds(entry)?,
            SourceKind::Mcap => {
                let recordings = crate::manifest::mcap_source::episode_files(&entry.data)
                    .map_err(BuildError::Plan)?;
                let (_, leaves) =
                    crate::manifest::mcap_source::reference_recording(&recordings, &entry.manifest)
                        .map_err(BuildError::Plan)?;
                let manifest = entry
                    .manifest
                    .fit(&leaves, &BTreeMap::new())
                    .map_err(|e| in_dataset(e, entry))?;
                let files = crate::manifest::mcap_source::episodes_for(recordings, &manifest)
                    .map_err(BuildError::Plan)?;
                let total = files.len() as u64;
                (SourceData::Mcap { files }, total, manifest)
            }
            SourceKind::LeRobot => {
                let ds = LeRobotDataset::open(&entry.data)?;
                let manifest = entry
                    .manifest
                    .fit(
                        &crate::manifest::lerobot_source::leaves(&ds),
                        &crate::manifest::lerobot_source::column_names(&ds.features),
                    )
                    .map_err(|e| in_dataset(e, entry))?;
                if ds.fps() != manifest.fps {
                    return Err(BuildError::Plan(format!(
                        "{}: the dataset runs at {} fps but {} says {} (give its mixture entry `fps = {}`)",
                        entry.data.display(),
                        ds.fps(),
                        entry.manifest_path.display(),
                        manifest.fps,
                        ds.fps()
                    )));
                }
                let total = ds.num_episodes() as u64;
                for note in &ds.shape_notes {
                    eprintln!("{}: {note}", entry.data.display());
                }
                let kind = SourceData::LeRobot {
                    generation,
                    notes: ds.shape_notes.clone(),
                    lengths: ds.episodes.iter().map(|e| e.length).collect(),
                    version: ds.info.codebase_version.clone(),
                    name: entry
                        .data
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                    features: ds.features.clone(),
                };
                (kind, total, manifest)
            }
        };
        let state_names = manifest.state_names.clone().or_else(|| match &kind {
            SourceData::LeRobot { features, .. } => {
                crate::manifest::lerobot_source::state_names(features, &manifest)
            }
            _ => None,
        });
        sources.push(Source {
            entry,
            manifest,
            kind,
            range: shard.range(total),
            state_names,
            filters: entry.filters.clone(),
        });
    }
    Ok(sources)
}

/// A manifest that does not fit a dataset's features: the error names the dataset as well.
fn in_dataset(e: crate::manifest::ManifestError, entry: &MixtureDataset) -> BuildError {
    BuildError::Manifest(crate::manifest::ManifestError {
        reason: format!(
            "{} (dataset '{}', {})",
            e.reason,
            entry.name,
            entry.data.display()
        ),
        ..e
    })
}

fn open_rlds(entry: &MixtureDataset) -> Result<(SourceData, u64, SourceManifest), BuildError> {
    let rlds = RldsDataset::open(&entry.data)?;
    let manifest = entry
        .manifest
        .fit(&rlds.leaves, &BTreeMap::new())
        .map_err(|e| in_dataset(e, entry))?;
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
        if let Some(len) = store::size(&p) {
            let most = ingest::rlds::tfrecord::max_records_in(len);
            if n > most {
                return Err(io_err(
                    &info_path,
                    format!(
                        "split '{}': shardLengths declares {n} records for {}, whose {} bytes hold at most {most}",
                        entry.split,
                        p.display(),
                        len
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
    let keys = manifest
        .key_refs()
        .into_iter()
        .map(|k| k.key.clone())
        .collect();
    Ok((SourceData::Rlds { rlds, files, keys }, first, manifest))
}

/// Episode `e` of a LeRobot source mapped without its cameras, if the mixture's filters leave
/// it out: decided on the data alone, so a left-out episode's video is never decoded (nor, for a
/// remote source, downloaded). `None` when it is kept, or when its data cannot be read or
/// mapped (the full read then says why).
fn filtered_on_data(src: &Source<'_>, s: usize, generation: u64, e: u64) -> Option<Mapped> {
    if !src.filters.any() {
        return None;
    }
    let data = LEROBOT_HANDLES.with(|cell| {
        let mut handles = cell.borrow_mut();
        handles.retain(|(g, _), _| *g == generation);
        if let std::collections::btree_map::Entry::Vacant(v) = handles.entry((generation, s)) {
            v.insert(LeRobotDataset::open(&src.entry.data).ok()?);
        }
        handles[&(generation, s)]
            .read_episode_with(e as usize, |_| false)
            .ok()
    })?;
    let (input, _) =
        crate::manifest::lerobot_source::mapper_input(data, &src.entry.data, e as usize);
    let mut manifest = src.manifest.clone();
    manifest.cameras.clear();
    let success = match &manifest.success {
        Some(rule) => Some(success_of(rule, &input).ok()?),
        None => None,
    };
    let ep = map_episode(&manifest, &input, &BTreeMap::new()).ok()?;
    verdict(&src.filters, success, &ep).map(|_| (ep, success))
}

/// Reads and maps episode `e` of LeRobot source `s`, with this worker's own handle.
/// Episode `e` of a LeRobot source, mapped, or why the data could not be (`Ok(Err)`); an error
/// of the machine's (a full disk, no memory, too many open files) is `Err`: it stops the build.
fn read_lerobot(
    src: &Source<'_>,
    s: usize,
    generation: u64,
    e: u64,
) -> Result<Result<(Mapped, SourceVideos), String>, BuildError> {
    if let Some(left_out) = filtered_on_data(src, s, generation, e) {
        return Ok(Ok((left_out, SourceVideos::new())));
    }
    let read = LEROBOT_HANDLES.with(|cell| {
        let mut handles = cell.borrow_mut();
        handles.retain(|(g, _), _| *g == generation);
        if let std::collections::btree_map::Entry::Vacant(v) = handles.entry((generation, s)) {
            v.insert(LeRobotDataset::open(&src.entry.data)?);
        }
        let ds = &handles[&(generation, s)];
        // Only the cameras the manifest maps are decoded.
        let ep = ds.read_episode_with(e as usize, |k| {
            src.manifest.cameras.iter().any(|(_, c)| c.key == k)
        })?;
        // Where each output camera's frames are in the source's own video files.
        let fps = ds.fps().as_f64();
        let mut videos = SourceVideos::new();
        if let Some(rec) = ds.episodes.get(e as usize) {
            for (role, k) in &src.manifest.cameras {
                if let Some(span) = rec.videos.get(&k.key) {
                    let declared = ds
                        .features
                        .iter()
                        .find(|f| f.key == k.key)
                        .and_then(|f| f.info.as_ref())
                        .and_then(|i| i["video.codec"].as_str())
                        .and_then(|c| c.parse().ok());
                    videos.insert(
                        format!("observation.images.{role}"),
                        lerobot::writer::SourceVideo {
                            path: span.path.clone(),
                            from_frame: (span.from_timestamp * fps).round() as u64
                                + src.manifest.drop_first as u64,
                            codec: declared,
                        },
                    );
                }
            }
        }
        Ok::<_, lerobot::ReadError>((ep, videos))
    });
    let (read, videos) = match read {
        Ok(ep) => ep,
        Err(err) if err.is_resource() => {
            return Err(BuildError::Resource {
                context: String::new(),
                error: Box::new(BuildError::Read(err)),
            })
        }
        Err(err) => return Ok(Err(err.to_string())),
    };
    let (input, decoded) =
        crate::manifest::lerobot_source::mapper_input(read, &src.entry.data, e as usize);
    Ok(map_with_success(src, &input, &decoded).map(|m| (m, videos)))
}

/// Per output camera key, where its frames already are, encoded (LeRobot sources).
type SourceVideos = BTreeMap<String, lerobot::writer::SourceVideo>;

/// An episode mapped, with its success as its dataset records it (if it does).
type Mapped = (Episode, Option<bool>);

/// Maps `input` by the source's manifest and reads its success where the manifest says where
/// the dataset records it.
fn map_with_success(
    src: &Source<'_>,
    input: &ingest::rlds::RldsEpisode,
    decoded: &BTreeMap<String, lerobot::ImageStream>,
) -> Result<Mapped, String> {
    let success = match &src.manifest.success {
        Some(rule) => Some(success_of(rule, input)?),
        None => None,
    };
    let ep = map_episode(&src.manifest, input, decoded).map_err(|err| err.reason)?;
    Ok((ep, success))
}

/// The progress bars of a build: one per dataset and one for all.
pub(super) struct Bars {
    pub multi: MultiProgress,
    pub per_source: Vec<ProgressBar>,
    pub overall: ProgressBar,
}

/// Prepares every episode of `sources` not prepared yet, in parallel; returns the frames and the
/// episodes this run prepared.
pub(super) fn prepare_all(
    sources: &[Source<'_>],
    parts: &Path,
    opts: &BuildOptions,
    bars: &Bars,
    start: Instant,
) -> Result<(u64, u64), BuildError> {
    let out = &opts.out;
    let (multi, overall) = (&bars.multi, &bars.overall);
    let bars = &bars.per_source;
    // Stage 1: prepare every episode not yet prepared, in parallel.
    let ranges: BTreeMap<&str, Vec<(u64, u64)>> = sources
        .iter()
        .map(|s| (s.entry.name.as_str(), finished_ranges(parts, &s.entry.name)))
        .collect();
    let done = |name: &str, e: u64| {
        part_dir(parts, name, e).join("part.json").is_file()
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
                    .flat_map(move |f| FileWork::new(s, f, src.range, done, &src.entry.source)),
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
        let item = match item {
            Work::MachineFailed { error, .. } => {
                return Err(BuildError::Resource {
                    context: String::new(),
                    error: Box::new(error),
                })
            }
            item => item,
        };
        let (s, e) = item.place();
        let src = &sources[s];
        let through = match &item {
            Work::Unreadable { through, .. } => *through,
            _ => None,
        };
        let dir = match through {
            Some(t) if t > e + 1 => range_dir(parts, &src.entry.name, e, t),
            _ => part_dir(parts, &src.entry.name, e),
        };
        lerobot::files::remove_dir_within(out, &dir)?;
        lerobot::files::create_dir_durably(&dir)?;
        type Outcome = Result<u64, (String, String)>;
        let finish = |mapped: Result<Mapped, String>,
                      origin: String,
                      videos: Option<SourceVideos>|
         -> Result<Outcome, BuildError> {
            let (ep, success) = match mapped {
                Err(reason) => return Ok(Err((origin, reason))),
                Ok(m) => m,
            };
            if let Some(reason) = verdict(&src.filters, success, &ep) {
                write_filtered(out, &dir, e, &origin, reason)?;
                return Ok(Ok(0));
            }
            if let Err(err) = ep.check() {
                return Ok(Err((origin, err.reason)));
            }
            let fps = src.manifest.fps;
            let encoder = &opts.writer.encoder;
            let prepared = match videos {
                Some(videos) if !opts.reencode => {
                    copy_or_encode_cameras(&ep, &dir, fps, encoder, &videos)
                }
                _ => encode_cameras(&ep, &dir, fps, encoder).map(|cams| {
                    cams.into_iter()
                        .map(|camera| PreparedCamera {
                            camera,
                            reencoded: Some("encoded".into()),
                        })
                        .collect()
                }),
            };
            match prepared {
                // A full disk or no memory is not the episode's fault: stop, keep nothing.
                Err(error) if error.is_resource() => {
                    let _ = lerobot::files::remove_dir_within(out, &dir);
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
            Work::MachineFailed { .. } => unreachable!("returned above"),
            Work::Mcap { .. } => {
                let SourceData::Mcap { files } = &src.kind else {
                    unreachable!("MCAP work comes from MCAP sources")
                };
                let episode = &files[e as usize];
                let mapped = crate::manifest::mcap_source::mapper_input(
                    episode,
                    e as usize,
                    src.manifest.fps,
                    src.manifest.clock.as_deref(),
                )
                .and_then(|(input, decoded)| map_with_success(src, &input, &decoded));
                // The MCAP reader passes OS errors on as text: one of the machine's stops here.
                if let Err(reason) = &mapped {
                    if lerobot::files::errno_in_message(reason)
                        .is_some_and(lerobot::files::is_resource_errno)
                    {
                        return Err(BuildError::Resource {
                            context: format!("{episode}: "),
                            error: Box::new(BuildError::Plan(reason.clone())),
                        });
                    }
                }
                finish(mapped, episode.to_string(), None)?
            }
            Work::LeRobot { .. } => {
                let SourceData::LeRobot { generation, .. } = &src.kind else {
                    unreachable!("LeRobot work comes from LeRobot sources")
                };
                let origin = format!("{} episode {e}", src.entry.source);
                match read_lerobot(src, s, *generation, e)? {
                    Ok((mapped, videos)) => finish(Ok(mapped), origin, Some(videos))?,
                    Err(reason) => finish(Err(reason), origin, None)?,
                }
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
                    file_label(&src.entry.source, &file)
                );
                let SourceData::Rlds { rlds, keys, .. } = &src.kind else {
                    unreachable!("records come from RLDS sources")
                };
                let mapped = rlds
                    .decode_record_only(&file, offset, index_in_file, &bytes, &|k| keys.contains(k))
                    .map_err(|err| err.to_string())
                    .and_then(|rec| map_with_success(src, &rec, &BTreeMap::new()));
                drop(bytes);
                finish(mapped, origin, None)?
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
                    let _ = lerobot::files::remove_dir_within(out, &dir);
                    return Err(BuildError::Strict { origin, reason });
                }
                multi.suspend(|| eprintln!("quarantined {origin}: {reason}"));
                write_quarantined(out, &dir, (e, through), &origin, &reason)?;
            }
        }
        // A run of unreadable episodes is one part but all of its episodes.
        let n = through.map_or(1, |t| t.saturating_sub(e).max(1));
        prepared_now.fetch_add(n, Ordering::Relaxed);
        bars[s].inc(n);
        overall.inc(n);
        Ok(())
    };
    work_items
        .par_bridge()
        .try_for_each(prepare)
        .map_err(BuildError::blame_resources)?;

    Ok((
        frames_now.load(Ordering::Relaxed),
        prepared_now.load(Ordering::Relaxed),
    ))
}
