//! A training run: the loop, the data-loader thread, checkpoints, resume and evaluation.
//!
//! ```text
//! RUN/config.json                                 everything that defines the run
//! RUN/metrics.jsonl                               one line per step, one per evaluation
//! RUN/checkpoints/step-00000100/model.safetensors the parameters
//! RUN/checkpoints/step-00000100/optimizer.safetensors  AdamW's moments
//! RUN/checkpoints/step-00000100/state.json        the step
//! RUN/latest                                      the newest complete checkpoint's name
//! ```
//!
//! Everything random is a function of the seed and the step, the optimiser state is saved
//! whole, and checkpoints are written under `.partial` and renamed, so `--resume` continues
//! bit for bit from the newest complete checkpoint whatever killed the run.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::data::{
    check_shape, differing_settings, make_batch, training_batch, CorpusOptions, Normalization,
    Sample, Source,
};
use crate::model::{Model, ModelConfig, Weights, ACTION_DIM, CHUNK};
use crate::optim::{AdamW, OptimConfig};
use crate::rng::{Rng, Stream};

pub use crate::model::Stage;

/// Everything that defines a run (`RUN/config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    pub model: ModelConfig,
    pub optim: OptimConfig,
    pub stage: Stage,
    pub weights: Weights,
    /// Samples per step (before replication).
    pub batch: usize,
    /// Copies of each sample with their own (t, eps): 4 in the paper.
    pub replicas: usize,
    pub seed: u64,
    /// Euler steps at inference and evaluation (4).
    pub euler_steps: usize,
    /// Evaluate every this many steps (0: only at the end).
    pub eval_every: u64,
    /// Checkpoint every this many steps (0: only at the end).
    pub save_every: u64,
    /// Checkpoints kept (the newest).
    pub keep: usize,
    /// The corpus and its split (absent for other sources).
    pub data: Option<CorpusOptions>,
    /// The action normalisation (to turn predictions back into each dataset's units).
    pub normalization: Option<Normalization>,
    /// The run whose weights this one started from (`--init`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<Init>,
}

/// The largest run `config.json` read (the trainer's own are a few KB; the normalisation of a
/// many-dataset corpus is the bulk).
pub const MAX_RUN_CONFIG_BYTES: u64 = 64 << 20;
/// Samples a step, copies of a sample, and Euler steps a run may declare.
const MAX_BATCH: usize = 1 << 16;
const MAX_REPLICAS: usize = 1024;
const MAX_EULER_STEPS: usize = 10_000;

impl RunConfig {
    /// Reads and checks a run's `config.json` (see [`RunConfig::check`]); errors name the file.
    pub fn read(path: &Path) -> Result<RunConfig, TrainError> {
        let len = std::fs::metadata(path).map_err(|e| io(path, e))?.len();
        if len > MAX_RUN_CONFIG_BYTES {
            return Err(io(
                path,
                format!("{len} bytes; a run config is at most {MAX_RUN_CONFIG_BYTES}"),
            ));
        }
        let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
        let cfg: RunConfig =
            serde_json::from_str(&text).map_err(|e| io(path, format!("not a run config: {e}")))?;
        cfg.check().map_err(|e| io(path, e))?;
        Ok(cfg)
    }

    /// The model's bounds ([`ModelConfig::check`]), the batch, replicas and Euler steps at
    /// least 1 and bounded, and every dataset's normalisation one finite-or-null low and high
    /// per slot of the 14-D space.
    pub fn check(&self) -> Result<(), String> {
        self.model.check()?;
        for (name, v, max) in [
            ("batch", self.batch, MAX_BATCH),
            ("replicas", self.replicas, MAX_REPLICAS),
            ("euler_steps", self.euler_steps, MAX_EULER_STEPS),
        ] {
            if v == 0 || v > max {
                return Err(format!("{name} is {v}; it must be between 1 and {max}"));
            }
        }
        for (name, stats) in self.normalization.iter().flat_map(|n| &n.datasets) {
            if stats.low.len() != ACTION_DIM || stats.high.len() != ACTION_DIM {
                return Err(format!(
                    "normalization of '{name}': {} lows and {} highs, one of each per slot of the {ACTION_DIM}-D action is needed",
                    stats.low.len(),
                    stats.high.len()
                ));
            }
            if stats.low.iter().chain(&stats.high).any(|v| v.is_infinite()) {
                return Err(format!("normalization of '{name}': an infinite bound"));
            }
        }
        Ok(())
    }
}

