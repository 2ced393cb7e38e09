//! `oxemix validate` passes a dataset oxemix wrote, and reports each breakage lerobot's loader
//! suffers silently (or fails on obscurely) on a deliberately broken copy, naming the file.

#![allow(clippy::unwrap_used)]

mod common;

use common::copy_dir;

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{ArrayRef, Float32Array, Float64Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use lerobot::validate::validate;
use lerobot::writer::{write_dataset, DatasetSpec, WriterOptions};
use lerobot::LeRobotDataset;
use oxemix::bench::synthetic::{self, SyntheticSpec};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

/// A dataset of synthetic episodes of these lengths (one 64x64 camera, a 4-D state), written
/// at `root` with `options`.
fn write_synthetic(root: &Path, lengths: &[usize], options: WriterOptions) {
    let spec = SyntheticSpec {
        frames: 0,
        cameras: vec!["observation.images.primary".into()],
        height: 64,
        width: 64,
        state_dim: 4,
    };
    let episodes: Vec<_> = lengths
        .iter()
        .enumerate()
        .map(|(e, &n)| {
            synthetic::episode(
                &SyntheticSpec {
                    frames: n,
                    ..spec.clone()
                },
                e,
            )
        })
        .collect();
    let ds_spec =
        DatasetSpec::from_episode(&episodes[0], video::FrameRate::whole(10).unwrap(), None);
    write_dataset(root, ds_spec, options, &episodes).unwrap();
}

fn good_dataset(dir: &Path) -> PathBuf {
    let root = dir.join("good");
    write_synthetic(&root, &[9, 14, 6], WriterOptions::default());
    root
}

fn read(path: &Path) -> Vec<RecordBatch> {
    let b = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
    b.build().unwrap().collect::<Result<Vec<_>, _>>().unwrap()
}

/// Rewrites a parquet file with `f` applied to each batch; the schema (and metadata) is the first
/// result's.
fn rewrite(path: &Path, f: impl Fn(&RecordBatch) -> RecordBatch) {
    let batches: Vec<RecordBatch> = read(path).iter().map(f).collect();
    let mut w =
        ArrowWriter::try_new(File::create(path).unwrap(), batches[0].schema(), None).unwrap();
    for b in &batches {
        w.write(b).unwrap();
        w.flush().unwrap();
    }
    w.close().unwrap();
}

fn replace(b: &RecordBatch, name: &str, col: ArrayRef) -> RecordBatch {
    let schema = b.schema();
    let i = schema.index_of(name).unwrap();
    let mut cols = b.columns().to_vec();
    cols[i] = col;
    let fields: Vec<Field> = schema
        .fields()
        .iter()
        .enumerate()
        .map(|(j, f)| {
            if j == i {
                Field::new(name, cols[i].data_type().clone(), true)
            } else {
                f.as_ref().clone()
            }
        })
        .collect();
    RecordBatch::try_new(
        Arc::new(Schema::new(fields).with_metadata(schema.metadata().clone())),
        cols,
    )
    .unwrap()
}

fn f32s(b: &RecordBatch, name: &str) -> Vec<f32> {
    b.column_by_name(name)
        .unwrap()
        .as_primitive::<Float32Type>()
        .values()
        .to_vec()
}

fn f64s(b: &RecordBatch, name: &str) -> Vec<f64> {
    b.column_by_name(name)
        .unwrap()
        .as_primitive::<Float64Type>()
        .values()
        .to_vec()
}

fn ints(b: &RecordBatch, name: &str) -> Vec<i64> {
    b.column_by_name(name)
        .unwrap()
        .as_primitive::<Int64Type>()
        .values()
        .to_vec()
}

/// What lerobot 0.6.1 does with a broken dataset when a training run uses it
/// (`tests/python/lerobot_misreads.py`: loaded with a 16-step action window, its policy
/// features made, every item read and its action normalised in QUANTILES mode, each episode
/// opened alone).
#[derive(Debug, Clone, Copy)]
enum Lerobot {
    /// It raises, with this in the message (`where: Type: message`).
    Fails(&'static str),
    /// Every item's `task` is the task's row number, not its text.
    TaskNotText,
    /// Items hold None for this key.
    NoneFor(&'static str),
    /// Items' `index` is not their position, and their action windows are padded wrongly.
    WrongFrames,
    /// make_policy would take this key for one of the policy's outputs.
    ActionOutput(&'static str),
    /// It reads every item right: the rule is a note.
    ReadsItRight,
    /// Not a file lerobot reads (oxemix's own, for GR00T's loader).
    DoesNotRead,
}

/// The frames of the good dataset (episodes of 9, 14 and 6).
const GOOD_FRAMES: u64 = 29;

/// lerobot 0.6.1 does with the dataset at `root` what `want` says.
fn assert_lerobot(root: &Path, want: Lerobot) {
    let Some(py) = common::python() else {
        return;
    };
    if matches!(want, Lerobot::DoesNotRead) {
        return;
    }
    let seen = common::served(
        &py,
        "lerobot_misreads.py",
        &serde_json::json!({"root": root, "hf_home": root.with_extension("hf")}),
    );
    let fails = seen["fails"].as_str().unwrap_or("");
    let count = |k: &str| seen[k].as_u64().unwrap();
    let ok = match want {
        Lerobot::Fails(what) => !fails.is_empty() && fails.contains(what),
        Lerobot::TaskNotText => {
            fails.is_empty()
                && count("items") == GOOD_FRAMES
                && count("task_not_text") == GOOD_FRAMES
        }
        Lerobot::NoneFor(key) => fails.is_empty() && seen["none_keys"] == serde_json::json!([key]),
        Lerobot::WrongFrames => {
            fails.is_empty() && count("wrong_index") > 0 && count("wrong_padding") > 0
        }
        Lerobot::ActionOutput(key) => {
            fails.is_empty()
                && seen["action_features"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k == key)
        }
        Lerobot::ReadsItRight => {
            fails.is_empty()
                && count("items") == GOOD_FRAMES
                && [
                    "task_not_text",
                    "wrong_index",
                    "wrong_time",
                    "wrong_padding",
                    "wrong_selection",
                ]
                .iter()
                .all(|k| count(k) == 0)
                && seen["none_keys"] == serde_json::json!([])
        }
        Lerobot::DoesNotRead => true,
    };
    assert!(
        ok,
        "lerobot 0.6.1 on {}: expected {want:?}, saw {seen}",
        root.display()
    );
}

/// Breaks a copy of the good dataset with `breaker`, checks what lerobot 0.6.1 does with it,
/// and returns validate's report and the broken dataset (in the returned directory).
fn report_after(
    name: &str,
    lerobot: Lerobot,
    breaker: impl FnOnce(&Path),
) -> (tempfile::TempDir, PathBuf, lerobot::validate::Report) {
    let dir = tempfile::tempdir().unwrap();
    let good = good_dataset(dir.path());
    let report = validate(&good);
    assert!(
        report.problems.is_empty(),
        "the unbroken dataset: {:?}",
        report.problems
    );
    let broken = dir.path().join(name);
    copy_dir(&good, &broken);
    breaker(&broken);
    assert_lerobot(&broken, lerobot);
    let report = validate(&broken);
    (dir, broken, report)
}

/// A report's problems, one line each (`FILE: MESSAGE`).
fn problem_lines(report: &lerobot::validate::Report) -> Vec<String> {
    report.problems.iter().map(ToString::to_string).collect()
}

/// [`report_after`]'s problems, for a rule whose breach lerobot fails or misreads on.
fn problems_after(name: &str, lerobot: Lerobot, breaker: impl FnOnce(&Path)) -> Vec<String> {
    problem_lines(&report_after(name, lerobot, breaker).2)
}

fn assert_reported(problems: &[String], file: &str, phrase: &str) {
    assert!(
        problems
            .iter()
            .any(|p| p.starts_with(file) && p.contains(phrase)),
        "expected a problem in {file} containing {phrase:?}, got {problems:#?}"
    );
}

const DATA: &str = "data/chunk-000/file-000.parquet";
const EPISODES: &str = "meta/episodes/chunk-000/file-000.parquet";

#[test]
fn tasks_parquet_without_pandas_metadata_is_reported() {
    let p = problems_after("tasks", Lerobot::TaskNotText, |root| {
        let path = root.join("meta/tasks.parquet");
        let batches = read(&path);
        let schema = Arc::new(Schema::new(batches[0].schema().fields().clone()));
        let plain: Vec<RecordBatch> = batches
            .iter()
            .map(|b| RecordBatch::try_new(schema.clone(), b.columns().to_vec()).unwrap())
            .collect();
        let mut w = ArrowWriter::try_new(File::create(&path).unwrap(), schema, None).unwrap();
        for b in &plain {
            w.write(b).unwrap();
        }
        w.close().unwrap();
    });
    assert_reported(&p, "meta/tasks.parquet", "index_columns");
}

/// lerobot's own recorder has been seen to write tasks.parquet with the task strings as an
/// unnamed pandas index (`__index_level_0__`, index_columns ["__index_level_0__"]); pandas
/// restores it as the index and lerobot's load_tasks names it `task`, so lerobot reads the text.
/// validate passes it and the reader returns the same tasks.
#[test]
fn tasks_as_an_unnamed_pandas_index_are_read_and_pass() {
    let dir = tempfile::tempdir().unwrap();
    let good = good_dataset(dir.path());
    let want: Vec<String> = (0..LeRobotDataset::open(&good).unwrap().num_episodes())
        .map(|e| {
            let ds = LeRobotDataset::open(&good).unwrap();
            ds.read_episode_data(e).unwrap().task(0).to_string()
        })
        .collect();
    let unnamed = dir.path().join("unnamed");
    copy_dir(&good, &unnamed);
    let path = unnamed.join("meta/tasks.parquet");
    let batches = read(&path);
    let old = batches[0].schema();
    let kv = ParquetRecordBatchReaderBuilder::try_new(File::open(&path).unwrap())
        .unwrap()
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .unwrap()
        .clone();
    let text = kv.iter().find(|e| e.key == "pandas").unwrap().value.clone();
    let mut pandas: serde_json::Value = serde_json::from_str(&text.unwrap()).unwrap();
    pandas["index_columns"] = serde_json::json!(["__index_level_0__"]);
    for c in pandas["columns"].as_array_mut().unwrap() {
        if c["name"] == "task" {
            c["name"] = serde_json::Value::Null;
            c["field_name"] = "__index_level_0__".into();
        }
    }
    let fields: Vec<Field> = old
        .fields()
        .iter()
        .map(|f| match f.name().as_str() {
            "task" => f.as_ref().clone().with_name("__index_level_0__"),
            _ => f.as_ref().clone(),
        })
        .collect();
    let metadata: std::collections::HashMap<String, String> =
        [("pandas".to_string(), pandas.to_string())].into();
    let schema = Arc::new(Schema::new(fields).with_metadata(metadata));
    // As pyarrow writes it: the pandas metadata inside ARROW:schema and as its own key.
    let props = parquet::file::properties::WriterProperties::builder()
        .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
            "pandas".to_string(),
            pandas.to_string(),
        )]))
        .build();
    let mut w =
        ArrowWriter::try_new(File::create(&path).unwrap(), schema.clone(), Some(props)).unwrap();
    for b in &batches {
        w.write(&RecordBatch::try_new(schema.clone(), b.columns().to_vec()).unwrap())
            .unwrap();
    }
    w.close().unwrap();
    let report = validate(&unnamed);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    let ds = LeRobotDataset::open(&unnamed).unwrap();
    for (e, task) in want.iter().enumerate() {
        assert_eq!(ds.read_episode_data(e).unwrap().task(0), task);
    }
    assert_eq!(
        ds.tasks_storage(),
        "tasks.parquet, an unnamed pandas index ('__index_level_0__')"
    );
    // And lerobot 0.6.1 reads the text back, as its load_tasks names the index `task`.
    common::assert_lerobot_loads(dir.path(), &[unnamed]);
}

