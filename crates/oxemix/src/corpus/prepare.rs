//! Stage 1 of a build, prepare (parallel over every episode of every dataset): read the episode,
//! map it into the 14-D space and encode its cameras, into
//! `OUT/.oxemix/parts/<dataset>/<episode>/`. Its `part.json` is written last and is the journal
//! entry: a part with it is finished, one without it is redone. An episode that fails for its
//! data becomes a part that records why (the quarantine), unless `--strict`; a run of episodes a
//! shard cannot hold is one such part (`<from>-<through>/`). A failure of the machine (a full
//! disk, no memory) stops the build and is never recorded.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use lerobot::writer::{
    copy_or_encode_cameras, encode_cameras, write_atomic, CameraStats, PreparedCamera,
};
use lerobot::{Episode, Values};
use rayon::prelude::*;
use serde_json::{json, Value};

use super::progress::{Part, Report, Start};
use super::sources::{Mapped, Source, SourceVideos, Work};
use super::{cpu_seconds, files_io, BuildError, BuildOptions};
use crate::manifest::filter::{verdict, FilterReason};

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

/// What became of an episode: its frames, kept (0 for one a filter left out), or why it is
/// quarantined (its origin and the reason).
type Outcome = Result<u64, (String, String)>;

/// Episode `e` of `src` as it was read, into its part `dir`: left out by a filter (recorded as
/// such), or checked and its cameras encoded (or their packets pointed at, where `videos` says
/// where they are and the build does not re-encode) and its part written; or why it cannot be
/// kept. A failure of the machine's is `Err`, with nothing of the part left.
fn keep_episode(
    src: &Source<'_>,
    (out, writer, reencode): (&Path, &lerobot::writer::WriterOptions, bool),
    dir: &Path,
    e: u64,
    mapped: Result<Mapped, String>,
    origin: String,
    videos: Option<SourceVideos>,
) -> Result<Outcome, BuildError> {
    let (ep, success) = match mapped {
        Err(reason) => return Ok(Err((origin, reason))),
        Ok(m) => m,
    };
    if let Some(reason) = verdict(&src.filters, success, &ep) {
        write_filtered(out, dir, e, &origin, reason)?;
        return Ok(Ok(0));
    }
    if let Err(err) = ep.check() {
        return Ok(Err((origin, err.reason)));
    }
    let fps = src.manifest.fps;
    let encoder = &writer.encoder;
    let prepared = match videos {
        Some(videos) if !reencode => copy_or_encode_cameras(&ep, dir, fps, encoder, &videos),
        _ => encode_cameras(&ep, dir, fps, encoder).map(|cams| {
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
            let _ = lerobot::files::remove_dir_within(out, dir);
            Err(BuildError::Resource {
                context: format!("{origin}: "),
                error: Box::new(BuildError::Write(error)),
            })
        }
        Err(err) => Ok(Err((origin, err.to_string()))),
        Ok(cameras) => {
            write_part(dir, e, &ep, &cameras)?;
            Ok(Ok(ep.length as u64))
        }
    }
}

/// What building the first episodes of one source cost on this machine (`build --plan
/// --estimate`): the episodes and frames built, the CPU seconds reading, mapping, encoding
/// and writing them took (every thread of the process, the encoder's included), and the bytes
/// of the LeRobot dataset they made, with the first episode alone and with all of them.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Calibration {
    pub episodes: u64,
    pub frames: u64,
    /// The first episode's frames.
    pub first_frames: u64,
    pub cpu_s: f64,
    /// The bytes of a dataset of the first episode, and of one of all of them.
    pub first_bytes: u64,
    pub bytes: u64,
}

impl Calibration {
    /// The bytes of a dataset of `frames` frames, by the line through the two datasets built:
    /// a fixed part (metadata, statistics) and a part per frame (video, data, the episode's
    /// row of metadata spread over its frames).
    pub fn bytes_for(&self, frames: u64) -> u64 {
        let later = self.frames.saturating_sub(self.first_frames);
        let per_frame = if later > 0 {
            self.bytes.saturating_sub(self.first_bytes) as f64 / later as f64
        } else {
            self.bytes as f64 / self.frames.max(1) as f64
        };
        let fixed = (self.first_bytes as f64 - per_frame * self.first_frames as f64).max(0.0);
        (fixed + per_frame * frames as f64).round() as u64
    }
}

