//! What the trainer reads: samples from a built corpus (or any other [`Source`]) and the
//! batches made of them.
//!
//! A corpus sample is one frame of one dataset: its task, the current V-JEPA latent, the latent
//! `offset` frames later (from `latents/index.parquet`; none past the episode's end), the next 16
//! actions normalised with the corpus's global q01/q99 (gripper slots stay 0..1, values clipped
//! to [-1, 1], steps past the episode's end masked) with `mask.action`, and the frame's action
//! description. Datasets are drawn by the corpus's sampling probabilities (`oxemix.json`), frames
//! uniformly within a dataset (episodes in proportion to their length, SPEC section 7).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::Array;
use lerobot::LeRobotDataset;
use memmap2::Mmap;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::model::{description_tokens, text_tokens, Batch, ModelConfig, ACTION_DIM, CHUNK};
use crate::rng::{flow_time, Rng, Stream};

/// One training or evaluation sample, on the host.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub task: String,
    /// (latent_tokens * latent_dim) values.
    pub z_cur: Vec<f32>,
    pub z_fut: Option<Vec<f32>>,
    /// (CHUNK * ACTION_DIM) normalised actions and their 0/1 mask.
    pub actions: Vec<f32>,
    pub mask: Vec<f32>,
    pub description: String,
}

/// Where samples come from. Implementations must be deterministic: the same `rng` state gives
/// the same sample.
pub trait Source: Send + Sync {
    /// (tokens, width) of one frame's latent.
    fn latent_shape(&self) -> (usize, usize);
    fn train_sample(&self, rng: &mut Rng) -> Result<Sample, String>;
    /// The held-out samples, in a fixed order.
    fn eval_samples(&self) -> Result<Vec<Sample>, String>;
}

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
}

const GRIPPER_SLOTS: [usize; 2] = [6, 13];
const TEXT_KEY: &str = "annotation.action_text";
const INT_KEY: &str = "annotation.action_int";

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
    at: (usize, usize),
    future: Option<(usize, usize)>,
}

struct EpisodeData {
    /// (length * ACTION_DIM) normalised actions and mask.
    actions: Vec<f32>,
    mask: Vec<f32>,
    tasks: Vec<String>,
    descriptions: Vec<String>,
}

struct DatasetData {
    name: String,
    probability: f64,
    episodes: Vec<EpisodeData>,
    shards: Vec<Shard>,
    train: Vec<FrameRef>,
    held_out: Vec<FrameRef>,
}

/// A built corpus as a sample source.
pub struct Corpus {
    pub options: CorpusOptions,
    tokens: usize,
    width: usize,
    datasets: Vec<DatasetData>,
    /// What `oxemix.json` says about the corpus (its manifest hash), for the run's config.
    pub manifest_hash: String,
    /// The global q01/q99 the actions are normalised with.
    pub normalization: Normalization,
}

fn read_json(path: &Path) -> Result<Value, String> {
    let text = std::fs::read_to_string(path).map_err(|e| err(path, e))?;
    serde_json::from_str(&text).map_err(|e| err(path, format!("not JSON: {e}")))
}

fn slots(v: &Value) -> [f64; ACTION_DIM] {
    let mut out = [f64::NAN; ACTION_DIM];
    for (i, x) in out.iter_mut().enumerate() {
        *x = v[i].as_f64().unwrap_or(f64::NAN);
    }
    out
}

/// The corpus's normalisation: per-slot q01/q99 over valid values (`oxemix.json` stats).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
}

impl Normalization {
    /// From a corpus's `oxemix.json` (read from `path`).
    pub fn from_manifest(v: &Value, path: &Path) -> Result<Normalization, String> {
        let a = &v["stats"]["action"];
        if !a["q01"].is_array() || !a["q99"].is_array() {
            return Err(err(
                path,
                "no stats.action.q01/q99 (was it made by oxemix build?)",
            ));
        }
        Ok(Normalization {
            q01: slots(&a["q01"]).to_vec(),
            q99: slots(&a["q99"]).to_vec(),
        })
    }

    /// 2 (a - q01) / (q99 - q01 + 1e-6) - 1 clipped to [-1, 1]; gripper slots as they are.
    pub fn normalize(&self, slot: usize, a: f64) -> f64 {
        if GRIPPER_SLOTS.contains(&slot) {
            return a;
        }
        (2.0 * (a - self.q01[slot]) / (self.q99[slot] - self.q01[slot] + 1e-6) - 1.0)
            .clamp(-1.0, 1.0)
    }