/// Refuses a checkpoint too small to hold a model of `config` before the model is built, so a
/// configuration's claimed sizes are checked against the file (parameters are stored as f32).
fn check_checkpoint_size(path: &Path, config: &ModelConfig) -> Result<(), TrainError> {
    let len = std::fs::metadata(path).map_err(|e| io(path, e))?.len();
    let needed = config.minimum_parameters().saturating_mul(4);
    if len < needed {
        return Err(io(
            path,
            format!(
                "{len} bytes, and a model of the run's configuration needs at least {needed}: the checkpoint and config.json do not belong together"
            ),
        ));
    }
    Ok(())
}

/// Where a run's starting weights came from: another run's checkpoint, weights only (the
/// optimiser state and the schedule start anew).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Init {
    pub run: PathBuf,
    /// Its checkpoint read, and that checkpoint's step.
    pub checkpoint: String,
    pub step: u64,
    /// Its parameters this model has no use for (heads the new paradigm drops).
    pub dropped: Vec<String>,
}

impl Init {
    /// The newest checkpoint of `run`, checked against a model of `config`: every parameter the
    /// model needs must be there in its shape; the others are listed as dropped. Where both
    /// record how their latents were made, they must have been made alike.
    pub fn resolve(run: &Path, config: &ModelConfig) -> Result<Init, TrainError> {
        check_latents(run, config)?;
        let (dir, step) = latest_checkpoint(run)?;
        let path = dir.join("model.safetensors");
        check_checkpoint_size(&path, config)?;
        let model = Model::new(config.clone(), 0, &Device::Cpu)?;
        let dropped = model.params.load_subset(
            &load_tensors(&path, &Device::Cpu)?,
            &path.display().to_string(),
        )?;
        Ok(Init {
            run: std::fs::canonicalize(run).map_err(|e| io(run, e))?,
            checkpoint: dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            step,
            dropped,
        })
    }

    fn model_path(&self) -> Result<PathBuf, TrainError> {
        let name = lerobot::files::EntryName::new(&self.checkpoint)
            .map_err(|e| TrainError(format!("init checkpoint: {e}")))?;
        Ok(self
            .run
            .join("checkpoints")
            .join(name.as_str())
            .join("model.safetensors"))
    }
}

/// Refuses to start `config` from `run` when both record the latents they read and these were
/// made with another encoder, camera or offset: the pre-trained expert learned to read (and to
/// predict) those latents.
fn check_latents(run: &Path, config: &ModelConfig) -> Result<(), TrainError> {
    let path = run.join("config.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let old: RunConfig =
        serde_json::from_str(&text).map_err(|e| io(&path, format!("not a run config: {e}")))?;
    match (&old.model.latent_source, &config.latent_source) {
        (Some(was), Some(now)) if was != now => Err(io(
            &path,
            format!("the run was trained on latents made with {was}, and this corpus's with {now}: compute the corpus's latents as the run's were (`oxemix latents` with the same weights, --view and --offset), or start from another run"),
        )),
        _ => Ok(()),
    }
}

/// A run failure, naming the file or the step.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct TrainError(pub String);

impl From<candle_core::Error> for TrainError {
    fn from(e: candle_core::Error) -> Self {
        TrainError(format!("tensor error: {e}"))
    }
}

impl From<String> for TrainError {
    fn from(e: String) -> Self {
        TrainError(e)
    }
}

fn io(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError(format!("{}: {e}", path.display()))
}

/// One step's numbers (a line of `metrics.jsonl`).
#[derive(Debug, Clone, Serialize)]
pub struct StepMetrics {
    pub step: u64,
    pub loss: f64,
    pub action: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latent: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub language: Option<f64>,
    pub grad_norm: f64,
    pub lr_context: f64,
    pub lr_expert: f64,
    pub samples_per_s: f64,
}

/// Held-out numbers, overall and per dataset.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EvalMetrics {
    pub samples: usize,
    /// Mean squared error over valid slots of the normalised actions after `euler_steps`.
    pub action_mse: f64,
    /// Mean over tokens of 1 - cos(predicted, true future latent), samples with a future only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latent_cosine_distance: Option<f64>,
    /// Element-wise mean squared error of the predicted future latent (the training loss's
    /// measure), samples with a future only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latent_mse: Option<f64>,
    /// Teacher-forced next-byte cross-entropy of the description (nats).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub language_ce: Option<f64>,
    /// The same numbers for each dataset's held-out samples.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub per_dataset: BTreeMap<String, EvalMetrics>,
}