/// Builds up to `episodes` of source `s`'s first episodes in its range into a LeRobot dataset
/// under `scratch` as the build would with `writer` (every camera encoded, as for a source
/// whose video cannot be copied), timing it, and the first of them alone into another (not
/// timed), and measures both. Episodes quarantined or left out by a filter are skipped; `None`
/// if none could be kept. Call it with nothing else running in the process: the CPU time is
/// the whole process's.
pub(super) fn calibrate(
    src: &Source<'_>,
    s: usize,
    writer: &lerobot::writer::WriterOptions,
    scratch: &Path,
    episodes: usize,
) -> Result<Option<Calibration>, BuildError> {
    let mut c = Calibration::default();
    let mut kept: Vec<Episode> = Vec::new();
    let none = |_: u64| false;
    let (all, first) = (scratch.join("all"), scratch.join("first"));
    let mut out: Option<lerobot::writer::LeRobotWriter> = None;
    // A few more tries than episodes wanted, for the ones quarantined or filtered.
    for item in src.data.work(s, src, &none).take(episodes * 3) {
        if kept.len() >= episodes {
            break;
        }
        let Work::Read {
            episode, record, ..
        } = item
        else {
            continue;
        };
        let cpu = cpu_seconds();
        let read = src.data.read(src, s, episode, record)?;
        let Ok((ep, success)) = read.mapped else {
            continue;
        };
        if verdict(&src.filters, success, &ep).is_some() || ep.check().is_err() {
            continue;
        }
        let w = match &mut out {
            Some(w) => w,
            None => out.insert(lerobot::writer::LeRobotWriter::create(
                &all,
                lerobot::writer::DatasetSpec::from_episode(
                    &ep,
                    src.manifest.fps,
                    src.manifest.robot_type.clone(),
                ),
                writer.clone(),
            )?),
        };
        if w.write_episode(&ep).is_err() {
            // Shaped unlike the first: the build quarantines it too.
            continue;
        }
        c.cpu_s += cpu_seconds() - cpu;
        c.frames += ep.length as u64;
        c.episodes += 1;
        kept.push(ep);
    }
    let Some(w) = out else {
        return Ok(None);
    };
    if kept.is_empty() {
        // The writer was made for an episode it then could not write.
        drop(w);
        lerobot::files::remove_dir_within(scratch, &all)?;
        return Ok(None);
    }
    w.finish()?;
    c.bytes = tree_bytes(&all);
    c.first_frames = kept[0].length as u64;
    let mut w = lerobot::writer::LeRobotWriter::create(
        &first,
        lerobot::writer::DatasetSpec::from_episode(
            &kept[0],
            src.manifest.fps,
            src.manifest.robot_type.clone(),
        ),
        writer.clone(),
    )?;
    w.write_episode(&kept[0])?;
    w.finish()?;
    c.first_bytes = tree_bytes(&first);
    lerobot::files::remove_dir_within(scratch, &all)?;
    lerobot::files::remove_dir_within(scratch, &first)?;
    Ok(Some(c))
}

/// The bytes of the files below `dir`.
fn tree_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => tree_bytes(&e.path()),
            Ok(_) => e.metadata().map(|m| m.len()).unwrap_or(0),
            Err(_) => 0,
        })
        .sum()
}

/// Prepares every episode of `sources` not prepared yet, in parallel; returns the frames and the
/// episodes this run prepared.
pub(super) fn prepare_all(
    sources: &[Source<'_>],
    parts: &Path,
    opts: &BuildOptions,
    report: &Report,
) -> Result<(u64, u64), BuildError> {
    let out = &opts.out;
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
    let parts_of: Vec<Part> = sources
        .iter()
        .map(|src| Part {
            name: src.entry.name.clone(),
            total: src.range.1 - src.range.0,
            done: (src.range.0..src.range.1)
                .filter(|&e| done(&src.entry.name, e))
                .count() as u64,
        })
        .collect();
    let stage = report.stage(Start {
        command: "build",
        stage: "prepare",
        unit: "episodes",
        total: parts_of.iter().map(|p| p.total).sum(),
        done: parts_of.iter().map(|p| p.done).sum(),
        parts: parts_of,
    });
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
    let work_items = sources
        .iter()
        .enumerate()
        .flat_map(|(s, src)| src.data.work(s, src, done_in[s].as_ref()));
    let prepare = |item: Work| -> Result<(), BuildError> {
        if let Work::MachineFailed { error, .. } = item {
            return Err(BuildError::Resource {
                context: String::new(),
                error: Box::new(error),
            });
        }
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
        let outcome: Outcome = match item {
            Work::Unreadable { origin, reason, .. } => Err((origin, reason)),
            // Returned above, before its part was begun.
            Work::MachineFailed { error, .. } => return Err(error),
            Work::Read { record, .. } => {
                let read = src.data.read(src, s, e, record)?;
                keep_episode(
                    src,
                    (out, &opts.writer, opts.reencode),
                    &dir,
                    e,
                    read.mapped,
                    read.origin,
                    read.videos,
                )?
            }
        };
        let frames = match outcome {
            Ok(frames) => {
                frames_now.fetch_add(frames, Ordering::Relaxed);
                frames
            }
            Err((origin, reason)) => {
                if opts.strict {
                    let _ = lerobot::files::remove_dir_within(out, &dir);
                    return Err(BuildError::Strict { origin, reason });
                }
                write_quarantined(out, &dir, (e, through), &origin, &reason)?;
                stage.quarantined(Some(s), &origin, &reason);
                0
            }
        };
        // A run of unreadable episodes is one part but all of its episodes.
        let n = through.map_or(1, |t| t.saturating_sub(e).max(1));
        prepared_now.fetch_add(n, Ordering::Relaxed);
        stage.advance(Some(s), n, frames);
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
