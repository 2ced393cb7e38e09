//! Stage 2 of a build, assemble (per dataset): the parts in episode order go through the LeRobot
//! writer, which copies their video packets into the dataset's MP4 files without re-encoding.
//! The dataset directory counts as done once its `meta/info.json` exists; a half-assembled one is
//! removed and assembled again. Then the dataset's parts are deleted. An episode that does not
//! fit the features its dataset's first episode set is quarantined here.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lerobot::stats::{ChannelCounts, NumericAccumulator};
use lerobot::writer::{CameraStats, EncodedCamera, LeRobotWriter, WriterOptions};
use lerobot::{Column, Dtype, Episode, Values};
use rayon::prelude::*;
use serde_json::Value;
use sha2::{Digest, Sha256};

use super::prepare::{finished_ranges, part_dir, range_dir};
use super::progress::{Report, Start};
use super::sources::Source;
use super::{
    add_valid_actions, io_err, manifest_provenance, read_assembled, spec_for, write_filtered_file,
    write_quarantine_file, Assembled, BuildError, VideoCounts, GRIPPER_SLOTS, VALID_ACTION,
};
use crate::manifest::mapping::ACTION_NAMES;
use crate::manifest::mixture::MixtureDataset;
use crate::manifest::SourceManifest;
use corpus::lists::ListedEpisode;
use corpus::provenance::{ActionLayout, Provenance};
use corpus::space::MASK_KEY;

/// A finished part, read back.
enum Part {
    Ok {
        episode: Episode,
        cameras: Vec<EncodedCamera>,
        /// Every camera's packets are copied from the source, none encoded.
        copied: bool,
    },
    Quarantined(ListedEpisode),
    /// Left out by a filter: its line for the filtered list.
    Filtered(ListedEpisode),
}

