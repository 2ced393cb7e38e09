//! What the trainer reads: samples from a built corpus (or any other [`Source`]) and the
//! batches made of them.
//!
//! A corpus sample is one frame of one dataset: its task, the frame of the dataset's primary
//! camera (`observation.images.primary`) decoded from the corpus's video and scaled to the
//! model's square image size, the next 16 actions normalised with the statistics of their
//! dataset ([`Normalization`]; steps past the episode's end masked) with `mask.action`, the
//! frame's action description, and, for models that read them, the current V-JEPA latent and the
//! latent `offset` frames later (from `latents/index.parquet`; none past the episode's end),
//! pooled as the paradigm wants. Datasets are drawn by the corpus's sampling probabilities
//! (`oxemix.json`), frames uniformly within a dataset (episodes in proportion to their length,
//! SPEC section 7).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::Array;
use lerobot::LeRobotDataset;
use memmap2::Mmap;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::model::{Batch, LatentSource, ModelConfig, ACTION_DIM, CHUNK};
use crate::rng::{Rng, Stream};

pub use crate::batch::{make_batch, Sample, Source};

/// Which description a language paradigm learns to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Language {
    /// `annotation.action_text` where a dataset has one (physical units), else the integers.
    Auto,
    Text,
    Int,
}

impl Language {
    /// The names [`Language::parse`] takes.
    pub const NAMES: &'static [&'static str] = &["auto", "text", "int"];

    pub fn parse(s: &str) -> Result<Language, String> {
        match s {
            "auto" => Ok(Language::Auto),
            "text" => Ok(Language::Text),
            "int" => Ok(Language::Int),
            _ => Err(format!(
                "unknown description form '{s}': use auto, text or int"
            )),
        }
    }
}

/// Which step of a dataset's actions a chunk starts with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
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

impl ChunkTiming {
    /// The names [`ChunkTiming::parse`] takes.
    pub const NAMES: &'static [&'static str] = &["stored", "vlaflow"];

    pub fn parse(s: &str) -> Result<ChunkTiming, String> {
        match s {
            "stored" => Ok(ChunkTiming::Stored),
            "vlaflow" => Ok(ChunkTiming::Vlaflow),
            _ => Err(format!("unknown chunk timing '{s}': use stored or vlaflow")),
        }
    }
}

/// How a corpus is split and read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorpusOptions {
    pub corpus: PathBuf,
    /// Fraction of each dataset's episodes held out for evaluation (at least one episode
    /// where a dataset has two or more and the fraction is above 0).
    pub holdout: f64,
    /// At most this many evaluation samples, spread evenly over the held-out frames.
    pub eval_samples: usize,
    pub language: Language,
    pub seed: u64,
    /// The side of the square frame samples carry.
    pub image_size: usize,
    /// Read the V-JEPA latents (`latents/` of every dataset): models whose expert reads them.
    pub latents: bool,
    /// Tokens averaged into one, counted on the encoder's tokens (1: none, 4: VLAFlow's
    /// AvgPool-k4); latents pooled at extraction count towards it.
    pub latent_pool: usize,
    pub normalization: NormMode,
    /// Which step a chunk starts with (VLAFlow's shift on pose-derived LeRobot sources).
    #[serde(default)]
    pub chunk_timing: ChunkTiming,
}

use corpus::latents::LatentsMeta;
pub use corpus::norm::{each_valid_action, NormMode, Normalization, SlotStats};
use corpus::provenance::{Provenance, PROVENANCE_PATH};
use corpus::space::{GRIPPER_SLOTS, INT_KEY};
pub use corpus::space::{PRIMARY_CAMERA, TEXT_KEY};

fn err(path: &Path, reason: impl std::fmt::Display) -> String {
    format!("{}: {reason}", path.display())
}

/// One latents shard, memory-mapped: rows of (tokens, width) in f32, f16 or bf16.
struct Shard {
    map: Mmap,
    start: usize,
    rows: usize,
    dtype: safetensors::Dtype,
}