    pub fn denormalize(&self, slot: usize, a_n: f64) -> f64 {
        if GRIPPER_SLOTS.contains(&slot) {
            return a_n;
        }
        0.5 * (a_n + 1.0) * (self.q99[slot] - self.q01[slot] + 1e-6) + self.q01[slot]
    }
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
    /// Opens every dataset of a corpus with its latents. Every dataset needs `latents/` (run
    /// `oxemix latents`), all with the same tokens and width.
    pub fn open(options: CorpusOptions) -> Result<Corpus, String> {
        let manifest_path = options.corpus.join("oxemix.json");
        let manifest = read_json(&manifest_path)?;
        let norm = Normalization::from_manifest(&manifest, &manifest_path)?;
        let listed = manifest["datasets"]
            .as_array()
            .ok_or_else(|| err(&manifest_path, "no datasets list"))?;
        let mut datasets = Vec::new();
        let mut shape: Option<(usize, usize, PathBuf)> = None;
        let mut missing = Vec::new();
        for (i, entry) in listed.iter().enumerate() {
            // oxemix.json is read back from disk: its names must be plain directory entries.
            let plain = |key: &str| -> Result<String, String> {
                let v = entry[key].as_str().unwrap_or_default();
                lerobot::files::EntryName::new(v)
                    .map(|n| n.as_str().to_string())
                    .map_err(|e| err(&manifest_path, format!("datasets[{i}].{key}: {e}")))
            };
            let name = plain("name")?;
            if entry["path"].is_null() {
                continue;
            }
            let root = options.corpus.join(plain("path")?);
            let lat = root.join("latents");
            if !lat.join("meta.json").is_file() {
                missing.push(name);
                continue;
            }
            let meta = read_json(&lat.join("meta.json"))?;
            let tokens = meta["tokens_per_frame"].as_u64().unwrap_or(0) as usize;
            let width = meta["hidden"].as_u64().unwrap_or(0) as usize;
            if tokens == 0 || width == 0 {
                return Err(err(&lat.join("meta.json"), "no tokens_per_frame/hidden"));
            }
            match &shape {
                Some((t, w, first)) if (*t, *w) != (tokens, width) => {
                    return Err(err(
                        &lat,
                        format!("latents are ({tokens}, {width}) a frame but {} has ({t}, {w}): compute all with the same model and pooling", first.display()),
                    ))
                }
                None => shape = Some((tokens, width, lat.clone())),
                _ => {}
            }
            let probability = entry["probability"].as_f64().unwrap_or(0.0);
            datasets.push(Corpus::open_dataset(
                &options,
                &norm,
                &name,
                &root,
                probability,
                tokens,
                width,
            )?);
        }
        if !missing.is_empty() {
            return Err(err(
                &options.corpus,
                format!(
                    "no latents for {} (run `oxemix latents --corpus {}` first)",
                    missing.join(", "),
                    options.corpus.display()
                ),
            ));
        }
        let (tokens, width, _) =
            shape.ok_or_else(|| err(&manifest_path, "the corpus has no datasets"))?;
        if datasets.iter().all(|d| d.train.is_empty()) {
            return Err(err(&options.corpus, "no training frames"));
        }
        Ok(Corpus {
            manifest_hash: manifest["manifest_hash"]
                .as_str()
                .unwrap_or_default()
                .to_string(),
            normalization: norm,
            options,
            tokens,
            width,
            datasets,
        })
    }

    fn open_dataset(
        o: &CorpusOptions,
        norm: &Normalization,
        name: &str,
        root: &Path,
        probability: f64,
        tokens: usize,
        width: usize,
    ) -> Result<DatasetData, String> {
        let ds = LeRobotDataset::open(root).map_err(|e| e.to_string())?;
        let lat = root.join("latents");
        let index = read_index(&lat.join("index.parquet"))?;
        let mut shards = Vec::new();
        loop {
            let p = lat.join(format!("shard-{:05}.safetensors", shards.len()));
            if !p.is_file() {
                break;
            }
            shards.push(Shard::open(&p, tokens, width)?);
        }
        let held = held_out_episodes(o.seed, name, ds.num_episodes(), o.holdout);
        let mut episodes = Vec::new();
        let (mut train, mut held_out) = (Vec::new(), Vec::new());
        for (e, rec) in ds.episodes.iter().enumerate() {
            let ep = ds.read_episode_data(e).map_err(|e| e.to_string())?;
            let col = |key: &str| {
                ep.numeric
                    .get(key)
                    .filter(|c| c.width() == ACTION_DIM)
                    .ok_or_else(|| format!("{}: no {ACTION_DIM}-wide '{key}'", ep.origin))
            };
            let (action, mask_col) = (col("action")?, col("mask.action")?);
            let n = ep.length;
            let mut actions = vec![0f32; n * ACTION_DIM];
            let mut mask = vec![0f32; n * ACTION_DIM];
            for i in 0..n * ACTION_DIM {
                let slot = i % ACTION_DIM;
                let a = action.values.get_f64(i);
                if mask_col.values.get_f64(i) != 0.0 && a.is_finite() && norm.q01[slot].is_finite()
                {
                    mask[i] = 1.0;
                    actions[i] = norm.normalize(slot, a) as f32;
                }
            }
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
                let Some(&(at, future)) = index.get(&(rec.episode_index as i64, f as i64)) else {
                    continue;
                };
                for (s, r) in std::iter::once(at).chain(future) {
                    if s >= shards.len() || r >= shards[s].rows {
                        return Err(err(&lat.join("index.parquet"), format!("episode {} frame {f} points at shard {s} row {r}, which does not exist", rec.episode_index)));
                    }
                }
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
            });
        }
        Ok(DatasetData {
            name: name.to_string(),
            probability,
            episodes,
            shards,
            train,
            held_out,
        })
    }

    fn sample(&self, d: &DatasetData, fr: &FrameRef) -> Sample {
        let n = self.tokens * self.width;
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
        Sample {
            task: ep.tasks[fr.frame].clone(),
            z_cur: d.shards[fr.at.0].row(fr.at.1, n),
            z_fut: fr.future.map(|(s, r)| d.shards[s].row(r, n)),
            actions,
            mask,
            description: ep.descriptions[fr.frame].clone(),
        }
    }

    /// The sample of one frame (dataset by name, episode by position, frame), whichever split it
    /// is in; `None` where the frame has no latent.
    pub fn frame_sample(&self, dataset: &str, episode: usize, frame: usize) -> Option<Sample> {
        let d = self.datasets.iter().find(|d| d.name == dataset)?;
        let fr = d
            .train
            .iter()
            .chain(&d.held_out)
            .find(|f| f.episode == episode && f.frame == frame)?;
        Some(self.sample(d, fr))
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

    /// Per dataset: name, training frames, held-out frames.
    pub fn split_summary(&self) -> Vec<(String, usize, usize)> {
        self.datasets
            .iter()
            .map(|d| (d.name.clone(), d.train.len(), d.held_out.len()))
            .collect()
    }
}

