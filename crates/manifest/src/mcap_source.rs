//! ROS 2 recordings in MCAP as build sources: a directory of `.mcap` files, one episode each
//! (in file-name order) or, with the manifest's `[episode] marker` topic, one episode per marker
//! message, resampled onto the manifest's frame rate and handed to the generic mapper.
//!
//! Keys (what a manifest names): for a `JointState` topic `T`, `T/position`, `T/velocity`,
//! `T/effort`; for a `PoseStamped` topic, `T/position` (x, y, z), `T/orientation` (x, y, z, w)
//! and `T/rpy` (the orientation as roll, pitch, yaw, extrinsic x-y-z); for a `Float32` topic,
//! `T/data`; for a JSON topic (DROID's layout) `T/FIELD` for each numeric field (`/robot_state/
//! cartesian_position`, `/action/data`); a `CompressedImage` topic (CDR or JSON) is the camera
//! `T`; and `task`, empty.
//!
//! Resampling: a message's time is its header stamp (its log time for types without a header).
//! Frame `k` is at `t0 + k / fps`, from `t0`, the first time every topic has a message, to the
//! last time every topic still has one; or, with the manifest's `episode.clock` topic, the frames
//! are that topic's message times in the same span (DROID's layout, one timestep's messages
//! sharing a log time). Each frame takes each topic's latest message at or
//! before its time (zero-order hold). If that message is older than the gap limit, 3 frames
//! (`3 / fps`), the episode is refused with the topic and the time: a dropped sensor is never
//! papered over with a stale value.
//!
//! Bounds on what a recording says: a numeric key is as wide in every episode as in the first
//! recording (the one the manifest was checked against); a grid of frames longer than its
//! sparsest topic's messages can hold within the gap limit is refused before it is laid out;
//! and a recording is decoded once for all its marker episodes (see [`mapper_input`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::SystemTime;

use ingest::mcap::{Decoded, Message};
use ingest::rlds::tfds::{Leaf, TensorEncoding, TfDtype, TfdsFeature};
use ingest::rlds::{decode_image, image_dimensions, RldsEpisode, TfData, TfTensor};
use lerobot::ImageStream;

use crate::SourceManifest;

/// Frames a topic may fall behind before the episode is refused.
pub const GAP_FRAMES: f64 = 3.0;

/// The most frames one message can fill: its own and the [`GAP_FRAMES`] after it. A grid of
/// frames longer than this many times its sparsest topic's messages cannot pass the gap check,
/// so it is refused before it is laid out (lying stamps would otherwise size it).
pub const FRAMES_PER_MESSAGE: u64 = GAP_FRAMES as u64 + 1;

/// The recordings of a source directory, sorted by name: its `.mcap` files and its rosbag2
/// directories (`metadata.yaml` with its `.mcap` files, `ros2 bag record`'s output), each one
/// recording; a source that is itself a rosbag2 directory is that one recording.
pub fn episode_files(dir: &Path) -> Result<Vec<PathBuf>, String> {
    if ingest::mcap::rosbag2::is_rosbag2(dir) {
        return Ok(vec![dir.to_path_buf()]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "mcap") || ingest::mcap::rosbag2::is_rosbag2(p)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(format!(
            "{}: no .mcap files or rosbag2 directories (metadata.yaml)",
            dir.display()
        ));
    }
    Ok(files)
}

/// What every episode of an MCAP source is read with and held to, shared by its episodes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SourcePlan {
    /// The recording the widths come from: the first, the one the manifest was checked against.
    pub first: PathBuf,
    /// The exact width of a numeric key in every episode.
    pub widths: BTreeMap<String, usize>,
    /// The keys read (a topic `T` is read when a key is `T` or `T/...`); `None`: every topic.
    pub keys: Option<BTreeSet<String>>,
}

impl SourcePlan {
    /// Whether the messages of `topic` are read.
    pub fn reads(&self, topic: &str) -> bool {
        self.keys.as_ref().is_none_or(|keys| {
            keys.iter().any(|k| {
                k.strip_prefix(topic)
                    .is_some_and(|rest| rest.is_empty() || rest.starts_with('/'))
            })
        })
    }
}

/// One episode of an MCAP source: a recording, or with episode markers the messages of a
/// recording whose log time is in `[from, to)`.
#[derive(Debug, Clone, PartialEq)]
pub struct McapEpisode {
    pub path: PathBuf,
    pub span: Option<(u64, u64)>,
    pub plan: Arc<SourcePlan>,
}