#[test]
fn timestamps_off_frame_index_over_fps_are_reported() {
    let p = problems_after(
        "timestamps",
        Lerobot::Fails("FrameTimestampError"),
        |root| {
            rewrite(&root.join(DATA), |b| {
                let mut ts = f32s(b, "timestamp");
                ts[5] += 0.01;
                replace(b, "timestamp", Arc::new(Float32Array::from(ts)))
            });
        },
    );
    assert_reported(&p, DATA, "timestamp");
    assert_reported(&p, DATA, "is not frame_index / fps");
}

/// A data file whose episodes share one row group (as `lerobot-edit-dataset ... delete_episodes`
/// leaves it): lerobot 0.6.1 loads it, frame for frame, so validate says it as a note and
/// passes; it once exited 1 on it.
#[test]
fn episodes_in_one_row_group_are_a_note_and_lerobot_loads_them() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let data = root.join(DATA);
    let batches = read(&data);
    let one = arrow_select::concat::concat_batches(&batches[0].schema(), &batches).unwrap();
    let mut w = ArrowWriter::try_new(File::create(&data).unwrap(), one.schema(), None).unwrap();
    w.write(&one).unwrap();
    w.close().unwrap();
    let report = validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.file == DATA && n.message.contains("1 row groups for 3 episodes")),
        "{:?}",
        report.notes
    );
    common::assert_lerobot_loads(dir.path(), &[root]);
}

