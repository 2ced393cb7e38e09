//! `oxemix merge`: joins the corpora that the shards of one build wrote (`oxemix build --shard
//! i/n`) into one corpus, equal to what one machine would have built. Nothing is re-encoded:
//! each episode's video packets are copied out of the shard's MP4 files, its data rows are
//! re-indexed, and the statistics are merged from the shards' histograms and pixel counts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use corpus::provenance::{Provenance, PROVENANCE_PATH};
use lerobot::format::is_default_feature;
use lerobot::LeRobotDataset;
use serde::Serialize;
use serde_json::{json, Value};

use crate::corpus::{
    add_valid_actions, corpus_manifest, dataset_summaries, io_err, write_filtered_file,
    write_quarantine_file, Assembled, BuildError, CorpusHead, CorpusManifest, DatasetRow,
    DatasetSummary, GlobalQuantiles, Shard, VideoCounts, CORPUS_MANIFEST, VALID_ACTION,
};
use lerobot::stats::{DatasetAccumulators, FeatureStats, NumericAccumulator};
use lerobot::writer::{
    video_feature, CameraStats, DatasetSpec, EncodedCamera, LeRobotWriter, WriterOptions,
};

/// What a merge did.
#[derive(Debug, Clone, Serialize)]
pub struct MergeSummary {
    pub output: String,
    pub inputs: Vec<String>,
    pub datasets: Vec<DatasetSummary>,
    pub episodes: u64,
    pub frames: u64,
    pub seconds: f64,
}

struct Input {
    root: PathBuf,
    manifest: CorpusManifest,
    shard: Shard,
}

fn read_corpus(root: &Path) -> Result<Input, BuildError> {
    let path = root.join(CORPUS_MANIFEST);
    let manifest = CorpusManifest::read(root)?;
    // Every name is joined onto the output and the inputs below: refuse any that is not a plain
    // directory entry before anything is written.
    crate::corpus::listed_datasets(root, &manifest)?;
    let shard = match &manifest.shard {
        Some(s) => serde_json::from_value(s.clone())
            .map_err(|e| io_err(&path, format!("'shard' is malformed: {e}")))?,
        None => Shard::WHOLE,
    };
    Ok(Input {
        root: root.to_path_buf(),
        manifest,
        shard,
    })
}

/// The writer's spec for a dataset as its `info.json` declares it.
fn spec_of(ds: &LeRobotDataset) -> DatasetSpec {
    let features = ds
        .features
        .iter()
        .filter(|f| !is_default_feature(&f.key))
        .map(|f| {
            if f.is_video() {
                let side = |d: usize| f.shape.get(d).map_or(0, |&v| u32::try_from(v).unwrap_or(0));
                let mut v = video_feature(&f.key, side(0), side(1));
                v.names = f.names.clone();
                v
            } else {
                let mut f = f.clone();
                f.info = None;
                f
            }
        })
        .collect();
    DatasetSpec {
        fps: ds.fps(),
        robot_type: ds.info.robot_type.clone(),
        features,
    }
}

/// The writer settings a shard's dataset was written with, as its `info.json` records them:
/// the file sizes and chunking, and each camera's encoding (`video.crf`, `video.g`, ...). The
/// merged dataset is written with the same: packets are copied, never re-encoded.
fn settings_of(ds: &LeRobotDataset) -> (WriterOptions, Value) {
    let defaults = WriterOptions::default();
    let options = WriterOptions {
        data_files_size_in_mb: ds
            .info
            .data_files_size_in_mb
            .unwrap_or(defaults.data_files_size_in_mb),
        video_files_size_in_mb: ds
            .info
            .video_files_size_in_mb
            .unwrap_or(defaults.video_files_size_in_mb),
        chunks_size: ds.info.chunks_size,
        // As every corpus dataset's (the corpus build's assemble step).
        aligned_files: true,
        ..defaults
    };
    let cameras: serde_json::Map<String, Value> = ds
        .features
        .iter()
        .filter(|f| f.is_video())
        .map(|f| (f.key.clone(), f.info.clone().unwrap_or(Value::Null)))
        .collect();
    let recorded = json!({
        "chunks_size": options.chunks_size,
        "data_files_size_in_mb": options.data_files_size_in_mb,
        "video_files_size_in_mb": options.video_files_size_in_mb,
        "cameras": cameras,
    });
    (options, recorded)
}