impl std::fmt::Display for McapEpisode {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self.span {
            None => write!(f, "{}", self.path.display()),
            Some((a, b)) if b == u64::MAX => {
                write!(f, "{} from log time {a} ns", self.path.display())
            }
            Some((a, b)) => write!(f, "{} log times [{a}, {b}) ns", self.path.display()),
        }
    }
}

/// The episodes of a source's recordings: one per file, or with a `marker` topic one per marker
/// message, from it to the next marker (the last to the end of the file; messages before the
/// first marker belong to no episode). A recording without a marker is an error. Every topic is
/// read, and every numeric key must be as wide as in the first recording.
pub fn episodes(files: Vec<PathBuf>, marker: Option<&str>) -> Result<Vec<McapEpisode>, String> {
    let first = files.first().ok_or("no recordings")?.clone();
    let widths = widths_of(&leaves_of(&recording(&first, None)?.messages));
    let plan = SourcePlan {
        first,
        widths,
        keys: None,
    };
    episodes_with(files, marker, plan)
}

/// [`episodes`] for what `manifest` reads: only the topics its keys (and its clock) name are
/// decoded and resampled, and a key it references without a slice must be as wide as in the
/// [reference recording](reference_recording) (the first that reads) in every episode.
pub fn episodes_for(
    files: Vec<PathBuf>,
    manifest: &SourceManifest,
) -> Result<Vec<McapEpisode>, String> {
    let (first, _) = reference_recording(&files, manifest)?;
    let keys = read_keys(manifest);
    // Decoded for what the manifest reads only (a cache hit after `leaves_for`); the first
    // episode reads it from the cache again.
    let all = widths_of(&leaves_of(&recording(&first, Some(&keys))?.messages));
    let widths = manifest
        .key_refs()
        .iter()
        .filter(|k| k.end.is_none())
        .filter_map(|k| all.get(&k.key).map(|&w| (k.key.clone(), w)))
        .collect();
    let plan = SourcePlan {
        first,
        widths,
        keys: Some(keys),
    };
    episodes_with(files, manifest.marker.as_deref(), plan)
}

fn episodes_with(
    files: Vec<PathBuf>,
    marker: Option<&str>,
    plan: SourcePlan,
) -> Result<Vec<McapEpisode>, String> {
    let plan = Arc::new(plan);
    let Some(topic) = marker else {
        return Ok(files
            .into_iter()
            .map(|path| McapEpisode {
                path,
                span: None,
                plan: plan.clone(),
            })
            .collect());
    };
    let mut out = Vec::new();
    for path in files {
        let mut times = ingest::mcap::topic_log_times(&path, topic).map_err(|e| e.to_string())?;
        times.sort_unstable();
        times.dedup();
        if times.is_empty() {
            return Err(format!(
                "{}: no message on the episode marker topic {topic}",
                path.display()
            ));
        }
        for (i, &from) in times.iter().enumerate() {
            let to = times.get(i + 1).copied().unwrap_or(u64::MAX);
            out.push(McapEpisode {
                path: path.clone(),
                span: Some((from, to)),
                plan: plan.clone(),
            });
        }
    }
    Ok(out)
}

/// One recording's decoded messages, shared by its episodes.
#[derive(Debug)]
struct Recording {
    messages: Vec<Message>,
    /// Indices of `messages` in log-time order, to find an episode's span without a scan.
    by_log_time: Vec<usize>,
}

impl Recording {
    /// The messages logged in `span` (all without one) on topics `plan` reads, in file order.
    fn select(&self, span: Option<(u64, u64)>, plan: &SourcePlan) -> Vec<&Message> {
        let mut picked: Vec<usize> = match span {
            None => (0..self.messages.len()).collect(),
            Some((from, to)) => {
                let at = |t: u64| {
                    self.by_log_time
                        .partition_point(|&i| self.messages[i].log_time_ns < t)
                };
                self.by_log_time[at(from)..at(to).max(at(from))].to_vec()
            }
        };
        picked.sort_unstable();
        picked
            .into_iter()
            .map(|i| &self.messages[i])
            .filter(|m| plan.reads(&m.topic))
            .collect()
    }
}