/// NaN compares false with every bound, so a check written as "off by more than" let NaN
/// timestamps through; lerobot 0.6.1 fails on them (its frame lookup finds no frame at NaN).
#[test]
fn nan_timestamps_are_reported() {
    let p = problems_after("nan_timestamp", Lerobot::Fails("NaN"), |root| {
        rewrite(&root.join(DATA), |b| {
            let mut ts = f32s(b, "timestamp");
            ts[5] = f32::NAN;
            replace(b, "timestamp", Arc::new(Float32Array::from(ts)))
        });
    });
    assert_reported(&p, DATA, "timestamp NaN is not frame_index / fps");
    let p = problems_after("nan_from_timestamp", Lerobot::Fails("NaN"), |root| {
        rewrite(&root.join(EPISODES), |b| {
            let key = "videos/observation.images.primary/from_timestamp";
            let mut from = f64s(b, key);
            from[1] = f64::NAN;
            replace(b, key, Arc::new(Float64Array::from(from)))
        });
    });
    assert_reported(&p, "meta/episodes", "from_timestamp NaN must be finite");
}

/// Spans whose `to_timestamp` is the last frame's time, `(n - 1) / fps` (as some converters
/// write it): lerobot 0.6.1 loads every frame, since it never reads `to_timestamp`, so validate
/// says it as a note and passes (it once refused it), and convert reads every frame.
#[test]
fn spans_ending_at_the_last_frame_are_a_note_and_load() {
    let dir = tempfile::tempdir().unwrap();
    let root = good_dataset(dir.path());
    let lengths = ints(&read(&root.join(EPISODES))[0], "length");
    rewrite(&root.join(EPISODES), |b| {
        let key = "videos/observation.images.primary/to_timestamp";
        let from = f64s(b, "videos/observation.images.primary/from_timestamp");
        let to: Vec<f64> = from
            .iter()
            .zip(&lengths)
            .map(|(f, &n)| f + (n - 1) as f64 / 10.0)
            .collect();
        replace(b, key, Arc::new(Float64Array::from(to)))
    });
    let report = validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.message.contains("to_timestamp - from_timestamp")),
        "{:?}",
        report.notes
    );
    let ds = LeRobotDataset::open(&root).unwrap();
    for (e, &n) in lengths.iter().enumerate() {
        assert_eq!(ds.read_episode(e).unwrap().length, n as usize);
    }
    common::assert_lerobot_loads(dir.path(), &[root]);
}

