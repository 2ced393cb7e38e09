//! `oxemix train`: the command line of the slim trainer (`crates/train`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use train::data::{ChunkTiming, Corpus, CorpusOptions, Language, NormMode, Source};
use train::model::{description_len_for, ModelConfig, Paradigm, Weights};
use train::optim::OptimConfig;
use train::run::{evaluate, load_run, Init, RunConfig, Stage};

/// `cpu` or `cuda:N`.
pub fn parse_device(d: &str) -> anyhow::Result<candle_core::Device> {
    if d == "cpu" {
        return Ok(candle_core::Device::Cpu);
    }
    let n: usize = d
        .strip_prefix("cuda:")
        .and_then(|n| n.parse().ok())
        .with_context(|| format!("--device '{d}': use cpu or cuda:N"))?;
    candle_core::Device::new_cuda(n)
        .with_context(|| format!("--device {d} (was oxemix built with --features cuda?)"))
}

/// The model's size (shared by `oxemix train` and `oxemix bench train`).
#[derive(Args, Clone, Debug)]
pub struct ModelSize {
    /// Token width of the action expert [default: the --init or resumed run's, else 256].
    #[arg(long)]
    pub dim: Option<usize>,
    /// Attention heads [default: the --init or resumed run's, else 8].
    #[arg(long)]
    pub heads: Option<usize>,
    /// DiT blocks of the action expert [default: the --init or resumed run's, else 6].
    #[arg(long)]
    pub depth: Option<usize>,
    /// Width of the context encoder's tokens (its attention runs at --dim, the keys and values
    /// the expert shares) [default: the --init or resumed run's, else 128].
    #[arg(long)]
    pub context_dim: Option<usize>,
    /// Context blocks (expert block i reads context block i, so at least --depth; more serve
    /// the language head alone) [default: the --init or resumed run's, else --depth].
    #[arg(long)]
    pub context_depth: Option<usize>,
    /// Hidden width of each MLP, as a multiple of its input width [default: the --init or
    /// resumed run's, else 4].
    #[arg(long)]
    pub mlp_ratio: Option<usize>,
    /// The current frame's side in pixels (the primary camera, scaled to a square) [default:
    /// the --init or resumed run's, else 64].
    #[arg(long)]
    pub image_size: Option<usize>,
    /// The image encoder's patch side in pixels [default: the --init or resumed run's, else 8].
    #[arg(long)]
    pub patch: Option<usize>,
    /// Task bytes read (longer tasks are cut) [default: the --init or resumed run's, else 64].
    #[arg(long)]
    pub text_len: Option<usize>,
    /// Description positions learned (BOS + bytes; longer descriptions are cut). Default: the
    /// resumed or --init run's; else the corpus's longest description and BOS, rounded up to a
    /// multiple of 64; 128 where there is no corpus (`oxemix bench train`).
    #[arg(long)]
    pub description_len: Option<usize>,
}

impl ModelSize {
    /// Each size as given, else `like`'s (the model of the run a command starts from or
    /// resumes, so `--init RUN` alone fine-tunes a model of RUN's shape), else the default.
    pub fn like(&self, like: Option<&ModelConfig>) -> ModelSize {
        let default = ModelConfig::default_size(Paradigm::Pi, false, (0, 0));
        let pick = |given: Option<usize>, field: fn(&ModelConfig) -> usize| {
            Some(given.unwrap_or_else(|| field(like.unwrap_or(&default))))
        };
        let depth = pick(self.depth, |m| m.depth);
        ModelSize {
            dim: pick(self.dim, |m| m.dim),
            heads: pick(self.heads, |m| m.heads),
            depth,
            context_dim: pick(self.context_dim, |m| m.context_dim),
            context_depth: self
                .context_depth
                .or(like.map(|m| m.context_depth))
                .or(depth),
            mlp_ratio: pick(self.mlp_ratio, |m| m.mlp_ratio),
            image_size: pick(self.image_size, |m| m.image_size),
            patch: pick(self.patch, |m| m.patch),
            text_len: pick(self.text_len, |m| m.text_len),
            description_len: self.description_len,
        }
    }