/// A file as last seen (path, size, modification time): a rewritten file is read afresh.
type FileStamp = (PathBuf, u64, Option<SystemTime>);
/// A cache entry's key: the file and the keys it was read for (`None`: every topic).
type CacheKey = (FileStamp, Option<BTreeSet<String>>);
type Slot = Arc<OnceLock<Result<Arc<Recording>, String>>>;

/// Recently decoded recordings, most recent last. An episode takes its recording from here, so
/// a recording's marker episodes decode it once between them; it is dropped after its last
/// episode, and at most [`cache_capacity`] are kept.
static RECORDINGS: Mutex<Vec<(CacheKey, Slot)>> = Mutex::new(Vec::new());

/// How many times each file was decoded, for tests and diagnostics ([`decoded_reads`]).
static DECODED_READS: Mutex<BTreeMap<PathBuf, u64>> = Mutex::new(BTreeMap::new());

/// One recording per worker, and one more for a worker moving on to the next file.
fn cache_capacity() -> usize {
    rayon::current_num_threads().saturating_add(1)
}

/// How many times this process has decoded the recording at `path` (read it whole).
pub fn decoded_reads(path: &Path) -> u64 {
    DECODED_READS
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .get(path)
        .copied()
        .unwrap_or(0)
}

fn stamp_of(path: &Path) -> Result<FileStamp, String> {
    if ingest::mcap::rosbag2::is_rosbag2(path) {
        // A rosbag2 recording changes when one of its files does: their sizes and newest time.
        let mut len = 0;
        let mut newest = None;
        for part in ingest::mcap::rosbag2::files(path).map_err(|e| e.to_string())? {
            let (_, l, t) = stamp_of(&part)?;
            len += l;
            newest = newest.max(t);
        }
        return Ok((path.to_path_buf(), len, newest));
    }
    let meta = store::ensure(path)
        .and_then(|()| std::fs::metadata(path))
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((path.to_path_buf(), meta.len(), meta.modified().ok()))
}

/// The recording at `path`, decoded for `keys` (`None`: every topic): from the cache, or read
/// now by this thread while others wanting it wait for it.
fn recording(path: &Path, keys: Option<&BTreeSet<String>>) -> Result<Arc<Recording>, String> {
    let key: CacheKey = (stamp_of(path)?, keys.cloned());
    let slot = {
        let mut cache = RECORDINGS.lock().unwrap_or_else(PoisonError::into_inner);
        let found = cache.iter().position(|(k, _)| *k == key);
        let entry = match found {
            Some(i) => cache.remove(i),
            None => {
                // An older version of the same file is stale.
                cache.retain(|((stamp, k), _)| !(stamp.0 == path && k.as_ref() == keys));
                (key, Slot::default())
            }
        };
        let slot = entry.1.clone();
        cache.push(entry);
        let excess = cache.len().saturating_sub(cache_capacity());
        cache.drain(..excess);
        slot
    };
    slot.get_or_init(|| {
        *DECODED_READS
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .entry(path.to_path_buf())
            .or_insert(0) += 1;
        let reads = SourcePlan {
            keys: keys.cloned(),
            ..SourcePlan::default()
        };
        let messages = ingest::mcap::read_messages_of(path, &|topic| reads.reads(topic))
            .map_err(|e| e.to_string())?;
        let mut by_log_time: Vec<usize> = (0..messages.len()).collect();
        by_log_time.sort_by_key(|&i| messages[i].log_time_ns);
        Ok(Arc::new(Recording {
            messages,
            by_log_time,
        }))
    })
    .clone()
}

/// Drops the cached recording at `path` read for `keys` (its last episode is done).
fn forget(path: &Path, keys: Option<&BTreeSet<String>>) {
    RECORDINGS
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .retain(|((stamp, k), _)| !(stamp.0 == path && k.as_ref() == keys));
}

fn time_of(m: &Message) -> u64 {
    m.stamp_ns.unwrap_or(m.log_time_ns)
}

/// Roll, pitch, yaw of a unit quaternion (x, y, z, w), extrinsic x-y-z (R = Rz Ry Rx).
pub fn quat_to_rpy(q: &[f64; 4]) -> [f64; 3] {
    let [x, y, z, w] = *q;
    [
        (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y)),
        (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin(),
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)),
    ]
}

