//! `oxemix verbalize --corpus DIR`: adds `annotation.action_text` and `annotation.action_int` to
//! every frame of every dataset of a corpus (the descriptions of [`crate::annotate::verbalize`]).
//!
//! A dataset is rewritten beside itself and swapped in: under `DIR/.oxemix-verbalize/<dataset>/`
//! the new copy gets its rewritten data parquet files, `meta/info.json` (two more string features),
//! `meta/modality.json` (with them as annotations) and `meta/oxemix.json` (how the descriptions
//! were made); every other file is hard-linked, so
//! the videos are neither copied nor touched. Once the copy is complete a `staged` marker is
//! written and the directories are swapped by two renames. A run killed before the marker leaves
//! the dataset as it was (the next run starts that dataset again); one killed after it is finished
//! by the next run, which sees the marker. A dataset whose `meta/oxemix.json` already records the
//! same options and statistics is left alone, so a second run changes nothing.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use arrow_array::{ArrayRef, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use lerobot::arrow_values::extend_numeric;
use lerobot::nested_parquet_files;
use lerobot::Values;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use rayon::prelude::*;
use serde::Serialize;
use serde_json::{json, Value};

use crate::annotate::verbalize::{
    int_form, text_form, Chunk, Norm, Options, CHUNK, INT_KEY, TEXT_KEY,
};
use crate::corpus::{io_err, listed_datasets, BuildError, CorpusManifest, CORPUS_MANIFEST};
use corpus::provenance::{Provenance, PROVENANCE_PATH};
use lerobot::writer::{huggingface_features, write_atomic, LeRobotWriter};

const WORK_DIR: &str = ".oxemix-verbalize";

#[derive(Debug, Clone, Serialize)]
pub struct DatasetVerbalized {
    pub name: String,
    pub frames: u64,
    /// Whether the natural-language form was written (physical units) or left empty.
    pub text: bool,
    /// Already verbalised with these options: nothing was done.
    pub unchanged: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct VerbalizeSummary {
    pub corpus: String,
    pub datasets: Vec<DatasetVerbalized>,
    /// Frames described by this run.
    pub frames: u64,
    pub seconds: f64,
    pub descriptions_per_second: f64,
}

fn read_json(path: &Path) -> Result<Value, BuildError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    serde_json::from_str(&text).map_err(|e| io_err(path, format!("not JSON: {e}")))
}

/// What a dataset's descriptions are made with: the corpus-wide q01/q99 the text form is
/// clipped with, and the statistics the integer form is normalised with (the trainer's).
pub struct Norms {
    pub text: Norm,
    pub int: Norm,
}

fn norm_of(low: &[f64], high: &[f64]) -> Norm {
    let mut norm = Norm {
        q01: [f64::NAN; 14],
        q99: [f64::NAN; 14],
    };
    for d in 0..14 {
        norm.q01[d] = low.get(d).copied().unwrap_or(f64::NAN);
        norm.q99[d] = high.get(d).copied().unwrap_or(f64::NAN);
    }
    norm
}

/// What `meta/oxemix.json` records about the descriptions (and what makes a re-run a no-op).
fn record(opts: &Options, norms: &Norms, text: bool) -> Value {
    let opt = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
    let list = |v: &[f64; 14]| v.iter().map(|&v| opt(v)).collect::<Vec<_>>();
    json!({
        "chunk": CHUNK,
        "options": opts,
        "q01": list(&norms.int.q01),
        "q99": list(&norms.int.q99),
        "text_clip": {"q01": list(&norms.text.q01), "q99": list(&norms.text.q99)},
        "features": {"text": TEXT_KEY, "int": INT_KEY},
        "action_text": if text {
            "right arm (both with bimanual), physical units: cm and degrees"
        } else {
            "empty: the dataset's manifest declares its actions not physical (joint-space or unitless), so only the integer form is written"
        },
    })
}

