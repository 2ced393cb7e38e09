//! The corpus read as samples: what `oxemix train` and the Python package (`crates/python`)
//! both read.
//!
//! A sample is one frame of one dataset: the frames of the chosen cameras (decoded from the
//! corpus's video, at their own size or scaled to one), the 16-step action chunk from that frame
//! with its `mask.action` and a padding mask for the steps past the episode's end (LeRobot's
//! `delta_timestamps` reading: a padded step repeats the episode's last action, its
//! `action_is_pad` set), the task, both action descriptions, and the current and future V-JEPA
//! latents where the corpus has them. Actions are as stored, or normalised as the trainer
//! normalises them (per dataset, per embodiment or corpus-wide; a normalised step is valid only
//! where its slot has statistics).
//!
//! [`Corpus::open`] reads every dataset's actions, tasks and descriptions into memory and maps
//! the latents shards; frames are decoded when a sample is made, by whichever thread makes it,
//! each thread with decoders of its own (the `videos` module). [`Stream`] makes samples in a
//! seeded order (drawn by the corpus's sampling probabilities, or every frame in turn) on
//! several threads with a bounded prefetch, in the same order whatever the number of threads.

use std::path::{Path, PathBuf};

use corpus::latents::LatentsMeta;
use corpus::norm::{NormMode, Normalization, SlotStats};
use corpus::provenance::{Provenance, PROVENANCE_PATH};
use corpus::space::{ACTION_DIM, CHUNK, GRIPPER_SLOTS, INT_KEY, MASK_KEY, TEXT_KEY};
use lerobot::LeRobotDataset;

mod latents;
pub mod stream;
mod videos;

pub use latents::pool_tokens;
pub use stream::{Order, Plan, Stream};

use latents::{read_index, Shard};

pub(crate) fn err(path: &Path, reason: impl std::fmt::Display) -> String {
    format!("{}: {reason}", path.display())
}

/// Which step of a dataset's actions a chunk starts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ChunkTiming {
    /// The chunk at frame t is the stored a_t .. a_{t+15}, a_t the step from t to t+1 (the OXE
    /// convention, and every dataset's as the corpus stores it).
    #[default]
    Stored,
    /// VLAFlow's delta mode on the sources whose steps its loader takes from poses (LeRobot
    /// sources: OXE-AugE, RoboCOIN): on the slots a dataset derives from consecutive poses
    /// (`action.from_poses` in its `meta/oxemix.json`) the chunk is [0, a_t, .., a_{t+14}], one
    /// step later, its first step the pose at t minus itself.
    Vlaflow,
}

/// What a [`Corpus`] reads and how.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    pub corpus: PathBuf,
    /// The video features samples carry, in this order (every dataset must have each).
    pub cameras: Vec<String>,
    /// Frames scaled to (width, height) with swscale's area filter; `None`: each stream's size.
    pub image_size: Option<(u32, u32)>,
    /// Actions normalised with these statistics; `None`: as stored.
    pub normalization: Option<NormMode>,
    pub chunk_timing: ChunkTiming,
    /// Read the V-JEPA latents (`latents/` of every dataset, all with the same shape).
    pub latents: bool,
    /// Tokens averaged into one, counted on the encoder's tokens (1: none, 4: VLAFlow's
    /// AvgPool-k4); latents pooled at extraction count towards it.
    pub latent_pool: usize,
}

impl Options {
    /// Every frame's actions as stored, the primary camera at its own size, no latents.
    pub fn new(corpus: impl Into<PathBuf>) -> Options {
        Options {
            corpus: corpus.into(),
            cameras: vec![corpus::space::PRIMARY_CAMERA.to_string()],
            image_size: None,
            normalization: None,
            chunk_timing: ChunkTiming::Stored,
            latents: false,
            latent_pool: 1,
        }
    }
}

/// One frame a sample can be made from, and where its latents are.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef {
    /// The episode's position in its dataset (not its `episode_index`).
    pub episode: usize,
    pub frame: usize,
    /// Its latent and its future's (shard, row), when the corpus is read with latents.
    at: Option<(usize, usize)>,
    future: Option<(usize, usize)>,
}

