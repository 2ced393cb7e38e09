//! `oxemix train`: the command line of the slim trainer (`crates/train`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use train::data::{Corpus, CorpusOptions, Language, Source};
use train::model::{ModelConfig, Paradigm};
use train::optim::OptimConfig;
use train::run::{evaluate, load_run, RunConfig, Stage};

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
    /// Token width, attention heads, DiT blocks, context blocks, MLP ratio.
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    #[arg(long, default_value_t = 8)]
    pub heads: usize,
    #[arg(long, default_value_t = 6)]
    pub depth: usize,
    #[arg(long, default_value_t = 2)]
    pub context_depth: usize,
    #[arg(long, default_value_t = 4)]
    pub mlp_ratio: usize,
    /// Task bytes read (longer tasks are cut).
    #[arg(long, default_value_t = 64)]
    pub text_len: usize,
    /// Description positions learned (BOS + bytes; longer descriptions are cut).
    #[arg(long, default_value_t = 128)]
    pub description_len: usize,
}

impl ModelSize {
    pub fn config(
        &self,
        paradigm: Paradigm,
        latent_tokens: usize,
        latent_dim: usize,
    ) -> ModelConfig {
        ModelConfig {
            paradigm,
            dim: self.dim,
            heads: self.heads,
            depth: self.depth,
            context_depth: self.context_depth,
            mlp_ratio: self.mlp_ratio,
            latent_tokens,
            latent_dim,
            text_len: self.text_len,
            description_len: self.description_len,
        }
    }
}

#[derive(Args)]
pub struct TrainArgs {
    /// A built corpus whose datasets have latents (`oxemix latents`).
    #[arg(long, required_unless_present = "eval")]
    corpus: Option<PathBuf>,
    /// pi (MindPI: actions only), lpi (+ action descriptions), wpi (+ future latents), lwpi (both).
    #[arg(long, default_value = "lwpi", value_parser = Paradigm::parse)]
    paradigm: Paradigm,
    /// The run directory (config.json, metrics.jsonl, checkpoints/).
    #[arg(long, required_unless_present = "eval")]
    out: Option<PathBuf>,
    /// Evaluate the newest checkpoint of this run on its held-out episodes and print the metrics.
    #[arg(long, conflicts_with_all = ["corpus", "out", "resume"])]
    eval: Option<PathBuf>,
    /// Continue the run in --out from its newest checkpoint (the same settings are required).
    #[arg(long)]
    resume: bool,
    /// pretrain (lambda_lat 1, lambda_lang 0.1) or finetune (lambda_lat 0.1, no language loss).
    #[arg(long, default_value = "pretrain", value_parser = Stage::parse)]
    stage: Stage,
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Samples per step (each replicated --replicas times with its own t and noise).
    #[arg(long, default_value_t = 8)]
    batch: usize,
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
    /// Linear warmup steps (default: 5000, or a tenth of --steps when that is less).
    #[arg(long)]
    warmup: Option<u64>,
    #[arg(long, default_value_t = 1e-8)]
    weight_decay: f64,
    /// Global gradient-norm clipping.
    #[arg(long, default_value_t = 1.0)]
    clip_norm: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    size: ModelSize,
    /// Description to learn: auto (text where the dataset has physical units, else integers),
    /// text or int.
    #[arg(long, default_value = "auto", value_parser = Language::parse)]
    language: Language,
    /// Fraction of each dataset's episodes held out for evaluation.
    #[arg(long, default_value_t = 0.1)]
    holdout: f64,
    #[arg(long, default_value_t = 256)]
    eval_samples: usize,
    /// Evaluate every N steps (and at the end); checkpoint every N steps (and at the end).
    #[arg(long, default_value_t = 500)]
    eval_every: u64,
    #[arg(long, default_value_t = 500)]
    save_every: u64,
    /// Checkpoints kept.
    #[arg(long, default_value_t = 3)]
    keep: usize,
    #[arg(long, default_value_t = 4)]
    euler_steps: usize,
    /// cpu or cuda:N (cuda needs a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Print the summary (or the evaluation) as JSON, without a progress bar.
    #[arg(long)]
    json: bool,
}

fn config(a: &TrainArgs, corpus: &Corpus) -> RunConfig {
    let (latent_tokens, latent_dim) = corpus.latent_shape();
    RunConfig {
        model: a.size.config(a.paradigm, latent_tokens, latent_dim),
        optim: OptimConfig {
            lr_context: a.lr_context,
            lr_expert: a.lr_expert,
            min_lr: a.min_lr,
            warmup: a.warmup.unwrap_or((a.steps / 10).min(5000)),
            steps: a.steps,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: a.weight_decay,
            clip_norm: a.clip_norm,
        },
        stage: a.stage,
        weights: a.stage.weights(),
        batch: a.batch,
        replicas: a.replicas,
        seed: a.seed,
        euler_steps: a.euler_steps,
        eval_every: a.eval_every,
        save_every: a.save_every,
        keep: a.keep,
        data: Some(corpus.options.clone()),
        normalization: Some(corpus.normalization.clone()),
    }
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
        let corpus = Corpus::open(data).map_err(anyhow::Error::msg)?;
        let e = evaluate(
            &model,
            &cfg,
            &corpus.eval_samples().map_err(anyhow::Error::msg)?,
        )?;
        if a.json {
            println!(
                "{}",
                serde_json::json!({"run": run, "step": step, "eval": e})
            );
        } else {
            println!(
                "{} at step {step}: {}",
                run.display(),
                serde_json::to_string(&e)?
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    let (Some(corpus_dir), Some(out)) = (&a.corpus, &a.out) else {
        anyhow::bail!("--corpus and --out are required");
    };
    let opts = CorpusOptions {
        // Absolute, so --eval works from anywhere.
        corpus: std::fs::canonicalize(corpus_dir)
            .with_context(|| format!("{}", corpus_dir.display()))?,
        holdout: a.holdout,
        eval_samples: a.eval_samples,
        language: a.language,
        seed: a.seed,
    };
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
    let cfg = config(&a, &corpus);
    if !a.json {
        for (name, train, held) in corpus.split_summary() {
            eprintln!("  {name:<28} {train:>8} training frames {held:>7} held out");
        }
    }
    let bar = if a.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(cfg.optim.steps).with_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}")
                .expect("valid template"),
        )
    };
    let source: Arc<dyn Source> = Arc::new(corpus);
    let summary = train::run::train(out, &cfg, source, a.resume, &device, &mut |m| {
        bar.set_position(m.step);
        bar.set_message(format!("loss {:.4} (action {:.4})", m.loss, m.action));
    })?;
    bar.finish_and_clear();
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
            println!("held-out: {}", serde_json::to_string(e)?);
        }
    }
    Ok(ExitCode::SUCCESS)
}
