//! `oxemix convert`: any LeRobot v2.1 or v3.0 dataset to a fresh LeRobot v3.0 dataset, written by
//! oxemix's writer (lerobot's statistics recomputed): AV1 or H.264 video copied packet for packet
//! where it can be, as `oxemix build` does, other cameras encoded.
//!
//! This is the LeRobot-to-LeRobot path of the pipeline on its own: v2.1 datasets (RoboCOIN,
//! older hub datasets) come out loadable by lerobot 0.6, and `image` features come out as video.

use std::path::Path;
use std::time::Instant;

use lerobot::format::is_default_feature;
use lerobot::{LeRobotDataset, ReadError};
use serde::Serialize;

use lerobot::writer::{video_feature, DatasetSpec, LeRobotWriter, WriteError, WriterOptions};

#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// What a conversion did.
#[derive(Debug, Clone, Serialize)]
pub struct ConvertSummary {
    pub source: String,
    pub source_version: String,
    pub output: String,
    pub episodes: u64,
    pub frames: u64,
    /// Episodes whose video was copied from the source, and encoded.
    pub video: super::VideoCounts,
    /// With `--skip-bad`, the episodes left out, each with its file and reason.
    pub skipped: Vec<Skipped>,
    pub seconds: f64,
    pub frames_per_second: f64,
}

/// Where episode `i`'s cameras are in `ds`'s own video files, with the codecs `ds` declares.
fn source_videos(
    ds: &LeRobotDataset,
    i: usize,
) -> std::collections::BTreeMap<String, lerobot::writer::SourceVideo> {
    let fps = ds.fps().as_f64();
    let Some(rec) = ds.episodes.get(i) else {
        return Default::default();
    };
    rec.videos
        .iter()
        .map(|(key, span)| {
            let codec = ds
                .features
                .iter()
                .find(|f| &f.key == key)
                .and_then(|f| f.info.as_ref())
                .and_then(|info| info["video.codec"].as_str())
                .and_then(|c| c.parse().ok());
            (
                key.clone(),
                lerobot::writer::SourceVideo {
                    path: span.path.clone(),
                    from_frame: (span.from_timestamp * fps).round() as u64,
                    codec,
                },
            )
        })
        .collect()
}

/// The output spec for a source dataset: its features as declared (names kept), cameras as
/// video with the channel-axis names lerobot needs, sized from the first episode's frames (or,
/// where it has none of a camera, from the shape info.json declares; an error where that has no
/// height and width either).
pub fn spec_for(src: &LeRobotDataset, first: &lerobot::Episode) -> Result<DatasetSpec, ReadError> {
    let mut features = Vec::new();
    for f in &src.features {
        if is_default_feature(&f.key) {
            continue;
        }
        if f.is_visual() {
            let declared = match f.shape[..] {
                [h, w, ..] => u32::try_from(h).ok().zip(u32::try_from(w).ok()),
                _ => None,
            };
            let Some((h, w)) = first
                .images
                .get(&f.key)
                .map(|c| (c.height, c.width))
                .or(declared)
            else {
                return Err(ReadError {
                    path: src.root.join("meta/info.json"),
                    reason: format!(
                        "features.{}: shape {:?} gives no height and width, and episode 0 has no frames of it to take them from",
                        f.key, f.shape
                    ),
                    errno: None,
                });
            };
            // As encoded: odd sides made even.
            let (w, h) = video::encoded_size(w, h);
            features.push(video_feature(&f.key, h, w));
        } else {
            let mut f = f.clone();
            f.info = None;
            if f.is_string() {
                f.dtype = "string".into();
            }
            features.push(f);
        }
    }
    Ok(DatasetSpec {
        fps: src.fps(),
        robot_type: src.info.robot_type.clone(),
        features,
    })
}

/// Converts `src` into a new dataset at `out`; `on_episode` is called after each episode with
/// (episodes done, frames in the episode). With `reencode` every camera is encoded, none copied.
/// With `skip_bad`, an episode that cannot be read (its video file missing or short, fewer or
/// more rows than declared, an unreadable data file) is left out and listed with its reason, as
/// a partial download needs; a failure of the machine (a full disk, no memory) or of the output
/// still stops the conversion.
pub fn convert(
    src: &Path,
    out: &Path,
    options: WriterOptions,
    max_episodes: Option<usize>,
    reencode: bool,
    skip_bad: bool,
    mut on_episode: impl FnMut(usize, u64),
) -> Result<ConvertSummary, ConvertError> {
    let start = Instant::now();
    let ds = LeRobotDataset::open(src)?;
    let n = max_episodes.unwrap_or(usize::MAX).min(ds.num_episodes());
    if n == 0 {
        return Err(ReadError {
            path: src.to_path_buf(),
            reason: "the dataset has no episodes".into(),
            errno: None,
        }
        .into());
    }
    let mut skipped = Vec::new();
    // An episode's read, or its reason for being skipped; Err stops the conversion.
    let mut read = |i: usize| -> Result<Option<lerobot::Episode>, ConvertError> {
        match ds.read_episode(i) {
            Ok(ep) => Ok(Some(ep)),
            Err(e) if skip_bad && !e.errno.is_some_and(lerobot::files::is_resource_errno) => {
                skipped.push(Skipped {
                    episode: format!("episode {i}"),
                    reason: e.to_string(),
                });
                Ok(None)
            }
            Err(e) => Err(e.into()),
        }
    };
    // The output's features are those of the first episode that reads.
    let mut first = None;
    let mut next = 0;
    while next < n && first.is_none() {
        first = read(next)?;
        next += 1;
    }
    let Some(first) = first else {
        return Err(ReadError {
            path: src.to_path_buf(),
            reason: format!("none of the {n} episodes could be read (--skip-bad skipped them all)"),
            errno: None,
        }
        .into());
    };
    let first_index = next - 1;
    let mut writer = LeRobotWriter::create(out, spec_for(&ds, &first)?, options)?;
    let mut frames = 0;
    let mut video = super::VideoCounts::default();
    let mut write = |writer: &mut LeRobotWriter, i: usize, ep: &lerobot::Episode| {
        let (w, copied) = if reencode {
            (writer.write_episode(ep)?, false)
        } else {
            writer.write_episode_from(ep, &source_videos(&ds, i))?
        };
        if copied {
            video.copied += 1;
        } else {
            video.encoded += 1;
        }
        frames += w.frames;
        on_episode(i + 1, w.frames);
        Ok::<_, ConvertError>(())
    };
    write(&mut writer, first_index, &first)?;
    drop(first);
    for i in next..n {
        if let Some(ep) = read(i)? {
            write(&mut writer, i, &ep)?;
        }
    }
    // Copied cameras keep the source's declared encoder settings.
    if video.copied > 0 {
        for f in ds.features.iter().filter(|f| f.is_video()) {
            if let Some(info) = &f.info {
                writer.set_video_encoding(&f.key, info);
            }
        }
    }
    writer.finish()?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(ConvertSummary {
        source: src.display().to_string(),
        source_version: ds.info.codebase_version.clone(),
        output: out.display().to_string(),
        episodes: (n - skipped.len()) as u64,
        frames,
        video,
        skipped,
        seconds,
        frames_per_second: frames as f64 / seconds.max(1e-9),
    })
}