fn read_part(dir: &Path) -> Result<Part, BuildError> {
    let pj = dir.join("part.json");
    let text = std::fs::read_to_string(&pj).map_err(|e| io_err(&pj, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| io_err(&pj, e))?;
    let bad = |what: &str| io_err(&pj, format!("{what} is malformed"));
    if v["status"] == "filtered" || v["status"] == "quarantined" {
        let listed = ListedEpisode {
            episode: v["episode"].as_u64().ok_or_else(|| bad("episode"))?,
            origin: v["origin"].as_str().unwrap_or_default().to_string(),
            reason: v["reason"]
                .as_str()
                .ok_or_else(|| bad("reason"))?
                .to_string(),
            through: v["through"].as_u64(),
        };
        return Ok(if v["status"] == "filtered" {
            Part::Filtered(listed)
        } else {
            Part::Quarantined(listed)
        });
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
    let mut copied = true;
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
        // A copied camera's frames are still in the source's video file.
        let (path, from_frame) = match &c["source"] {
            Value::Null => {
                copied = false;
                (dir.join(format!("{key}.mp4")), 0)
            }
            src => (
                PathBuf::from(src["path"].as_str().ok_or_else(|| bad("camera source"))?),
                src["from_frame"]
                    .as_u64()
                    .ok_or_else(|| bad("camera source"))?,
            ),
        };
        cameras.push(EncodedCamera {
            piece: video::Piece {
                path,
                from_frame,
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
        copied: copied && !cameras.is_empty(),
        cameras,
    })
}

/// The provenance a mapped dataset carries in `meta/oxemix.json` (the same on every shard).
fn provenance(entry: &MixtureDataset, m: &SourceManifest, source: &Source<'_>) -> Provenance {
    let manifest_sha = std::fs::read(&entry.manifest_path)
        .map(|b| format!("sha256:{:x}", Sha256::digest(&b)))
        .unwrap_or_default();
    Provenance {
        manifest_hash: Some(manifest_sha),
        state: Some(m.state.iter().map(|k| k.key.clone()).collect()),
        action: Some(ActionLayout {
            names: ACTION_NAMES.iter().map(|n| n.to_string()).collect(),
            mask: MASK_KEY.into(),
            gripper_slots: GRIPPER_SLOTS.to_vec(),
            from_poses: Some(m.slots_from_poses()),
            slots: Some(m.slot_semantics()),
        }),
        ..manifest_provenance(m, &entry.manifest_path, source.data.provenance(entry, m))
    }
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
    lerobot::files::remove_dir_within(out, &root)?;
    let m = &source.manifest;
    let mut writer: Option<LeRobotWriter> = None;
    let mut quarantine = Vec::new();
    let mut quarantined = 0u64;
    let mut filtered_list = Vec::new();
    let mut filtered: BTreeMap<String, u64> = BTreeMap::new();
    let mut video = VideoCounts::default();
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
            Part::Filtered(line) => {
                *filtered.entry(line.reason.clone()).or_default() += 1;
                filtered_list.push(line);
            }
            Part::Ok {
                episode,
                cameras,
                copied,
            } => {
                // An episode that does not fit the features its dataset's first episode set is
                // skipped, not fatal (its shapes differ from every other episode's).
                if let Some(w) = &writer {
                    if let Err(err) = w.conform(&episode, &cameras) {
                        quarantined += 1;
                        quarantine.push(ListedEpisode {
                            episode: this,
                            origin: episode.origin.clone(),
                            reason: format!(
                                "{err} (the dataset's features are those of its first episode)"
                            ),
                            through: None,
                        });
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
                    // A corpus dataset's files roll over together (GR00T-style loaders find an
                    // episode's videos by its data file's indices).
                    let options = WriterOptions {
                        aligned_files: true,
                        ..options.clone()
                    };
                    writer = Some(LeRobotWriter::create(&root, spec, options)?);
                }
                add_valid_actions(&mut valid, &episode);
                writer
                    .as_mut()
                    .expect("created above")
                    .append_episode(&episode, &cameras)?;
                if copied {
                    video.copied += 1;
                } else {
                    video.encoded += 1;
                }
            }
        }
    }
    let Some(mut writer) = writer else {
        return Ok(Assembled {
            episodes: 0,
            frames: 0,
            quarantined,
            filtered,
            video,
            valid_action: None,
        });
    };
    write_quarantine_file(&root, &quarantine)?;
    write_filtered_file(&root, &filtered_list)?;
    let mut prov = provenance(entry, m, source);
    prov.video = Some(video);
    writer.set_provenance(prov.to_value());
    // Copied cameras keep the source's declared encoder settings.
    if video.copied > 0 {
        for (role, k) in &m.cameras {
            if let Some(info) = source.data.video_info(&k.key) {
                writer.set_video_encoding(&format!("observation.images.{role}"), info);
            }
        }
    }
    writer.set_extra_accumulator(VALID_ACTION, valid.clone());
    writer.set_derived_meta(corpus::gr00t::derived_meta);
    let info = writer.finish()?;
    lerobot::files::remove_dir_within(out, &parts.join(&entry.name))?;
    Ok(Assembled {
        episodes: info.total_episodes,
        frames: info.total_frames,
        quarantined,
        filtered,
        video,
        valid_action: Some(valid),
    })
}

/// Assembles every dataset of `sources` from its parts, in parallel over datasets.
pub(super) fn assemble_all(
    sources: &[Source<'_>],
    parts: &Path,
    out: &Path,
    options: &WriterOptions,
    report: &Report,
) -> Result<Vec<Assembled>, BuildError> {
    // Stage 2: assemble each dataset from its parts, in episode order.
    let stage = report.stage(Start {
        command: "build",
        stage: "assemble",
        unit: "datasets",
        total: sources.len() as u64,
        done: 0,
        parts: Vec::new(),
    });
    sources
        .par_iter()
        .map(|src| {
            let started = std::time::Instant::now();
            let a = assemble(src, parts, out, options);
            stage.inc(1);
            tracing::info!(
                "{}: assembled in {:.1} s",
                src.entry.name,
                started.elapsed().as_secs_f64()
            );
            a
        })
        .collect::<Result<_, _>>()
        .map_err(BuildError::blame_resources)
}