#[test]
fn video_frame_times_off_by_more_than_1e4_s_are_reported() {
    let p = problems_after(
        "video_times",
        Lerobot::Fails("FrameTimestampError"),
        |root| {
            rewrite(&root.join(EPISODES), |b| {
                let key = "videos/observation.images.primary/from_timestamp";
                let mut from = f64s(b, key);
                from[1] += 0.0005;
                let to_key = "videos/observation.images.primary/to_timestamp";
                let mut to = f64s(b, to_key);
                to[1] += 0.0005;
                let b = replace(b, key, Arc::new(Float64Array::from(from)));
                replace(&b, to_key, Arc::new(Float64Array::from(to)))
            });
        },
    );
    assert_reported(
        &p,
        "videos/observation.images.primary/chunk-000/file-000.mp4",
        "episode 1 frame 0: no video frame within 0.0001 s",
    );
}

#[test]
fn an_undeclared_column_is_reported() {
    let p = problems_after("extra", Lerobot::Fails("DatasetGenerationError"), |root| {
        rewrite(&root.join(DATA), |b| {
            let mut fields: Vec<Field> = b
                .schema()
                .fields()
                .iter()
                .map(|f| f.as_ref().clone())
                .collect();
            fields.push(Field::new("observation.extra", DataType::Int64, true));
            let mut cols = b.columns().to_vec();
            cols.push(Arc::new(Int64Array::from(vec![7; b.num_rows()])));
            RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
        });
    });
    assert_reported(&p, DATA, "column 'observation.extra' is not declared");
}

#[test]
fn a_declared_feature_without_a_column_is_reported() {
    let p = problems_after("missing", Lerobot::NoneFor("observation.effort"), |root| {
        let path = root.join("meta/info.json");
        let mut info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        info["features"]["observation.effort"] =
            serde_json::json!({"dtype": "float32", "shape": [3], "names": null});
        std::fs::write(&path, info.to_string()).unwrap();
    });
    assert_reported(
        &p,
        DATA,
        "declared feature 'observation.effort' has no column",
    );
}

/// oxemix reads the broken dataset at `root` as it reads the good one: the same episodes, each
/// with the same data.
fn assert_reads_as_the_good_one(root: &Path) {
    let good = LeRobotDataset::open(&root.parent().unwrap().join("good")).unwrap();
    let got = LeRobotDataset::open(root).unwrap();
    assert_eq!(got.num_episodes(), good.num_episodes());
    for e in 0..good.num_episodes() {
        let (a, b) = (
            good.read_episode_data(e).unwrap(),
            got.read_episode_data(e).unwrap(),
        );
        assert_eq!(a.length, b.length, "episode {e}");
        assert_eq!(a.tasks, b.tasks, "episode {e}");
        assert_eq!(a.frame_tasks, b.frame_tasks, "episode {e}");
        assert_eq!(a.numeric.len(), b.numeric.len(), "episode {e}");
        for (key, col) in &a.numeric {
            assert_eq!(col.values, b.numeric[key].values, "episode {e} {key}");
        }
    }
}

/// A row of meta/episodes labelled with another episode than its position: lerobot's loader
/// takes episode k from row k, but its episode filters select by the label, so a filter for
/// episode 2 finds none; validate reports it (it once said lerobot "falls back to the Hub"), and
/// oxemix reads the frames as lerobot's loader does.
#[test]
fn a_mislabelled_episodes_row_is_reported_and_read_as_lerobots_loader_reads_it() {
    let (_dir, root, report) = report_after(
        "gaps",
        Lerobot::Fails("episode_filter on episode_index == 2"),
        |root| {
            rewrite(&root.join(EPISODES), |b| {
                let mut ep = ints(b, "episode_index");
                ep[2] = 3;
                replace(b, "episode_index", Arc::new(Int64Array::from(ep)))
            });
        },
    );
    let p = problem_lines(&report);
    assert_reported(&p, "meta/episodes", "row 2 is labelled episode 3");
    assert_reads_as_the_good_one(&root);
}

/// An episode whose `length` claims i64::MAX frames while its indices say 14: lerobot's loader
/// bounds it by the indices, but its episode filters read `length` (lerobot's own example
/// filters on it), so a filter for 14-frame episodes misses it; validate reports it (no
/// overflow adding the claim up), and oxemix takes the indices, as lerobot's loader does.
#[test]
fn a_length_off_its_indices_is_reported_and_the_indices_are_read() {
    let (_dir, root, report) = report_after(
        "length",
        Lerobot::Fails("episode_filter on length == 14"),
        |root| {
            rewrite(&root.join(EPISODES), |b| {
                let mut len = ints(b, "length");
                len[1] = i64::MAX;
                replace(b, "length", Arc::new(Int64Array::from(len)))
            });
        },
    );
    let p = problem_lines(&report);
    assert_reported(&p, "meta/episodes", "its episode filters the length");
    assert_reads_as_the_good_one(&root);
}