#[derive(Default)]
struct EvalSums {
    samples: usize,
    se: f64,
    valid: f64,
    cos: f64,
    cos_n: usize,
    lat_se: f64,
    lat_n: usize,
    ce: f64,
    ce_n: usize,
}

impl EvalSums {
    fn add(&mut self, o: &EvalSums) {
        self.samples += o.samples;
        self.se += o.se;
        self.valid += o.valid;
        self.cos += o.cos;
        self.cos_n += o.cos_n;
        self.lat_se += o.lat_se;
        self.lat_n += o.lat_n;
        self.ce += o.ce;
        self.ce_n += o.ce_n;
    }

    fn metrics(&self, m: &ModelConfig) -> EvalMetrics {
        let mean = |s: f64, n: f64| if n > 0.0 { s / n } else { f64::NAN };
        EvalMetrics {
            samples: self.samples,
            action_mse: mean(self.se, self.valid),
            latent_cosine_distance: m
                .paradigm
                .latent()
                .then(|| mean(self.cos, self.cos_n as f64)),
            latent_mse: m
                .paradigm
                .latent()
                .then(|| mean(self.lat_se, self.lat_n as f64)),
            language_ce: m
                .paradigm
                .language()
                .then(|| mean(self.ce, self.ce_n as f64)),
            per_dataset: BTreeMap::new(),
        }
    }
}

/// What a run ended with.
#[derive(Debug, Clone)]
pub struct Summary {
    pub first_step: u64,
    pub steps: u64,
    pub history: Vec<StepMetrics>,
    pub eval: Option<EvalMetrics>,
    pub checkpoint: PathBuf,
    pub parameters: usize,
}

fn checkpoint_name(step: u64) -> String {
    format!("step-{step:08}")
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    lerobot::files::write_atomic(path, bytes).map_err(|e| TrainError(e.to_string()))
}

fn files_err(e: lerobot::files::FilesError) -> TrainError {
    TrainError(e.to_string())
}

fn save_tensors(
    map: std::collections::BTreeMap<String, Tensor>,
    path: &Path,
) -> Result<(), TrainError> {
    let map: HashMap<String, Tensor> = map.into_iter().collect();
    candle_core::safetensors::save(&map, path).map_err(|e| io(path, e))?;
    lerobot::files::set_created_mode(path).map_err(files_err)
}

fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>, TrainError> {
    candle_core::safetensors::load(path, device).map_err(|e| io(path, e))
}

