//! `oxemix latents --corpus DIR --weights FILE --offset 8`: V-JEPA 2 latents of every frame of
//! one camera of every dataset, and which frame's latent is the future one, beside each dataset:
//!
//! ```text
//! <dataset>/latents/
//!   meta.json                 how they were made (model config, weights hash, view, offset, ...)
//!   shard-00000.safetensors   tensor "latents": (rows, tokens, hidden) in --dtype
//!   index.parquet             episode_index, frame_index, shard, row,
//!                             future_frame_index, future_shard, future_row (null past the end)
//! ```
//!
//! A dataset's latents are written under `latents.partial/` and renamed into place when complete,
//! so a killed run leaves either finished latents or none; a re-run skips datasets whose
//! `meta.json` records the same settings and redoes the others.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::{ArrayRef, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use candle_core::{DType, Device, Tensor};
use corpus::latents::LatentsMeta;
use latents::preprocess::{preprocess, Pipeline};
use latents::{avg_pool_tokens, Config, Encoder};
use lerobot::LeRobotDataset;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::corpus::{io_err, BuildError};
use lerobot::writer::write_atomic;

pub use corpus::latents::Pool;

#[derive(Debug, Clone)]
pub struct LatentsOptions {
    pub corpus: PathBuf,
    pub weights: PathBuf,
    pub config: Config,
    pub offset: usize,
    /// The camera role (`primary`, `wrist`, ...).
    pub view: String,
    /// Encode every `stride`-th frame (their futures are encoded too).
    pub stride: usize,
    pub pool: Pool,
    pub dtype: DType,
    pub batch: usize,
    pub device: Device,
    pub pipeline: Pipeline,
    /// Rows per safetensors shard.
    pub shard_rows: usize,
    /// Progress on stderr: a bar, lines, or nothing.
    pub report: crate::corpus::progress::Report,
}

#[derive(Debug, Clone, Serialize)]
pub struct DatasetLatents {
    pub name: String,
    pub frames: u64,
    pub encoded: u64,
    pub bytes: u64,
    pub unchanged: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct LatentsSummary {
    pub corpus: String,
    pub datasets: Vec<DatasetLatents>,
    pub encoded: u64,
    pub bytes: u64,
    pub seconds: f64,
    pub frames_per_second: f64,
}

fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        _ => "f32",
    }
}

/// Parses `bf16`, `f16` or `f32`.
pub fn parse_dtype(s: &str) -> Result<DType, String> {
    match s {
        "bf16" => Ok(DType::BF16),
        "f16" => Ok(DType::F16),
        "f32" => Ok(DType::F32),
        _ => Err(format!("'{s}': use bf16, f16 or f32")),
    }
}

fn settings(o: &LatentsOptions, weights_hash: &str) -> LatentsMeta {
    LatentsMeta {
        format: corpus::latents::LATENTS_FORMAT.into(),
        model: "V-JEPA 2 encoder".into(),
        config: serde_json::to_value(&o.config).unwrap_or_default(),
        // The file's name and its hash, not the user's directory layout.
        weights: o
            .weights
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        weights_hash: weights_hash.into(),
        view: format!("observation.images.{}", o.view),
        offset: o.offset as u64,
        stride: o.stride as u64,
        pool: o.pool,
        dtype: dtype_name(o.dtype).into(),
        preprocess: match o.pipeline {
            Pipeline::Robot => "robot",
            Pipeline::Eval => "eval",
            Pipeline::Hf => "hf",
        }
        .into(),
        crop: o.config.crop_size as u64,
        tokens_per_frame: ((o.config.crop_size / o.config.patch_size).pow(2) / o.pool.k()) as u64,
        hidden: o.config.hidden_size as u64,
        index: corpus::latents::INDEX_COLUMNS
            .iter()
            .map(|c| c.to_string())
            .collect(),
    }
}

/// Encodes queued frames and appends their rows to the open shard.
struct Writer<'a> {
    enc: &'a Encoder,
    o: &'a LatentsOptions,
    dir: PathBuf,
    queue: Vec<f32>,
    queued: usize,
    rows: Vec<Tensor>,
    shard: usize,
    rows_in_shard: usize,
    bytes: u64,
}