/// Episode indices at the ends of i64 (a debug build once overflowed subtracting and adding
/// them): reported as indices that do not follow on, no panic; lerobot fails on them.
#[test]
fn episode_indices_at_the_ends_of_i64_are_reported_not_a_panic() {
    let p = problems_after(
        "extreme_indices",
        Lerobot::Fails("IndexError: Invalid key: 29 is out of bounds"),
        |root| {
            rewrite(&root.join(EPISODES), |b| {
                let mut to = ints(b, "dataset_to_index");
                to[1] = i64::MAX;
                let b = replace(b, "dataset_to_index", Arc::new(Int64Array::from(to)));
                let mut from = ints(&b, "dataset_from_index");
                from[0] = i64::MIN;
                replace(&b, "dataset_from_index", Arc::new(Int64Array::from(from)))
            });
        },
    );
    assert_reported(&p, "meta/episodes", "do not follow on");
}

#[test]
fn index_off_the_row_position_is_reported() {
    let p = problems_after("index", Lerobot::WrongFrames, |root| {
        rewrite(&root.join(DATA), |b| {
            let idx: Vec<i64> = ints(b, "index")
                .iter()
                .map(|i| if *i >= 10 { i + 1 } else { *i })
                .collect();
            replace(b, "index", Arc::new(Int64Array::from(idx)))
        });
    });
    assert_reported(&p, DATA, "row 10: index is 11");
}

#[test]
fn missing_quantiles_are_reported() {
    let p = problems_after(
        "quantiles",
        Lerobot::Fails("QUANTILES normalization mode requires q01 and q99"),
        |root| {
            let path = root.join("meta/stats.json");
            let mut stats: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            stats["action"].as_object_mut().unwrap().remove("q01");
            std::fs::write(&path, stats.to_string()).unwrap();
        },
    );
    assert_reported(&p, "meta/stats.json", "'action' has no 'q01'");
}

#[test]
fn camera_names_without_a_channel_axis_are_reported() {
    let p = problems_after(
        "names",
        Lerobot::Fails("policy features: TypeError"),
        |root| {
            let path = root.join("meta/info.json");
            let mut info: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            info["features"]["observation.images.primary"]["names"] = serde_json::Value::Null;
            std::fs::write(&path, info.to_string()).unwrap();
        },
    );
    assert_reported(
        &p,
        "meta/info.json",
        "camera 'observation.images.primary': names must be",
    );
}

#[test]
fn a_truncated_video_is_reported_not_a_panic() {
    let p = problems_after("truncated", Lerobot::Fails("Invalid data"), |root| {
        let path = root.join("videos/observation.images.primary/chunk-000/file-000.mp4");
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    });
    assert_reported(
        &p,
        "videos/observation.images.primary/chunk-000/file-000.mp4",
        "open input: Invalid data",
    );
}

#[test]
fn a_missing_info_json_is_one_clear_problem() {
    let p = problems_after(
        "noinfo",
        Lerobot::Fails("load: OfflineModeIsEnabled"),
        |root| std::fs::remove_file(root.join("meta/info.json")).unwrap(),
    );
    assert_eq!(p.len(), 1, "{p:?}");
    assert_reported(&p, "meta/info.json", "No such file");
}

/// A `data_path` or `video_path` template with a field no writer fills: one problem naming
/// info.json and the field (it was a mismatch per episode against an empty file name, which hid
/// the cause). lerobot fails on the video one at load; its loader reads every data/*/*.parquet
/// whatever `data_path` says, but asking for an episode's data file (as a download of some
/// episodes from the Hub does) fails. oxemix reads the data at lerobot's layout.
#[test]
fn a_path_template_with_an_unknown_field_is_said_once_naming_it() {
    let broken = |key: &'static str| {
        move |root: &Path| {
            let path = root.join("meta/info.json");
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            v[key] = "x/{nope}/file-{file_index:03d}.bin".into();
            std::fs::write(&path, v.to_string()).unwrap();
        }
    };
    let (_dir, root, report) = report_after(
        "data_path",
        Lerobot::Fails("get_data_file_path(0): KeyError: 'nope'"),
        broken("data_path"),
    );
    let named: Vec<_> = report
        .problems
        .iter()
        .filter(|n| n.message.contains("unknown field 'nope'"))
        .collect();
    assert_eq!(named.len(), 1, "{:?}", report.problems);
    assert_reads_as_the_good_one(&root);
    let p = problems_after(
        "video_path",
        Lerobot::Fails("KeyError: 'nope'"),
        broken("video_path"),
    );
    let named: Vec<&String> = p.iter().filter(|m| m.contains("nope")).collect();
    assert_eq!(named.len(), 1, "{p:#?}");
    assert_reported(&p, "meta/info.json", "unknown field 'nope'");
    assert!(
        !p.iter().any(|m| m.ends_with(" in ")),
        "no mismatch against an empty name: {p:#?}"
    );
}