/// The newest complete checkpoint of a run.
pub fn latest_checkpoint(run: &Path) -> Result<(PathBuf, u64), TrainError> {
    let latest = run.join("latest");
    let name = std::fs::read_to_string(&latest)
        .map_err(|e| io(&latest, format!("{e} (no checkpoint yet?)")))?;
    // `latest` is read back from disk: it must name a checkpoint, not a path.
    let name = lerobot::files::EntryName::new(name.trim())
        .map_err(|e| io(&latest, format!("does not name a checkpoint: {e}")))?;
    let dir = run.join("checkpoints").join(name.as_str());
    let state = dir.join("state.json");
    let text = std::fs::read_to_string(&state).map_err(|e| io(&state, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| io(&state, format!("not JSON: {e}")))?;
    let step = v["step"].as_u64().ok_or_else(|| io(&state, "no step"))?;
    Ok((dir, step))
}

fn save_checkpoint(
    run: &Path,
    cfg: &RunConfig,
    model: &Model,
    opt: &AdamW,
) -> Result<PathBuf, TrainError> {
    let base = run.join("checkpoints");
    let name = checkpoint_name(opt.step);
    let dir = base.join(&name);
    let tmp = base.join(format!("{name}.partial"));
    lerobot::files::remove_dir_within(run, &tmp).map_err(files_err)?;
    lerobot::files::create_dir_durably(&tmp).map_err(files_err)?;
    for (tensors, file) in [
        (model.params.tensors(), "model.safetensors"),
        (opt.state(), "optimizer.safetensors"),
    ] {
        let path = tmp.join(file);
        save_tensors(tensors, &path)?;
        std::fs::File::open(&path)
            .and_then(|f| f.sync_all())
            .map_err(|e| io(&path, e))?;
    }
    let state = json!({"format": "oxemix-train-checkpoint/1", "step": opt.step, "paradigm": cfg.model.paradigm});
    write_atomic(
        &tmp.join("state.json"),
        &serde_json::to_vec_pretty(&state).map_err(|e| TrainError(e.to_string()))?,
    )?;
    lerobot::files::remove_dir_within(run, &dir).map_err(files_err)?;
    lerobot::files::rename_durably(&tmp, &dir).map_err(files_err)?;
    write_atomic(&run.join("latest"), name.as_bytes())?;
    // Keep the newest `keep` checkpoints.
    let mut all: Vec<PathBuf> = std::fs::read_dir(&base)
        .map_err(|e| io(&base, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step-") && !n.ends_with(".partial"))
        })
        .collect();
    all.sort();
    let drop = all.len().saturating_sub(cfg.keep.max(1));
    // Best effort: an old checkpoint that cannot be removed costs disk, not the run.
    for p in &all[..drop] {
        let _ = lerobot::files::remove_dir_within(run, p);
    }
    Ok(dir)
}

/// Keeps the lines of `metrics.jsonl` up to `step` (a killed run may have logged steps past its
/// last checkpoint; the resumed run logs them again, identically).
fn truncate_metrics(path: &Path, step: u64) -> Result<(), TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write_atomic(path, kept.as_bytes())
}

fn config_json(cfg: &RunConfig) -> Result<Value, TrainError> {
    serde_json::to_value(cfg).map_err(|e| TrainError(e.to_string()))
}

/// Whether `cfg` may resume the run whose `config.json` is `config_path`: `Ok(true)` where it
/// extends the run (more `optim.steps`, nothing else different; the caller records the new
/// total), `Ok(false)` where it is the run's own, and an error naming each other difference with
/// both values. A caller can check a resume this way before it reads anything else.
pub fn check_resume(config_path: &Path, cfg: &RunConfig) -> Result<bool, TrainError> {
    let text = std::fs::read_to_string(config_path)
        .map_err(|e| io(config_path, format!("{e} (nothing to resume)")))?;
    let mut old: Value =
        serde_json::from_str(&text).map_err(|e| io(config_path, format!("not JSON: {e}")))?;
    // An older config.json compares with the fields it lacks at their defaults.
    if let Ok(parsed) = serde_json::from_value::<RunConfig>(old.clone()) {
        old = config_json(&parsed)?;
    }
    let diff = differing_settings(&old, &config_json(cfg)?);
    // More steps extend the run (the schedule decays over the new total from here on);
    // anything else would make it another run.
    let extends = !diff.is_empty()
        && diff.iter().all(|(path, _, _)| path == "optim.steps")
        && cfg.optim.steps >= old["optim"]["steps"].as_u64().unwrap_or(u64::MAX);
    if extends || diff.is_empty() {
        return Ok(extends);
    }
    let shown: Vec<String> = diff
        .iter()
        .take(8)
        .map(|(path, was, now)| format!("{path}: {was} in the run, {now} now"))
        .collect();
    let more = diff.len().saturating_sub(shown.len());
    Err(io(
        config_path,
        format!(
            "--resume with other settings than the run was started with ({}{}); only --steps may grow on a resume: start a new run for the others",
            shown.join("; "),
            if more > 0 { format!("; and {more} more") } else { String::new() }
        ),
    ))
}