    pub fn config(
        &self,
        paradigm: Paradigm,
        current_latent: bool,
        (latent_tokens, latent_dim): (usize, usize),
    ) -> ModelConfig {
        let s = self.like(None);
        let get = |v: Option<usize>| v.unwrap_or_default();
        ModelConfig {
            paradigm,
            dim: get(s.dim),
            context_dim: get(s.context_dim),
            heads: get(s.heads),
            depth: get(s.depth),
            context_depth: get(s.context_depth),
            mlp_ratio: get(s.mlp_ratio),
            image_size: get(s.image_size),
            patch: get(s.patch),
            current_latent,
            latent_tokens,
            latent_dim,
            text_len: get(s.text_len),
            description_len: self.description_len.unwrap_or(
                ModelConfig::default_size(paradigm, current_latent, (0, 0)).description_len,
            ),
            longest_description: None,
            detach_action_kv: false,
            latent_source: None,
        }
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// A built corpus (with latents, `oxemix latents`, for wpi, lwpi and --current-latent).
    #[arg(long, required_unless_present = "eval")]
    corpus: Option<PathBuf>,
    /// pi (MindPI: actions only), lpi (+ action descriptions), wpi (+ future latents), lwpi (both).
    /// Every paradigm sees the primary camera's current frame and the task.
    #[arg(long, default_value = "lwpi", value_parser = super::choice(Paradigm::NAMES, Paradigm::parse))]
    paradigm: Paradigm,
    /// The paper's "action-only + current V-JEPA" control: pi (or lpi) with the current latents
    /// as the action expert's prefix, as wpi has them, and no future-latent loss.
    #[arg(long)]
    current_latent: bool,
    /// V-JEPA tokens averaged into one, counted on the encoder's tokens: auto (avg4 for lwpi,
    /// VLAFlow's AvgPool-k4; none otherwise), none, avg4, avg16. Latents pooled at extraction
    /// count towards it.
    #[arg(long, default_value = "auto")]
    latent_pool: String,
    /// Action statistics: dataset (each dataset's own q01/q99), embodiment (VLAFlow's: merged
    /// per embodiment tag, q01/q99 for OXE, min/max for OXE-AugE and RoboCOIN) or corpus (the
    /// corpus-wide q01/q99).
    #[arg(long, default_value = "dataset", value_parser = super::choice(NormMode::NAMES, NormMode::parse))]
    normalization: NormMode,
    /// Which step a chunk starts with: stored (a_t .. a_{t+15}, every dataset as the corpus
    /// stores it) or vlaflow (VLAFlow's delta mode: on the slots a LeRobot source's dataset
    /// derives from consecutive poses, OXE-AugE's and RoboCOIN's, [0, a_t .. a_{t+14}]).
    #[arg(long, default_value = "stored", value_parser = super::choice(ChunkTiming::NAMES, ChunkTiming::parse))]
    chunk_timing: ChunkTiming,
    /// Start from this run's newest checkpoint: its model weights only (a new optimiser and
    /// schedule), on this --corpus; heads this paradigm lacks are dropped. Latents made with
    /// another encoder, camera or offset than the run's are refused.
    #[arg(long)]
    init: Option<PathBuf>,
    /// The run directory (config.json, metrics.jsonl, checkpoints/).
    #[arg(long, required_unless_present = "eval")]
    out: Option<PathBuf>,
    /// Evaluate the newest checkpoint of this run on its held-out episodes and print the metrics.
    #[arg(long, conflicts_with_all = ["corpus", "out", "resume"])]
    eval: Option<PathBuf>,
    /// Continue the run in --out from its newest checkpoint (the same settings are required).
    #[arg(long)]
    resume: bool,
    /// The loss weights' presets: pretrain (lambda_act 1, lambda_lat 1, lambda_lang 0.1),
    /// finetune (1, 0.1, 0) or finetune-scratch (finetune's weights and warmup from random
    /// weights: the paper's "w/o PT" rows). Default: finetune with --init, else pretrain.
    #[arg(long, value_parser = super::choice(Stage::NAMES, Stage::parse))]
    stage: Option<Stage>,
    /// VLAFlow's detach_action_kv (the paper's stop-gradient ablation): the expert reads the
    /// context's keys and values detached, so only the language loss trains the context.
    #[arg(long)]
    detach_action_kv: bool,
    /// The action loss weight, replacing the --stage preset's.
    #[arg(long)]
    lambda_act: Option<f64>,
    /// The latent-prediction loss weight (wpi, lwpi), replacing the --stage preset's.
    #[arg(long)]
    lambda_lat: Option<f64>,
    /// The language loss weight (lpi, lwpi), replacing the --stage preset's.
    #[arg(long)]
    lambda_lang: Option<f64>,
    /// Optimiser steps.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Samples per step (each replicated --replicas times with its own t and noise).
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Copies of each sample in a step, each with its own flow time and noise.
    #[arg(long, default_value_t = 4)]
    replicas: usize,
    /// Peak learning rate of the context encoders (the paper's VLM: 1e-5).
    #[arg(long, default_value_t = 1e-5)]
    lr_context: f64,
    /// Peak learning rate of the action expert (1e-4).
    #[arg(long, default_value_t = 1e-4)]
    lr_expert: f64,
    /// The cosine schedule's floor (5e-7).
    #[arg(long, default_value_t = 5e-7)]
    min_lr: f64,
    /// Linear warmup steps (default: pre-training 5000 or a tenth of --steps when that is
    /// less; fine-tuning, --init or --stage finetune, 2% of --steps, the paper's 2k of 100k).
    #[arg(long)]
    warmup: Option<u64>,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 1e-8)]
    weight_decay: f64,
    /// Global gradient-norm clipping.
    #[arg(long, default_value_t = 1.0)]
    clip_norm: f64,
    /// Seed of the initial weights, the sampling and the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    size: ModelSize,
    /// Description to learn: auto (text where the dataset has physical units, else integers),
    /// text or int.
    #[arg(long, default_value = "auto", value_parser = super::choice(Language::NAMES, Language::parse))]
    language: Language,
    /// Fraction of each dataset's episodes held out for evaluation.
    #[arg(long, default_value_t = 0.1)]
    holdout: f64,
    /// Held-out samples an evaluation draws.
    #[arg(long, default_value_t = 256)]
    eval_samples: usize,
    /// Evaluate every N steps (and at the end).
    #[arg(long, default_value_t = 500)]
    eval_every: u64,
    /// Checkpoint every N steps (and at the end).
    #[arg(long, default_value_t = 500)]
    save_every: u64,
    /// Checkpoints kept.
    #[arg(long, default_value_t = 3)]
    keep: usize,
    /// Euler steps from noise to action at evaluation.
    #[arg(long, default_value_t = 4)]
    euler_steps: usize,
    /// cpu or cuda:N (cuda needs a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    progress: super::ProgressArgs,
    /// Print the summary (or the evaluation) as JSON (and no progress unless --progress asks
    /// for it).
    #[arg(long)]
    json: bool,
}