/// An image camera stored as paths to image files (the struct's `bytes` null, `path` set, as
/// Hugging Face `datasets` writes images it was given as files): read from those files inside
/// the dataset's directory, frame for frame the embedded images; converted with the bytes
/// embedded, and lerobot 0.6.1 loads the output. A path leaving the directory is refused.
#[test]
fn images_stored_as_paths_are_read_from_their_files() {
    use arrow_array::{Array, BinaryArray, StringArray, StructArray};
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("paths");
    copy_dir(&common::repo().join("tests/fixtures/lerobot_v30"), &src);
    let key = "observation.images.wrist";
    let before = LeRobotDataset::open(&src).unwrap();
    let want: Vec<_> = (0..before.num_episodes())
        .map(|e| before.read_episode(e).unwrap().images[key].pixels.clone())
        .collect();
    let data = src.join(DATA);
    std::fs::create_dir_all(src.join("images")).unwrap();
    let mut next = 0usize;
    let with_paths = |b: &RecordBatch, next: &mut usize| {
        let col = b.column_by_name(key).unwrap();
        let s = col.as_any().downcast_ref::<StructArray>().unwrap();
        let bytes = s.column_by_name("bytes").unwrap().as_binary::<i32>();
        let mut names = Vec::new();
        for r in 0..bytes.len() {
            let name = format!("images/wrist_{:05}.png", *next);
            *next += 1;
            std::fs::write(src.join(&name), bytes.value(r)).unwrap();
            names.push(name);
        }
        let fields = s.fields().clone();
        let nulls: BinaryArray = (0..bytes.len()).map(|_| None::<&[u8]>).collect();
        let paths = StringArray::from(names);
        let arr = StructArray::new(fields, vec![Arc::new(nulls), Arc::new(paths)], None);
        replace(b, key, Arc::new(arr))
    };
    let batches: Vec<RecordBatch> = read(&data)
        .iter()
        .map(|b| with_paths(b, &mut next))
        .collect();
    let mut w =
        ArrowWriter::try_new(File::create(&data).unwrap(), batches[0].schema(), None).unwrap();
    for b in &batches {
        w.write(b).unwrap();
        w.flush().unwrap();
    }
    w.close().unwrap();
    let after = LeRobotDataset::open(&src).unwrap();
    for (e, pixels) in want.iter().enumerate() {
        assert_eq!(
            &after.read_episode(e).unwrap().images[key].pixels,
            pixels,
            "episode {e}"
        );
    }
    let out = dir.path().join("converted");
    oxemix::corpus::convert::convert(
        &src,
        &out,
        WriterOptions::default(),
        None,
        false,
        false,
        |_, _| {},
    )
    .unwrap();
    let report = validate(&out);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    common::assert_lerobot_loads(dir.path(), &[out]);
    // A path out of the dataset's directory is refused, naming it.
    let first = src.join("images/wrist_00000.png");
    std::fs::rename(&first, dir.path().join("outside.png")).unwrap();
    let batches: Vec<RecordBatch> = read(&data)
        .iter()
        .map(|b| {
            let col = b.column_by_name(key).unwrap();
            let s = col.as_any().downcast_ref::<StructArray>().unwrap();
            let mut names = strings_of(s.column_by_name("path").unwrap().as_ref());
            if names[0].ends_with("00000.png") {
                names[0] = "../outside.png".into();
            }
            let arr = StructArray::new(
                s.fields().clone(),
                vec![s.column(0).clone(), Arc::new(StringArray::from(names))],
                None,
            );
            replace(b, key, Arc::new(arr))
        })
        .collect();
    let mut w =
        ArrowWriter::try_new(File::create(&data).unwrap(), batches[0].schema(), None).unwrap();
    for b in &batches {
        w.write(b).unwrap();
    }
    w.close().unwrap();
    let e = LeRobotDataset::open(&src)
        .unwrap()
        .read_episode(0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("'../outside.png' is not a file inside"), "{e}");
}

fn strings_of(a: &dyn arrow_array::Array) -> Vec<String> {
    a.as_string::<i32>()
        .iter()
        .map(|s| s.unwrap_or_default().to_string())
        .collect()
}