/// Rewrites one data parquet file with the two description columns, one row group per row group.
fn rewrite_data_file(
    src: &Path,
    dst: &Path,
    norms: &Norms,
    opts: &Options,
    text: bool,
) -> Result<u64, BuildError> {
    let file = File::open(src).map_err(|e| io_err(src, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| io_err(src, e))?;
    let groups = builder.metadata().num_row_groups();
    let old_schema = builder.schema().clone();
    let keep: Vec<usize> = (0..old_schema.fields().len())
        .filter(|&i| {
            let n = old_schema.field(i).name();
            n != TEXT_KEY && n != INT_KEY
        })
        .collect();
    let mut fields: Vec<Field> = keep.iter().map(|&i| old_schema.field(i).clone()).collect();
    fields.push(Field::new(TEXT_KEY, DataType::Utf8, true));
    fields.push(Field::new(INT_KEY, DataType::Utf8, true));
    let mut metadata: HashMap<String, String> = old_schema
        .metadata()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    metadata.insert(
        "huggingface".into(),
        huggingface_features(&fields).to_string(),
    );
    let schema = Arc::new(Schema::new(fields).with_metadata(metadata));
    let partial = dst.with_extension("parquet.partial");
    let out = lerobot::files::create_partial(&partial)?;
    let mut writer =
        ArrowWriter::try_new(out, schema.clone(), Some(LeRobotWriter::parquet_props()))
            .map_err(|e| io_err(&partial, e))?;
    let mut frames = 0u64;
    for g in 0..groups {
        let file = File::open(src).map_err(|e| io_err(src, e))?;
        let reader = ParquetRecordBatchReaderBuilder::try_new(file)
            .and_then(|b| b.with_row_groups(vec![g]).with_batch_size(1 << 20).build())
            .map_err(|e| io_err(src, e))?;
        let batches: Vec<RecordBatch> = reader
            .collect::<Result<_, _>>()
            .map_err(|e| io_err(src, e))?;
        let batch = arrow_select::concat::concat_batches(&old_schema, &batches)
            .map_err(|e| io_err(src, e))?;
        let n = batch.num_rows();
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .cloned()
                .ok_or_else(|| io_err(src, format!("no '{name}' column")))
        };
        let rows: Vec<usize> = (0..n).collect();
        let mut action = Values::F32(Vec::new());
        let mut mask = Values::F32(Vec::new());
        extend_numeric(col("action")?.as_ref(), &rows, 14, &mut action)
            .map_err(|e| io_err(src, format!("action: {e}")))?;
        extend_numeric(col("mask.action")?.as_ref(), &rows, 14, &mut mask)
            .map_err(|e| io_err(src, format!("mask.action: {e}")))?;
        let mut episode = Values::I64(Vec::new());
        extend_numeric(col("episode_index")?.as_ref(), &rows, 1, &mut episode)
            .map_err(|e| io_err(src, format!("episode_index: {e}")))?;
        let (Values::F32(action), Values::F32(mask), Values::I64(episode)) =
            (action, mask, episode)
        else {
            unreachable!("extend_numeric keeps the output's type")
        };
        // A valid value needs statistics to be described by: null or missing ones for a slot
        // that has data are an inconsistent corpus, refused rather than described as anything.
        for (i, (&m, &a)) in mask.iter().zip(&action).enumerate() {
            let slot = i % 14;
            if m != 0.0 && a.is_finite() {
                let which = if !norms.int.covers(slot) {
                    Some("the dataset's own statistics (the integer form's)")
                } else if text && !norms.text.covers(slot) {
                    Some("oxemix.json's stats.action (the text form's clip)")
                } else {
                    None
                };
                if let Some(which) = which {
                    return Err(io_err(
                        src,
                        format!(
                            "row group {g}, row {}: action slot {slot} is valid ({a}) but {which} have no finite q01 <= q99 for it; the statistics do not belong to this data (rebuild them)",
                            i / 14
                        ),
                    ));
                }
            }
        }
        let mut texts = Vec::with_capacity(n);
        let mut ints = Vec::with_capacity(n);
        let mut start = 0;
        while start < n {
            let mut end = start;
            while end < n && episode[end] == episode[start] {
                end += 1;
            }
            for t in start..end {
                let stop = (t + CHUNK).min(end);
                let chunk = Chunk {
                    action: &action[t * 14..stop * 14],
                    mask: &mask[t * 14..stop * 14],
                };
                texts.push(if text {
                    text_form(&chunk, &norms.text, opts)
                } else {
                    String::new()
                });
                ints.push(int_form(&chunk, &norms.int, opts.int_levels));
            }
            start = end;
        }
        let mut columns: Vec<ArrayRef> = keep.iter().map(|&i| batch.column(i).clone()).collect();
        columns.push(Arc::new(StringArray::from(texts)));
        columns.push(Arc::new(StringArray::from(ints)));
        let out = RecordBatch::try_new(schema.clone(), columns).map_err(|e| io_err(src, e))?;
        writer.write(&out).map_err(|e| io_err(&partial, e))?;
        writer.flush().map_err(|e| io_err(&partial, e))?;
        frames += n as u64;
    }
    let f = writer.into_inner().map_err(|e| io_err(&partial, e))?;
    f.sync_all().map_err(|e| io_err(&partial, e))?;
    lerobot::files::rename_durably(&partial, dst)?;
    Ok(frames)
}