/// The held-out numbers overall on one line, then one line per dataset.
/// Held-out metrics as text: the whole set's on one line, then a line per dataset.
fn eval_lines(e: &train::EvalMetrics) -> String {
    let line = |e: &train::EvalMetrics| {
        let mut parts = vec![format!("action MSE {:.4}", e.action_mse)];
        if let Some(d) = e.latent_cosine_distance {
            parts.push(format!("latent cosine distance {d:.4}"));
        }
        if let Some(m) = e.latent_mse {
            parts.push(format!("latent MSE {m:.4}"));
        }
        if let Some(ce) = e.language_ce {
            parts.push(format!("description cross-entropy {ce:.4} nats"));
        }
        let samples = super::count(e.samples as u64, "sample");
        format!("{} ({samples})", parts.join(", "))
    };
    let mut out = line(e);
    for (name, d) in &e.per_dataset {
        out.push_str(&format!("\n  {name}: {}", line(d)));
    }
    out
}

/// A language paradigm learns the integer form, which must be normalised as the run
/// normalises its actions: every dataset's `meta/oxemix.json` must record
/// `verbalize --stats` equal to `--normalization`.
fn check_verbalized_with(
    corpus: &Corpus,
    dir: &std::path::Path,
    mode: NormMode,
) -> anyhow::Result<()> {
    let want = serde_json::to_value(mode)?;
    let want = want.as_str().unwrap_or_default();
    for (name, _, _) in corpus.split_summary() {
        let root = dir.join(&name);
        let path = root.join(corpus::provenance::PROVENANCE_PATH);
        if !path.is_file() {
            continue;
        }
        let v = corpus::provenance::Provenance::read(&root)?;
        let record = v.verbalize.unwrap_or_default();
        if let Some(got) = record["options"]["stats"].as_str() {
            if got != want {
                anyhow::bail!(
                    "{}: {name}'s integer descriptions were normalised with --stats {got}, and this run normalises its actions with --normalization {want}: re-run `oxemix verbalize --corpus {} --stats {want}`, or train with --normalization {got}",
                    path.display(),
                    dir.display()
                );
            }
        }
    }
    Ok(())
}

