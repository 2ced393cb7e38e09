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

/// Breaks a copy of the good dataset with `breaker` and returns the problems found.
fn problems_after(name: &str, breaker: impl FnOnce(&Path)) -> Vec<String> {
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
    validate(&broken)
        .problems
        .iter()
        .map(ToString::to_string)
        .collect()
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
    let p = problems_after("tasks", |root| {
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
    let p = problems_after("timestamps", |root| {
        rewrite(&root.join(DATA), |b| {
            let mut ts = f32s(b, "timestamp");
            ts[5] += 0.01;
            replace(b, "timestamp", Arc::new(Float32Array::from(ts)))
        });
    });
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
    let p = problems_after("nan_timestamp", |root| {
        rewrite(&root.join(DATA), |b| {
            let mut ts = f32s(b, "timestamp");
            ts[5] = f32::NAN;
            replace(b, "timestamp", Arc::new(Float32Array::from(ts)))
        });
    });
    assert_reported(&p, DATA, "timestamp NaN is not frame_index / fps");
    let p = problems_after("nan_from_timestamp", |root| {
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
    let p = problems_after("video_times", |root| {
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
    });
    assert_reported(
        &p,
        "videos/observation.images.primary/chunk-000/file-000.mp4",
        "episode 1 frame 0: no video frame within 0.0001 s",
    );
}

#[test]
fn an_undeclared_column_is_reported() {
    let p = problems_after("extra", |root| {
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
    let p = problems_after("missing", |root| {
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

#[test]
fn non_contiguous_episode_indices_are_reported() {
    let p = problems_after("gaps", |root| {
        rewrite(&root.join(EPISODES), |b| {
            let mut ep = ints(b, "episode_index");
            ep[2] = 3;
            replace(b, "episode_index", Arc::new(Int64Array::from(ep)))
        });
    });
    assert_reported(&p, "meta/episodes", "row 2 holds episode 3");
}

/// Episode indices at the ends of i64 (a debug build once overflowed subtracting and adding
/// them): reported as indices that do not follow on, no panic.
#[test]
fn episode_indices_at_the_ends_of_i64_are_reported_not_a_panic() {
    let p = problems_after("extreme_indices", |root| {
        rewrite(&root.join(EPISODES), |b| {
            // Episode 1 follows on from episode 0 but claims i64::MAX frames: the expected end
            // (its start + its length) and the sum of the lengths both overflowed.
            let mut len = ints(b, "length");
            len[1] = i64::MAX;
            replace(b, "length", Arc::new(Int64Array::from(len)))
        });
    });
    assert_reported(&p, "meta/episodes", "do not follow on");
}

#[test]
fn index_off_the_row_position_is_reported() {
    let p = problems_after("index", |root| {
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
    let p = problems_after("quantiles", |root| {
        let path = root.join("meta/stats.json");
        let mut stats: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        stats["action"].as_object_mut().unwrap().remove("q01");
        std::fs::write(&path, stats.to_string()).unwrap();
    });
    assert_reported(&p, "meta/stats.json", "'action' has no 'q01'");
}

#[test]
fn camera_names_without_a_channel_axis_are_reported() {
    let p = problems_after("names", |root| {
        let path = root.join("meta/info.json");
        let mut info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        info["features"]["observation.images.primary"]["names"] = serde_json::Value::Null;
        std::fs::write(&path, info.to_string()).unwrap();
    });
    assert_reported(
        &p,
        "meta/info.json",
        "camera 'observation.images.primary': names must be",
    );
}

#[test]
fn a_truncated_video_is_reported_not_a_panic() {
    let p = problems_after("truncated", |root| {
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
    let p = problems_after("noinfo", |root| {
        std::fs::remove_file(root.join("meta/info.json")).unwrap()
    });
    assert_eq!(p.len(), 1, "{p:?}");
    assert_reported(&p, "meta/info.json", "No such file");
}

/// A `data_path` or `video_path` template with a field no writer fills: one problem naming
/// info.json and the field (it was a mismatch per episode against an empty file name, which
/// hid the cause).
#[test]
fn a_path_template_with_an_unknown_field_is_one_problem_naming_it() {
    for key in ["data_path", "video_path"] {
        let p = problems_after(key, |root| {
            let path = root.join("meta/info.json");
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            v[key] = "x/{nope}/file-{file_index:03d}.bin".into();
            std::fs::write(&path, v.to_string()).unwrap();
        });
        let named: Vec<&String> = p.iter().filter(|m| m.contains("nope")).collect();
        assert_eq!(named.len(), 1, "{key}: {p:#?}");
        assert_reported(&p, "meta/info.json", "unknown field 'nope'");
        assert!(
            !p.iter().any(|m| m.ends_with(" in ")),
            "no mismatch against an empty name: {p:#?}"
        );
    }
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
    let p = problems_after("modality_good", |root| {
        write_modality(root);
    });
    assert!(p.is_empty(), "{p:?}");
    let p = problems_after("modality_bad", |root| {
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