/// Hard-links (or, across file systems, copies) every file of `from` into `to` but `skip`.
fn link_tree(from: &Path, to: &Path, skip: &dyn Fn(&Path) -> bool) -> Result<(), BuildError> {
    std::fs::create_dir_all(to).map_err(|e| io_err(to, e))?;
    for e in std::fs::read_dir(from).map_err(|e| io_err(from, e))? {
        let e = e.map_err(|e| io_err(from, e))?;
        let (src, dst) = (e.path(), to.join(e.file_name()));
        let kind = e.file_type().map_err(|e| io_err(&src, e))?;
        if kind.is_symlink() {
            // Rewriting through a link would change the files it points at, outside the corpus.
            return Err(io_err(
                &src,
                "is a symlink: verbalize rewrites a dataset in place and refuses to write through links",
            ));
        }
        if kind.is_dir() {
            link_tree(&src, &dst, skip)?;
        } else if !skip(&src) && std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst).map_err(|e| io_err(&dst, e))?;
            File::open(&dst)
                .and_then(|f| f.sync_all())
                .map_err(|e| io_err(&dst, e))?;
        }
    }
    Ok(())
}

/// Finishes a swap a killed run left half done, and clears the work directory.
fn finish_swap(corpus: &Path, root: &Path, work: &Path) -> Result<(), BuildError> {
    use lerobot::files::{check_within, remove_dir_within, rename_durably};
    check_within(corpus, root)?;
    let (new, old) = (work.join("new"), work.join("old"));
    if work.join("staged").is_file() {
        if new.exists() {
            if root.exists() {
                lerobot::files::sync_dir(root)?;
                rename_durably(root, &old)?;
            }
            rename_durably(&new, root)?;
        }
    } else if !root.exists() && old.exists() {
        // Not reachable through this module's own order of steps, but never lose a dataset.
        rename_durably(&old, root)?;
    }
    remove_dir_within(corpus, work)?;
    Ok(())
}

fn verbalize_dataset(
    corpus: &Path,
    name: &str,
    root: &Path,
    work: &Path,
    norms: &Norms,
    opts: &Options,
    bar: &crate::corpus::progress::Stage,
) -> Result<DatasetVerbalized, BuildError> {
    finish_swap(corpus, root, work)?;
    let prov_path = root.join(PROVENANCE_PATH);
    let mut prov = Provenance::read(root)?;
    let text = prov.physical_units;
    let rec = record(opts, norms, text);
    let info_path = root.join("meta/info.json");
    let mut info = read_json(&info_path)?;
    if prov.verbalize.as_ref() == Some(&rec) {
        return Ok(DatasetVerbalized {
            name: name.to_string(),
            frames: info["total_frames"].as_u64().unwrap_or(0),
            text,
            unchanged: true,
        });
    }
    let new = work.join("new");
    let data_dir = root.join("data");
    let files = nested_parquet_files(&data_dir)?;
    let modality_path = root.join(corpus::gr00t::MODALITY_PATH);
    let skip = |p: &Path| {
        p == info_path || p == prov_path || p == modality_path || files.iter().any(|f| f == p)
    };
    link_tree(root, &new, &skip)?;
    let mut frames = 0;
    for f in &files {
        let dst = new.join(f.strip_prefix(root).expect("under the dataset"));
        frames += rewrite_data_file(f, &dst, norms, opts, text)?;
        bar.inc(1);
    }
    for key in [TEXT_KEY, INT_KEY] {
        info["features"][key] = json!({"dtype": "string", "shape": [1], "names": null});
    }
    prov.verbalize = Some(rec);
    write_atomic(
        &new.join(PROVENANCE_PATH),
        serde_json::to_string_pretty(&prov)
            .map_err(|e| io_err(&prov_path, e))?
            .as_bytes(),
    )?;
    write_atomic(
        &new.join("meta/info.json"),
        serde_json::to_string_pretty(&info)
            .map_err(|e| io_err(&info_path, e))?
            .as_bytes(),
    )?;
    // GR00T's modality.json names the two new string columns as annotations.
    corpus::gr00t::write(&new, &new)?;
    // The new tree's links and directories must survive a power loss before the marker says so.
    lerobot::files::sync_tree(&new)?;
    write_atomic(&work.join("staged"), b"complete\n")?;
    finish_swap(corpus, root, work)?;
    Ok(DatasetVerbalized {
        name: name.to_string(),
        frames,
        text,
        unchanged: false,
    })
}