/// An episode that was skipped, and why.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub episode: String,
    pub reason: String,
}

/// What an RLDS conversion did.
#[derive(Debug, Clone, Serialize)]
pub struct RldsConvertSummary {
    pub source: String,
    pub manifest: String,
    pub output: String,
    pub episodes: u64,
    pub frames: u64,
    pub skipped: Vec<Skipped>,
    pub seconds: f64,
    pub frames_per_second: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum RldsConvertError {
    #[error(transparent)]
    Rlds(#[from] ingest::rlds::RldsError),
    #[error(transparent)]
    Manifest(#[from] crate::manifest::ManifestError),
    #[error(transparent)]
    Map(#[from] crate::manifest::mapping::MapError),
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Converts an RLDS split into a LeRobot v3.0 dataset through a source manifest: shards in
/// order, episodes in order, one at a time. With `skip_bad`, an episode that fails to read or
/// map is listed in the summary and left out; otherwise the first one stops the conversion.
pub fn convert_rlds(
    src: &Path,
    manifest: &Path,
    out: &Path,
    options: WriterOptions,
    max_episodes: Option<usize>,
    skip_bad: bool,
    mut on_episode: impl FnMut(usize, u64),
) -> Result<RldsConvertSummary, RldsConvertError> {
    use crate::manifest::mapping::{map_rlds_episode, ACTION_NAMES};
    use crate::manifest::SourceManifest;
    let start = Instant::now();
    let ds = ingest::rlds::RldsDataset::open(src)?;
    let m = SourceManifest::load(manifest)?.fit(&ds.leaves, &Default::default())?;
    let limit = max_episodes.unwrap_or(usize::MAX);
    let mut writer: Option<LeRobotWriter> = None;
    let (mut episodes, mut frames) = (0usize, 0u64);
    let mut skipped = Vec::new();
    'shards: for shard in ds.shards("train")? {
        for rec in ds.read_shard(&shard)? {
            if episodes >= limit {
                break 'shards;
            }
            let mapped = rec
                .map_err(RldsConvertError::from)
                .and_then(|ep| map_rlds_episode(&m, &ep).map_err(RldsConvertError::from));
            let ep = match mapped {
                Ok(ep) => ep,
                Err(e) if skip_bad => {
                    skipped.push(Skipped {
                        episode: format!("{} #{}", shard.display(), episodes + skipped.len()),
                        reason: e.to_string(),
                    });
                    continue;
                }
                Err(e) => return Err(e),
            };
            if writer.is_none() {
                let mut spec = DatasetSpec::from_episode(&ep, m.fps, m.robot_type.clone());
                spec.set_names("action", serde_json::json!(ACTION_NAMES));
                spec.set_names("mask.action", serde_json::json!(ACTION_NAMES));
                if let Some(names) = &m.state_names {
                    spec.set_names("observation.state", serde_json::json!(names));
                }
                writer = Some(LeRobotWriter::create(out, spec, options.clone())?);
            }
            let w = writer.as_mut().expect("created above").write_episode(&ep)?;
            episodes += 1;
            frames += w.frames;
            on_episode(episodes, w.frames);
        }
    }
    let Some(mut writer) = writer else {
        return Err(ingest::rlds::RldsError {
            path: src.to_path_buf(),
            offset: None,
            episode: None,
            reason: "no episode could be converted".into(),
            recoverable: false,
        }
        .into());
    };
    let provenance = corpus::provenance::Provenance {
        skipped: Some(serde_json::json!(skipped)),
        ..super::manifest_provenance(
            &m,
            manifest,
            serde_json::json!({"format": "rlds", "path": src.display().to_string(),
                "name": ds.info.name, "version": ds.info.version}),
        )
    };
    writer.set_provenance(provenance.to_value());
    writer.finish()?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(RldsConvertSummary {
        source: src.display().to_string(),
        manifest: manifest.display().to_string(),
        output: out.display().to_string(),
        episodes: episodes as u64,
        frames,
        skipped,
        seconds,
        frames_per_second: frames as f64 / seconds.max(1e-9),
    })
}
