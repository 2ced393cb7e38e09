//! A v3.0 dataset written out in LeRobot's v2.1 layout, the one lerobot 0.3.x writes and the
//! trainers that pin it (openpi, Isaac-GR00T) read: one parquet file and one MP4 per camera for
//! every episode, `meta/episodes.jsonl`, `meta/episodes_stats.jsonl` and `meta/tasks.jsonl`.
//!
//! Nothing is decoded that need not be: each episode's rows are sliced out of the v3.0 data file
//! with their arrow types and schema metadata as they are, and each camera's frames of an episode
//! are cut out of the v3.0 MP4 by copying their packets, which works whenever the episode starts
//! on a keyframe (every episode an oxemix build writes does). An episode that does not is decoded
//! and encoded again in the codec the dataset declares, and counted as such.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::RecordBatch;
use parquet::arrow::ArrowWriter;
use serde::Serialize;
use serde_json::{json, Map, Value};
use video::{Codec, EncoderConfig, Mp4Concat, Mp4Reader, Mp4Writer, Piece};

use crate::episode_stats::{read_episode_stats, EpisodeStats};
use crate::files::{commit, create_dir_durably, create_partial, partial_of, write_atomic};
use crate::format::fill_episode_template;
use crate::writer::{LeRobotWriter, WriteError};
use crate::{read_parquet, LeRobotDataset, Version};

/// lerobot 0.3.x's `CODEBASE_VERSION`.
pub const CODEBASE_VERSION_V21: &str = "v2.1";
/// lerobot 0.3.x's `DEFAULT_PARQUET_PATH`.
pub const DATA_PATH_V21: &str =
    "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
/// lerobot 0.3.x's `DEFAULT_VIDEO_PATH`.
pub const VIDEO_PATH_V21: &str =
    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";

/// The files of a v3.0 dataset's `meta/` that mean the same in v2.1 and are copied as they are:
/// the dataset statistics (which lerobot 0.3.x recomputes from `episodes_stats.jsonl`, and
/// GR00T-style loaders read), GR00T's modality and statistics, and oxemix's own records.
const META_COPIED: [&str; 6] = [
    "meta/stats.json",
    "meta/modality.json",
    "meta/stats_gr00t.json",
    "meta/oxemix.json",
    "meta/quarantine.txt",
    "meta/filtered.txt",
];

/// What [`write_v21`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct V21Summary {
    pub episodes: u64,
    pub frames: u64,
    /// Episode videos whose packets were copied from the v3.0 file.
    pub videos_copied: u64,
    /// Episode videos decoded and encoded again (an episode that does not start on a keyframe).
    pub videos_reencoded: u64,
    /// Why the first few re-encoded videos were, one line each.
    pub reencoded: Vec<String>,
}