impl Shard {
    fn open(path: &Path, tokens: usize, width: usize) -> Result<Shard, String> {
        let file = File::open(path).map_err(|e| err(path, e))?;
        // SAFETY: the file is only read; oxemix writes shards under latents.partial/ and renames
        // the directory when complete, so a finished shard is not modified while mapped.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| err(path, e))?;
        let (header, meta) = safetensors::SafeTensors::read_metadata(&map)
            .map_err(|e| err(path, format!("not a safetensors file: {e}")))?;
        let info = meta
            .info("latents")
            .ok_or_else(|| err(path, "no tensor 'latents'"))?;
        if info.shape.len() != 3 || info.shape[1] != tokens || info.shape[2] != width {
            return Err(err(
                path,
                format!(
                    "'latents' is {:?}, meta.json says (rows, {tokens}, {width})",
                    info.shape
                ),
            ));
        }
        if !matches!(
            info.dtype,
            safetensors::Dtype::F32 | safetensors::Dtype::F16 | safetensors::Dtype::BF16
        ) {
            return Err(err(
                path,
                format!("'latents' is {:?}; expected F32, F16 or BF16", info.dtype),
            ));
        }
        Ok(Shard {
            start: 8 + header + info.data_offsets.0,
            rows: info.shape[0],
            dtype: info.dtype,
            map,
        })
    }

    fn row(&self, r: usize, n: usize) -> Vec<f32> {
        let size = self.dtype.bitsize() / 8;
        let at = self.start + r * n * size;
        let bytes = &self.map[at..at + n * size];
        match self.dtype {
            safetensors::Dtype::F32 => bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            safetensors::Dtype::F16 => bytes
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            _ => bytes
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
        }
    }
}

/// One frame a sample can be made from.
#[derive(Debug, Clone, Copy)]
struct FrameRef {
    episode: usize,
    frame: usize,
    /// Its latent and its future's ((shard, row)), when the source reads latents.
    at: Option<(usize, usize)>,
    future: Option<(usize, usize)>,
}

struct EpisodeData {
    /// (length * ACTION_DIM) normalised actions and mask.
    actions: Vec<f32>,
    mask: Vec<f32>,
    tasks: Vec<String>,
    descriptions: Vec<String>,
    /// The primary camera's file and the episode's first timestamp in it.
    video: (PathBuf, f64),
}

struct DatasetData {
    name: String,
    probability: f64,
    fps: f64,
    episodes: Vec<EpisodeData>,
    shards: Vec<Shard>,
    train: Vec<FrameRef>,
    held_out: Vec<FrameRef>,
    /// The slots a chunk takes one step later ([`ChunkTiming::Vlaflow`]), each with the
    /// normalised zero step its chunk starts with.
    shifted: Vec<(usize, f32)>,
}

/// Open video files, the most recently used last.
struct Videos {
    open: Vec<(PathBuf, video::Mp4Reader)>,
}

const OPEN_VIDEOS: usize = 16;

/// A built corpus as a sample source.
pub struct Corpus {
    pub options: CorpusOptions,
    /// (tokens, width) of the latents as samples carry them (after pooling).
    latent: Option<(usize, usize)>,
    /// Encoder tokens averaged into one by the trainer (on top of any pooling at extraction).
    pool: usize,
    /// How the latents were made (`latents/meta.json`), when read and recorded there.
    latent_source: Option<LatentSource>,
    datasets: Vec<DatasetData>,
    videos: Mutex<Videos>,
    /// What `oxemix.json` says about the corpus (its manifest hash), for the run's config.
    pub manifest_hash: String,
    /// The statistics each dataset's actions are normalised with.
    pub normalization: Normalization,
}

/// Averages every `k` consecutive tokens of one frame's (tokens, width) latent, in token order:
/// VLAFlow's AvgPool-k4 (`LatentCompressor`) for `k = 4`, as `oxemix latents --pool avg4` does.
pub fn pool_tokens(z: &[f32], tokens: usize, width: usize, k: usize) -> Vec<f32> {
    if k <= 1 {
        return z.to_vec();
    }
    let mut out = vec![0f32; tokens / k * width];
    for (o, group) in out.chunks_exact_mut(width).zip(z.chunks_exact(k * width)) {
        for tok in group.chunks_exact(width) {
            for (a, &v) in o.iter_mut().zip(tok) {
                *a += v;
            }
        }
        for a in o.iter_mut() {
            *a /= k as f32;
        }
    }
    out
}