impl Writer<'_> {
    fn push(&mut self, frame: Vec<f32>) -> Result<(usize, usize), BuildError> {
        let at = (self.shard, self.rows_in_shard + self.queued);
        self.queue.extend(frame);
        self.queued += 1;
        if self.queued >= self.o.batch || self.rows_in_shard + self.queued >= self.o.shard_rows {
            self.flush()?;
        }
        Ok(at)
    }

    fn flush(&mut self) -> Result<(), BuildError> {
        if self.queued == 0 {
            return Ok(());
        }
        let s = self.o.config.crop_size;
        let err = |e: candle_core::Error| BuildError::Plan(format!("latents: {e}"));
        let x = Tensor::from_vec(
            std::mem::take(&mut self.queue),
            (self.queued, 1, 3, s, s),
            &Device::Cpu,
        )
        .map_err(err)?
        .to_device(&self.o.device)
        .map_err(err)?;
        let y = self
            .enc
            .forward(&x)
            .map_err(|e| BuildError::Plan(e.to_string()))?;
        let y = if self.o.pool.k() > 1 {
            avg_pool_tokens(&y, self.o.pool.k()).map_err(|e| BuildError::Plan(e.to_string()))?
        } else {
            y
        };
        self.rows.push(
            y.to_dtype(self.o.dtype)
                .map_err(err)?
                .to_device(&Device::Cpu)
                .map_err(err)?,
        );
        self.rows_in_shard += self.queued;
        self.queued = 0;
        if self.rows_in_shard >= self.o.shard_rows {
            self.close_shard()?;
        }
        Ok(())
    }

    fn close_shard(&mut self) -> Result<(), BuildError> {
        if self.rows.is_empty() {
            return Ok(());
        }
        let err = |e: candle_core::Error| BuildError::Plan(format!("latents: {e}"));
        let t = Tensor::cat(&std::mem::take(&mut self.rows), 0).map_err(err)?;
        let path = self
            .dir
            .join(format!("shard-{:05}.safetensors", self.shard));
        let map = BTreeMap::from([("latents".to_string(), t)]);
        let map: std::collections::HashMap<_, _> = map.into_iter().collect();
        candle_core::safetensors::save(&map, &path).map_err(|e| io_err(&path, e))?;
        lerobot::files::set_created_mode(&path)?;
        self.bytes += std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        self.shard += 1;
        self.rows_in_shard = 0;
        Ok(())
    }
}

/// A frame the index lists.
struct Listed {
    episode: u64,
    frame: u64,
    length: u64,
}

fn dataset_latents(
    corpus: &Path,
    name: &str,
    root: &Path,
    enc: &Encoder,
    o: &LatentsOptions,
    weights_hash: &str,
    bar: &crate::corpus::progress::Stage,
) -> Result<DatasetLatents, BuildError> {
    let done = root.join("latents");
    let want = settings(o, weights_hash);
    if let Ok(was) = LatentsMeta::read(&done.join("meta.json")) {
        if was == want {
            let frames = lerobot::read_info(root)?.total_frames;
            return Ok(DatasetLatents {
                name: name.into(),
                frames,
                encoded: 0,
                bytes: 0,
                unchanged: true,
            });
        }
    }
    let ds = LeRobotDataset::open(root)?;
    let key = format!("observation.images.{}", o.view);
    if !ds.features.iter().any(|f| f.key == key && f.is_video()) {
        return Err(io_err(
            &root.join("meta/info.json"),
            format!("no video camera '{key}' (--view)"),
        ));
    }
    let partial = root.join("latents.partial");
    lerobot::files::remove_dir_within(corpus, &partial)?;
    lerobot::files::create_dir_durably(&partial)?;
    let mut w = Writer {
        enc,
        o,
        dir: partial.clone(),
        queue: Vec::new(),
        queued: 0,
        rows: Vec::new(),
        shard: 0,
        rows_in_shard: 0,
        bytes: 0,
    };
    let s = o.config.crop_size;
    // (episode, frame) -> (shard, row), and the frames the index lists.
    let mut at: BTreeMap<(u64, u64), (usize, usize)> = BTreeMap::new();
    let mut listed: Vec<Listed> = Vec::new();
    let mut frames = 0u64;
    // Which frames each episode needs: every stride-th, and the future of each.
    let mut plan: Vec<Vec<usize>> = Vec::with_capacity(ds.episodes.len());
    for rec in &ds.episodes {
        let n = rec.length as usize;
        frames += n as u64;
        let mut need = vec![false; n];
        for t in (0..n).step_by(o.stride.max(1)) {
            need[t] = true;
            listed.push(Listed {
                episode: rec.episode_index,
                frame: t as u64,
                length: n as u64,
            });
            if t + o.offset < n {
                need[t + o.offset] = true;
            }
        }
        plan.push((0..n).filter(|&t| need[t]).collect());
    }
    // Decoding and pre-processing run on a thread of their own (with its own dataset handle)
    // a few batches ahead, so the encoder (the GPU, with --device cuda) is not kept waiting.
    type Decoded = Result<(u64, usize, Vec<f32>), BuildError>;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Decoded>(4 * o.batch);
    std::thread::scope(|scope| -> Result<(), BuildError> {
        let plan = &plan;
        let key = &key;
        scope.spawn(move || {
            let ds = match LeRobotDataset::open(root) {
                Ok(ds) => ds,
                Err(e) => {
                    let _ = tx.send(Err(e.into()));
                    return;
                }
            };
            for (i, rec) in ds.episodes.iter().enumerate() {
                let cam = match ds.read_camera(i, key) {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = tx.send(Err(e.into()));
                        return;
                    }
                };
                for &t in &plan[i] {
                    let x = preprocess(
                        cam.frame(t),
                        cam.height as usize,
                        cam.width as usize,
                        s,
                        o.pipeline,
                    );
                    if tx.send(Ok((rec.episode_index, t, x))).is_err() {
                        return; // the encoder side stopped on an error
                    }
                }
            }
        });
        let mut last_episode = None;
        for item in rx {
            let (episode, t, x) = item?;
            let place = w.push(x)?;
            at.insert((episode, t as u64), place);
            if last_episode != Some(episode) {
                if last_episode.is_some() {
                    bar.inc(1);
                }
                last_episode = Some(episode);
            }
        }
        bar.inc(u64::from(last_episode.is_some()));
        Ok(())
    })?;
    w.flush()?;
    w.close_shard()?;
    let encoded = at.len() as u64;
    // The index: one row per listed frame, its future's place or nulls past the episode's end.
    let col = |f: &dyn Fn(&Listed) -> Option<i64>| -> ArrayRef {
        Arc::new(Int64Array::from(listed.iter().map(f).collect::<Vec<_>>()))
    };
    let place = |e: u64, t: u64| at.get(&(e, t)).copied();
    let off = o.offset as u64;
    let fut = |x: &Listed| (x.frame + off < x.length).then_some(x.frame + off);
    let columns = vec![
        col(&|x| Some(x.episode as i64)),
        col(&|x| Some(x.frame as i64)),
        col(&|x| place(x.episode, x.frame).map(|p| p.0 as i64)),
        col(&|x| place(x.episode, x.frame).map(|p| p.1 as i64)),
        col(&|x| fut(x).map(|t| t as i64)),
        col(&|x| fut(x).and_then(|t| place(x.episode, t)).map(|p| p.0 as i64)),
        col(&|x| fut(x).and_then(|t| place(x.episode, t)).map(|p| p.1 as i64)),
    ];
    let names = corpus::latents::INDEX_COLUMNS;
    let schema = Arc::new(Schema::new(
        names
            .iter()
            .enumerate()
            .map(|(i, n)| Field::new(*n, DataType::Int64, i >= 4))
            .collect::<Vec<_>>(),
    ));
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| io_err(&partial, e))?;
    let ipath = partial.join("index.parquet");
    let f = std::fs::File::create(&ipath).map_err(|e| io_err(&ipath, e))?;
    let mut pw =
        parquet::arrow::ArrowWriter::try_new(f, schema, None).map_err(|e| io_err(&ipath, e))?;
    pw.write(&batch).map_err(|e| io_err(&ipath, e))?;
    pw.close().map_err(|e| io_err(&ipath, e))?;
    write_atomic(&partial.join("meta.json"), want.to_json().as_bytes())?;
    lerobot::files::sync_tree(&partial)?;
    lerobot::files::remove_dir_within(corpus, &done)?;
    lerobot::files::rename_durably(&partial, &done)?;
    Ok(DatasetLatents {
        name: name.into(),
        frames,
        encoded,
        bytes: w.bytes,
        unchanged: false,
    })
}