/// Opens a run directory: a new one (refusing one that already holds a run), or with `resume`
/// the existing one, whose config must equal `cfg`. Returns the model, the optimiser and the
/// step to continue from.
pub fn open_run(
    run: &Path,
    cfg: &RunConfig,
    resume: bool,
    device: &Device,
) -> Result<(Model, AdamW), TrainError> {
    let config_path = run.join("config.json");
    let model = Model::new(cfg.model.clone(), cfg.seed, device)?;
    let mut opt = AdamW::new(&model.params, cfg.optim.clone())?;
    // A fine-tuning run starts from its --init weights; a resumed one with a checkpoint of its
    // own loads that instead (the pre-trained run need not be there any more).
    let own_checkpoint = resume && run.join("latest").is_file();
    if let (Some(init), false) = (&cfg.init, own_checkpoint) {
        let path = init.model_path()?;
        model
            .params
            .load_subset(&load_tensors(&path, device)?, &path.display().to_string())?;
    }
    if resume {
        if check_resume(&config_path, cfg)? {
            write_atomic(
                &config_path,
                &serde_json::to_vec_pretty(&config_json(cfg)?)
                    .map_err(|e| TrainError(e.to_string()))?,
            )?;
        }
        if run.join("latest").is_file() {
            let (dir, step) = latest_checkpoint(run)?;
            model.params.load(
                &load_tensors(&dir.join("model.safetensors"), device)?,
                &dir.join("model.safetensors").display().to_string(),
            )?;
            opt.load_state(
                &load_tensors(&dir.join("optimizer.safetensors"), device)?,
                step,
                &dir.join("optimizer.safetensors").display().to_string(),
            )?;
        }
        truncate_metrics(&run.join("metrics.jsonl"), opt.step)?;
    } else {
        if config_path.exists() {
            return Err(io(run, "already holds a run (config.json): pass --resume to continue it, or choose another --out"));
        }
        // A new run starts in a new or empty directory: nothing of someone else's is replaced.
        let foreign: Vec<String> = match std::fs::read_dir(run) {
            Ok(rd) => rd
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n != lerobot::files::LOCK_FILE)
                .collect(),
            Err(_) => Vec::new(),
        };
        if !foreign.is_empty() {
            return Err(io(
                run,
                format!(
                    "is not empty ({}): a new run needs a new or empty --out",
                    foreign.join(", ")
                ),
            ));
        }
        write_atomic(
            &config_path,
            &serde_json::to_vec_pretty(&config_json(cfg)?)
                .map_err(|e| TrainError(e.to_string()))?,
        )?;
        // After config.json: a run killed here can be resumed.
        lerobot::files::create_dir_durably(&run.join("checkpoints")).map_err(files_err)?;
    }
    Ok((model, opt))
}

/// Loads a run's newest checkpoint for evaluation or inference.
pub fn load_run(run: &Path, device: &Device) -> Result<(RunConfig, Model, u64), TrainError> {
    let cfg = RunConfig::read(&run.join("config.json"))?;
    let (dir, step) = latest_checkpoint(run)?;
    let path = dir.join("model.safetensors");
    check_checkpoint_size(&path, &cfg.model)?;
    let model = Model::new(cfg.model.clone(), cfg.seed, device)?;
    model
        .params
        .load(&load_tensors(&path, device)?, &path.display().to_string())?;
    Ok((cfg, model, step))
}

