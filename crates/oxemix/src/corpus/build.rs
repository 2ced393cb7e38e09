//! `oxemix build`: a mixture manifest in, a corpus of LeRobot v3.0 datasets out.
//!
//! The build runs in two stages (`prepare`, `assemble`), so that it can run in
//! parallel, be killed and resumed, and be spread over machines while its output stays the same.
//! `OUT/oxemix.json`, the corpus manifest, is written last; then the work directory goes. Every
//! episode is encoded on its own and assembled in source order, so the output does not depend on
//! `--jobs`, on interruptions, or (see [`super::merge`]) on `--shard`. One build at a time holds
//! `OUT` (`lock_corpus`).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use lerobot::writer::write_atomic;
use serde::Serialize;
use serde_json::{json, Value};

use super::assemble::assemble_all;
use super::prepare::prepare_all;
use super::sources::open_sources;
use super::{
    corpus_manifest, dataset_summaries, io_err, lock_corpus, BuildError, CorpusHead, DatasetRow,
    DatasetSummary, Shard, CORPUS_MANIFEST, WORK_DIR,
};
use crate::manifest::mixture::Mixture;
use crate::manifest::RotationDifference;

pub use super::BuildOptions;

/// What a build did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildSummary {
    pub output: String,
    pub mixture: String,
    pub shard: Shard,
    pub datasets: Vec<DatasetSummary>,
    pub episodes: u64,
    pub frames: u64,
    pub quarantined: u64,
    /// Episodes the mixture's filters left out, per reason, over all datasets.
    pub filtered: BTreeMap<String, u64>,
    /// Episodes prepared by this run (the rest were already done before a resume).
    pub prepared_now: u64,
    pub seconds: f64,
    pub frames_per_second: f64,
}

/// What a work directory was started for; a resume must match it.
fn plan_key(mixture: &Mixture, opts: &BuildOptions) -> Value {
    let enc = &opts.writer.encoder;
    json!({
        "tool": format!("oxemix {}", env!("CARGO_PKG_VERSION")),
        "manifest_hash": mixture.hash,
        "mixture": mixture.name,
        "shard": opts.shard,
        "encoder": {"codec": enc.codec.stream_name(), "gop": enc.gop, "crf": enc.crf, "preset": enc.preset, "x264_preset": enc.x264_preset},
        "data_files_size_in_mb": opts.writer.data_files_size_in_mb,
        "video_files_size_in_mb": opts.writer.video_files_size_in_mb,
        "chunks_size": opts.writer.chunks_size,
        "reencode": opts.reencode,
    })
}