/// The file settings of `b` that differ from those of `a` (as `key a vs b`), and with `cameras`
/// the camera settings too, every key of either side.
fn settings_differences(a: &Value, b: &Value, cameras: bool) -> Vec<String> {
    let mut out = Vec::new();
    for key in [
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
    ] {
        if a[key] != b[key] {
            out.push(format!("{key} {} vs {}", a[key], b[key]));
        }
    }
    if !cameras {
        return out;
    }
    let empty = serde_json::Map::new();
    let keys = |v: &Value| -> std::collections::BTreeSet<String> {
        v.as_object().unwrap_or(&empty).keys().cloned().collect()
    };
    let (ca, cb) = (&a["cameras"], &b["cameras"]);
    for camera in keys(ca).union(&keys(cb)) {
        let (ia, ib) = (&ca[camera], &cb[camera]);
        if ia.is_null() || ib.is_null() {
            out.push(format!("camera {camera} only on one side"));
            continue;
        }
        for k in keys(ia).union(&keys(ib)) {
            if ia[k] != ib[k] {
                out.push(format!("{camera} {k} {} vs {}", ia[k], ib[k]));
            }
        }
    }
    out
}

fn merge_dataset(
    name: &str,
    inputs: &[Input],
    out: &Path,
    bar: &super::progress::Stage,
) -> Result<Assembled, BuildError> {
    let root = out.join(name);
    let mut writer: Option<LeRobotWriter> = None;
    let mut quarantine: Vec<corpus::lists::ListedEpisode> = Vec::new();
    let mut quarantined = 0u64;
    let mut filtered_list: Vec<corpus::lists::ListedEpisode> = Vec::new();
    let mut filtered: BTreeMap<String, u64> = BTreeMap::new();
    let mut video = VideoCounts::default();
    let mut provenance: Option<Provenance> = None;
    // The first shard's writer settings and where they were read: the others share its file
    // settings. Camera settings are compared between shards of the same kind: those that copied
    // some source video declare the source's encoding (as a one-machine build that copies any
    // does), those that encoded every episode declare the build's encoder.
    let mut settings: Option<(Value, PathBuf)> = None;
    let mut cameras_of: [Option<(Value, PathBuf)>; 2] = [None, None];
    let mut cameras_copied = false;
    let mut valid = NumericAccumulator::default();
    for input in inputs {
        let entry = input
            .manifest
            .datasets
            .iter()
            .find(|d| d.name == name)
            .ok_or_else(|| {
                io_err(
                    &input.root.join(CORPUS_MANIFEST),
                    format!("no dataset '{name}'"),
                )
            })?;
        quarantined = quarantined.saturating_add(entry.quarantined);
        for (reason, n) in &entry.filtered {
            let total = filtered.entry(reason.clone()).or_default();
            *total = total.saturating_add(*n);
        }
        let counts = entry.video;
        video += counts;
        let copied = counts.copied > 0;
        let src = input.root.join(name);
        if !src.join("meta/info.json").is_file() {
            if entry.episodes > 0 {
                return Err(io_err(
                    &src,
                    "the corpus lists episodes here but the dataset is missing",
                ));
            }
            continue;
        }
        let ds = LeRobotDataset::open(&src)?;
        let spec = spec_of(&ds);
        let (options, recorded) = settings_of(&ds);
        let same_kind = &mut cameras_of[usize::from(copied)];
        for (first, cameras) in [(&mut settings, false), (same_kind, true)] {
            match first {
                None => *first = Some((recorded.clone(), src.clone())),
                Some((first, first_src)) => {
                    let differ = settings_differences(first, &recorded, cameras);
                    if !differ.is_empty() {
                        return Err(io_err(
                            &src.join("meta/info.json"),
                            format!(
                                "was written with other settings than {}: {}; build every shard with the same",
                                first_src.join("meta/info.json").display(),
                                differ.join(", ")
                            ),
                        ));
                    }
                }
            }
        }
        if writer.is_none() {
            writer = Some(LeRobotWriter::create(&root, spec.clone(), options)?);
        }
        // The shard declares how its cameras were encoded; so does the merged dataset, the
        // source's encoding once any shard copied it.
        if let Some(w) = writer.as_mut().filter(|_| !cameras_copied) {
            for f in ds.features.iter().filter(|f| f.is_video()) {
                if let Some(info) = &f.info {
                    w.set_video_encoding(&f.key, info);
                }
            }
            cameras_copied = copied;
        }
        if provenance.is_none() && src.join(PROVENANCE_PATH).is_file() {
            provenance = Some(Provenance::read(&src)?);
        }
        let w = writer.as_mut().expect("created above");
        if w.spec() != &spec {
            return Err(io_err(
                &src.join("meta/info.json"),
                format!(
                    "its features differ from those of {name} in {}",
                    inputs[0].root.display()
                ),
            ));
        }
        let acc = DatasetAccumulators::load(&src).map_err(|e| io_err(&src, e))?;
        let cameras: Vec<_> = ds.features.iter().filter(|f| f.is_video()).collect();
        let episode_stats = lerobot::episode_stats::read_episode_stats(&ds)?;
        let mut cam_stats = Vec::new();
        for f in &cameras {
            let counts = acc
                .cameras
                .get(&f.key)
                .ok_or_else(|| io_err(&src, format!("no pixel counts for '{}'", f.key)))?;
            w.add_camera_totals(&f.key, counts)?;
            let s: Vec<FeatureStats> = episode_stats
                .iter()
                .zip(&ds.episodes)
                .map(|(stats, rec)| {
                    stats
                        .get(&f.key)
                        .filter(|s| s.quantiles.len() == lerobot::stats::QUANTILES.len())
                        .cloned()
                        .ok_or_else(|| {
                            io_err(
                                &src.join("meta/episodes"),
                                format!(
                                    "episode {}: no statistics (with quantiles) for camera '{}'",
                                    rec.episode_index, f.key
                                ),
                            )
                        })
                })
                .collect::<Result<_, _>>()?;
            cam_stats.push(s);
        }
        let fps = ds.fps().as_f64();
        for (i, rec) in ds.episodes.iter().enumerate() {
            bar.inc(1);
            let ep = ds.read_episode_data(i)?;
            let mut encoded = Vec::new();
            for (c, f) in cameras.iter().enumerate() {
                let span = rec
                    .videos
                    .get(&f.key)
                    .ok_or_else(|| io_err(&src, format!("episode {i} has no '{}' video", f.key)))?;
                let codec = f
                    .info
                    .as_ref()
                    .and_then(|v| v["video.codec"].as_str())
                    .and_then(|c| c.parse::<video::Codec>().ok())
                    .ok_or_else(|| {
                        io_err(&src, format!("'{}' declares no known video.codec", f.key))
                    })?;
                let dim = |d: usize| -> Result<u32, BuildError> {
                    f.shape
                        .get(d)
                        .and_then(|&v| u32::try_from(v).ok())
                        .ok_or_else(|| {
                            io_err(
                                &src.join("meta/info.json"),
                                format!(
                                    "'{}' has shape {:?}, not [height, width, 3]",
                                    f.key, f.shape
                                ),
                            )
                        })
                };
                encoded.push(EncodedCamera {
                    key: f.key.clone(),
                    piece: video::Piece {
                        path: span.path.clone(),
                        from_frame: (span.from_timestamp * fps).round() as u64,
                        frames: rec.length,
                    },
                    codec,
                    height: dim(0)?,
                    width: dim(1)?,
                    stats: CameraStats::Episode(cam_stats[c][i].clone()),
                });
            }
            add_valid_actions(&mut valid, &ep);
            w.append_episode(&ep, &encoded)?;
        }
        quarantine.extend(corpus::lists::read_quarantine(&src)?);
        filtered_list.extend(corpus::lists::read_filtered(&src)?);
    }
    let Some(mut w) = writer else {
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
    // The first shard's provenance, with the whole dataset's video counts.
    if let Some(mut p) = provenance {
        p.video = Some(video);
        w.set_provenance(p.to_value());
    }
    w.set_derived_meta(corpus::gr00t::derived_meta);
    w.set_extra_accumulator(VALID_ACTION, valid.clone());
    let info = w.finish()?;
    Ok(Assembled {
        episodes: info.total_episodes,
        frames: info.total_frames,
        quarantined,
        filtered,
        video,
        valid_action: Some(valid),
    })
}

/// Merges the shard corpora `inputs` (all shards of one build, in any order) into `out`.
/// Each dataset is written with the settings its shards were (which must agree).
pub fn merge(
    inputs: &[PathBuf],
    out: &Path,
    report: &super::progress::Report,
) -> Result<MergeSummary, BuildError> {
    let existed = out.exists();
    let merged = merge_into(inputs, out, report);
    if merged.is_err() && !existed {
        // A merge that made `out` and then failed leaves no empty directory behind.
        let _ = std::fs::remove_dir(out);
    }
    merged
}

fn merge_into(
    inputs: &[PathBuf],
    out: &Path,
    report: &super::progress::Report,
) -> Result<MergeSummary, BuildError> {
    use rayon::prelude::*;
    let start = Instant::now();
    let mut corpora = inputs
        .iter()
        .map(|p| read_corpus(p))
        .collect::<Result<Vec<_>, _>>()?;
    let first = corpora
        .first()
        .ok_or_else(|| BuildError::Plan("merge needs at least one corpus".into()))?;
    let hash = first.manifest.manifest_hash.clone();
    let count = first.shard.count;
    for c in &corpora {
        if c.manifest.manifest_hash != hash || c.manifest.mixture != first.manifest.mixture {
            return Err(io_err(
                &c.root,
                format!(
                    "was built from another mixture than {}",
                    first.root.display()
                ),
            ));
        }
        if c.shard.count != count {
            return Err(io_err(
                &c.root,
                format!(
                    "is shard {}/{}, but {} is one of {count}",
                    c.shard.index,
                    c.shard.count,
                    first.root.display()
                ),
            ));
        }
    }
    corpora.sort_by_key(|c| c.shard.index);
    for (i, c) in corpora.iter().enumerate() {
        if c.shard.index != i as u64 {
            let have: Vec<String> = corpora
                .iter()
                .map(|c| format!("{}/{}", c.shard.index, c.shard.count))
                .collect();
            return Err(BuildError::Plan(format!(
                "merge needs every shard of the build exactly once: have {}, need 0/{count} to {}/{count}",
                have.join(", "),
                count - 1
            )));
        }
    }
    if corpora.len() as u64 != count {
        return Err(BuildError::Plan(format!(
            "merge needs all {count} shards, got {}",
            corpora.len()
        )));
    }
    let lock = crate::corpus::lock_corpus(out, "this corpus (a merge)")?;
    // Empty but for the lock just taken (a killed build's work directory is not empty).
    let busy = std::fs::read_dir(out)
        .map_err(|e| io_err(out, e))?
        .filter_map(|e| e.ok())
        .any(|e| e.file_name() != ".oxemix")
        || std::fs::read_dir(out.join(".oxemix"))
            .map_err(|e| io_err(out, e))?
            .filter_map(|e| e.ok())
            .any(|e| e.file_name() != lerobot::files::LOCK_FILE);
    if busy {
        return Err(io_err(
            out,
            if out.join(CORPUS_MANIFEST).is_file() {
                "is not empty (it holds a corpus): merge into a new or empty directory"
            } else {
                "is not empty, and holds no oxemix.json: an unfinished merge (stopped by an error or a full disk) or other files; remove it (or name a new directory) and merge again"
            },
        ));
    }
    let head_json = &corpora[0].manifest;
    let rows: Vec<DatasetRow> = serde_json::to_value(&head_json.datasets)
        .and_then(serde_json::from_value)
        .map_err(|e| {
            io_err(
                &corpora[0].root.join(CORPUS_MANIFEST),
                format!("'datasets' is malformed: {e}"),
            )
        })?;
    let method: GlobalQuantiles = head_json
        .stats
        .action
        .as_ref()
        .and_then(|a| serde_json::from_value(a.quantile_method.clone()).ok())
        .unwrap_or(GlobalQuantiles::Merged);
    let head = CorpusHead {
        mixture: head_json.mixture.clone(),
        manifest: head_json.manifest.clone(),
        manifest_hash: hash,
        alpha: head_json.sampling.alpha,
        method,
        // The shards agree on it: it is part of their manifest hash.
        rotation: serde_json::from_value(head_json.rotation_difference.clone()).unwrap_or_default(),
        padding_valid: head_json.padding == "valid",
        // So do the filters (the mixture file's text is hashed).
        filters: serde_json::from_value(head_json.filters.clone()).unwrap_or_default(),
    };
    let episodes: u64 = corpora
        .iter()
        .flat_map(|c| c.manifest.datasets.iter().map(|d| d.episodes))
        // A claim of the inputs' oxemix.json, for the progress bar only: saturating.
        .fold(0u64, u64::saturating_add);
    let bar = report.stage(super::progress::Start {
        command: "merge",
        stage: "merge",
        unit: "episodes",
        total: episodes,
        done: 0,
        parts: Vec::new(),
    });
    let assembled: Vec<Assembled> = rows
        .par_iter()
        .map(|r| merge_dataset(&r.name, &corpora, out, &bar))
        .collect::<Result<_, _>>()?;
    drop(bar);
    corpus_manifest(&head, &rows, &assembled, None).write(out)?;
    lock.release()?;
    let datasets = dataset_summaries(&rows, &assembled);
    Ok(MergeSummary {
        output: out.display().to_string(),
        inputs: corpora
            .iter()
            .map(|c| c.root.display().to_string())
            .collect(),
        episodes: datasets.iter().map(|d| d.episodes).sum(),
        frames: datasets.iter().map(|d| d.frames).sum(),
        datasets,
        seconds: start.elapsed().as_secs_f64(),
    })
}