/// Held-out evaluation: `euler_steps` Euler steps from noise fixed by the seed and the sample's
/// place, so every evaluation of a run sees the same noise; per dataset (`names`, by
/// [`Sample::dataset`]) and overall.
pub fn evaluate(
    model: &Model,
    cfg: &RunConfig,
    names: &[String],
    samples: &[Sample],
) -> Result<EvalMetrics, TrainError> {
    let m = &model.config;
    let bs = cfg.batch.max(1);
    let mut by_dataset: BTreeMap<usize, Vec<&Sample>> = BTreeMap::new();
    for s in samples {
        by_dataset.entry(s.dataset).or_default().push(s);
    }
    let mut total = EvalSums::default();
    let mut per_dataset = BTreeMap::new();
    let mut c = 0u64;
    for (di, group) in by_dataset {
        let mut sums = EvalSums::default();
        for chunk in group.chunks(bs) {
            let chunk: Vec<Sample> = chunk.iter().map(|s| (*s).clone()).collect();
            let mut noise = Rng::keyed(cfg.seed, c, Stream::Eval);
            c += 1;
            let batch = make_batch(m, &chunk, 1, &mut noise);
            let (x, z_pred) = model.sample(&batch, batch.noise.clone(), cfg.euler_steps)?;
            let x = x.flatten_all()?.to_vec1::<f32>()?;
            sums.samples += chunk.len();
            for ((p, a), w) in x.iter().zip(&batch.actions).zip(&batch.mask) {
                sums.se += *w as f64 * (*p as f64 - *a as f64).powi(2);
                sums.valid += *w as f64;
            }
            if let Some(z) = z_pred {
                let z = z.flatten_all()?.to_vec1::<f32>()?;
                let w = m.latent_dim;
                for (s, sample) in chunk.iter().enumerate() {
                    let Some(fut) = &sample.z_fut else { continue };
                    for tok in 0..m.latent_tokens {
                        let off = (s * m.latent_tokens + tok) * w;
                        let (p, q) = (&z[off..off + w], &fut[tok * w..(tok + 1) * w]);
                        let dot: f64 = p.iter().zip(q).map(|(a, b)| *a as f64 * *b as f64).sum();
                        let np: f64 = p.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
                        let nq: f64 = q.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
                        sums.cos += 1.0 - dot / (np * nq).max(1e-12);
                        sums.cos_n += 1;
                        sums.lat_se += p
                            .iter()
                            .zip(q)
                            .map(|(a, b)| (*a as f64 - *b as f64).powi(2))
                            .sum::<f64>();
                        sums.lat_n += w;
                    }
                }
            }
            if let Some(l) = model.language_loss_of(&batch)? {
                sums.ce += l.to_scalar::<f32>()? as f64 * chunk.len() as f64;
                sums.ce_n += chunk.len();
            }
        }
        total.add(&sums);
        let name = names
            .get(di)
            .cloned()
            .unwrap_or_else(|| format!("dataset {di}"));
        per_dataset.insert(name, sums.metrics(m));
    }
    let mut out = total.metrics(m);
    out.per_dataset = per_dataset;
    Ok(out)
}

fn append_line(path: &Path, v: &Value) -> Result<(), TrainError> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| io(path, e))?;
    writeln!(f, "{v}").map_err(|e| io(path, e))
}