fn file_err(path: &Path, reason: impl ToString) -> WriteError {
    WriteError::File {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// The rows of each episode in one data file, as slices of its batches (an episode's rows need
/// not be one run, though lerobot and oxemix write them so).
fn rows_by_episode(path: &Path) -> Result<BTreeMap<u64, Vec<RecordBatch>>, WriteError> {
    let mut out: BTreeMap<u64, Vec<RecordBatch>> = BTreeMap::new();
    for batch in read_parquet(path)? {
        let eps = batch
            .column_by_name("episode_index")
            .and_then(|c| c.as_primitive_opt::<Int64Type>().cloned())
            .ok_or_else(|| file_err(path, "no int64 episode_index column"))?;
        let mut start = 0;
        for r in 1..=batch.num_rows() {
            if r == batch.num_rows() || eps.value(r) != eps.value(start) {
                let ep = u64::try_from(eps.value(start)).map_err(|_| {
                    file_err(path, format!("row {start}: a negative episode_index"))
                })?;
                out.entry(ep)
                    .or_default()
                    .push(batch.slice(start, r - start));
                start = r;
            }
        }
    }
    Ok(out)
}

fn write_parquet(target: &Path, batches: &[RecordBatch]) -> Result<(), WriteError> {
    let schema = batches
        .first()
        .map(RecordBatch::schema)
        .ok_or_else(|| file_err(target, "no rows to write"))?;
    create_dir_durably(target.parent().unwrap_or(Path::new(".")))?;
    let partial = partial_of(target);
    let f = create_partial(&partial)?;
    let mut w = ArrowWriter::try_new(
        BufWriter::new(f),
        schema,
        Some(LeRobotWriter::parquet_props()),
    )
    .map_err(|e| file_err(&partial, e))?;
    for b in batches {
        w.write(b).map_err(|e| file_err(&partial, e))?;
    }
    w.close().map_err(|e| file_err(&partial, e))?;
    commit(&partial, target)?;
    Ok(())
}

fn jsonl(lines: impl IntoIterator<Item = Value>) -> Vec<u8> {
    let mut out = Vec::new();
    for v in lines {
        out.extend_from_slice(v.to_string().as_bytes());
        out.push(b'\n');
    }
    out
}

/// An episode's statistics as lerobot 0.3.x's `episodes_stats.jsonl` holds them: min, max, mean,
/// std and count (it had no quantiles), cameras with shape (3, 1, 1).
fn v21_stats(stats: &EpisodeStats) -> Value {
    let mut m = Map::new();
    for (key, s) in stats {
        let mut full = s.to_json();
        let keep: Map<String, Value> = ["min", "max", "mean", "std", "count"]
            .iter()
            .filter_map(|k| full.get_mut(*k).map(|v| (k.to_string(), v.take())))
            .collect();
        m.insert(key.clone(), Value::Object(keep));
    }
    Value::Object(m)
}

/// One camera of one episode into `target`: its packets copied when the episode starts on a
/// keyframe, else decoded and encoded again. Returns why it was re-encoded, if it was.
fn write_camera(
    ds: &LeRobotDataset,
    i: usize,
    key: &str,
    target: &Path,
    codec: Codec,
) -> Result<(Option<String>, Codec), WriteError> {
    let rec = &ds.episodes[i];
    let span = rec
        .videos
        .get(key)
        .ok_or_else(|| file_err(&rec.data_path, format!("episode {i} has no '{key}' video")))?;
    let fps = ds.fps();
    let from_frame = (span.from_timestamp * fps.as_f64()).round() as u64;
    create_dir_durably(target.parent().unwrap_or(Path::new(".")))?;
    let partial = partial_of(target);
    drop(create_partial(&partial)?);
    let mut reader = Mp4Reader::open(&span.path)?;
    let why = reader.copy_check(from_frame, rec.length, fps)?;
    // copy_check passes only AV1 and H.264 streams.
    let stream_codec = reader.info().codec.parse::<Codec>().unwrap_or(codec);
    drop(reader);
    let written = match &why {
        None => {
            let mut mp4 = Mp4Concat::create(&partial, fps)?;
            mp4.append(&Piece {
                path: span.path.clone(),
                from_frame,
                frames: rec.length,
            })?;
            mp4.finish()?;
            stream_codec
        }
        Some(_) => {
            let frames = ds.read_camera(i, key)?;
            let config = EncoderConfig {
                codec,
                ..EncoderConfig::default()
            };
            let mut mp4 = Mp4Writer::create(&partial, frames.width, frames.height, fps, &config)?;
            let written = mp4.codec();
            for f in 0..frames.frames() {
                mp4.push_rgb(frames.frame(f))?;
            }
            mp4.finish()?;
            written
        }
    };
    commit(&partial, target)?;
    Ok((
        why.map(|w| format!("episode {} {key}: {w}", rec.episode_index)),
        written,
    ))
}

/// `info.json` for the v2.1 copy of `ds`, in lerobot 0.3.x's key order; `codecs` is each
/// camera's codec as written when every episode of it was written in one.
fn info_v21(ds: &LeRobotDataset, codecs: &BTreeMap<String, Codec>) -> Value {
    let cameras = ds.features.iter().filter(|f| f.is_video()).count() as u64;
    let episodes = ds.episodes.len() as u64;
    let chunks = ds.info.chunks_size.max(1);
    let mut features = Map::new();
    for (key, f) in &ds.info.features {
        let mut f = f.clone();
        if let Some(o) = f.as_object_mut() {
            if o.get("dtype").and_then(Value::as_str) == Some("video") {
                if let (Some(codec), Some(info)) = (
                    codecs.get(key),
                    o.get_mut("info").and_then(Value::as_object_mut),
                ) {
                    info.insert("video.codec".into(), json!(codec.stream_name()));
                }
                // Copied streams are yuv420p (copy_check passes no other), and so are encoded ones.
                if let Some(info) = o.get_mut("info").and_then(Value::as_object_mut) {
                    info.insert("video.pix_fmt".into(), json!("yuv420p"));
                }
            } else {
                // lerobot's v2.1-to-v3.0 converter adds the dataset's fps to every non-video
                // feature; v2.1 had none.
                o.remove("fps");
            }
        }
        features.insert(key.clone(), f);
    }
    let mut info = Map::new();
    info.insert("codebase_version".into(), json!(CODEBASE_VERSION_V21));
    info.insert("robot_type".into(), json!(ds.info.robot_type));
    info.insert("total_episodes".into(), json!(episodes));
    let frames: u64 = ds.episodes.iter().map(|e| e.length).sum();
    info.insert("total_frames".into(), json!(frames));
    info.insert("total_tasks".into(), json!(ds.tasks.len()));
    info.insert("total_videos".into(), json!(episodes * cameras));
    info.insert("total_chunks".into(), json!(episodes.div_ceil(chunks)));
    info.insert("chunks_size".into(), json!(chunks));
    let fps = ds.info.fps;
    info.insert(
        "fps".into(),
        if fps.fract() == 0.0 && fps > 0.0 && fps < 1e9 {
            json!(fps as u64)
        } else {
            json!(fps)
        },
    );
    info.insert("splits".into(), json!({"train": format!("0:{episodes}")}));
    info.insert("data_path".into(), json!(DATA_PATH_V21));
    info.insert(
        "video_path".into(),
        if cameras > 0 {
            json!(VIDEO_PATH_V21)
        } else {
            Value::Null
        },
    );
    info.insert("features".into(), Value::Object(features));
    for (k, v) in &ds.info.extra {
        info.entry(k.clone()).or_insert_with(|| v.clone());
    }
    Value::Object(info)
}

/// Writes the v3.0 dataset `ds` into `out` (new or empty) in the v2.1 layout. `on_episode` is
/// called after each episode. `meta/info.json` is written last, so a directory without it is an
/// export that did not finish.
pub fn write_v21(
    ds: &LeRobotDataset,
    out: &Path,
    on_episode: &dyn Fn(),
) -> Result<V21Summary, WriteError> {
    if ds.version != Version::V30 {
        return Err(file_err(
            &ds.root.join("meta/info.json"),
            "is already a v2.x dataset; only v3.0 datasets are exported to v2.1",
        ));
    }
    if out.exists()
        && std::fs::read_dir(out)
            .map_err(|e| file_err(out, e))?
            .next()
            .is_some()
    {
        return Err(file_err(out, "is not empty; export into a new directory"));
    }
    // lerobot 0.3.x finds episode i's files by counting up to total_episodes and its rows by
    // episode_index: both must be 0..n-1, and every episode must have a frame.
    for (i, rec) in ds.episodes.iter().enumerate() {
        if rec.episode_index != i as u64 || rec.length == 0 {
            return Err(file_err(
                &ds.root.join("meta/episodes"),
                if rec.length == 0 {
                    format!(
                        "episode {} has no frames; v2.1 has no place for it",
                        rec.episode_index
                    )
                } else {
                    format!(
                        "episode {} is the dataset's episode number {i}: v2.1 needs episodes numbered 0 to {} without gaps",
                        rec.episode_index,
                        ds.episodes.len().saturating_sub(1)
                    )
                },
            ));
        }
    }
    create_dir_durably(out)?;
    let stats = read_episode_stats(ds)?;
    let chunks = ds.info.chunks_size.max(1);
    let cameras: Vec<(String, Codec)> = ds
        .features
        .iter()
        .filter(|f| f.is_video())
        .map(|f| {
            let declared = f
                .info
                .as_ref()
                .and_then(|i| i["video.codec"].as_str())
                .and_then(|c| c.parse::<Codec>().ok())
                .unwrap_or(Codec::Av1);
            (f.key.clone(), declared)
        })
        .collect();
    let mut written: BTreeMap<String, Option<Codec>> = BTreeMap::new();
    let mut summary = V21Summary::default();
    let mut rows: Option<(PathBuf, BTreeMap<u64, Vec<RecordBatch>>)> = None;
    for (i, rec) in ds.episodes.iter().enumerate() {
        if rows.as_ref().map(|(p, _)| p) != Some(&rec.data_path) {
            rows = Some((rec.data_path.clone(), rows_by_episode(&rec.data_path)?));
        }
        let (_, by_episode) = rows.as_mut().expect("read above");
        let batches = by_episode.remove(&rec.episode_index).unwrap_or_default();
        let n: usize = batches.iter().map(RecordBatch::num_rows).sum();
        if n as u64 != rec.length {
            return Err(file_err(
                &rec.data_path,
                format!(
                    "episode {} has {n} rows, its metadata says {}",
                    rec.episode_index, rec.length
                ),
            ));
        }
        let rel = fill_episode_template(DATA_PATH_V21, rec.episode_index, chunks, "")
            .map_err(|e| file_err(out, e))?;
        write_parquet(&out.join(rel), &batches)?;
        for (key, codec) in &cameras {
            let rel = fill_episode_template(VIDEO_PATH_V21, rec.episode_index, chunks, key)
                .map_err(|e| file_err(out, e))?;
            let (why, used) = write_camera(ds, i, key, &out.join(rel), *codec)?;
            match why {
                None => summary.videos_copied += 1,
                Some(why) => {
                    summary.videos_reencoded += 1;
                    if summary.reencoded.len() < 8 {
                        summary.reencoded.push(why);
                    }
                }
            }
            let seen = written.entry(key.clone()).or_insert(Some(used));
            if *seen != Some(used) {
                *seen = None;
            }
        }
        summary.episodes += 1;
        summary.frames += rec.length;
        on_episode();
    }
    let meta = out.join("meta");
    create_dir_durably(&meta)?;
    write_atomic(
        &meta.join("tasks.jsonl"),
        &jsonl(
            ds.tasks
                .iter()
                .enumerate()
                .map(|(i, t)| json!({"task_index": i, "task": t})),
        ),
    )?;
    write_atomic(
        &meta.join("episodes.jsonl"),
        &jsonl(ds.episodes.iter().map(
            |e| json!({"episode_index": e.episode_index, "tasks": e.tasks, "length": e.length}),
        )),
    )?;
    write_atomic(
        &meta.join("episodes_stats.jsonl"),
        &jsonl(
            ds.episodes
                .iter()
                .zip(&stats)
                .map(|(e, s)| json!({"episode_index": e.episode_index, "stats": v21_stats(s)})),
        ),
    )?;
    for rel in META_COPIED {
        let src = ds.root.join(rel);
        if src.is_file() {
            let bytes = std::fs::read(&src).map_err(|e| file_err(&src, e))?;
            write_atomic(&out.join(rel), &bytes)?;
        }
    }
    let codecs: BTreeMap<String, Codec> = written
        .into_iter()
        .filter_map(|(k, c)| c.map(|c| (k, c)))
        .collect();
    let info = serde_json::to_vec_pretty(&info_v21(ds, &codecs)).map_err(|e| file_err(out, e))?;
    write_atomic(&meta.join("info.json"), &info)?;
    Ok(summary)
}
