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

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::model::{Batch, LatentSource, ModelConfig};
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

pub use corpus::norm::{each_valid_action, NormMode, Normalization, SlotStats};
pub use corpus::space::{PRIMARY_CAMERA, TEXT_KEY};
pub use loader::pool_tokens;

fn err(path: &std::path::Path, reason: impl std::fmt::Display) -> String {
    format!("{}: {reason}", path.display())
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

/// A built corpus as a sample source: the shared loader ([`loader::Corpus`]) reading the
/// primary camera at the model's size, actions normalised, split into training and held-out
/// episodes.
pub struct Corpus {
    pub options: CorpusOptions,
    frames: loader::Corpus,
    /// Per dataset, the frame positions ([`loader::Dataset::frames`]) of each split (frames
    /// with a latent only, for a corpus read with latents).
    train: Vec<Vec<usize>>,
    held_out: Vec<Vec<usize>>,
    /// How the latents were made (`latents/meta.json`), when read.
    latent_source: Option<LatentSource>,
    /// What `oxemix.json` says about the corpus (its manifest hash), for the run's config.
    pub manifest_hash: String,
    /// The statistics each dataset's actions are normalised with.
    pub normalization: Normalization,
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
        let norm = match normalization {
            Some(n) => n.clone(),
            None => {
                let (manifest, path, listed) =
                    corpus::norm::datasets_with_episodes(&options.corpus)?;
                Normalization::of(options.normalization, &manifest, &path, &listed)?
            }
        };
        let side = options.image_size as u32;
        let read = loader::Options {
            corpus: options.corpus.clone(),
            cameras: vec![PRIMARY_CAMERA.to_string()],
            image_size: Some((side, side)),
            normalization: Some(norm.mode),
            chunk_timing: match options.chunk_timing {
                ChunkTiming::Stored => loader::ChunkTiming::Stored,
                ChunkTiming::Vlaflow => loader::ChunkTiming::Vlaflow,
            },
            latents: options.latents,
            latent_pool: options.latent_pool,
        };
        let frames = loader::Corpus::open_with(read, Some(norm.clone())).map_err(|e| {
            if e.contains("no latents for") {
                format!("{e}; only wpi, lwpi and --current-latent read them")
            } else {
                e
            }
        })?;
        let (mut train, mut held_out) = (Vec::new(), Vec::new());
        for d in &frames.datasets {
            let held = held_out_episodes(options.seed, &d.name, d.episodes.len(), options.holdout);
            let (mut t, mut h) = (Vec::new(), Vec::new());
            for (pos, fr) in d.frames.iter().enumerate() {
                if options.latents && !fr.has_latent() {
                    continue;
                }
                if held[fr.episode] {
                    h.push(pos);
                } else {
                    t.push(pos);
                }
            }
            train.push(t);
            held_out.push(h);
        }
        if train.iter().all(Vec::is_empty) {
            return Err(err(&options.corpus, "no training frames"));
        }
        let latent_source = frames.latents_meta.as_ref().map(|m| LatentSource {
            weights_hash: m.weights_hash.clone(),
            camera: m.view.clone(),
            offset: m.offset,
        });
        Ok(Corpus {
            manifest_hash: frames.manifest.manifest_hash.clone(),
            normalization: norm,
            options,
            frames,
            train,
            held_out,
            latent_source,
        })
    }

    /// The trainer's sample of a dataset's frame position: the primary camera's frame, the
    /// chunk with nothing past the episode's end, the description in the form asked for.
    fn sample(&self, di: usize, position: usize) -> Result<Sample, String> {
        let mut s = self.frames.sample(di, position)?;
        self.frames.zero_padding(&mut s);
        let description = match self.options.language {
            Language::Text => s.text,
            Language::Int => s.int,
            Language::Auto if !s.text.is_empty() => s.text,
            Language::Auto => s.int,
        };
        Ok(Sample {
            dataset: di,
            task: s.task,
            image: s
                .images
                .into_iter()
                .next()
                .map(|i| i.rgb)
                .unwrap_or_default(),
            z_cur: s.latent.unwrap_or_default(),
            z_fut: s.latent_future,
            actions: s.actions,
            mask: s.mask,
            description,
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
        let di = self
            .frames
            .datasets
            .iter()
            .position(|d| d.name == dataset)?;
        let d = &self.frames.datasets[di];
        let pos = self.train[di]
            .iter()
            .chain(&self.held_out[di])
            .copied()
            .find(|&p| d.frames[p].episode == episode && d.frames[p].frame == frame)?;
        Some(self.sample(di, pos))
    }

    /// The descriptions of every frame, in the form read.
    fn descriptions(&self) -> impl Iterator<Item = &str> + '_ {
        let language = self.options.language;
        self.frames
            .datasets
            .iter()
            .flat_map(|d| &d.episodes)
            .flat_map(move |e| {
                (0..e.length).map(move |f| {
                    let (text, int) = e.descriptions(f);
                    match language {
                        Language::Text => text,
                        Language::Int => int,
                        Language::Auto if !text.is_empty() => text,
                        Language::Auto => int,
                    }
                })
            })
    }

    /// The datasets none of whose frames has a description (a corpus not run through
    /// `oxemix verbalize`, or a description form the dataset does not have).
    pub fn without_descriptions(&self) -> Vec<String> {
        let language = self.options.language;
        self.frames
            .datasets
            .iter()
            .filter(|d| {
                d.episodes.iter().all(|e| {
                    (0..e.length).all(|f| {
                        let (text, int) = e.descriptions(f);
                        match language {
                            Language::Text => text.is_empty(),
                            Language::Int => int.is_empty(),
                            Language::Auto => text.is_empty() && int.is_empty(),
                        }
                    })
                })
            })
            .map(|d| d.name.clone())
            .collect()
    }

    /// How the latents the samples carry were made (a corpus read with latents whose
    /// `latents/meta.json` records it).
    pub fn latent_source(&self) -> Option<&LatentSource> {
        self.latent_source.as_ref()
    }

    /// The longest description in bytes (0 without descriptions).
    pub fn longest_description(&self) -> usize {
        self.descriptions().map(str::len).max().unwrap_or(0)
    }

    /// How many frames' descriptions `description_len` positions cut (longer than
    /// `description_len - 1` bytes, BOS taking the first position), of how many frames.
    pub fn descriptions_cut(&self, description_len: usize) -> (usize, usize) {
        let bytes = description_len.saturating_sub(1);
        self.descriptions().fold((0, 0), |(cut, all), d| {
            (cut + usize::from(d.len() > bytes), all + 1)
        })
    }

    /// Per dataset: name, training frames, held-out frames.
    pub fn split_summary(&self) -> Vec<(String, usize, usize)> {
        self.frames
            .datasets
            .iter()
            .zip(self.train.iter().zip(&self.held_out))
            .map(|(d, (t, h))| (d.name.clone(), t.len(), h.len()))
            .collect()
    }
}

impl Source for Corpus {
    fn latent_shape(&self) -> Option<(usize, usize)> {
        self.frames.latent_shape
    }

    fn image_size(&self) -> usize {
        self.options.image_size
    }

    fn datasets(&self) -> Vec<String> {
        self.frames
            .datasets
            .iter()
            .map(|d| d.name.clone())
            .collect()
    }

    fn train_sample(&self, rng: &mut Rng) -> Result<Sample, String> {
        let weights: Vec<f64> = self
            .frames
            .datasets
            .iter()
            .zip(&self.train)
            .map(|(d, t)| {
                if t.is_empty() {
                    0.0
                } else {
                    d.probability.max(0.0)
                }
            })
            .collect();
        let weights = if weights.iter().sum::<f64>() > 0.0 {
            weights
        } else {
            self.train.iter().map(|t| t.len() as f64).collect()
        };
        let di = rng.weighted(&weights);
        let t = &self.train[di];
        let pos = t[rng.below(t.len())];
        self.sample(di, pos)
    }

    fn eval_samples(&self) -> Result<Vec<Sample>, String> {
        let all: Vec<(usize, usize)> = self
            .held_out
            .iter()
            .enumerate()
            .flat_map(|(i, h)| h.iter().map(move |&p| (i, p)))
            .collect();
        let k = all.len().min(self.options.eval_samples);
        (0..k)
            .map(|j| {
                let (i, p) = all[j * all.len() / k];
                self.sample(i, p)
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