/// Computes the latents of every dataset of the corpus.
pub fn latents_corpus(o: &LatentsOptions) -> Result<LatentsSummary, BuildError> {
    let start = Instant::now();
    if o.offset == 0 || o.stride == 0 || o.batch == 0 || o.shard_rows == 0 {
        return Err(BuildError::Plan(
            "--offset, --stride, --batch and shard rows must be positive".into(),
        ));
    }
    let per = (o.config.crop_size / o.config.patch_size).pow(2);
    if !per.is_multiple_of(o.pool.k()) {
        return Err(BuildError::Plan(format!(
            "{per} tokens per frame do not pool by {}",
            o.pool.k()
        )));
    }
    let bytes = std::fs::read(&o.weights).map_err(|e| io_err(&o.weights, e))?;
    let weights_hash = format!("sha256:{:x}", Sha256::digest(&bytes));
    drop(bytes);
    let enc = Encoder::load(o.config.clone(), &o.weights, o.dtype, &o.device)
        .map_err(|e| BuildError::Plan(e.to_string()))?;
    let lock = crate::corpus::lock_corpus(&o.corpus, "this corpus (latents)")?;
    let manifest = crate::corpus::CorpusManifest::read(&o.corpus)?;
    let datasets: Vec<(String, PathBuf, u64)> =
        crate::corpus::listed_datasets(&o.corpus, &manifest)?
            .into_iter()
            .filter_map(|d| Some((d.name, d.root?, d.entry.episodes)))
            .collect();
    let bar = o.report.stage(crate::corpus::progress::Start {
        command: "latents",
        stage: "latents",
        unit: "episodes",
        total: datasets.iter().map(|d| d.2).sum(),
        done: 0,
        parts: Vec::new(),
    });
    let mut out = Vec::new();
    for (name, root, _) in &datasets {
        out.push(dataset_latents(
            &o.corpus,
            name,
            root,
            &enc,
            o,
            &weights_hash,
            &bar,
        )?);
    }
    lock.release()?;
    drop(bar);
    let encoded: u64 = out.iter().map(|d| d.encoded).sum();
    let seconds = start.elapsed().as_secs_f64();
    Ok(LatentsSummary {
        corpus: o.corpus.display().to_string(),
        bytes: out.iter().map(|d| d.bytes).sum(),
        datasets: out,
        encoded,
        seconds,
        frames_per_second: encoded as f64 / seconds.max(1e-9),
    })
}