/// Builds (or, with `resume`, finishes building) the corpus a mixture manifest describes.
pub fn build(opts: &BuildOptions) -> Result<BuildSummary, BuildError> {
    let start = Instant::now();
    let mut mixture = Mixture::load(
        &opts.mixture,
        opts.select.as_deref(),
        opts.data_root.as_deref(),
    )?;
    let rotation = opts.rotation.or(mixture.rotation).unwrap_or_default();
    if rotation != RotationDifference::Relative {
        for d in &mut mixture.datasets {
            d.manifest = d.manifest.clone().with_rotation_difference(rotation);
        }
        // Shards (and resumes) of the two conventions never mix: it is part of the hash.
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(mixture.hash.as_bytes());
        h.update(b"rotation=euler_difference");
        mixture.hash = format!("sha256:{:x}", h.finalize());
    }
    if opts.openvla_padding {
        for d in &mut mixture.datasets {
            d.manifest = d.manifest.clone().with_padding_valid(true);
        }
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(mixture.hash.as_bytes());
        h.update(b"padding=valid");
        mixture.hash = format!("sha256:{:x}", h.finalize());
    }
    let alpha = opts.alpha.unwrap_or(mixture.alpha);
    let out = &opts.out;
    let work = out.join(WORK_DIR);
    let parts = work.join("parts");
    let key = plan_key(&mixture, opts);
    let plan_path = work.join("build.json");
    if out.join(CORPUS_MANIFEST).is_file() {
        if opts.resume {
            return finished_summary(out, opts.shard, start);
        }
        return Err(io_err(out, "already holds a finished corpus (oxemix.json)"));
    }
    let lock = lock_corpus(out, "this corpus (a build)")?;
    if out.join(CORPUS_MANIFEST).is_file() {
        // Another build finished while this one waited to start.
        lock.release()?;
        if opts.resume {
            return finished_summary(out, opts.shard, start);
        }
        return Err(io_err(out, "already holds a finished corpus (oxemix.json)"));
    }
    let entries: Vec<std::ffi::OsString> = match std::fs::read_dir(out) {
        Ok(rd) => rd
            .map(|e| e.map(|e| e.file_name()))
            .collect::<Result<_, _>>()
            .map_err(|e| io_err(out, e))?,
        Err(_) => Vec::new(),
    };
    // A build killed before its plan was written left at most an empty work directory.
    let fresh =
        entries.is_empty() || (entries == [WORK_DIR] && !plan_path.exists() && !parts.exists());
    if !fresh {
        if !opts.resume {
            // --resume only where there is a build to continue: elsewhere it would lead to
            // another error.
            let a_build = plan_path.exists() || out.join(CORPUS_MANIFEST).is_file();
            return Err(io_err(
                out,
                if a_build {
                    "is not empty (it holds a build); pass --resume to continue it, or choose a new or empty --out"
                } else {
                    "is not empty and holds no oxemix build (no work directory, no oxemix.json): choose a new or empty --out"
                },
            ));
        }
        let text = std::fs::read_to_string(&plan_path)
            .map_err(|e| io_err(&plan_path, format!("cannot resume: {e}")))?;
        let was: Value = serde_json::from_str(&text).map_err(|e| io_err(&plan_path, e))?;
        if was != key {
            return Err(io_err(
                &plan_path,
                format!("cannot resume: the build there was started with other settings\n  there: {was}\n  now:   {key}"),
            ));
        }
    } else {
        write_atomic(&plan_path, key.to_string().as_bytes())?;
    }
    let sources = open_sources(&mixture, opts.shard, &opts.report)?;
    for s in &sources {
        tracing::info!(
            "{}: episodes {} to {} of {}",
            s.entry.name,
            s.range.0,
            s.range.1,
            store::describe(&s.entry.data)
        );
    }

    // Stage 1: prepare every episode not yet prepared, in parallel.
    let (frames_now, prepared_now) = prepare_all(&sources, &parts, opts, &opts.report)?;
    // Stage 2: assemble each dataset from its parts, in episode order.
    let assembled = assemble_all(&sources, &parts, out, &opts.writer, &opts.report)?;

    let rows: Vec<DatasetRow> = sources.iter().map(|s| DatasetRow::of(s.entry)).collect();
    let head = CorpusHead {
        mixture: mixture.name.clone(),
        manifest: mixture.path.display().to_string(),
        manifest_hash: mixture.hash.clone(),
        alpha,
        method: opts.global_quantiles,
        rotation,
        padding_valid: opts.openvla_padding,
        filters: mixture.filters.clone(),
    };
    let shard = (opts.shard.count > 1).then_some(opts.shard);
    corpus_manifest(&head, &rows, &assembled, shard)
        .write(out)
        .map_err(|e| BuildError::from(e).blame_resources())?;
    // The parts and the plan go, then the lock (still ours), then the emptied work directory.
    lerobot::files::remove_dir_within(out, &parts)?;
    lerobot::files::remove_file_within(out, &plan_path)?;
    lock.release()?;
    let _ = std::fs::remove_dir(&work);
    lerobot::files::sync_dir(out)?;

    let seconds = start.elapsed().as_secs_f64();
    let datasets = dataset_summaries(&rows, &assembled);
    let frames: u64 = datasets.iter().map(|d| d.frames).sum();
    let now = frames_now;
    Ok(BuildSummary {
        output: out.display().to_string(),
        mixture: mixture.name.clone(),
        shard: opts.shard,
        episodes: datasets.iter().map(|d| d.episodes).sum(),
        quarantined: datasets.iter().map(|d| d.quarantined).sum(),
        filtered: total_filtered(&datasets),
        frames,
        datasets,
        prepared_now,
        seconds,
        frames_per_second: now as f64 / seconds.max(1e-9),
    })
}

/// The filtered episodes of every dataset, per reason.
pub(crate) fn total_filtered(datasets: &[DatasetSummary]) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for d in datasets {
        for (reason, n) in &d.filtered {
            *out.entry(reason.clone()).or_default() += n;
        }
    }
    out
}

/// The summary of a build that had already finished (a `--resume` with nothing left to do).
fn finished_summary(out: &Path, shard: Shard, start: Instant) -> Result<BuildSummary, BuildError> {
    let v = crate::corpus::CorpusManifest::read(out)?;
    let datasets: Vec<DatasetSummary> = v
        .datasets
        .iter()
        .map(|d| DatasetSummary {
            name: d.name.clone(),
            episodes: d.episodes,
            frames: d.frames,
            quarantined: d.quarantined,
            filtered: d.filtered.clone(),
            video: d.video,
            fps: d.fps,
            hours: d.hours,
        })
        .collect();
    Ok(BuildSummary {
        output: out.display().to_string(),
        mixture: v.mixture.clone(),
        shard,
        episodes: datasets.iter().map(|d| d.episodes).sum(),
        frames: datasets.iter().map(|d| d.frames).sum(),
        quarantined: datasets.iter().map(|d| d.quarantined).sum(),
        filtered: total_filtered(&datasets),
        datasets,
        prepared_now: 0,
        seconds: start.elapsed().as_secs_f64(),
        frames_per_second: 0.0,
    })
}