/// A run directory's config.json; `None` where it has none.
fn run_config_of(run: &std::path::Path) -> anyhow::Result<Option<RunConfig>> {
    let path = run.join("config.json");
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(RunConfig::read(&path)?))
}

/// With `--resume`, the config.json of the run in `--out`.
fn stored_config(a: &TrainArgs) -> anyhow::Result<Option<RunConfig>> {
    match a.out.as_ref().filter(|_| a.resume) {
        Some(out) => run_config_of(out),
        None => Ok(None),
    }
}

/// The pooling `--latent-pool` asks for, as encoder tokens a token: `auto` is the `--init`
/// run's pooling when there is one (its latent positions are per token), else avg4 for `lwpi`
/// and none otherwise.
fn latent_pool(a: &TrainArgs) -> anyhow::Result<usize> {
    if let (Some(run), "auto") = (&a.init, a.latent_pool.as_str()) {
        let cfg = run_config_of(run)?
            .with_context(|| format!("--init {}: no config.json", run.display()))?;
        if let Some(d) = cfg.data.filter(|d| d.latents) {
            return Ok(d.latent_pool);
        }
    }
    Ok(match a.latent_pool.as_str() {
        "auto" if a.paradigm == Paradigm::Lwpi => 4,
        "auto" | "none" => 1,
        "avg4" => 4,
        "avg16" => 16,
        other => anyhow::bail!("--latent-pool '{other}': use auto, none, avg4 or avg16"),
    })
}

/// `--stage`, else the resumed run's, else finetune with `--init` and pretrain without.
fn stage(a: &TrainArgs, stored: Option<&RunConfig>) -> anyhow::Result<Stage> {
    let default = if a.init.is_some() {
        Stage::Finetune
    } else {
        Stage::Pretrain
    };
    let stage = a.stage.or(stored.map(|c| c.stage)).unwrap_or(default);
    if stage == Stage::FinetuneScratch && a.init.is_some() {
        anyhow::bail!("--stage finetune-scratch trains from random weights (the paper's \"w/o PT\" rows): drop --init, or use --stage finetune");
    }
    Ok(stage)
}

fn weights(a: &TrainArgs, stage: Stage) -> Weights {
    let preset = stage.weights();
    Weights {
        action: a.lambda_act.unwrap_or(preset.action),
        latent: a.lambda_lat.unwrap_or(preset.latent),
        language: a.lambda_lang.unwrap_or(preset.language),
    }
}

/// Description positions: `--description-len`, else the resumed run's, else the `--init` run's
/// (the positions are learned), else what holds the corpus's longest description whole.
fn description_len(
    a: &TrainArgs,
    stored: Option<&RunConfig>,
    facts: &CorpusFacts,
) -> anyhow::Result<usize> {
    if let Some(n) = a
        .size
        .description_len
        .or(stored.map(|c| c.model.description_len))
    {
        return Ok(n);
    }
    if let Some(run) = &a.init {
        if let Some(cfg) = run_config_of(run)? {
            return Ok(cfg.model.description_len);
        }
    }
    Ok(description_len_for(facts.longest_description))
}

/// The sizes of the model to train: as given, else those of the run resumed or started from
/// (`--init`), else the defaults.
fn model_size(a: &TrainArgs) -> anyhow::Result<ModelSize> {
    let base = match stored_config(a)? {
        Some(c) => Some(c.model),
        None => match &a.init {
            Some(run) => run_config_of(run)?.map(|c| c.model),
            None => None,
        },
    };
    Ok(a.size.like(base.as_ref()))
}

/// What a run's settings take from its corpus: read from the opened corpus, or, to check a
/// resume before the corpus is read, as the resumed run recorded them.
struct CorpusFacts<'a> {
    /// Models without latents get a placeholder shape; nothing reads it.
    latent: (usize, usize),
    longest_description: usize,
    latent_source: Option<train::model::LatentSource>,
    options: CorpusOptions,
    normalization: Option<train::data::Normalization>,
    /// The corpus itself, for the warning about descriptions the model cuts.
    corpus: Option<&'a Corpus>,
}