/// How a dataset's latents were made, from its `latents/meta.json`.
fn latent_source(meta: &LatentsMeta) -> Option<LatentSource> {
    Some(LatentSource {
        weights_hash: meta.weights_hash.clone(),
        camera: meta.view.clone(),
        offset: meta.offset,
    })
}

/// The slots [`ChunkTiming::Vlaflow`] shifts in one dataset, from its `meta/oxemix.json`: those
/// it derives from consecutive poses (`action.from_poses`), where the source is a LeRobot
/// dataset (VLAFlow's loader takes those steps itself; an RLDS source's, Bridge's, it reads as
/// its port stores them), and that have statistics; each with its normalised zero.
fn shifted_slots(root: &Path, norm: &SlotStats) -> Result<Vec<(usize, f32)>, String> {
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
        if norm.has(slot) && !GRIPPER_SLOTS.contains(&slot) {
            out.push((slot, norm.normalize(slot, 0.0) as f32));
        }
    }
    Ok(out)
}

/// Reads `latents/index.parquet`: (episode, frame) -> ((shard, row), future (shard, row)).
type LatentIndex = BTreeMap<(i64, i64), ((usize, usize), Option<(usize, usize)>)>;

fn read_index(path: &Path) -> Result<LatentIndex, String> {
    let file = File::open(path).map_err(|e| err(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| err(path, format!("not a readable parquet file: {e}")))?;
    let mut out = BTreeMap::new();
    for batch in reader {
        let batch = batch.map_err(|e| err(path, format!("corrupt parquet data: {e}")))?;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .and_then(|c| c.as_primitive_opt::<Int64Type>().cloned())
                .ok_or_else(|| err(path, format!("no int64 column '{name}'")))
        };
        let (ep, fr, sh, row) = (
            col("episode_index")?,
            col("frame_index")?,
            col("shard")?,
            col("row")?,
        );
        let (fsh, frow) = (col("future_shard")?, col("future_row")?);
        for i in 0..batch.num_rows() {
            let future = if fsh.is_null(i) || frow.is_null(i) {
                None
            } else {
                Some((fsh.value(i) as usize, frow.value(i) as usize))
            };
            out.insert(
                (ep.value(i), fr.value(i)),
                ((sh.value(i) as usize, row.value(i) as usize), future),
            );
        }
    }
    Ok(out)
}