impl FrameRef {
    /// Whether the frame has a current latent (every frame of a corpus read without them).
    pub fn has_latent(&self) -> bool {
        self.at.is_some()
    }
}

/// One episode as the loader keeps it.
pub struct Episode {
    /// Its `episode_index`.
    pub index: u64,
    pub length: usize,
    /// (length * ACTION_DIM) actions (normalised or as stored) and their 0/1 mask.
    actions: Vec<f32>,
    mask: Vec<f32>,
    tasks: Vec<String>,
    frame_tasks: Vec<u32>,
    text: Vec<String>,
    int: Vec<String>,
    /// Each camera's file and the episode's first timestamp in it, as [`Options::cameras`].
    videos: Vec<(PathBuf, f64)>,
}

impl Episode {
    /// The task of frame `f`.
    pub fn task(&self, f: usize) -> &str {
        &self.tasks[self.frame_tasks[f] as usize]
    }

    /// The descriptions of frame `f`: (`annotation.action_text`, `annotation.action_int`),
    /// empty where the dataset has none.
    pub fn descriptions(&self, f: usize) -> (&str, &str) {
        fn get(v: &[String], f: usize) -> &str {
            v.get(f).map_or("", |s| s.as_str())
        }
        (get(&self.text, f), get(&self.int, f))
    }
}

/// One dataset of the corpus as the loader keeps it.
pub struct Dataset {
    pub name: String,
    /// Its sampling probability in `oxemix.json`.
    pub probability: f64,
    pub fps: f64,
    pub episodes: Vec<Episode>,
    /// Every frame, episode by episode.
    pub frames: Vec<FrameRef>,
    shards: Vec<Shard>,
    /// The slots a chunk takes one step later ([`ChunkTiming::Vlaflow`]), each with the zero
    /// step its chunk starts with (normalised as the actions are).
    shifted: Vec<(usize, f32)>,
}

/// One camera's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// height x width x 3, row-major.
    pub rgb: Vec<u8>,
}

/// One sample: frame `frame` of episode `episode` (by position) of dataset `dataset`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The dataset's position in [`Corpus::datasets`].
    pub dataset: usize,
    pub episode: usize,
    /// The episode's `episode_index`.
    pub episode_index: u64,
    pub frame: usize,
    /// The frame's position among all the corpus's frames ([`Corpus::global`]).
    pub index: u64,
    /// `frame / fps`, the frame's time in its episode.
    pub timestamp: f64,
    pub task: String,
    /// One per camera of [`Options::cameras`], in that order.
    pub images: Vec<Image>,
    /// (CHUNK * ACTION_DIM) actions and their `mask.action` (0/1); past the episode's end the
    /// last step repeated, as LeRobot pads.
    pub actions: Vec<f32>,
    pub mask: Vec<f32>,
    /// (CHUNK) whether step k lies past the episode's end (LeRobot's `action_is_pad`). Under
    /// [`ChunkTiming::Vlaflow`] a shifted slot reads one step later, so its step at the first
    /// padded position still holds the episode's last action: the trainer's mask
    /// ([`Corpus::zero_padding`]) keeps it.
    pub is_pad: Vec<bool>,
    pub text: String,
    pub int: String,
    /// (tokens * width) values each, pooled as asked; `None` without latents (or past the
    /// episode's end, for the future).
    pub latent: Option<Vec<f32>>,
    pub latent_future: Option<Vec<f32>>,
}

/// A built corpus, ready to make samples from any number of threads.
pub struct Corpus {
    pub options: Options,
    pub datasets: Vec<Dataset>,
    /// Where each dataset's frames start among all the corpus's frames, and their total last.
    starts: Vec<u64>,
    /// (tokens, width) of the latents as samples carry them (after pooling).
    pub latent_shape: Option<(usize, usize)>,
    /// Encoder tokens averaged into one here (on top of any pooling at extraction).
    pool: usize,
    /// Every dataset's `latents/meta.json`, the first one's (they agree on shape).
    pub latents_meta: Option<LatentsMeta>,
    /// The statistics actions are normalised with (`None`: as stored).
    pub normalization: Option<Normalization>,
    /// `oxemix.json` as read.
    pub manifest: corpus::CorpusManifest,
    videos: videos::Pool,
}