impl CorpusFacts<'_> {
    fn of(corpus: &Corpus) -> CorpusFacts<'_> {
        CorpusFacts {
            latent: corpus.latent_shape().unwrap_or((1, 1)),
            longest_description: corpus.longest_description(),
            latent_source: corpus.latent_source().cloned(),
            options: corpus.options.clone(),
            normalization: Some(corpus.normalization.clone()),
            corpus: Some(corpus),
        }
    }

    /// The resumed run's facts, with the corpus options of this command: `open_run` checks
    /// the corpus's own again once it is read.
    fn recorded(run: &RunConfig, options: &CorpusOptions) -> CorpusFacts<'static> {
        CorpusFacts {
            latent: (run.model.latent_tokens, run.model.latent_dim),
            longest_description: run.model.longest_description.unwrap_or(0),
            latent_source: run.model.latent_source.clone(),
            options: options.clone(),
            normalization: run.normalization.clone(),
            corpus: None,
        }
    }
}

fn config(a: &TrainArgs, size: &ModelSize, facts: &CorpusFacts) -> anyhow::Result<RunConfig> {
    let stored = stored_config(a)?;
    let mut model = size.config(a.paradigm, a.current_latent, facts.latent);
    model.description_len = description_len(a, stored.as_ref(), facts)?;
    model.longest_description = a.paradigm.language().then_some(facts.longest_description);
    model.detach_action_kv = a.detach_action_kv;
    model.latent_source = facts.latent_source.clone();
    model.check().map_err(anyhow::Error::msg)?;
    let stage = stage(a, stored.as_ref())?;
    let weights = weights(a, stage);
    if let (Some(corpus), true) = (
        facts.corpus,
        model.paradigm.language() && weights.language > 0.0,
    ) {
        let (cut, all) = corpus.descriptions_cut(model.description_len);
        if cut > 0 {
            eprintln!(
                "warning: {cut} of {all} descriptions are longer than the {} bytes --description-len {} holds (the longest has {}): the language head learns them cut",
                model.description_len - 1,
                model.description_len,
                corpus.longest_description()
            );
        }
    }
    // A resumed run keeps its warmup unless --warmup says otherwise: derived from --steps, it
    // would change with them, and more --steps are how a run is extended.
    let stored_warmup = stored.as_ref().map(|c| c.optim.warmup);
    let init = match (&a.init, stored.and_then(|c| c.init)) {
        // Resuming: the checkpoint the run started from, as its config.json records it (the
        // pre-trained run may have saved newer ones since).
        (Some(run), Some(stored))
            if std::fs::canonicalize(run).ok().as_ref() == Some(&stored.run) =>
        {
            Some(stored)
        }
        (Some(run), _) => {
            Some(Init::resolve(run, &model).with_context(|| format!("--init {}", run.display()))?)
        }
        (None, _) => None,
    };
    let finetune = init.is_some() || stage.fine_tunes();
    let warmup = a.warmup.or(stored_warmup).unwrap_or(if finetune {
        a.steps / 50
    } else {
        (a.steps / 10).min(5000)
    });
    Ok(RunConfig {
        model,
        optim: OptimConfig {
            lr_context: a.lr_context,
            lr_expert: a.lr_expert,
            min_lr: a.min_lr,
            warmup,
            steps: a.steps,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: a.weight_decay,
            clip_norm: a.clip_norm,
        },
        stage,
        weights,
        batch: a.batch,
        replicas: a.replicas,
        seed: a.seed,
        euler_steps: a.euler_steps,
        eval_every: a.eval_every,
        save_every: a.save_every,
        keep: a.keep,
        data: Some(facts.options.clone()),
        normalization: facts.normalization.clone(),
        init,
    })
}