/// The numeric keys one message gives, with their values.
fn fields(topic: &str, v: &Decoded) -> Vec<(String, Vec<f64>)> {
    match v {
        Decoded::JointState {
            position,
            velocity,
            effort,
            ..
        } => vec![
            (format!("{topic}/position"), position.clone()),
            (format!("{topic}/velocity"), velocity.clone()),
            (format!("{topic}/effort"), effort.clone()),
        ],
        Decoded::Pose {
            position,
            orientation,
        } => vec![
            (format!("{topic}/position"), position.to_vec()),
            (format!("{topic}/orientation"), orientation.to_vec()),
            (format!("{topic}/rpy"), quat_to_rpy(orientation).to_vec()),
        ],
        Decoded::Float32(x) => vec![(format!("{topic}/data"), vec![*x as f64])],
        Decoded::Fields(f) => f
            .iter()
            .map(|(k, v)| (format!("{topic}/{k}"), v.clone()))
            .collect(),
        Decoded::Image { .. } => Vec::new(),
    }
    .into_iter()
    .filter(|(_, v)| !v.is_empty())
    .collect()
}

/// The manifest-checkable leaves of a recording (its first file's topics and widths).
pub fn leaves(first: &Path) -> Result<Vec<Leaf>, String> {
    Ok(leaves_of(&recording(first, None)?.messages))
}

/// The topics `manifest` reads: its keys and its clock.
pub fn read_keys(manifest: &SourceManifest) -> BTreeSet<String> {
    let mut keys: BTreeSet<String> = manifest.key_refs().iter().map(|k| k.key.clone()).collect();
    keys.extend(manifest.clock.clone());
    keys
}

/// [`leaves`] of the topics `manifest` reads, so a broken message on a topic it never reads
/// cannot stop the build (what the manifest is checked against).
pub fn leaves_for(first: &Path, manifest: &SourceManifest) -> Result<Vec<Leaf>, String> {
    Ok(leaves_of(
        &recording(first, Some(&read_keys(manifest)))?.messages,
    ))
}