/// A `meta/modality.json` (GR00T-style loaders') is checked against the dataset: what
/// `corpus::gr00t` writes passes; a slice past its column, a camera or a column that is not
/// there are each a problem naming the file and the key.
#[test]
fn a_modality_json_that_names_what_is_not_there_is_reported() {
    let write_modality = |root: &Path| {
        let info = lerobot::read_info(root).unwrap();
        let m = corpus::gr00t::modality(&info.features, None);
        std::fs::write(root.join(corpus::gr00t::MODALITY_PATH), m.to_string()).unwrap();
        m
    };
    let p = problems_after("modality_good", Lerobot::DoesNotRead, |root| {
        write_modality(root);
    });
    assert!(p.is_empty(), "{p:?}");
    let p = problems_after("modality_bad", Lerobot::DoesNotRead, |root| {
        let mut m = write_modality(root);
        m["action"]["right_gripper"]["end"] = 15.into();
        m["state"]["state"]["original_key"] = "observation.nothing".into();
        m["video"]["wrist"] = serde_json::json!({"original_key": "observation.images.wrist"});
        m["annotation"]["notes"] = serde_json::json!({});
        std::fs::write(root.join(corpus::gr00t::MODALITY_PATH), m.to_string()).unwrap();
    });
    assert_eq!(p.len(), 4, "{p:?}");
    assert_reported(&p, "meta/modality.json", "action.right_gripper: [13:15]");
    assert_reported(&p, "meta/modality.json", "'observation.nothing'");
    assert_reported(&p, "meta/modality.json", "video.wrist");
    assert_reported(
        &p,
        "meta/modality.json",
        "'annotation.notes' is not a column",
    );
}

/// GR00T-style loaders open an episode's video by its data file's indices: with a
/// `modality.json`, a dataset whose video files rolled over apart from its data file is a
/// problem, and one written with the files rolling over together passes.
#[test]
fn videos_in_other_files_than_their_data_are_reported_for_gr00t_loaders() {
    let dir = tempfile::tempdir().unwrap();
    for aligned in [false, true] {
        let root = dir.path().join(format!("aligned_{aligned}"));
        let options = WriterOptions {
            video_files_size_in_mb: 1e-6,
            aligned_files: aligned,
            ..WriterOptions::default()
        };
        write_synthetic(&root, &[6, 6, 6], options);
        assert!(validate(&root).problems.is_empty());
        let info = lerobot::read_info(&root).unwrap();
        let m = corpus::gr00t::modality(&info.features, None);
        std::fs::write(root.join(corpus::gr00t::MODALITY_PATH), m.to_string()).unwrap();
        let p: Vec<String> = validate(&root)
            .problems
            .iter()
            .map(|p| p.to_string())
            .collect();
        if aligned {
            assert!(p.is_empty(), "{p:?}");
            assert!(root.join("data/chunk-000/file-002.parquet").is_file());
        } else {
            assert_eq!(p.len(), 1, "{p:?}");
            assert_reported(
                &p,
                "meta/modality.json",
                "episode 1: its videos are not in the files",
            );
        }
    }
}

/// A good dataset with each episode edited by `edit` before it is written (a feature renamed,
/// one added), so its info.json, data, statistics and episodes metadata all agree.
fn written_with(dir: &Path, name: &str, edit: impl Fn(&mut lerobot::Episode)) -> PathBuf {
    let root = dir.join(name);
    let mut episodes: Vec<_> = [9usize, 14, 6]
        .iter()
        .enumerate()
        .map(|(e, &n)| {
            synthetic::episode(
                &SyntheticSpec {
                    frames: n,
                    cameras: vec!["observation.images.primary".into()],
                    height: 64,
                    width: 64,
                    state_dim: 4,
                },
                e,
            )
        })
        .collect();
    for ep in &mut episodes {
        edit(ep);
    }
    let spec = DatasetSpec::from_episode(&episodes[0], video::FrameRate::whole(10).unwrap(), None);
    write_dataset(&root, spec, WriterOptions::default(), &episodes).unwrap();
    root
}

/// Renames feature `from` to `to` everywhere a dataset names it: info.json, the data
/// column, stats.json and the episodes metadata's `stats/FROM/*` columns (past the writer,
/// which refuses some names).
fn rename_feature(root: &Path, from: &str, to: &str) {
    let path = root.join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let f = info["features"]
        .as_object_mut()
        .unwrap()
        .remove(from)
        .unwrap();
    info["features"][to] = f;
    std::fs::write(&path, info.to_string()).unwrap();
    let path = root.join("meta/stats.json");
    let mut stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let f = stats.as_object_mut().unwrap().remove(from).unwrap();
    stats[to] = f;
    std::fs::write(&path, stats.to_string()).unwrap();
    let renamed = |name: &str| -> String {
        if name == from {
            to.to_string()
        } else if let Some(rest) = name.strip_prefix(&format!("stats/{from}/")) {
            format!("stats/{to}/{rest}")
        } else {
            name.to_string()
        }
    };
    for file in [DATA, EPISODES] {
        rewrite(&root.join(file), |b| {
            let fields: Vec<Field> = b
                .schema()
                .fields()
                .iter()
                .map(|f| f.as_ref().clone().with_name(renamed(f.name())))
                .collect();
            RecordBatch::try_new(Arc::new(Schema::new(fields)), b.columns().to_vec()).unwrap()
        });
    }
}

/// `report_after` over a dataset made by `make` in its own directory instead of a broken copy.
fn report_of(
    name: &str,
    lerobot: Lerobot,
    make: impl FnOnce(&Path) -> PathBuf,
) -> (tempfile::TempDir, lerobot::validate::Report) {
    let dir = tempfile::tempdir().unwrap();
    let root = make(dir.path());
    assert!(root.ends_with(name));
    assert_lerobot(&root, lerobot);
    let report = validate(&root);
    (dir, report)
}

fn edit_info(root: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let path = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&path, v.to_string()).unwrap();
}

