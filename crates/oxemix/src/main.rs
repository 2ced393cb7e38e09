//! The `oxemix` command line: argument parsing and output; the work is in the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use oxemix::bench::{write_bench, WriteBenchOptions};
use oxemix::lerobot_writer::WriterOptions;
use oxemix::synthetic::SyntheticSpec;
use video::{Codec, EncoderConfig};

mod train_cmd;

#[derive(Parser)]
#[command(
    name = "oxemix",
    version,
    about = "Builds VLA pre-training corpora in the LeRobot v3.0 format"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check LeRobot v3.0 datasets against every rule lerobot's loader relies on.
    Validate {
        /// Dataset directories (each holding meta/info.json).
        #[arg(required = true)]
        datasets: Vec<PathBuf>,
        /// Print one JSON report per dataset instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Convert a LeRobot v2.1/v3.0 dataset, or an RLDS dataset through a source manifest, into a
    /// new LeRobot v3.0 dataset.
    Convert {
        /// The source: a LeRobot dataset directory, or a TFDS dataset version directory.
        source: PathBuf,
        /// The source manifest (manifests/*.toml), required for RLDS sources.
        #[arg(long)]
        manifest: Option<PathBuf>,
        /// Leave out (and list) episodes that fail to read or map instead of stopping.
        #[arg(long)]
        skip_bad: bool,
        /// The output directory (must not exist or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Convert only the first N episodes.
        #[arg(long)]
        episodes: Option<usize>,
        #[command(flatten)]
        encoding: Encoding,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Show what a source holds: a TFDS/RLDS directory's feature tree, splits, shards and first
    /// episode, or a LeRobot dataset's features.
    Inspect {
        /// A TFDS dataset version directory (with features.json) or a LeRobot dataset directory.
        path: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Build a corpus from a mixture manifest: every source read, mapped into the 14-D action
    /// space and written as one LeRobot v3.0 dataset per source, plus the corpus manifest
    /// oxemix.json with the sampling probabilities and corpus-wide statistics.
    Build {
        /// The mixture manifest (manifests/oxemix.toml, manifests/sample.toml, ...).
        #[arg(long)]
        manifest: PathBuf,
        /// A named mixture of the file ([mixtures.NAME]), instead of all its datasets.
        #[arg(long)]
        mixture: Option<String>,
        /// Replaces {data_root} in the manifest's data paths.
        #[arg(long, env = "OXEMIX_DATA_ROOT")]
        data_root: Option<PathBuf>,
        /// The corpus directory (new or empty, unless --resume).
        #[arg(long)]
        out: PathBuf,
        /// Worker threads (default: all cores). The output does not depend on it.
        #[arg(long)]
        jobs: Option<usize>,
        /// Build only shard I of N (0-based, "I/N"); join the shards with `oxemix merge`.
        #[arg(long, value_parser = oxemix::build::Shard::parse)]
        shard: Option<oxemix::build::Shard>,
        /// Continue an interrupted build in --out.
        #[arg(long)]
        resume: bool,
        /// Stop at the first bad episode instead of quarantining it.
        #[arg(long)]
        strict: bool,
        /// Sampling exponent: p_i ~ (w_i * n_i)^alpha (default: the mixture's, else 1).
        #[arg(long)]
        alpha: Option<f64>,
        /// Corpus-wide q01/q99: merged (quantiles of all valid values) or min-max-of-datasets
        /// (VLAFlow's min of q01 / max of q99).
        #[arg(long, default_value = "merged", value_parser = parse_global_quantiles)]
        global_quantiles: oxemix::build::GlobalQuantiles,
        #[command(flatten)]
        encoding: Encoding,
        /// Print the summary as JSON (and no progress bars).
        #[arg(long)]
        json: bool,
    },
    /// Join the corpora of the shards of one build into one corpus, without re-encoding video.
    Merge {
        /// The shard corpora (any order; every shard exactly once).
        #[arg(required = true)]
        corpora: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        jobs: Option<usize>,
        #[command(flatten)]
        encoding: Encoding,
        #[arg(long)]
        json: bool,
    },
    /// Add LAP-style descriptions of each frame's 16-step action chunk to every dataset of a
    /// corpus (annotation.action_text in cm and degrees, annotation.action_int as 1000-bin
    /// integers), or, with --parse, turn a description back into numbers.
    Verbalize {
        /// The corpus directory (with oxemix.json).
        #[arg(long, required_unless_present = "parse")]
        corpus: Option<PathBuf>,
        /// Parse a description (either form) and print its numbers as JSON.
        #[arg(long, conflicts_with = "corpus")]
        parse: Option<String>,
        /// 1000 (uniform bins) or 1001 (LAP's and VLAFlow's rounding to 1001 levels).
        #[arg(long, default_value_t = 1000)]
        int_levels: u32,
        /// Round rotations to multiples of this many degrees (the paper: 5; LAP: 10).
        #[arg(long, default_value_t = 5.0)]
        rot_step: f64,
        /// Describe both arms ("Left arm: ... Right arm: ...") where the left arm has data.
        #[arg(long)]
        bimanual: bool,
        /// Normalise with the corpus's q01/q99 (what the trainer uses) or each dataset's own.
        #[arg(long, default_value = "corpus", value_parser = ["corpus", "dataset"])]
        stats: String,
        #[arg(long)]
        jobs: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Precompute V-JEPA 2 latents of one camera of every frame, and the frame `--offset` ahead,
    /// beside each dataset of a corpus (<dataset>/latents/: safetensors shards + index.parquet).
    Latents {
        #[arg(long)]
        corpus: PathBuf,
        /// HuggingFace VJEPA2Model safetensors (e.g. facebook/vjepa2-vitl-fpc64-256's
        /// model.safetensors); its config.json beside it is used unless --model names a preset.
        #[arg(long)]
        weights: PathBuf,
        /// vitl, vith, vitg or vitg-384 (default: config.json beside the weights, else vitl).
        #[arg(long)]
        model: Option<String>,
        #[arg(long, default_value_t = 8)]
        offset: usize,
        /// The camera role (primary, secondary, wrist, ...).
        #[arg(long, default_value = "primary")]
        view: String,
        #[arg(long, default_value_t = 1)]
        stride: usize,
        /// none, avg4 (every 4 adjacent tokens averaged: 256 -> 64) or avg16.
        #[arg(long, default_value = "none", value_parser = oxemix::latents_corpus::Pool::parse)]
        pool: oxemix::latents_corpus::Pool,
        /// bf16, f16 or f32 (compute and storage).
        #[arg(long, default_value = "bf16")]
        dtype: String,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// cpu or cuda:N (cuda needs a build with --features cuda).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// robot (largest centred square, V-JEPA 2-AC) or eval (short side, centre crop).
        #[arg(long, default_value = "robot")]
        preprocess: String,
        /// Rows per safetensors shard.
        #[arg(long, default_value_t = 4096)]
        shard_rows: usize,
        #[arg(long)]
        json: bool,
    },
    /// Train the slim flow-matching action expert on a corpus with latents, in one of VLAFlow's
    /// four paradigms (pi, lpi, wpi, lwpi); or evaluate a run (--eval RUN).
    Train(train_cmd::TrainArgs),
    /// Show what a corpus is made of: hours and trajectories per dataset and group, as markdown
    /// (printed and written to DIR/report.md) and an SVG bar chart (DIR/report.svg), and what
    /// was quarantined.
    Report {
        /// A corpus directory (with oxemix.json).
        corpus: PathBuf,
        /// Where to write the chart (default: CORPUS/report.svg).
        #[arg(long)]
        svg: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Read every episode of a LeRobot dataset, every camera frame decoded (one thread).
    ReadLerobot {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Read and CDR-decode every supported message of MCAP files.
    ReadMcap {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Read the files this many times over.
        #[arg(long, default_value_t = 1)]
        repeat: usize,
        #[arg(long)]
        json: bool,
    },
    /// Time the V-JEPA 2 encoder on random single-frame inputs (frames/s), for comparing with
    /// transformers (bench/latents_cpu.py) on the same weights.
    Latents {
        /// HuggingFace VJEPA2Model safetensors with its config.json beside it.
        #[arg(long)]
        weights: PathBuf,
        #[arg(long, default_value_t = 4)]
        batch: usize,
        /// Timed batches (after one warm-up batch).
        #[arg(long, default_value_t = 3)]
        iters: usize,
        #[arg(long, default_value = "f32")]
        dtype: String,
        #[arg(long)]
        json: bool,
    },
    /// Time full training steps (forward, backward, clipping, AdamW) of the trainer's model on a
    /// fixed random batch, for comparing with the same model in PyTorch (bench/train_torch.py).
    Train {
        #[arg(long, default_value = "lwpi", value_parser = train::Paradigm::parse)]
        paradigm: train::Paradigm,
        #[command(flatten)]
        size: train_cmd::ModelSize,
        /// Latent tokens and width a frame (64 x 1024: ViT-L with AvgPool-k4).
        #[arg(long, default_value_t = 64)]
        latent_tokens: usize,
        #[arg(long, default_value_t = 1024)]
        latent_dim: usize,
        #[arg(long, default_value_t = 8)]
        batch: usize,
        #[arg(long, default_value_t = 4)]
        replicas: usize,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Leave glibc's allocator settings alone (see train::tune_allocator).
        #[arg(long)]
        plain_allocator: bool,
        #[arg(long)]
        json: bool,
    },
    /// Read and fully decode a TFDS/RLDS split (every feature, every image), shards in parallel.
    ReadRlds {
        /// The TFDS dataset version directory.
        dir: PathBuf,
        #[arg(long, default_value = "train")]
        split: String,
        /// Worker threads (default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Write N DROID-shaped episodes (three 180x320 cameras by default) and time the writer
    /// against the codec alone.
    Write {
        #[arg(long, default_value_t = 8)]
        episodes: usize,
        /// Frames per episode.
        #[arg(long, default_value_t = 120)]
        frames: usize,
        #[arg(long, default_value_t = 3)]
        cameras: usize,
        #[arg(long, default_value_t = 180)]
        height: u32,
        #[arg(long, default_value_t = 320)]
        width: u32,
        #[arg(long, default_value_t = 15)]
        fps: u32,
        /// Working directory for the outputs.
        #[arg(long)]
        out: PathBuf,
        /// Also dump the raw frames here, for bench/run.sh's Python and ffmpeg runs.
        #[arg(long)]
        raw: Option<PathBuf>,
        #[command(flatten)]
        encoding: Encoding,
        #[arg(long)]
        json: bool,
    },
}

/// Video and file settings of the LeRobot writer (defaults: lerobot's).
#[derive(Args, Clone)]
struct Encoding {
    /// Camera codec: av1 (libsvtav1) or h264 (libx264).
    #[arg(long, default_value = "av1")]
    codec: Codec,
    #[arg(long, default_value_t = 30)]
    crf: u32,
    /// SVT-AV1 preset.
    #[arg(long, default_value_t = 12)]
    preset: u32,
    #[arg(long, default_value_t = 2)]
    gop: u32,
    /// Roll data parquet files over at this size.
    #[arg(long, default_value_t = 100.0)]
    data_file_size_mb: f64,
    /// Roll video files over at this size.
    #[arg(long, default_value_t = 200.0)]
    video_file_size_mb: f64,
}

impl Encoding {
    fn options(&self) -> WriterOptions {
        WriterOptions {
            encoder: EncoderConfig {
                codec: self.codec,
                crf: self.crf,
                preset: self.preset,
                gop: self.gop,
                x264_preset: None,
            },
            data_files_size_in_mb: self.data_file_size_mb,
            video_files_size_in_mb: self.video_file_size_mb,
            ..WriterOptions::default()
        }
    }
}

fn parse_global_quantiles(s: &str) -> Result<oxemix::build::GlobalQuantiles, String> {
    match s {
        "merged" => Ok(oxemix::build::GlobalQuantiles::Merged),
        "min-max-of-datasets" => Ok(oxemix::build::GlobalQuantiles::MinMaxOfDatasets),
        _ => Err(format!("'{s}': use merged or min-max-of-datasets")),
    }
}

fn pool(jobs: Option<usize>) -> anyhow::Result<rayon::ThreadPool> {
    let mut b = rayon::ThreadPoolBuilder::new();
    if let Some(j) = jobs {
        b = b.num_threads(j.max(1));
    }
    Ok(b.build()?)
}

fn print_datasets(datasets: &[oxemix::build::DatasetSummary]) {
    for d in datasets {
        println!(
            "  {:<28} {:>7} episodes {:>9} frames {:>8.2} h at {} fps, {} quarantined",
            d.name, d.episodes, d.frames, d.hours, d.fps, d.quarantined
        );
    }
}

fn main() -> ExitCode {
    // Before any thread: the codecs' environment is set once, here, and never again.
    video::init_process();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Validate { datasets, json } => {
            let mut all_ok = true;
            for root in &datasets {
                let report = oxemix::validate::validate(root);
                all_ok &= report.ok();
                if json {
                    println!("{}", serde_json::to_string(&report)?);
                } else if report.ok() {
                    println!(
                        "{}: ok ({} episodes, {} frames)",
                        root.display(),
                        report.episodes,
                        report.frames
                    );
                } else {
                    for p in &report.problems {
                        println!("{}: {p}", root.display());
                    }
                    println!("{}: {} problem(s)", root.display(), report.problems.len());
                }
            }
            Ok(if all_ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Command::Convert {
            source,
            manifest,
            skip_bad,
            out,
            episodes,
            encoding,
            json,
        } if source.join("features.json").is_file() => {
            let manifest = manifest.context("an RLDS source needs --manifest (see manifests/)")?;
            let summary = oxemix::convert::convert_rlds(
                &source,
                &manifest,
                &out,
                encoding.options(),
                episodes,
                skip_bad,
                |_, _| {},
            )
            .with_context(|| format!("converting {}", source.display()))?;
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                for s in &summary.skipped {
                    eprintln!("skipped {}: {}", s.episode, s.reason);
                }
                println!(
                    "converted {} (RLDS, {}) -> {}: {} episodes, {} frames, {} skipped, in {:.1} s ({:.0} frames/s)",
                    summary.source,
                    summary.manifest,
                    summary.output,
                    summary.episodes,
                    summary.frames,
                    summary.skipped.len(),
                    summary.seconds,
                    summary.frames_per_second
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Convert {
            source,
            out,
            episodes,
            encoding,
            json,
            ..
        } => {
            let total = ingest::lerobot::read_info(&source)
                .map(|i| episodes.map_or(i.total_episodes, |n| i.total_episodes.min(n as u64)))
                .unwrap_or(0);
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} episodes, {msg} [{elapsed} < {eta}]",
                )
                .expect("valid template"),
            );
            let mut frames = 0u64;
            let started = std::time::Instant::now();
            let summary =
                oxemix::convert::convert(&source, &out, encoding.options(), episodes, |done, f| {
                    frames += f;
                    bar.set_position(done as u64);
                    bar.set_message(format!(
                        "{:.0} frames/s",
                        frames as f64 / started.elapsed().as_secs_f64()
                    ));
                })
                .with_context(|| format!("converting {}", source.display()))?;
            bar.finish_and_clear();
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "converted {} ({}) -> {}: {} episodes, {} frames in {:.1} s ({:.0} frames/s)",
                    summary.source,
                    summary.source_version,
                    summary.output,
                    summary.episodes,
                    summary.frames,
                    summary.seconds,
                    summary.frames_per_second
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Build {
            manifest,
            mixture,
            data_root,
            out,
            jobs,
            shard,
            resume,
            strict,
            alpha,
            global_quantiles,
            encoding,
            json,
        } => {
            let opts = oxemix::build::BuildOptions {
                mixture: manifest,
                select: mixture,
                data_root,
                out,
                shard: shard.unwrap_or(oxemix::build::Shard::WHOLE),
                resume,
                strict,
                writer: encoding.options(),
                alpha,
                global_quantiles,
                progress: !json,
            };
            let summary = pool(jobs)?.install(|| oxemix::build::build(&opts))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "built {} (mixture {}, shard {}/{}) in {:.1} s: {} episodes, {} frames, {} quarantined; \
                     {} episodes prepared by this run at {:.0} frames/s",
                    summary.output,
                    summary.mixture,
                    summary.shard.index,
                    summary.shard.count,
                    summary.seconds,
                    summary.episodes,
                    summary.frames,
                    summary.quarantined,
                    summary.prepared_now,
                    summary.frames_per_second
                );
                print_datasets(&summary.datasets);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Merge {
            corpora,
            out,
            jobs,
            encoding,
            json,
        } => {
            let summary = pool(jobs)?
                .install(|| oxemix::merge::merge(&corpora, &out, &encoding.options()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "merged {} corpora into {} in {:.1} s: {} episodes, {} frames",
                    summary.inputs.len(),
                    summary.output,
                    summary.seconds,
                    summary.episodes,
                    summary.frames
                );
                print_datasets(&summary.datasets);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Verbalize {
            parse: Some(text),
            int_levels,
            ..
        } => {
            let t = text.trim();
            let out = if !t.is_empty() && t.chars().all(|c| c.is_ascii_digit() || c.is_whitespace())
            {
                serde_json::json!({"form": "int", "levels": int_levels,
                    "normalized": oxemix::verbalize::parse_int(t, int_levels)?})
            } else {
                let (left, right) = oxemix::verbalize::parse_text(t)?;
                serde_json::json!({"form": "text", "left": left, "right": right})
            };
            println!("{}", serde_json::to_string_pretty(&out)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Verbalize {
            corpus,
            int_levels,
            rot_step,
            bimanual,
            stats,
            jobs,
            json,
            ..
        } => {
            let corpus = corpus.context("--corpus or --parse is required")?;
            let opts = oxemix::verbalize::Options {
                int_levels,
                rot_step,
                bimanual,
                stats: if stats == "dataset" {
                    oxemix::verbalize::StatsSource::Dataset
                } else {
                    oxemix::verbalize::StatsSource::Corpus
                },
            };
            let summary = pool(jobs)?
                .install(|| oxemix::verbalize_corpus::verbalize_corpus(&corpus, &opts, !json))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                println!(
                    "verbalized {}: {} frames in {:.2} s ({:.0} descriptions/s)",
                    summary.corpus,
                    summary.frames,
                    summary.seconds,
                    summary.descriptions_per_second
                );
                for d in &summary.datasets {
                    println!(
                        "  {:<28} {:>9} frames  {}",
                        d.name,
                        d.frames,
                        match (d.unchanged, d.text) {
                            (true, _) => "unchanged (already verbalized with these options)",
                            (false, true) => "text and integers",
                            (false, false) => "integers only (actions not physical)",
                        }
                    );
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Latents {
            corpus,
            weights,
            model,
            offset,
            view,
            stride,
            pool,
            dtype,
            batch,
            device,
            preprocess,
            shard_rows,
            json,
        } => {
            let config = match model {
                Some(m) => latents::Config::preset(&m).with_context(|| {
                    format!("unknown --model '{m}' (vitl, vith, vitg, vitg-384)")
                })?,
                None => {
                    let c = weights.with_file_name("config.json");
                    if c.is_file() {
                        serde_json::from_str(&std::fs::read_to_string(&c)?)
                            .with_context(|| format!("{}: not a V-JEPA 2 config", c.display()))?
                    } else {
                        latents::Config::vit_large()
                    }
                }
            };
            let device = train_cmd::parse_device(&device)?;
            let opts = oxemix::latents_corpus::LatentsOptions {
                corpus,
                weights,
                config,
                offset,
                view,
                stride,
                pool,
                dtype: oxemix::latents_corpus::parse_dtype(&dtype).map_err(anyhow::Error::msg)?,
                batch,
                device,
                pipeline: match preprocess.as_str() {
                    "robot" => latents::preprocess::Pipeline::Robot,
                    "eval" => latents::preprocess::Pipeline::Eval,
                    p => anyhow::bail!("--preprocess '{p}': use robot or eval"),
                },
                shard_rows,
                progress: !json,
            };
            let s = oxemix::latents_corpus::latents_corpus(&opts)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                println!(
                    "latents for {}: {} frames encoded, {:.1} MB, in {:.1} s ({:.1} frames/s)",
                    s.corpus,
                    s.encoded,
                    s.bytes as f64 / 1e6,
                    s.seconds,
                    s.frames_per_second
                );
                for d in &s.datasets {
                    println!(
                        "  {:<28} {:>9} frames {:>9} encoded{}",
                        d.name,
                        d.frames,
                        d.encoded,
                        if d.unchanged { "  (unchanged)" } else { "" }
                    );
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Train(args) => train_cmd::run(args),
        Command::Report { corpus, svg, json } => {
            let report = oxemix::report::report(&corpus)?;
            let md = report.markdown();
            let svg = svg.unwrap_or_else(|| corpus.join("report.svg"));
            oxemix::lerobot_writer::write_atomic(&svg, report.svg().as_bytes())?;
            oxemix::lerobot_writer::write_atomic(&corpus.join("report.md"), md.as_bytes())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{md}");
                println!("\nchart: {}", svg.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Inspect { path, json } => {
            let report = oxemix::inspect::inspect(&path)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", oxemix::inspect::render(&report));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            which: BenchCommand::ReadLerobot { dir, json },
        } => {
            let r = oxemix::bench::read_lerobot_bench(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{}: {} episodes, {} frames, {} camera frames decoded in {:.2} s wall, {:.2} s cpu: \
                     {:.0} camera frames/s, {:.0} per cpu-s",
                    r.source, r.episodes, r.frames, r.decoded, r.wall_s, r.cpu_s, r.per_s, r.per_cpu_s
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            which:
                BenchCommand::ReadMcap {
                    files,
                    repeat,
                    json,
                },
        } => {
            let r = oxemix::bench::read_mcap_bench(&files, repeat)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} files, {} messages decoded, {:.1} MB in {:.2} s wall, {:.2} s cpu: {:.0} messages/s, {:.1} MB/s",
                    r.episodes,
                    r.decoded,
                    r.bytes as f64 / 1e6,
                    r.wall_s,
                    r.cpu_s,
                    r.per_s,
                    r.bytes as f64 / 1e6 / r.wall_s.max(1e-9)
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            which:
                BenchCommand::Latents {
                    weights,
                    batch,
                    iters,
                    dtype,
                    json,
                },
        } => {
            let c = weights.with_file_name("config.json");
            let config: latents::Config = serde_json::from_str(&std::fs::read_to_string(&c)?)
                .with_context(|| format!("{}: not a V-JEPA 2 config", c.display()))?;
            let dtype = oxemix::latents_corpus::parse_dtype(&dtype).map_err(anyhow::Error::msg)?;
            let dev = candle_core::Device::Cpu;
            let enc = latents::Encoder::load(config.clone(), &weights, dtype, &dev)?;
            let s = config.crop_size;
            let x = candle_core::Tensor::randn(0f32, 1f32, (batch, 1, 3, s, s), &dev)?;
            enc.forward(&x)?;
            let (t0, c0) = (std::time::Instant::now(), oxemix::bench::cpu_seconds());
            for _ in 0..iters {
                enc.forward(&x)?;
            }
            let (wall, cpu) = (
                t0.elapsed().as_secs_f64(),
                oxemix::bench::cpu_seconds() - c0,
            );
            let frames = (batch * iters) as f64;
            let r = serde_json::json!({
                "hidden": config.hidden_size, "layers": config.num_hidden_layers, "crop": s,
                "tokens_per_frame": (s / config.patch_size).pow(2), "batch": batch, "frames": frames,
                "threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
                "wall_s": wall, "cpu_s": cpu, "frames_per_s": frames / wall, "frames_per_cpu_s": frames / cpu,
            });
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{r}");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            which:
                BenchCommand::Train {
                    paradigm,
                    size,
                    latent_tokens,
                    latent_dim,
                    batch,
                    replicas,
                    steps,
                    plain_allocator,
                    json,
                },
        } => {
            let cfg = size.config(paradigm, latent_tokens, latent_dim);
            let r = oxemix::bench::train_bench(cfg, batch, replicas, steps, plain_allocator)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{} parameters, batch {} x {} replicas: {:.3} steps/s, {:.2} samples/s ({} steps, {:.2} s wall, {:.2} CPU-s, {} threads)",
                    r.parameters, r.batch, r.replicas, r.steps_per_s, r.samples_per_s, r.steps, r.wall_s, r.cpu_s, r.threads
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            which:
                BenchCommand::ReadRlds {
                    dir,
                    split,
                    jobs,
                    json,
                },
        } => {
            let threads =
                jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let r = oxemix::bench::read_rlds_bench(&dir, &split, threads)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "{}: {} episodes, {} steps, {} images from {} shards on {} threads: {:.2} s wall, {:.2} s cpu, \
                     {:.1} episodes/s, {:.0} steps/s, {:.0} steps/cpu-s ({} errors)",
                    r.dataset, r.episodes, r.steps, r.images, r.shards, r.threads, r.wall_s, r.cpu_s,
                    r.episodes_per_s, r.steps_per_s, r.steps_per_cpu_s, r.errors
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            which:
                BenchCommand::Write {
                    episodes,
                    frames,
                    cameras,
                    height,
                    width,
                    fps,
                    out,
                    raw,
                    encoding,
                    json,
                },
        } => {
            let mut spec = SyntheticSpec::droid_like(frames);
            spec.cameras.truncate(cameras.max(1));
            while spec.cameras.len() < cameras {
                spec.cameras
                    .push(format!("observation.images.extra_{}", spec.cameras.len()));
            }
            spec.height = height;
            spec.width = width;
            let result = write_bench(&WriteBenchOptions {
                episodes,
                spec,
                fps: video::FrameRate::whole(fps).context("--fps must be at least 1")?,
                writer: encoding.options(),
                out,
                raw,
            })?;
            if json {
                println!("{}", serde_json::to_string_pretty(&result)?);
            } else {
                println!(
                    "{} episodes, {} frames of {} cameras {}x{} ({}):",
                    result.episodes,
                    result.frames,
                    result.cameras,
                    result.height,
                    result.width,
                    result.codec
                );
                for (name, p) in [
                    ("oxemix writer", &result.oxemix),
                    ("codec alone", &result.codec_only),
                    ("all but codec", &result.non_codec_only),
                ] {
                    println!(
                        "  {name:<14} {:>7.2} s wall {:>7.2} s cpu {:>8.1} frames/s {:>8.1} frames/cpu-s",
                        p.wall_s, p.cpu_s, p.frames_per_s, p.frames_per_cpu_s
                    );
                }
                println!(
                    "  non-codec share of the writer's CPU time: {:.1}%",
                    result.non_codec_share * 100.0
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
