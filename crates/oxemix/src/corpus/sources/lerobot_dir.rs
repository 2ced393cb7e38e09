//! LeRobot sources (v2.1 or v3.0 datasets): each episode is read on its own by the worker that
//! prepares it, with that worker's own handle; the cameras' packets are copied where the
//! source's video allows, so the source tells where each camera's frames already are.

use std::cell::RefCell;
use std::collections::btree_map::Entry;
use std::collections::BTreeMap;

use lerobot::LeRobotDataset;
use serde_json::{json, Value};

use super::{
    in_dataset, map_with_success, Counted, EpisodeSource, Mapped, Read, Record, Source,
    SourceVideos,
};
use crate::corpus::progress::Report;
use crate::corpus::BuildError;
use crate::manifest::filter::{success_of, verdict};
use crate::manifest::lerobot_source;
use crate::manifest::mapping::map_episode;
use crate::manifest::mixture::MixtureDataset;
use crate::manifest::SourceManifest;

thread_local! {
    /// Each worker's open LeRobot datasets (a handle keeps its video files open and is not
    /// shareable between threads), by (build, source index).
    static HANDLES: RefCell<BTreeMap<(u64, usize), LeRobotDataset>> =
        const { RefCell::new(BTreeMap::new()) };
}

/// A LeRobot dataset, opened (its metadata; the workers open their own handles).
struct LeRobotDir {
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
}

pub(super) fn open(
    entry: &MixtureDataset,
    generation: u64,
    report: &Report,
) -> Result<(Box<dyn EpisodeSource>, SourceManifest), BuildError> {
    let ds = LeRobotDataset::open(&entry.data)?;
    let manifest = entry
        .manifest
        .fit(
            &lerobot_source::leaves(&ds),
            &lerobot_source::column_names(&ds.features),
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
    for note in &ds.shape_notes {
        report.notice(&format!("{}: {note}", entry.data.display()));
    }
    let dir = LeRobotDir {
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
    Ok((Box::new(dir), manifest))
}

impl EpisodeSource for LeRobotDir {
    fn format(&self) -> &'static str {
        "lerobot"
    }

    fn episodes(&self) -> u64 {
        self.lengths.len() as u64
    }

    fn read(
        &self,
        src: &Source<'_>,
        s: usize,
        e: u64,
        _record: Option<Record>,
    ) -> Result<Read, BuildError> {
        let origin = format!("{} episode {e}", src.entry.source);
        Ok(match read_lerobot(src, self.generation, s, e)? {
            Ok((mapped, videos)) => Read {
                origin,
                mapped: Ok(mapped),
                videos: Some(videos),
            },
            Err(reason) => Read {
                origin,
                mapped: Err(reason),
                videos: None,
            },
        })
    }

    fn count(&self, src: &Source<'_>, _count: bool) -> Result<Option<Counted>, BuildError> {
        let (from, to) = src.range;
        let drop_first = src.entry.manifest.drop_first as u64;
        Ok(Some(Counted {
            episodes: to - from,
            frames: self.lengths[from as usize..to as usize]
                .iter()
                .map(|n| n.saturating_sub(drop_first))
                .sum(),
            filtered: BTreeMap::new(),
        }))
    }

    fn provenance(&self, entry: &MixtureDataset, _manifest: &SourceManifest) -> Value {
        json!({"format": "lerobot",
            "path": entry.source, "name": self.name, "version": self.version,
            "notes": self.notes})
    }

    fn state_names(&self, manifest: &SourceManifest) -> Option<Vec<String>> {
        lerobot_source::state_names(&self.features, manifest)
    }

    fn video_info(&self, key: &str) -> Option<&Value> {
        self.features
            .iter()
            .find(|f| f.key == key)
            .and_then(|f| f.info.as_ref())
    }
}

/// Episode `e` of a LeRobot source mapped without its cameras, if the mixture's filters leave
/// it out: decided on the data alone, so a left-out episode's video is never decoded (nor, for a
/// remote source, downloaded). `None` when it is kept, or when its data cannot be read or
/// mapped (the full read then says why).
fn filtered_on_data(src: &Source<'_>, generation: u64, s: usize, e: u64) -> Option<Mapped> {
    if !src.filters.any() {
        return None;
    }
    let data = HANDLES.with(|cell| {
        let mut handles = cell.borrow_mut();
        handles.retain(|(g, _), _| *g == generation);
        if let Entry::Vacant(v) = handles.entry((generation, s)) {
            v.insert(LeRobotDataset::open(&src.entry.data).ok()?);
        }
        handles[&(generation, s)]
            .read_episode_with(e as usize, |_| false)
            .ok()
    })?;
    let (input, _) = lerobot_source::mapper_input(data, &src.entry.data, e as usize);
    let mut manifest = src.manifest.clone();
    manifest.cameras.clear();
    let success = match &manifest.success {
        Some(rule) => Some(success_of(rule, &input).ok()?),
        None => None,
    };
    let ep = map_episode(&manifest, &input, &BTreeMap::new()).ok()?;
    verdict(&src.filters, success, &ep).map(|_| (ep, success))
}

/// Episode `e` of LeRobot source `s`, read with this worker's own handle and mapped, or why the data could not be (`Ok(Err)`); an error
/// of the machine's (a full disk, no memory, too many open files) is `Err`: it stops the build.
fn read_lerobot(
    src: &Source<'_>,
    generation: u64,
    s: usize,
    e: u64,
) -> Result<Result<(Mapped, SourceVideos), String>, BuildError> {
    if let Some(left_out) = filtered_on_data(src, generation, s, e) {
        return Ok(Ok((left_out, SourceVideos::new())));
    }
    let read = HANDLES.with(|cell| {
        let mut handles = cell.borrow_mut();
        handles.retain(|(g, _), _| *g == generation);
        if let Entry::Vacant(v) = handles.entry((generation, s)) {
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
    let (input, decoded) = lerobot_source::mapper_input(read, &src.entry.data, e as usize);
    Ok(map_with_success(src, &input, &decoded).map(|m| (m, videos)))
}