impl Corpus {
    /// Opens every dataset of a corpus (see [`Options`]); with `options.latents` every dataset
    /// needs `latents/` (run `oxemix latents`), all with the same tokens and width.
    pub fn open(options: Options) -> Result<Corpus, String> {
        let norm = match options.normalization {
            Some(mode) => {
                let (manifest, path, listed) =
                    corpus::norm::datasets_with_episodes(&options.corpus)?;
                Some(Normalization::of(mode, &manifest, &path, &listed)?)
            }
            None => None,
        };
        Corpus::open_with(options, norm)
    }

    /// [`Corpus::open`] normalising with `normalization` (a run's recorded statistics, so an
    /// evaluation scales its targets as the run's training did) instead of computing it; every
    /// dataset must be in it.
    pub fn open_with(
        options: Options,
        normalization: Option<Normalization>,
    ) -> Result<Corpus, String> {
        let (manifest, manifest_path, listed) =
            corpus::norm::datasets_with_episodes(&options.corpus)?;
        if let Some(n) = &normalization {
            if let Some((name, _, _)) = listed.iter().find(|(name, _, _)| n.get(name).is_none()) {
                return Err(err(
                    &manifest_path,
                    format!("the run's normalisation has no statistics for dataset '{name}' (was the corpus rebuilt with other datasets?)"),
                ));
            }
        }
        let meta = if options.latents {
            Some(latents_meta(&options.corpus, &listed)?)
        } else {
            None
        };
        let (shape, stored, pool) = match &meta {
            Some((m, lat)) => {
                let (tokens, width, pooled) =
                    (m.tokens_per_frame as usize, m.hidden as usize, m.pool.k());
                let want = options.latent_pool.max(1);
                if !want.is_multiple_of(pooled) || !(tokens * pooled).is_multiple_of(want) {
                    return Err(err(lat, format!("the latents were pooled {pooled} at extraction ({tokens} tokens a frame); {want} encoder tokens a token were asked for: recompute them with `oxemix latents --pool none`, or pick a pooling they allow")));
                }
                let k = want / pooled;
                (Some((tokens / k, width)), Some((tokens, width)), k)
            }
            None => (None, None, 1),
        };
        let mut datasets = Vec::new();
        for (name, root, entry) in &listed {
            let stats = normalization
                .as_ref()
                .map(|n| n.get(name).expect("checked above"));
            datasets.push(open_dataset(
                &options,
                stats,
                name,
                root,
                entry.probability,
                stored,
            )?);
        }
        let mut starts = vec![0u64];
        for d in &datasets {
            starts.push(starts.last().expect("one") + d.frames.len() as u64);
        }
        Ok(Corpus {
            options,
            datasets,
            starts,
            latent_shape: shape,
            pool,
            latents_meta: meta.map(|m| m.0),
            normalization,
            manifest,
            videos: videos::Pool::default(),
        })
    }