/// Trains `cfg` on `source` into `run` (a new directory, or with `resume` the run to continue),
/// calling `on_step` after every step.
pub fn train(
    run: &Path,
    cfg: &RunConfig,
    source: Arc<dyn Source>,
    resume: bool,
    device: &Device,
    on_step: &mut dyn FnMut(&StepMetrics),
) -> Result<Summary, TrainError> {
    check_shape(source.as_ref(), &cfg.model)?;
    if cfg.batch == 0 || cfg.replicas == 0 || cfg.euler_steps == 0 {
        return Err(TrainError(
            "batch, replicas and Euler steps must be at least 1".into(),
        ));
    }
    let lock =
        lerobot::files::WriterLock::acquire(&run.join(lerobot::files::LOCK_FILE), "this run")
            .map_err(files_err)?;
    let (model, mut opt) = open_run(run, cfg, resume, device)?;
    let first = opt.step;
    let eval_set = source.eval_samples()?;
    let names = source.datasets();
    let metrics = run.join("metrics.jsonl");
    // The loaders make the batches of the coming steps, one thread a core: loader j the steps
    // first + j, first + j + n, ..., each batch a function of the seed and its step alone, so
    // the run is the same whatever the number of threads.
    // (At most 8 threads, each one batch ahead: 16 batches in memory at most.)
    let n = std::thread::available_parallelism().map_or(1, |n| n.get().min(8));
    let (mut feeds, mut loaders) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for j in 0..n as u64 {
        let (tx, rx) = mpsc::sync_channel::<Result<crate::model::Batch, String>>(1);
        let (source, m, cfg) = (source.clone(), cfg.model.clone(), cfg.clone());
        loaders.push(std::thread::spawn(move || {
            let mut step = first + j;
            while step < cfg.optim.steps {
                let b =
                    training_batch(source.as_ref(), &m, cfg.batch, cfg.replicas, cfg.seed, step);
                if tx.send(b).is_err() {
                    break;
                }
                step += n as u64;
            }
        }));
        feeds.push(rx);
    }
    let mut history = Vec::new();
    let mut last_eval = None;
    let mut checkpoint = None;
    let mut timer = Instant::now();
    for step in first..cfg.optim.steps {
        let batch = feeds[((step - first) % n as u64) as usize]
            .recv()
            .map_err(|_| TrainError("the data loader stopped".into()))??;
        let losses = model.losses(&batch, cfg.weights)?;
        let grads = losses.total.backward()?;
        let info = opt.step(&grads)?;
        let scalar = |t: &Tensor| t.to_scalar::<f32>().map(|v| v as f64);
        let elapsed = timer.elapsed().as_secs_f64();
        timer = Instant::now();
        let m = StepMetrics {
            step: step + 1,
            loss: scalar(&losses.total)?,
            action: scalar(&losses.action)?,
            latent: losses.latent.as_ref().map(scalar).transpose()?,
            language: losses.language.as_ref().map(scalar).transpose()?,
            grad_norm: info.grad_norm,
            lr_context: info.lr_context,
            lr_expert: info.lr_expert,
            samples_per_s: cfg.batch as f64 / elapsed.max(1e-9),
        };
        if !m.loss.is_finite() {
            return Err(TrainError(format!(
                "step {}: the loss is {} (lower the learning rates?)",
                m.step, m.loss
            )));
        }
        let mut line = serde_json::to_value(&m).map_err(|e| TrainError(e.to_string()))?;
        // Timing is not part of what a resumed run reproduces.
        line.as_object_mut().map(|o| o.remove("samples_per_s"));
        append_line(&metrics, &line)?;
        on_step(&m);
        history.push(m);
        let done = step + 1 == cfg.optim.steps;
        if ((cfg.eval_every > 0 && (step + 1) % cfg.eval_every == 0) || done)
            && !eval_set.is_empty()
        {
            let e = evaluate(&model, cfg, &names, &eval_set)?;
            append_line(&metrics, &json!({"step": step + 1, "eval": e}))?;
            last_eval = Some(e);
        }
        if (cfg.save_every > 0 && (step + 1) % cfg.save_every == 0) || done {
            checkpoint = Some(save_checkpoint(run, cfg, &model, &opt)?);
        }
    }
    drop(feeds);
    for l in loaders {
        let _ = l.join();
    }
    lock.release().map_err(files_err)?;
    let checkpoint = match checkpoint {
        Some(c) => c,
        None => latest_checkpoint(run)?.0,
    };
    Ok(Summary {
        first_step: first,
        steps: opt.step,
        history,
        eval: last_eval,
        checkpoint,
        parameters: model.params.count(),
    })
}

/// The inference API: a trained checkpoint and what it needs to act.
pub struct Policy {
    pub config: RunConfig,
    pub model: Model,
    pub step: u64,
}

impl Policy {
    /// Loads the newest checkpoint of a run.
    pub fn load(run: &Path, device: &Device) -> Result<Policy, TrainError> {
        let (config, model, step) = load_run(run, device)?;
        Ok(Policy {
            config,
            model,
            step,
        })
    }