fn held_out_episodes(seed: u64, name: &str, n: usize, fraction: f64) -> Vec<bool> {
    let k = if fraction > 0.0 && n >= 2 {
        ((fraction * n as f64).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    let key = name
        .bytes()
        .fold(seed, |h, c| h.wrapping_mul(0x100_0000_01b3) ^ c as u64);
    let mut order: Vec<(u64, usize)> = (0..n)
        .map(|e| (Rng::keyed(key, e as u64, Stream::Holdout).next_u64(), e))
        .collect();
    order.sort();
    let mut out = vec![false; n];
    for &(_, e) in order.iter().take(k) {
        out[e] = true;
    }
    out
}

impl Corpus {
    /// Opens every dataset of a corpus: its actions, tasks, descriptions and the primary
    /// camera's files, and with `options.latents` its latents (every dataset needs `latents/`,
    /// run `oxemix latents`, all with the same tokens and width).
    pub fn open(options: CorpusOptions) -> Result<Corpus, String> {
        Corpus::open_with(options, None)
    }

    /// [`Corpus::open`] normalising with `normalization` (a run's recorded statistics, so an
    /// evaluation scales its targets as the run's training did) instead of computing it; every
    /// dataset must be in it.
    pub fn open_with(
        options: CorpusOptions,
        normalization: Option<&Normalization>,
    ) -> Result<Corpus, String> {
        let (manifest, manifest_path, listed) =
            corpus::norm::datasets_with_episodes(&options.corpus)?;
        let norm = match normalization {
            Some(n) => {
                if let Some((name, _, _)) = listed.iter().find(|(name, _, _)| n.get(name).is_none())
                {
                    return Err(err(
                        &manifest_path,
                        format!("the run's normalisation has no statistics for dataset '{name}' (was the corpus rebuilt with other datasets?)"),
                    ));
                }
                n.clone()
            }
            None => Normalization::of(options.normalization, &manifest, &manifest_path, &listed)?,
        };
        // Latent shape and source, from every dataset's latents/meta.json.
        let mut latent: Option<(usize, usize, usize, PathBuf)> = None;
        let mut source: Option<(Option<LatentSource>, PathBuf)> = None;
        if options.latents {
            let mut missing = Vec::new();
            for (name, root, _) in &listed {
                let lat = root.join("latents");
                if !lat.join("meta.json").is_file() {
                    missing.push(name.clone());
                    continue;
                }
                let meta = LatentsMeta::read(&lat.join("meta.json")).map_err(|e| e.to_string())?;
                let (tokens, width) = (meta.tokens_per_frame as usize, meta.hidden as usize);
                let pooled = meta.pool.k();
                match &latent {
                    Some((t, w, p, first)) if (*t, *w, *p) != (tokens, width, pooled) => {
                        return Err(err(
                            &lat,
                            format!("latents are ({tokens}, {width}) a frame pooled {pooled} but {} has ({t}, {w}) pooled {p}: compute all with the same model and pooling", first.display()),
                        ))
                    }
                    None => latent = Some((tokens, width, pooled, lat.clone())),
                    _ => {}
                }
                let made = latent_source(&meta);
                match &source {
                    Some((first, path)) if *first != made => {
                        let say = |s: &Option<LatentSource>| {
                            s.as_ref()
                                .map_or("no record".to_string(), |s| s.to_string())
                        };
                        return Err(err(
                            &lat.join("meta.json"),
                            format!("latents made with {} but {} with {}: compute all with the same encoder, camera and offset", say(&made), path.display(), say(first)),
                        ));
                    }
                    None => source = Some((made, lat.join("meta.json"))),
                    _ => {}
                }
            }
            if !missing.is_empty() {
                return Err(err(
                    &options.corpus,
                    format!(
                        "no latents for {} (run `oxemix latents --corpus {}` first; only wpi, lwpi and --current-latent read them)",
                        missing.join(", "),
                        options.corpus.display()
                    ),
                ));
            }
        }
        let (shape, pool) = match &latent {
            Some((tokens, width, pooled, lat)) => {
                let want = options.latent_pool.max(1);
                if !want.is_multiple_of(*pooled) || !(tokens * pooled).is_multiple_of(want) {
                    return Err(err(lat, format!("the latents were pooled {pooled} at extraction ({tokens} tokens a frame); the run wants {want} encoder tokens a token: recompute them with `oxemix latents --pool none`, or pick a pooling they allow")));
                }
                let k = want / pooled;
                (Some((tokens / k, *width)), k)
            }
            None => (None, 1),
        };
        let mut datasets = Vec::new();
        for (name, root, entry) in &listed {
            let probability = entry.probability;
            let stats = norm.get(name).expect("statistics for every listed dataset");
            datasets.push(Corpus::open_dataset(
                &options,
                stats,
                name,
                root,
                probability,
                latent.as_ref().map(|l| (l.0, l.1)),
            )?);
        }
        if datasets.iter().all(|d| d.train.is_empty()) {
            return Err(err(&options.corpus, "no training frames"));
        }
        Ok(Corpus {
            manifest_hash: manifest.manifest_hash.clone(),
            normalization: norm,
            options,
            latent: shape,
            pool,
            latent_source: source.and_then(|s| s.0),
            datasets,
            videos: Mutex::new(Videos { open: Vec::new() }),
        })
    }

    fn open_dataset(
        o: &CorpusOptions,
        norm: &SlotStats,
        name: &str,
        root: &Path,
        probability: f64,
        latent: Option<(usize, usize)>,
    ) -> Result<DatasetData, String> {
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
        let held = held_out_episodes(o.seed, name, ds.num_episodes(), o.holdout);
        let mut episodes = Vec::new();
        let (mut train, mut held_out) = (Vec::new(), Vec::new());
        for (e, rec) in ds.episodes.iter().enumerate() {
            let span = rec.videos.get(PRIMARY_CAMERA).ok_or_else(|| {
                err(
                    &root.join("meta/info.json"),
                    format!("no video feature '{PRIMARY_CAMERA}': the trainer shows the model the primary camera's current frame"),
                )
            })?;
            let ep = ds.read_episode_data(e).map_err(|e| e.to_string())?;
            let n = ep.length;
            let mut actions = vec![0f32; n * ACTION_DIM];
            let mut mask = vec![0f32; n * ACTION_DIM];
            each_valid_action(&ep, norm, |i, a| {
                mask[i] = 1.0;
                actions[i] = a as f32;
            })?;
            let strings = |key: &str| {
                ep.strings
                    .get(key)
                    .cloned()
                    .unwrap_or_else(|| vec![String::new(); n])
            };
            let (text, int) = (strings(TEXT_KEY), strings(INT_KEY));
            let descriptions = (0..n)
                .map(|i| match o.language {
                    Language::Text => text[i].clone(),
                    Language::Int => int[i].clone(),
                    Language::Auto if !text[i].is_empty() => text[i].clone(),
                    Language::Auto => int[i].clone(),
                })
                .collect();
            let tasks = (0..n).map(|i| ep.task(i).to_string()).collect();
            for f in 0..n {
                let (at, future) = match &index {
                    Some(index) => {
                        let Some(&(at, future)) = index.get(&(rec.episode_index as i64, f as i64))
                        else {
                            continue;
                        };
                        for (s, r) in std::iter::once(at).chain(future) {
                            if s >= shards.len() || r >= shards[s].rows {
                                return Err(err(&lat.join("index.parquet"), format!("episode {} frame {f} points at shard {s} row {r}, which does not exist", rec.episode_index)));
                            }
                        }
                        (Some(at), future)
                    }
                    None => (None, None),
                };
                let fr = FrameRef {
                    episode: e,
                    frame: f,
                    at,
                    future,
                };
                if held[e] {
                    held_out.push(fr);
                } else {
                    train.push(fr);
                }
            }
            episodes.push(EpisodeData {
                actions,
                mask,
                tasks,
                descriptions,
                video: (span.path.clone(), span.from_timestamp),
            });
        }
        Ok(DatasetData {
            name: name.to_string(),
            probability,
            fps: ds.fps().as_f64(),
            episodes,
            shards,
            train,
            held_out,
            shifted,
        })
    }

    /// Frame `frame` of an episode's primary camera, scaled to the image size.
    fn image(&self, d: &DatasetData, ep: &EpisodeData, frame: usize) -> Result<Vec<u8>, String> {
        let size = self.options.image_size;
        let (path, from) = &ep.video;
        let t = from + frame as f64 / d.fps;
        let mut videos = self.videos.lock().unwrap_or_else(|p| p.into_inner());
        let at = match videos.open.iter().position(|(p, _)| p == path) {
            Some(i) => i,
            None => {
                let mut reader = video::Mp4Reader::open(path).map_err(|e| e.to_string())?;
                reader.set_output_size(size as u32, size as u32);
                if videos.open.len() >= OPEN_VIDEOS {
                    videos.open.remove(0);
                }
                videos.open.push((path.clone(), reader));
                videos.open.len() - 1
            }
        };
        let entry = videos.open.remove(at);
        videos.open.push(entry);
        let reader = &mut videos.open.last_mut().expect("pushed above").1;
        let frames = reader
            .decode_range_at_most(t, t + 0.5 / d.fps, 1)
            .map_err(|e| e.to_string())?;
        let frame_rgb = frames.into_iter().next().ok_or_else(|| {
            err(
                path,
                format!("no frame at {t:.4} s ({} frame {frame})", d.name),
            )
        })?;
        Ok(frame_rgb.rgb)
    }

    fn latent_row(&self, d: &DatasetData, (s, r): (usize, usize)) -> Vec<f32> {
        let (tokens, width) = self.latent.expect("latents were read");
        let raw = d.shards[s].row(r, tokens * self.pool * width);
        pool_tokens(&raw, tokens * self.pool, width, self.pool)
    }

    fn sample(&self, di: usize, fr: &FrameRef) -> Result<Sample, String> {
        let d = &self.datasets[di];
        let ep = &d.episodes[fr.episode];
        let len = ep.tasks.len();
        let mut actions = vec![0f32; CHUNK * ACTION_DIM];
        let mut mask = vec![0f32; CHUNK * ACTION_DIM];
        for k in 0..CHUNK.min(len - fr.frame) {
            let src = (fr.frame + k) * ACTION_DIM;
            actions[k * ACTION_DIM..(k + 1) * ACTION_DIM]
                .copy_from_slice(&ep.actions[src..src + ACTION_DIM]);
            mask[k * ACTION_DIM..(k + 1) * ACTION_DIM]
                .copy_from_slice(&ep.mask[src..src + ACTION_DIM]);
        }
        // VLAFlow's timing: the first step is the pose minus itself, step k the stored k - 1.
        for &(slot, zero) in &d.shifted {
            for k in 0..CHUNK {
                let (value, valid) = match k {
                    0 => (zero, 1.0),
                    _ if fr.frame + k - 1 < len => {
                        let src = (fr.frame + k - 1) * ACTION_DIM + slot;
                        (ep.actions[src], ep.mask[src])
                    }
                    _ => (0.0, 0.0),
                };
                actions[k * ACTION_DIM + slot] = value;
                mask[k * ACTION_DIM + slot] = valid;
            }
        }
        Ok(Sample {
            dataset: di,
            task: ep.tasks[fr.frame].clone(),
            image: self.image(d, ep, fr.frame)?,
            z_cur: fr.at.map(|at| self.latent_row(d, at)).unwrap_or_default(),
            z_fut: fr.future.map(|at| self.latent_row(d, at)),
            actions,
            mask,
            description: ep.descriptions[fr.frame].clone(),
        })
    }

    /// The sample of one frame (dataset by name, episode by position, frame), whichever split it
    /// is in; `None` where the frame has no sample (no latent, for a corpus read with latents).
    pub fn frame_sample(
        &self,
        dataset: &str,
        episode: usize,
        frame: usize,
    ) -> Option<Result<Sample, String>> {
        let di = self.datasets.iter().position(|d| d.name == dataset)?;
        let d = &self.datasets[di];
        let fr = d
            .train
            .iter()
            .chain(&d.held_out)
            .find(|f| f.episode == episode && f.frame == frame)?;
        Some(self.sample(di, fr))
    }

    /// The datasets none of whose frames has a description (a corpus not run through
    /// `oxemix verbalize`, or a description form the dataset does not have).
    pub fn without_descriptions(&self) -> Vec<String> {
        self.datasets
            .iter()
            .filter(|d| {
                d.episodes
                    .iter()
                    .all(|e| e.descriptions.iter().all(String::is_empty))
            })
            .map(|d| d.name.clone())
            .collect()
    }

    /// How the latents the samples carry were made (a corpus read with latents whose
    /// `latents/meta.json` records it).
    pub fn latent_source(&self) -> Option<&LatentSource> {
        self.latent_source.as_ref()
    }

    /// The byte lengths of every frame's description, in the form read.
    fn description_lengths(&self) -> impl Iterator<Item = usize> + '_ {
        self.datasets
            .iter()
            .flat_map(|d| &d.episodes)
            .flat_map(|e| e.descriptions.iter().map(String::len))
    }

    /// The longest description in bytes (0 without descriptions).
    pub fn longest_description(&self) -> usize {
        self.description_lengths().max().unwrap_or(0)
    }

    /// How many frames' descriptions `description_len` positions cut (longer than
    /// `description_len - 1` bytes, BOS taking the first position), of how many frames.
    pub fn descriptions_cut(&self, description_len: usize) -> (usize, usize) {
        let bytes = description_len.saturating_sub(1);
        self.description_lengths().fold((0, 0), |(cut, all), n| {
            (cut + usize::from(n > bytes), all + 1)
        })
    }

    /// Per dataset: name, training frames, held-out frames.
    pub fn split_summary(&self) -> Vec<(String, usize, usize)> {
        self.datasets
            .iter()
            .map(|d| (d.name.clone(), d.train.len(), d.held_out.len()))
            .collect()
    }
}

impl Source for Corpus {
    fn latent_shape(&self) -> Option<(usize, usize)> {
        self.latent
    }

    fn image_size(&self) -> usize {
        self.options.image_size
    }

    fn datasets(&self) -> Vec<String> {
        self.datasets.iter().map(|d| d.name.clone()).collect()
    }

    fn train_sample(&self, rng: &mut Rng) -> Result<Sample, String> {
        let weights: Vec<f64> = self
            .datasets
            .iter()
            .map(|d| {
                if d.train.is_empty() {
                    0.0
                } else {
                    d.probability.max(0.0)
                }
            })
            .collect();
        let weights = if weights.iter().sum::<f64>() > 0.0 {
            weights
        } else {
            self.datasets.iter().map(|d| d.train.len() as f64).collect()
        };
        let di = rng.weighted(&weights);
        let d = &self.datasets[di];
        let fr = d.train[rng.below(d.train.len())];
        self.sample(di, &fr)
    }

    fn eval_samples(&self) -> Result<Vec<Sample>, String> {
        let all: Vec<(usize, FrameRef)> = self
            .datasets
            .iter()
            .enumerate()
            .flat_map(|(i, d)| d.held_out.iter().map(move |f| (i, *f)))
            .collect();
        let k = all.len().min(self.options.eval_samples);
        (0..k)
            .map(|j| {
                let (i, fr) = all[j * all.len() / k];
                self.sample(i, &fr)
            })
            .collect()
    }
}

/// The batch of training step `step`: `b` samples from the data stream and the noise stream of
/// that step, so it depends on nothing but the seed and the step.
pub fn training_batch(
    source: &dyn Source,
    cfg: &ModelConfig,
    b: usize,
    replicas: usize,
    seed: u64,
    step: u64,
) -> Result<Batch, String> {
    let mut data = Rng::keyed(seed, step, Stream::Data);
    let samples = (0..b)
        .map(|_| source.train_sample(&mut data))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(make_batch(
        cfg,
        &samples,
        replicas,
        &mut Rng::keyed(seed, step, Stream::Noise),
    ))
}

/// Checks that a source's samples fit a model: its image size, and its latents where the model
/// reads them.
pub fn check_shape(source: &dyn Source, cfg: &ModelConfig) -> Result<(), String> {
    if source.image_size() != cfg.image_size {
        return Err(format!(
            "the data's images are {0}x{0}, the model's {1}x{1}",
            source.image_size(),
            cfg.image_size
        ));
    }
    if !cfg.reads_latents() {
        return Ok(());
    }
    match source.latent_shape() {
        None => Err(format!(
            "the {} model reads the current V-JEPA latents, and the data has none",
            cfg.paradigm.name()
        )),
        Some((t, w)) if (t, w) != (cfg.latent_tokens, cfg.latent_dim) => Err(format!(
            "the data's latents are ({t}, {w}) a frame, the model's ({}, {})",
            cfg.latent_tokens, cfg.latent_dim
        )),
        Some(_) => Ok(()),
    }
}

/// Where two JSON values differ: each differing leaf as (its path, `a`'s value, `b`'s value),
/// objects compared key by key and lists element by element (a list of another length, or a
/// value of another kind, is one difference at its own path). Values are shown as JSON, cut to
/// 60 characters.
pub fn differing_settings(a: &Value, b: &Value) -> Vec<(String, String, String)> {
    fn show(v: Option<&Value>) -> String {
        let s = v.map_or("(absent)".to_string(), Value::to_string);
        if s.chars().count() > 60 {
            format!("{}...", s.chars().take(57).collect::<String>())
        } else {
            s
        }
    }
    fn walk(
        path: &str,
        a: Option<&Value>,
        b: Option<&Value>,
        out: &mut Vec<(String, String, String)>,
    ) {
        if a == b {
            return;
        }
        let join = |k: &str| {
            if path.is_empty() {
                k.to_string()
            } else {
                format!("{path}.{k}")
            }
        };
        match (a, b) {
            (Some(Value::Object(x)), Some(Value::Object(y))) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    walk(&join(k), x.get(k), y.get(k), out);
                }
            }
            (Some(Value::Array(x)), Some(Value::Array(y))) if x.len() == y.len() => {
                for (i, (p, q)) in x.iter().zip(y).enumerate() {
                    walk(&format!("{path}[{i}]"), Some(p), Some(q), out);
                }
            }
            _ => out.push((
                if path.is_empty() {
                    "(root)".into()
                } else {
                    path.to_string()
                },
                show(a),
                show(b),
            )),
        }
    }
    let mut out = Vec::new();
    walk("", Some(a), Some(b), &mut out);
    out
}