    /// How many frames the corpus has.
    pub fn len(&self) -> u64 {
        *self.starts.last().expect("at least the zero")
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frame `i` of all the corpus's frames (dataset by dataset, as `oxemix.json` lists them,
    /// episode by episode): (dataset, frame position in it).
    pub fn global(&self, i: u64) -> Option<(usize, usize)> {
        if i >= self.len() {
            return None;
        }
        let d = self.starts.partition_point(|&s| s <= i) - 1;
        Some((d, (i - self.starts[d]) as usize))
    }

    /// The position among all frames of a dataset's frame position.
    pub fn global_index(&self, dataset: usize, position: usize) -> u64 {
        self.starts[dataset] + position as u64
    }

    /// The sample of frame position `position` of dataset `dataset` ([`Dataset::frames`]).
    pub fn sample(&self, dataset: usize, position: usize) -> Result<Sample, String> {
        let d = self.datasets.get(dataset).ok_or_else(|| {
            format!(
                "no dataset {dataset}: the corpus has {}",
                self.datasets.len()
            )
        })?;
        let fr = *d.frames.get(position).ok_or_else(|| {
            format!(
                "{} has {} frames: no frame {position}",
                d.name,
                d.frames.len()
            )
        })?;
        let ep = &d.episodes[fr.episode];
        let (actions, mask, is_pad) = chunk(d, ep, fr.frame);
        let mut images = Vec::with_capacity(ep.videos.len());
        let mut videos = self.videos.take();
        let t = fr.frame as f64 / d.fps;
        for (path, from) in &ep.videos {
            match videos.frame(path, from + t, d.fps, self.options.image_size) {
                Ok(image) => images.push(image),
                Err(e) => {
                    self.videos.put(videos);
                    return Err(format!(
                        "{e} ({} episode {} frame {})",
                        d.name, ep.index, fr.frame
                    ));
                }
            }
        }
        self.videos.put(videos);
        let (text, int) = ep.descriptions(fr.frame);
        Ok(Sample {
            dataset,
            episode: fr.episode,
            episode_index: ep.index,
            frame: fr.frame,
            index: self.global_index(dataset, position),
            timestamp: t,
            task: ep.task(fr.frame).to_string(),
            images,
            actions,
            mask,
            is_pad,
            text: text.to_string(),
            int: int.to_string(),
            latent: fr.at.map(|at| self.latent_row(d, at)),
            latent_future: fr.future.map(|at| self.latent_row(d, at)),
        })
    }

    /// Sets a sample's actions and mask to 0 on every step that reads past its episode's end
    /// (a shifted slot's one step later, [`ChunkTiming::Vlaflow`]): the chunk as the trainer
    /// learns from it, nothing but valid steps marked.
    pub fn zero_padding(&self, s: &mut Sample) {
        zero_padding(&self.datasets[s.dataset], s);
    }

    fn latent_row(&self, d: &Dataset, (s, r): (usize, usize)) -> Vec<f32> {
        let (tokens, width) = self.latent_shape.expect("latents were read");
        let raw = d.shards[s].row(r, tokens * self.pool * width);
        pool_tokens(&raw, tokens * self.pool, width, self.pool)
    }

    /// The datasets' sampling weights: their probabilities, or where none is above zero their
    /// frame counts.
    pub fn weights(&self) -> Vec<f64> {
        let p: Vec<f64> = self
            .datasets
            .iter()
            .map(|d| {
                if d.frames.is_empty() {
                    0.0
                } else {
                    d.probability.max(0.0)
                }
            })
            .collect();
        if p.iter().sum::<f64>() > 0.0 {
            p
        } else {
            self.datasets
                .iter()
                .map(|d| d.frames.len() as f64)
                .collect()
        }
    }
}

/// The chunk at frame `t`: actions, mask, padding.
fn chunk(d: &Dataset, ep: &Episode, t: usize) -> (Vec<f32>, Vec<f32>, Vec<bool>) {
    let len = ep.length;
    let mut actions = vec![0f32; CHUNK * ACTION_DIM];
    let mut mask = vec![0f32; CHUNK * ACTION_DIM];
    let mut is_pad = vec![false; CHUNK];
    for k in 0..CHUNK {
        let src = (t + k).min(len - 1) * ACTION_DIM;
        actions[k * ACTION_DIM..(k + 1) * ACTION_DIM]
            .copy_from_slice(&ep.actions[src..src + ACTION_DIM]);
        mask[k * ACTION_DIM..(k + 1) * ACTION_DIM].copy_from_slice(&ep.mask[src..src + ACTION_DIM]);
        is_pad[k] = t + k >= len;
    }
    // VLAFlow's timing: the first step is the pose minus itself, step k the stored k - 1.
    for &(slot, zero) in &d.shifted {
        for k in 0..CHUNK {
            let (value, valid) = match k {
                0 => (zero, 1.0),
                _ => {
                    let src = (t + k - 1).min(len - 1) * ACTION_DIM + slot;
                    (ep.actions[src], ep.mask[src])
                }
            };
            actions[k * ACTION_DIM + slot] = value;
            mask[k * ACTION_DIM + slot] = valid;
        }
    }
    (actions, mask, is_pad)
}

/// [`Corpus::zero_padding`] on a sample of `d`.
fn zero_padding(d: &Dataset, s: &mut Sample) {
    let len = d.episodes[s.episode].length;
    for k in 0..CHUNK {
        for slot in 0..ACTION_DIM {
            let shifted = d.shifted.iter().any(|&(x, _)| x == slot);
            let past = if shifted {
                k >= 1 && s.frame + k > len
            } else {
                s.frame + k >= len
            };
            if past {
                s.actions[k * ACTION_DIM + slot] = 0.0;
                s.mask[k * ACTION_DIM + slot] = 0.0;
            }
        }
    }
}

/// Every dataset's `latents/meta.json` agreeing on shape and making: the first one, and its path.
fn latents_meta(
    corpus: &Path,
    listed: &[(String, PathBuf, corpus::DatasetEntry)],
) -> Result<(LatentsMeta, PathBuf), String> {
    let mut first: Option<(LatentsMeta, PathBuf)> = None;
    let mut missing = Vec::new();
    for (name, root, _) in listed {
        let path = root.join("latents/meta.json");
        if !path.is_file() {
            missing.push(name.clone());
            continue;
        }
        let meta = LatentsMeta::read(&path).map_err(|e| e.to_string())?;
        match &first {
            Some((m, at)) => {
                let shape = |m: &LatentsMeta| (m.tokens_per_frame, m.hidden, m.pool.k());
                if shape(m) != shape(&meta) {
                    let (t, w, p) = shape(&meta);
                    let (t0, w0, p0) = shape(m);
                    return Err(err(
                        &path,
                        format!("latents are ({t}, {w}) a frame pooled {p} but {} has ({t0}, {w0}) pooled {p0}: compute all with the same model and pooling", at.display()),
                    ));
                }
                let made = |m: &LatentsMeta| (m.weights_hash.clone(), m.view.clone(), m.offset);
                if made(m) != made(&meta) {
                    let say = |m: &LatentsMeta| {
                        format!(
                            "weights {}, camera {}, offset {}",
                            m.weights_hash, m.view, m.offset
                        )
                    };
                    return Err(err(
                        &path,
                        format!("latents made with {} but {} with {}: compute all with the same encoder, camera and offset", say(&meta), at.display(), say(m)),
                    ));
                }
            }
            None => first = Some((meta, path)),
        }
    }
    if !missing.is_empty() {
        return Err(err(
            corpus,
            format!(
                "no latents for {} (run `oxemix latents --corpus {}` first)",
                missing.join(", "),
                corpus.display()
            ),
        ));
    }
    first.ok_or_else(|| err(corpus, "the corpus has no datasets"))
}

/// The slots [`ChunkTiming::Vlaflow`] shifts in one dataset, from its `meta/oxemix.json`: those
/// it derives from consecutive poses (`action.from_poses`), where the source is a LeRobot
/// dataset (VLAFlow's loader takes those steps itself; an RLDS source's, Bridge's, it reads as
/// its port stores them); each with its zero step (normalised, where the slot has statistics).
fn shifted_slots(root: &Path, norm: Option<&SlotStats>) -> Result<Vec<(usize, f32)>, String> {
    let meta = Provenance::read(root).map_err(|e| e.to_string())?;
    let path = root.join(PROVENANCE_PATH);
    if meta.source["format"] != "lerobot" {
        return Ok(Vec::new());
    }
    let slots = meta.action.and_then(|a| a.from_poses).ok_or_else(|| {
        err(
            &path,
            "no action.from_poses (written before oxemix recorded it; rebuild the corpus for --chunk-timing vlaflow)",
        )
    })?;
    let mut out = Vec::new();
    for slot in slots {
        if slot >= ACTION_DIM {
            return Err(err(
                &path,
                format!("action.from_poses: {slot} is not a slot 0..13"),
            ));
        }
        if GRIPPER_SLOTS.contains(&slot) {
            continue;
        }
        match norm {
            Some(n) if n.has(slot) => out.push((slot, n.normalize(slot, 0.0) as f32)),
            Some(_) => {}
            None => out.push((slot, 0.0)),
        }
    }
    Ok(out)
}

fn open_dataset(
    o: &Options,
    norm: Option<&SlotStats>,
    name: &str,
    root: &Path,
    probability: f64,
    latent: Option<(usize, usize)>,
) -> Result<Dataset, String> {
    let ds = LeRobotDataset::open(root).map_err(|e| e.to_string())?;
    let lat = root.join("latents");
    let mut shards = Vec::new();
    let index = match latent {
        Some((tokens, width)) => {
            loop {
                let p = lat.join(format!("shard-{:05}.safetensors", shards.len()));
                if !p.is_file() {
                    break;
                }
                shards.push(Shard::open(&p, tokens, width)?);
            }
            Some(read_index(&lat.join("index.parquet"))?)
        }
        None => None,
    };
    let shifted = match o.chunk_timing {
        ChunkTiming::Stored => Vec::new(),
        ChunkTiming::Vlaflow => shifted_slots(root, norm)?,
    };
    let mut episodes = Vec::with_capacity(ds.episodes.len());
    let mut frames = Vec::new();
    for (e, rec) in ds.episodes.iter().enumerate() {
        let mut videos = Vec::with_capacity(o.cameras.len());
        for camera in &o.cameras {
            let span = rec.videos.get(camera).ok_or_else(|| {
                let has: Vec<&str> = rec.videos.keys().map(String::as_str).collect();
                err(
                    &root.join("meta/info.json"),
                    format!(
                        "no video feature '{camera}' (episode {}; it has {})",
                        rec.episode_index,
                        if has.is_empty() {
                            "none".to_string()
                        } else {
                            has.join(", ")
                        }
                    ),
                )
            })?;
            videos.push((span.path.clone(), span.from_timestamp));
        }
        let ep = ds.read_episode_data(e).map_err(|e| e.to_string())?;
        // An episode without frames is kept (no frame refers to it), so episodes stay at the
        // dataset's own positions.
        let n = ep.length;
        let (actions, mask) = episode_actions(&ep, norm)?;
        let strings = |key: &str| ep.strings.get(key).cloned().unwrap_or_default();
        for f in 0..n {
            let (at, future) = match &index {
                Some(index) => match index.get(&(rec.episode_index as i64, f as i64)) {
                    Some(&(at, future)) => {
                        for (s, r) in std::iter::once(at).chain(future) {
                            if s >= shards.len() || r >= shards[s].rows {
                                return Err(err(&lat.join("index.parquet"), format!("episode {} frame {f} points at shard {s} row {r}, which does not exist", rec.episode_index)));
                            }
                        }
                        (Some(at), future)
                    }
                    None => (None, None),
                },
                None => (None, None),
            };
            frames.push(FrameRef {
                episode: episodes.len(),
                frame: f,
                at,
                future,
            });
        }
        episodes.push(Episode {
            index: rec.episode_index,
            length: n,
            actions,
            mask,
            tasks: ep.tasks.clone(),
            frame_tasks: ep.frame_tasks.clone(),
            text: strings(TEXT_KEY),
            int: strings(INT_KEY),
            videos,
        });
    }
    Ok(Dataset {
        name: name.to_string(),
        probability,
        fps: ds.fps().as_f64(),
        episodes,
        frames,
        shards,
        shifted,
    })
}

/// An episode's (length * ACTION_DIM) actions and mask: as stored (`action`, `mask.action`), or
/// normalised with `norm`, a step valid where `mask.action` is 1, the value finite and its slot
/// has statistics (0 elsewhere).
fn episode_actions(
    ep: &lerobot::Episode,
    norm: Option<&SlotStats>,
) -> Result<(Vec<f32>, Vec<f32>), String> {
    let n = ep.length * ACTION_DIM;
    match norm {
        Some(norm) => {
            let (mut actions, mut mask) = (vec![0f32; n], vec![0f32; n]);
            corpus::norm::each_valid_action(ep, norm, |i, a| {
                mask[i] = 1.0;
                actions[i] = a as f32;
            })?;
            Ok((actions, mask))
        }
        None => {
            let col = |key: &str| {
                ep.numeric
                    .get(key)
                    .filter(|c| c.width() == ACTION_DIM)
                    .ok_or_else(|| format!("{}: no {ACTION_DIM}-wide '{key}'", ep.origin))
            };
            let (action, mask) = (col("action")?, col(MASK_KEY)?);
            Ok((
                (0..n).map(|i| action.values.get_f64(i) as f32).collect(),
                (0..n).map(|i| mask.values.get_f64(i) as f32).collect(),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dataset of one 3-frame episode whose action at frame f, slot k is 100 f + k.
    fn dataset(shifted: Vec<(usize, f32)>) -> Dataset {
        let actions = (0..3 * ACTION_DIM)
            .map(|i| (100 * (i / ACTION_DIM) + i % ACTION_DIM) as f32)
            .collect();
        Dataset {
            name: "d".into(),
            probability: 1.0,
            fps: 10.0,
            episodes: vec![Episode {
                index: 7,
                length: 3,
                actions,
                mask: vec![1.0; 3 * ACTION_DIM],
                tasks: vec!["t".into()],
                frame_tasks: vec![0; 3],
                text: Vec::new(),
                int: Vec::new(),
                videos: Vec::new(),
            }],
            frames: Vec::new(),
            shards: Vec::new(),
            shifted,
        }
    }

    fn at(v: &[f32], k: usize, slot: usize) -> f32 {
        v[k * ACTION_DIM + slot]
    }

    /// The sample of frame 1 of [`dataset`]'s episode, with this chunk.
    fn frame_one(actions: Vec<f32>, mask: Vec<f32>, is_pad: Vec<bool>) -> Sample {
        Sample {
            dataset: 0,
            episode: 0,
            episode_index: 7,
            frame: 1,
            index: 1,
            timestamp: 0.1,
            task: "t".into(),
            images: Vec::new(),
            actions,
            mask,
            is_pad,
            text: String::new(),
            int: String::new(),
            latent: None,
            latent_future: None,
        }
    }

    #[test]
    fn a_chunk_pads_past_the_end_as_lerobot_does_and_the_trainer_sees_only_valid_steps() {
        let d = dataset(Vec::new());
        let (actions, mask, is_pad) = chunk(&d, &d.episodes[0], 1);
        assert_eq!(at(&actions, 0, 2), 102.0);
        assert_eq!(at(&actions, 1, 2), 202.0);
        // Past the end: the last step repeated, marked as padding, its mask as stored.
        assert_eq!(at(&actions, 2, 2), 202.0);
        assert_eq!(at(&actions, 15, 13), 213.0);
        assert_eq!(at(&mask, 15, 13), 1.0);
        assert_eq!(is_pad[..3], [false, false, true]);
        assert!(is_pad[2..].iter().all(|&p| p));
        let mut s = frame_one(actions, mask, is_pad);
        zero_padding(&d, &mut s);
        assert_eq!(at(&s.actions, 1, 2), 202.0);
        assert_eq!((at(&s.actions, 2, 2), at(&s.mask, 2, 2)), (0.0, 0.0));
        assert_eq!(s.mask.iter().sum::<f32>(), (2 * ACTION_DIM) as f32);
    }

    #[test]
    fn vlaflows_timing_starts_a_shifted_slot_one_step_later_with_its_zero() {
        let d = dataset(vec![(0, -0.5)]);
        let (actions, mask, _) = chunk(&d, &d.episodes[0], 1);
        assert_eq!(
            [at(&actions, 0, 0), at(&actions, 1, 0), at(&actions, 2, 0)],
            [-0.5, 100.0, 200.0]
        );
        assert_eq!(at(&actions, 0, 1), 101.0);
        let mut s = frame_one(actions, mask, vec![false; CHUNK]);
        zero_padding(&d, &mut s);
        // The shifted slot reads frame 1 + k - 1: valid one step longer than the others.
        assert_eq!(at(&s.mask, 2, 0), 1.0);
        assert_eq!(at(&s.mask, 2, 1), 0.0);
        assert_eq!((at(&s.actions, 3, 0), at(&s.mask, 3, 0)), (0.0, 0.0));
    }
}