/// The recording a source is checked against: the first of `files` that reads, with its
/// [`leaves_for`]. Recordings before it that do not read are left to fail as episodes (and be
/// quarantined) like any later one; only a source none of whose recordings reads is an error
/// (the first one's).
pub fn reference_recording(
    files: &[PathBuf],
    manifest: &SourceManifest,
) -> Result<(PathBuf, Vec<Leaf>), String> {
    let mut first_err = None;
    for f in files {
        match leaves_for(f, manifest) {
            Ok(leaves) => return Ok((f.clone(), leaves)),
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    Err(first_err.unwrap_or_else(|| "no recordings".into()))
}

fn leaves_of(msgs: &[Message]) -> Vec<Leaf> {
    let mut out = vec![Leaf {
        key: "task".into(),
        per_step: true,
        feature: TfdsFeature::Text,
    }];
    let mut seen = BTreeSet::new();
    for m in msgs {
        if !seen.insert(m.topic.clone()) {
            continue;
        }
        if let Decoded::Image { .. } = m.value {
            out.push(Leaf {
                key: m.topic.clone(),
                per_step: true,
                feature: TfdsFeature::Image {
                    shape: vec![None, None, Some(3)],
                    dtype: TfDtype::Uint8,
                    format: None,
                },
            });
        }
        for (key, v) in fields(&m.topic, &m.value) {
            out.push(Leaf {
                key,
                per_step: true,
                feature: TfdsFeature::Tensor {
                    shape: if v.len() == 1 {
                        vec![]
                    } else {
                        vec![Some(v.len())]
                    },
                    dtype: TfDtype::Float64,
                    encoding: TensorEncoding::None,
                },
            });
        }
    }
    out
}

/// The width of every numeric leaf (a scalar is 1 wide).
fn widths_of(leaves: &[Leaf]) -> BTreeMap<String, usize> {
    leaves
        .iter()
        .filter_map(|l| match &l.feature {
            TfdsFeature::Tensor { shape, .. } => Some((
                l.key.clone(),
                shape.iter().map(|d| d.unwrap_or(0)).product::<usize>(),
            )),
            _ => None,
        })
        .collect()
}

/// One recording resampled onto `fps` in the mapper's form (cameras decoded). The recording is
/// decoded once for all its episodes (cached until its last episode, the one whose span runs to
/// the end of the file, is done).
pub fn mapper_input(
    episode: &McapEpisode,
    index: usize,
    fps: video::FrameRate,
    clock: Option<&str>,
) -> Result<(RldsEpisode, BTreeMap<String, ImageStream>), String> {
    let keys = episode.plan.keys.as_ref();
    let out = recording(&episode.path, keys).and_then(|r| {
        resample(
            episode,
            &r.select(episode.span, &episode.plan),
            index,
            fps,
            clock,
        )
    });
    if episode.span.is_none_or(|(_, to)| to == u64::MAX) {
        forget(&episode.path, keys);
    }
    out
}

fn resample(
    episode: &McapEpisode,
    msgs: &[&Message],
    index: usize,
    fps: video::FrameRate,
    clock: Option<&str>,
) -> Result<(RldsEpisode, BTreeMap<String, ImageStream>), String> {
    let path = &episode.path;
    let plan = &episode.plan;
    let mut by_topic: BTreeMap<String, Vec<&Message>> = BTreeMap::new();
    for &m in msgs {
        by_topic.entry(m.topic.clone()).or_default().push(m);
    }
    if by_topic.is_empty() {
        return Err(format!("{episode}: no messages of a type oxemix decodes"));
    }
    for list in by_topic.values_mut() {
        list.sort_by_key(|m| time_of(m));
    }
    let t0 = by_topic
        .values()
        .map(|l| time_of(l[0]))
        .max()
        .expect("non-empty");
    let t_end = by_topic
        .values()
        .map(|l| time_of(l[l.len() - 1]))
        .min()
        .expect("non-empty");
    if t_end < t0 {
        return Err(format!("{}: the topics never overlap in time", episode));
    }
    let step = 1e9 / fps.as_f64();
    if !(step.is_finite() && step > 0.0) {
        return Err(format!("{episode}: {fps} fps is not a frame rate"));
    }
    let times: Vec<u64> = match clock {
        None => {
            let frames = ((t_end - t0) as f64 / step).floor() + 1.0;
            let (sparsest, fewest) = by_topic
                .iter()
                .map(|(t, l)| (t, l.len()))
                .min_by_key(|&(_, n)| n)
                .expect("non-empty");
            let most = u64::try_from(fewest)
                .unwrap_or(u64::MAX)
                .saturating_mul(FRAMES_PER_MESSAGE);
            if frames > most as f64 {
                return Err(format!(
                    "{episode}: the stamps run from {t0} ns to {t_end} ns, {frames:.0} frames at {fps} fps, but {sparsest} has {fewest} messages, which fill at most {most} frames within the {GAP_FRAMES}-frame gap limit: the stamps are wrong"
                ));
            }
            // `frames` is at most `most`, a count of messages times 4: it fits.
            (0..frames as u64)
                .map(|k| t0.checked_add((k as f64 * step).round() as u64))
                .collect::<Option<Vec<u64>>>()
                .ok_or_else(|| format!("{episode}: frame times past {t_end} ns overflow"))?
        }
        Some(topic) => {
            let list = by_topic
                .get(topic)
                .ok_or_else(|| format!("{}: the clock topic {topic} has no messages", episode))?;
            let mut t: Vec<u64> = list
                .iter()
                .map(|m| time_of(m))
                .filter(|t| (t0..=t_end).contains(t))
                .collect();
            t.dedup();
            t
        }
    };
    let n = times.len();
    let gap = (GAP_FRAMES * step) as u64;
    // Per key: its width, its values, and the frames that gave them.
    let mut numeric: BTreeMap<String, (usize, Vec<f64>, usize)> = BTreeMap::new();
    let mut images: BTreeMap<String, ImageStream> = BTreeMap::new();
    for (topic, list) in &by_topic {
        let mut j = 0;
        for (k, &t) in times.iter().enumerate() {
            while j + 1 < list.len() && time_of(list[j + 1]) <= t {
                j += 1;
            }
            let m = list[j];
            // Never negative: every topic has a message at or before t0.
            let age = t.saturating_sub(time_of(m));
            if age > gap {
                return Err(format!(
                    "{}: {topic} has no message in the {:.3} s before frame {k} (t = {t} ns); the last is {:.3} s older",
                    episode,
                    gap as f64 / 1e9,
                    age as f64 / 1e9
                ));
            }
            if let Decoded::Image { data, .. } = &m.value {
                // A frame of another size is refused from its header, before it is decoded.
                if let Some(cam) = images.get(topic) {
                    let (h, w) = image_dimensions(data)
                        .map_err(|e| format!("{}: {topic} frame {k}: {e}", episode))?;
                    if (cam.height, cam.width) != (h, w) {
                        return Err(format!(
                            "{}: {topic} changes size at frame {k} ({h}x{w}, earlier {}x{})",
                            episode, cam.height, cam.width
                        ));
                    }
                }
                let (h, w, px) = decode_image(data)
                    .map_err(|e| format!("{}: {topic} frame {k}: {e}", episode))?;
                let cam = images
                    .entry(topic.clone())
                    .or_insert_with(|| ImageStream::new(h, w));
                if (cam.height, cam.width) != (h, w) {
                    return Err(format!("{}: {topic} changes size at frame {k}", episode));
                }
                cam.push_frame(&px);
            }
            for (key, v) in fields(topic, &m.value) {
                if let Some(&w) = plan.widths.get(&key) {
                    if v.len() != w {
                        return Err(format!(
                            "{}: {key} is {} values wide at frame {k}, but {w} wide in {}, the recording the manifest was checked against",
                            episode,
                            v.len(),
                            plan.first.display()
                        ));
                    }
                }
                let e = numeric
                    .entry(key.clone())
                    .or_insert_with(|| (v.len(), Vec::new(), 0));
                if e.0 != v.len() {
                    return Err(format!(
                        "{}: {key} has {} values at frame {k}, earlier {}",
                        episode,
                        v.len(),
                        e.0
                    ));
                }
                e.1.extend(v);
                e.2 += 1;
            }
        }
    }
    let mut values = BTreeMap::new();
    for (key, (w, v, frames)) in numeric {
        if frames != n {
            // Empty in some messages: a key the plan holds is refused, another is left out (a
            // tensor short of rows would fail the mapper's indexing).
            if plan.widths.contains_key(&key)
                || plan.keys.as_ref().is_some_and(|k| k.contains(&key))
            {
                return Err(format!(
                    "{}: {key} has values at {frames} of the {n} frames (its messages are empty at the others)",
                    episode
                ));
            }
            continue;
        }
        let shape = if w == 1 { vec![n] } else { vec![n, w] };
        values.insert(
            key,
            TfTensor {
                dtype: TfDtype::Float64,
                shape,
                data: TfData::F64(v),
            },
        );
    }
    values.insert(
        "task".into(),
        TfTensor {
            dtype: TfDtype::String,
            shape: vec![n],
            data: TfData::Bytes(vec![Vec::new(); n]),
        },
    );
    Ok((
        RldsEpisode {
            shard: path.to_path_buf(),
            offset: 0,
            index_in_shard: index,
            steps: n,
            values,
        },
        images,
    ))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// Runs `body` in a child of this test binary under `prlimit --as` (1.5 GB), alone in its
    /// process: a regression that allocates without bound fails the test instead of the
    /// machine, and the process-wide recording cache sees no other test.
    fn capped(name: &str, body: impl FnOnce()) {
        let full = format!(
            "{}::{name}",
            module_path!().split_once("::").map_or("", |(_, m)| m)
        );
        if std::env::var("OXEMIX_CAPPED_TEST").as_deref() == Ok(full.as_str()) {
            body();
            return;
        }
        let out = std::process::Command::new("prlimit")
            .arg("--as=1500000000")
            .arg("--")
            .arg(std::env::current_exe().unwrap())
            .args([full.as_str(), "--exact", "--nocapture", "--test-threads=1"])
            .env("OXEMIX_CAPPED_TEST", &full)
            .env("MALLOC_ARENA_MAX", "2")
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .expect("prlimit (util-linux) runs the test binary");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && stdout.contains("1 passed"),
            "{full} in a capped child: {}\n{stdout}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// A message of a test recording: topic, log time (ns) and JSON payload.
    type Msg = (&'static str, u64, String);

    /// A `droid.RobotState` JSON message stamped `ns` with `joint_positions`.
    fn state(ns: u64, joints: &[f64]) -> Msg {
        let (sec, nsec) = (ns / 1_000_000_000, ns % 1_000_000_000);
        let body = serde_json::json!({"timestamp": {"sec": sec, "nsec": nsec},
            "joint_positions": joints, "gripper_position": 0.5});
        ("/robot_state", ns, body.to_string())
    }

    /// Writes an MCAP file: `/robot_state` and `/other` as JSON `droid.RobotState`, any other
    /// topic schemaless (an episode marker).
    fn write_mcap(path: &Path, msgs: &[Msg]) {
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut w = mcap::Writer::new(file).unwrap();
        let schema = w
            .add_schema("droid.RobotState", "jsonschema", b"{}")
            .unwrap();
        let mut channels = BTreeMap::new();
        for (seq, (topic, log_time, body)) in msgs.iter().enumerate() {
            let id = *channels.entry(*topic).or_insert_with(|| {
                let s = if topic.starts_with("/robot_state") || *topic == "/other" {
                    schema
                } else {
                    0
                };
                w.add_channel(s, topic, "json", &BTreeMap::new()).unwrap()
            });
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: seq as u32,
                log_time: *log_time,
                publish_time: *log_time,
            };
            w.write_to_known_channel(&header, body.as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }

    fn fps(n: u32) -> video::FrameRate {
        video::FrameRate::whole(n).unwrap()
    }

    /// Header stamps at 1 s and 2^31 - 1 s on the only topic imply 21 billion frames at 10 fps:
    /// refused from the message count (2 messages fill at most 8 frames) before any frame time
    /// is laid out, naming the file and the stamps.
    #[test]
    fn stamps_implying_billions_of_frames_are_refused_before_they_are_laid_out() {
        capped(
            "stamps_implying_billions_of_frames_are_refused_before_they_are_laid_out",
            || {
                let tmp = tempfile::tempdir().unwrap();
                let p = tmp.path().join("stamps.mcap");
                let last = (1u64 << 31) - 1;
                write_mcap(
                    &p,
                    &[
                        state(1_000_000_000, &[0.0]),
                        state(last * 1_000_000_000, &[1.0]),
                    ],
                );
                let eps = episodes(vec![p.clone()], None).unwrap();
                let e = mapper_input(&eps[0], 0, fps(10), None).unwrap_err();
                assert_eq!(
                    e,
                    format!(
                        "{}: the stamps run from 1000000000 ns to 2147483647000000000 ns, 21474836461 frames at 10 fps, but /robot_state has 2 messages, which fill at most 8 frames within the 3-frame gap limit: the stamps are wrong",
                        p.display()
                    )
                );
            },
        );
    }

    /// The frames bound refuses nothing the gap check passes: messages 4 frames apart, each
    /// held for the 3 frames after it, still fill the grid.
    #[test]
    fn messages_at_the_gap_limit_apart_still_fill_the_grid() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("sparse.mcap");
        let msgs: Vec<Msg> = (0..4u64)
            .map(|k| state(1_000_000_000 + k * 400_000_000, &[k as f64]))
            .collect();
        write_mcap(&p, &msgs);
        let eps = episodes(vec![p], None).unwrap();
        let (rec, _) = mapper_input(&eps[0], 0, fps(10), None).unwrap();
        assert_eq!(rec.steps, 13);
        assert_eq!(
            rec.values["/robot_state/joint_positions"].data,
            TfData::F64(vec![
                0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 3.0
            ])
        );
    }

    /// 40 marker episodes of one recording decode it once between them (it was read 40 times,
    /// once an episode), and each episode gets exactly its own 10 messages.
    #[test]
    fn a_recording_with_40_marker_episodes_is_decoded_once_for_all_of_them() {
        capped(
            "a_recording_with_40_marker_episodes_is_decoded_once_for_all_of_them",
            || {
                let tmp = tempfile::tempdir().unwrap();
                let p = tmp.path().join("markers.mcap");
                let mut msgs: Vec<Msg> = Vec::new();
                for k in 0..400u64 {
                    let t = 1_000_000_000 + k * 100_000_000;
                    if k % 10 == 0 {
                        msgs.push(("/episode", t, "{}".into()));
                    }
                    msgs.push(state(t, &[k as f64, 0.0]));
                }
                write_mcap(&p, &msgs);
                let eps = episodes(vec![p.clone()], Some("/episode")).unwrap();
                assert_eq!(eps.len(), 40);
                for (i, ep) in eps.iter().enumerate() {
                    let (rec, _) = mapper_input(ep, i, fps(10), None).unwrap();
                    assert_eq!(rec.steps, 10, "episode {i}");
                    let TfData::F64(v) = &rec.values["/robot_state/joint_positions"].data else {
                        panic!("episode {i}: not f64");
                    };
                    assert_eq!(v[0], (i * 10) as f64, "episode {i}");
                    assert_eq!(v[18], (i * 10 + 9) as f64, "episode {i}");
                }
                assert_eq!(decoded_reads(&p), 1);
                // The last episode dropped it: a later build reads it afresh.
                assert!(RECORDINGS.lock().unwrap().is_empty());
            },
        );
    }

    /// `joint_positions` 3 wide in the first recording and 6 or 40 in later ones (which filled
    /// the next slots with position values, or panicked on an index) fails those episodes,
    /// naming the key, both widths and the files; a recording of the same width still maps.
    #[test]
    fn a_key_wider_than_in_the_first_recording_fails_its_episode() {
        let tmp = tempfile::tempdir().unwrap();
        let mut files = Vec::new();
        for (name, width) in [("a", 3), ("b", 6), ("c", 40), ("d", 3)] {
            let p = tmp.path().join(format!("{name}.mcap"));
            let joints: Vec<f64> = (0..width).map(f64::from).collect();
            let msgs: Vec<Msg> = (0..5u64)
                .map(|k| state(1_000_000_000 + k * 100_000_000, &joints))
                .collect();
            write_mcap(&p, &msgs);
            files.push(p);
        }
        let eps = episodes(files.clone(), None).unwrap();
        for (i, want) in [(0, None), (1, Some(6)), (2, Some(40)), (3, None)] {
            let got = mapper_input(&eps[i], i, fps(10), None);
            match want {
                None => {
                    let (rec, _) = got.unwrap();
                    assert_eq!(rec.values["/robot_state/joint_positions"].shape, vec![5, 3]);
                }
                Some(w) => assert_eq!(
                    got.unwrap_err(),
                    format!(
                        "{}: /robot_state/joint_positions is {w} values wide at frame 0, but 3 wide in {}, the recording the manifest was checked against",
                        files[i].display(),
                        files[0].display()
                    )
                ),
            }
        }
    }

    fn manifest(dir: &Path) -> SourceManifest {
        let text = r#"
[dataset]
name = "t"
source = "mcap"
fps = 10
units = "physical"
reproduces = "test"

[state]
keys = ["/robot_state/joint_positions"]

[arm.right]
gripper = "/robot_state/gripper_position"
"#;
        SourceManifest::parse(&dir.join("t.toml"), text).unwrap()
    }

    /// With the manifest's keys, a topic it never reads is neither decoded nor resampled: its
    /// 1 s hole, which refuses the episode when every topic is read, costs nothing.
    #[test]
    fn topics_the_manifest_does_not_read_are_left_out() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("a.mcap");
        let mut msgs: Vec<Msg> = Vec::new();
        for k in 0..20u64 {
            let t = 1_000_000_000 + k * 100_000_000;
            msgs.push(state(t, &[k as f64]));
            if !(5..15).contains(&k) {
                let (_, t, body) = state(t, &[0.0]);
                msgs.push(("/other", t, body));
            }
        }
        write_mcap(&p, &msgs);
        let every = episodes(vec![p.clone()], None).unwrap();
        let e = mapper_input(&every[0], 0, fps(10), None).unwrap_err();
        assert!(
            e.contains("/other has no message in the 0.300 s before frame 8"),
            "{e}"
        );
        let m = manifest(tmp.path());
        let read = episodes_for(vec![p.clone()], &m).unwrap();
        assert_eq!(
            read[0].plan.keys,
            Some(BTreeSet::from([
                "/robot_state/gripper_position".to_string(),
                "/robot_state/joint_positions".to_string()
            ]))
        );
        assert_eq!(
            read[0].plan.widths,
            BTreeMap::from([
                ("/robot_state/gripper_position".to_string(), 1),
                ("/robot_state/joint_positions".to_string(), 1)
            ])
        );
        let (rec, _) = mapper_input(&read[0], 0, fps(10), None).unwrap();
        assert_eq!(rec.steps, 20);
        assert!(!rec.values.keys().any(|k| k.starts_with("/other")));
    }
}