    /// The observation as one sample (actions zero), checked against the model.
    fn sample_of(&self, obs: &Observation) -> Result<Sample, TrainError> {
        let m = &self.model.config;
        let px = m.image_size * m.image_size * 3;
        if obs.image.len() != px {
            let side = m.image_size;
            return Err(TrainError(format!(
                "the image has {} bytes; this model reads {side}x{side} RGB = {px}",
                obs.image.len()
            )));
        }
        let z_cur = match (m.reads_latents(), obs.latent) {
            (false, _) => Vec::new(),
            (true, None) => {
                return Err(TrainError(format!(
                    "the {} model reads the current V-JEPA latent: give one",
                    m.paradigm.name()
                )))
            }
            (true, Some(z)) => {
                let n = m.latent_tokens * m.latent_dim;
                if z.len() != n {
                    return Err(TrainError(format!(
                        "the latent has {} values; this model reads {} x {} = {n}",
                        z.len(),
                        m.latent_tokens,
                        m.latent_dim
                    )));
                }
                z.to_vec()
            }
        };
        Ok(Sample {
            dataset: 0,
            task: obs.instruction.to_string(),
            image: obs.image.to_vec(),
            z_cur,
            z_fut: None,
            actions: vec![0.0; CHUNK * ACTION_DIM],
            mask: vec![0.0; CHUNK * ACTION_DIM],
            description: String::new(),
        })
    }

    /// The action description the language head writes for an observation (`lpi`/`lwpi`; an
    /// error for the others).
    pub fn describe(&self, obs: &Observation) -> Result<String, TrainError> {
        let sample = self.sample_of(obs)?;
        let batch = make_batch(&self.model.config, &[sample], 1, &mut Rng::new(0));
        Ok(self.model.describe(&batch.text, &batch.image)?)
    }

    /// 16 x 14 actions for one observation: `euler_steps` Euler steps from noise drawn with
    /// `seed`, then back into the units of `obs.dataset` with the statistics the run normalised
    /// that dataset with (normalised values where no dataset is named). Slots the target robot
    /// lacks are whatever the model says: apply your robot's mask.
    pub fn predict(
        &self,
        obs: &Observation,
        seed: u64,
    ) -> Result<[[f32; ACTION_DIM]; CHUNK], TrainError> {
        let stats = match obs.dataset {
            None => None,
            Some(name) => {
                let norm = self.config.normalization.as_ref().ok_or_else(|| {
                    TrainError(
                        "the run has no normalisation (it was not trained on a corpus)".into(),
                    )
                })?;
                Some(norm.get(name).ok_or_else(|| {
                    TrainError(format!(
                        "the run normalised no dataset '{name}' (it knows {})",
                        norm.datasets.keys().cloned().collect::<Vec<_>>().join(", ")
                    ))
                })?)
            }
        };
        let sample = self.sample_of(obs)?;
        let batch = make_batch(&self.model.config, &[sample], 1, &mut Rng::new(seed));
        let (x, _) = self
            .model
            .sample(&batch, batch.noise.clone(), self.config.euler_steps)?;
        let x = x.flatten_all()?.to_vec1::<f32>()?;
        let mut out = [[0f32; ACTION_DIM]; CHUNK];
        for (k, row) in out.iter_mut().enumerate() {
            for (s, v) in row.iter_mut().enumerate() {
                let a = x[k * ACTION_DIM + s];
                *v = match stats {
                    Some(st) if st.has(s) => st.denormalize(s, a as f64) as f32,
                    _ => a,
                };
            }
        }
        Ok(out)
    }
}

/// What a policy sees at one step.
pub struct Observation<'a> {
    /// The primary camera's frame, `image_size` x `image_size` RGB, row-major (the run's
    /// `config.json` says the size).
    pub image: &'a [u8],
    pub instruction: &'a str,
    /// The current V-JEPA latent, (tokens x width) as the model reads it (pooled as the run
    /// pools), for models that read one.
    pub latent: Option<&'a [f32]>,
    /// The dataset whose units the actions come back in; `None`: the normalised values.
    pub dataset: Option<&'a str>,
}