impl Source for Corpus {
    fn latent_shape(&self) -> (usize, usize) {
        (self.tokens, self.width)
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
        let d = &self.datasets[rng.weighted(&weights)];
        let fr = d.train[rng.below(d.train.len())];
        Ok(self.sample(d, &fr))
    }

    fn eval_samples(&self) -> Result<Vec<Sample>, String> {
        let all: Vec<(usize, FrameRef)> = self
            .datasets
            .iter()
            .enumerate()
            .flat_map(|(i, d)| d.held_out.iter().map(move |f| (i, *f)))
            .collect();
        let k = all.len().min(self.options.eval_samples);
        Ok((0..k)
            .map(|j| {
                let (i, fr) = all[j * all.len() / k];
                self.sample(&self.datasets[i], &fr)
            })
            .collect())
    }
}

/// Builds the host batch of `samples`, each replicated `replicas` times with its own flow time
/// and noise drawn from `noise`.
pub fn make_batch(
    cfg: &ModelConfig,
    samples: &[Sample],
    replicas: usize,
    noise: &mut Rng,
) -> Batch {
    let b = samples.len();
    let zn = cfg.latent_tokens * cfg.latent_dim;
    let mut batch = Batch {
        b,
        replicas,
        text: Vec::with_capacity(b * cfg.text_len),
        z_cur: Vec::with_capacity(b * zn),
        z_fut: Vec::with_capacity(b * zn),
        has_future: Vec::with_capacity(b),
        actions: Vec::with_capacity(b * CHUNK * ACTION_DIM),
        mask: Vec::with_capacity(b * CHUNK * ACTION_DIM),
        description: Vec::with_capacity(b * cfg.description_len),
        t: Vec::with_capacity(b * replicas),
        noise: Vec::with_capacity(b * replicas * CHUNK * ACTION_DIM),
    };
    for s in samples {
        text_tokens(&s.task, cfg.text_len, &mut batch.text);
        batch.z_cur.extend_from_slice(&s.z_cur);
        match &s.z_fut {
            Some(z) => {
                batch.z_fut.extend_from_slice(z);
                batch.has_future.push(1.0);
            }
            None => {
                batch.z_fut.extend(std::iter::repeat_n(0.0, zn));
                batch.has_future.push(0.0);
            }
        }
        batch.actions.extend_from_slice(&s.actions);
        batch.mask.extend_from_slice(&s.mask);
        description_tokens(&s.description, cfg.description_len, &mut batch.description);
    }
    for _ in 0..b * replicas {
        batch.t.push(flow_time(noise) as f32);
        batch
            .noise
            .extend((0..CHUNK * ACTION_DIM).map(|_| noise.normal() as f32));
    }
    batch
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

/// Checks that a source's latents fit a model.
pub fn check_shape(source: &dyn Source, cfg: &ModelConfig) -> Result<(), String> {
    let (t, w) = source.latent_shape();
    if (t, w) != (cfg.latent_tokens, cfg.latent_dim) {
        return Err(format!(
            "the data's latents are ({t}, {w}) a frame, the model's ({}, {})",
            cfg.latent_tokens, cfg.latent_dim
        ));
    }
    Ok(())
}

/// The top-level keys whose values differ between two JSON objects.
pub fn differing_keys(a: &Value, b: &Value) -> Vec<String> {
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return if a == b {
            vec![]
        } else {
            vec!["(root)".into()]
        };
    };
    let mut keys: Vec<String> = a
        .keys()
        .chain(b.keys())
        .cloned()
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    keys.retain(|k| a.get(k) != b.get(k));
    keys
}