#[test]
fn a_v2_codebase_version_or_a_zero_fps_is_reported() {
    let p = problems_after(
        "codebase",
        Lerobot::Fails("BackwardCompatibilityError"),
        |root| edit_info(root, |v| v["codebase_version"] = "v2.1".into()),
    );
    assert_reported(&p, "meta/info.json", "this is a LeRobot v2 dataset");
    let p = problems_after("fps", Lerobot::Fails("fps must be positive"), |root| {
        edit_info(root, |v| v["fps"] = 0.into())
    });
    assert_reported(&p, "meta/info.json", "fps 0 is not a positive frame rate");
}

#[test]
fn an_undeclared_default_feature_is_reported() {
    let p = problems_after(
        "no_frame_index",
        Lerobot::Fails("DatasetGenerationError"),
        |root| {
            edit_info(root, |v| {
                v["features"].as_object_mut().unwrap().remove("frame_index");
            })
        },
    );
    assert_reported(
        &p,
        "meta/info.json",
        "default feature 'frame_index' is not declared",
    );
}

/// lerobot reads stats.json back unflattened at '/': a feature named `observation/state` has
/// its statistics under `observation`, which aggregating (training on several datasets) refuses.
#[test]
fn a_slash_in_a_feature_name_is_reported() {
    let p = problems_after("slash", Lerobot::Fails("stats aggregation"), |root| {
        rename_feature(root, "observation.state", "observation/state")
    });
    assert_reported(&p, "meta/info.json", "'/' is lerobot's flatten separator");
}

/// lerobot takes any key containing "image" for a camera when it aggregates statistics.
#[test]
fn a_numeric_feature_named_image_is_reported() {
    let (_dir, report) = report_of("image_key", Lerobot::Fails("(3,1,1)"), |dir| {
        written_with(dir, "image_key", |ep| {
            let c = ep.numeric.remove("observation.state").unwrap();
            ep.numeric.insert("observation.image_score".into(), c);
        })
    });
    let p = problem_lines(&report);
    assert_reported(&p, "meta/info.json", "requires (3,1,1) stats");
}

/// A mask named `action_mask` is one of the policy's outputs to lerobot (make_policy types
/// every key starting with "action" ACTION): it would be predicted, silently.
#[test]
fn a_mask_named_like_an_action_is_reported() {
    let (_dir, report) = report_of("action_mask", Lerobot::ActionOutput("action_mask"), |dir| {
        written_with(dir, "action_mask", |ep| {
            let c = ep.numeric["action"].clone();
            ep.numeric.insert("action_mask".into(), c);
        })
    });
    let p = problem_lines(&report);
    assert_reported(
        &p,
        "meta/info.json",
        "keys starting with 'action' are policy outputs",
    );
}

#[test]
fn a_task_index_out_of_range_is_reported() {
    let p = problems_after("task_range", Lerobot::Fails("IndexError"), |root| {
        rewrite(&root.join(DATA), |b| {
            let mut t = ints(b, "task_index");
            t[3] = 99;
            replace(b, "task_index", Arc::new(Int64Array::from(t)))
        });
    });
    assert_reported(&p, DATA, "row 3: task_index 99 is out of range");
}

/// Episodes metadata without its per-episode statistics: lerobot's loader does not read them
/// (the statistics come from stats.json; only its dataset tools, lerobot-edit-dataset and
/// aggregation, do), so it is a note, and oxemix reads the dataset as lerobot does. Without its
/// `tasks` column, lerobot-train's `--dataset.eval_split` fails: an error.
#[test]
fn episodes_metadata_without_statistics_is_a_note_without_tasks_an_error() {
    let dropping = |prefix: &'static str| {
        move |root: &Path| {
            rewrite(&root.join(EPISODES), |b| {
                let keep: Vec<usize> = (0..b.num_columns())
                    .filter(|&i| !b.schema().field(i).name().starts_with(prefix))
                    .collect();
                b.project(&keep).unwrap()
            });
        }
    };
    let (_dir, root, report) =
        report_after("no_stats", Lerobot::ReadsItRight, dropping("stats/action/"));
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert!(
        report
            .notes
            .iter()
            .any(|n| n.message.contains("lerobot's loader does not read them")),
        "{:?}",
        report.notes
    );
    assert_reads_as_the_good_one(&root);
    let p = problems_after(
        "no_tasks",
        Lerobot::Fails(
            "eval split (the episodes' tasks): ValueError: Column 'tasks' doesn't exist",
        ),
        dropping("tasks"),
    );
    assert_reported(&p, "meta/episodes", "missing columns [\"tasks\"]");
}

/// Without meta/stats.json lerobot has no statistics to normalise with: aggregating them (as
/// training on several datasets does) raises, and a normaliser would have none. `convert`
/// computes the file (lerobot_writers.rs).
#[test]
fn a_missing_stats_json_is_reported() {
    let p = problems_after(
        "no_stats_json",
        Lerobot::Fails("stats aggregation"),
        |root| std::fs::remove_file(root.join("meta/stats.json")).unwrap(),
    );
    assert_reported(&p, "meta/stats.json", "lerobot's training setup needs it");
}