/// Adds the descriptions to every dataset of the corpus at `corpus`.
pub fn verbalize_corpus(
    corpus: &Path,
    opts: &Options,
    report: &crate::corpus::progress::Report,
) -> Result<VerbalizeSummary, BuildError> {
    let start = Instant::now();
    if opts.int_levels != 1000 && opts.int_levels != 1001 {
        return Err(BuildError::Plan(format!(
            "--int-levels {}: use 1000 or 1001",
            opts.int_levels
        )));
    }
    if !(opts.rot_step.is_finite() && opts.rot_step > 0.0) {
        return Err(BuildError::Plan(format!(
            "--rot-step {}: must be positive",
            opts.rot_step
        )));
    }
    // Locked before anything is read: the manifest written back is the one this run read.
    let lock = crate::corpus::lock_corpus(corpus, "this corpus (verbalize)")?;
    let manifest_path = corpus.join(CORPUS_MANIFEST);
    let manifest = CorpusManifest::read(corpus)?;
    let text_norm = match &manifest.stats.action {
        Some(a) => norm_of(&a.q01, &a.q99),
        None => norm_of(&[], &[]),
    };
    let datasets: Vec<(String, PathBuf)> = listed_datasets(corpus, &manifest)?
        .into_iter()
        .filter_map(|d| Some((d.name, d.root?)))
        .collect();
    let total_files: usize = datasets
        .iter()
        .map(|(_, r)| {
            nested_parquet_files(&r.join("data"))
                .map(|f| f.len())
                .unwrap_or(0)
        })
        .sum();
    let bar = report.stage(crate::corpus::progress::Start {
        command: "verbalize",
        stage: "verbalize",
        unit: "data files",
        total: total_files as u64,
        done: 0,
        parts: Vec::new(),
    });
    let work = corpus.join(WORK_DIR);
    // A run killed mid-swap is finished first: the statistics are read from the datasets.
    for (name, root) in &datasets {
        finish_swap(corpus, root, &work.join(name))?;
    }
    let int_stats = corpus::norm::Normalization::open(corpus, opts.stats)
        .map_err(|e| io_err(&manifest_path, e))?;
    let results: Vec<DatasetVerbalized> = datasets
        .par_iter()
        .map(|(name, root)| {
            let int = int_stats
                .get(name)
                .ok_or_else(|| io_err(root, "no action statistics for this dataset"))?;
            let norms = Norms {
                text: text_norm.clone(),
                int: norm_of(&int.low, &int.high),
            };
            verbalize_dataset(corpus, name, root, &work.join(name), &norms, opts, &bar)
        })
        .collect::<Result<_, _>>()?;
    drop(bar);
    lerobot::files::remove_dir_within(corpus, &work)?;
    let mut m = manifest.clone();
    m.verbalize = Some(
        json!({"options": opts, "chunk": CHUNK, "features": {"text": TEXT_KEY, "int": INT_KEY}}),
    );
    if m != manifest {
        m.write(corpus)?;
    }
    lock.release()?;
    let frames: u64 = results
        .iter()
        .filter(|d| !d.unchanged)
        .map(|d| d.frames)
        .sum();
    let seconds = start.elapsed().as_secs_f64();
    Ok(VerbalizeSummary {
        corpus: corpus.display().to_string(),
        datasets: results,
        frames,
        seconds,
        descriptions_per_second: frames as f64 / seconds.max(1e-9),
    })
}