pub fn run(a: TrainArgs) -> anyhow::Result<ExitCode> {
    train::tune_allocator();
    let device = parse_device(&a.device)?;
    if let Some(run) = &a.eval {
        let (cfg, model, step) = load_run(run, &device)?;
        let data = cfg
            .data
            .clone()
            .with_context(|| format!("{}: the run was not trained on a corpus", run.display()))?;
        // The run's own statistics: held-out targets scaled as its training scaled them.
        let corpus =
            Corpus::open_with(data, cfg.normalization.as_ref()).map_err(anyhow::Error::msg)?;
        let e = evaluate(
            &model,
            &cfg,
            &corpus.datasets(),
            &corpus.eval_samples().map_err(anyhow::Error::msg)?,
        )?;
        if a.json {
            println!(
                "{}",
                serde_json::json!({"run": run, "step": step, "eval": e})
            );
        } else {
            println!("{} at step {step}: {}", run.display(), eval_lines(&e));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let (Some(corpus_dir), Some(out)) = (&a.corpus, &a.out) else {
        anyhow::bail!("--corpus and --out are required");
    };
    // The model's sizes, once: each as given, else the resumed or --init run's.
    let size = model_size(&a)?;
    let opts = CorpusOptions {
        // Absolute, so --eval works from anywhere.
        corpus: std::fs::canonicalize(corpus_dir)
            .with_context(|| format!("{}", corpus_dir.display()))?,
        holdout: a.holdout,
        eval_samples: a.eval_samples,
        language: a.language,
        seed: a.seed,
        image_size: size.image_size.unwrap_or_default(),
        latents: a.paradigm.latent() || a.current_latent,
        latent_pool: latent_pool(&a)?,
        normalization: a.normalization,
        chunk_timing: a.chunk_timing,
    };
    // A resume whose settings differ is refused before the corpus is read (which takes a while
    // for a large one); the corpus's own facts are checked again once it is.
    if let Some(stored) = stored_config(&a)? {
        train::run::check_resume(
            &out.join("config.json"),
            &config(&a, &size, &CorpusFacts::recorded(&stored, &opts))?,
        )?;
    }
    let corpus = Corpus::open(opts).map_err(anyhow::Error::msg)?;
    let bare = corpus.without_descriptions();
    if a.paradigm.language() && !bare.is_empty() {
        anyhow::bail!(
            "{}: --paradigm {} learns the action descriptions, and {} has none (run `oxemix verbalize --corpus {}`, or check --language)",
            corpus_dir.display(),
            a.paradigm.name(),
            bare.join(", "),
            corpus_dir.display()
        );
    }
    if a.paradigm.language() {
        check_verbalized_with(&corpus, corpus_dir, a.normalization)?;
    }
    let cfg = config(&a, &size, &CorpusFacts::of(&corpus))?;
    if !a.json {
        for (name, train, held) in corpus.split_summary() {
            eprintln!("  {name:<28} {train:>8} training frames {held:>7} held out");
        }
    }
    let bar = a
        .progress
        .report(a.json)?
        .stage(oxemix::corpus::progress::Start {
            command: "train",
            stage: "train",
            unit: "steps",
            total: cfg.optim.steps,
            done: 0,
            parts: Vec::new(),
        });
    let source: Arc<dyn Source> = Arc::new(corpus);
    let summary = train::run::train(out, &cfg, source, a.resume, &device, &mut |m| {
        bar.set_position(m.step);
        bar.set_message(&format!("loss {:.4} (action {:.4})", m.loss, m.action));
    })?;
    drop(bar);
    let last = summary.history.last();
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "run": out,
                "paradigm": cfg.model.paradigm,
                "parameters": summary.parameters,
                "first_step": summary.first_step,
                "steps": summary.steps,
                "loss": last.map(|m| m.loss),
                "eval": summary.eval,
                "checkpoint": summary.checkpoint,
            })
        );
    } else {
        println!(
            "{} ({}, {} parameters): steps {}..{}, last loss {}, checkpoint {}",
            out.display(),
            cfg.model.paradigm.name(),
            summary.parameters,
            summary.first_step,
            summary.steps,
            last.map_or("-".into(), |m| format!("{:.4}", m.loss)),
            summary.checkpoint.display()
        );
        if let Some(e) = &summary.eval {
            println!("held-out: {}", eval_lines(e));
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_out_metrics_read_as_text_a_line_a_dataset() {
        let one = |samples, action_mse| train::EvalMetrics {
            samples,
            action_mse,
            latent_cosine_distance: None,
            latent_mse: None,
            language_ce: None,
            per_dataset: Default::default(),
        };
        let mut all = one(46, 1.96798);
        all.language_ce = Some(2.5);
        all.per_dataset.insert("bridge_orig".into(), one(1, 1.9078));
        assert_eq!(
            eval_lines(&all),
            "action MSE 1.9680, description cross-entropy 2.5000 nats (46 samples)\n  bridge_orig: action MSE 1.9078 (1 sample)"
        );
    }
}
