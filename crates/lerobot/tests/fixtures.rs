//! Datasets written by lerobot's own writer (tests/fixtures, made by
//! generate_lerobot_fixtures.py) read back in oxemix with every value equal to what the generator
//! handed to lerobot: numbers and PNG images exactly, video frames within codec tolerance.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use lerobot::Values;
use lerobot::{LeRobotDataset, Version};
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures")
}

fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

fn check_fixture(version: &str, expect_version: Version) {
    let root = fixtures().join(format!("lerobot_{version}"));
    check_dataset(
        &root,
        &fixtures().join(format!("lerobot_{version}.expected.json")),
        expect_version,
    );
}

/// The dataset at `root` holds every value of `expected` (generate_lerobot_fixtures.py's or
/// generate_lerobot_writer_fixtures.py's record), and the writers' extra features where it has
/// them: a float64 vector and an int64 counter as written, and names given as a dict.
fn check_dataset(root: &Path, expected: &Path, expect_version: Version) {
    let expected: Value =
        serde_json::from_str(&std::fs::read_to_string(expected).unwrap()).unwrap();
    let frames = std::fs::read(fixtures().join("lerobot_fixture.frames.bin")).unwrap();
    let ds = LeRobotDataset::open(root).unwrap();
    assert_eq!(ds.version, expect_version);
    assert_eq!(ds.fps().as_whole(), Some(10));
    let eps = expected["episodes"].as_array().unwrap();
    assert_eq!(ds.num_episodes(), eps.len());
    for (i, exp) in eps.iter().enumerate() {
        let ep = ds.read_episode(i).unwrap();
        let n = exp["length"].as_u64().unwrap() as usize;
        assert_eq!(ep.length, n, "episode {i}");
        assert_eq!(ep.tasks, vec![exp["task"].as_str().unwrap().to_string()]);
        for (key, field) in [("observation.state", "state"), ("action", "action")] {
            let want: Vec<f32> = exp[field]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|row| {
                    row.as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_f64().unwrap() as f32)
                })
                .collect();
            assert_eq!(
                ep.numeric[key].values,
                Values::F32(want),
                "episode {i} {key}"
            );
        }
        if let Some(effort) = ep.numeric.get("observation.effort") {
            let want: Vec<f64> = exp["effort"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|row| row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
                .collect();
            assert_eq!(effort.values, Values::F64(want), "episode {i} effort");
            let want: Vec<i64> = exp["counter"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_i64().unwrap())
                .collect();
            assert_eq!(
                ep.numeric["observation.counter"].values,
                Values::I64(want),
                "episode {i} counter"
            );
        }
        let wrist = &ep.images["observation.images.wrist"];
        let front = &ep.images["observation.images.front"];
        assert_eq!((wrist.height, wrist.width), (48, 64));
        assert_eq!((front.height, front.width), (64, 96));
        for t in 0..n {
            let off = exp["wrist"][t].as_u64().unwrap() as usize;
            assert_eq!(
                wrist.frame(t),
                &frames[off..off + 48 * 64 * 3],
                "episode {i} wrist frame {t} (PNG: exact)"
            );
            let orig = |tt: usize| {
                let off = exp["front"][tt].as_u64().unwrap() as usize;
                &frames[off..off + 64 * 96 * 3]
            };
            let err = mean_abs(front.frame(t), orig(t));
            assert!(
                err < 8.0,
                "episode {i} front frame {t}: mean abs error {err}"
            );
            for nb in [t.checked_sub(1), (t + 1 < n).then_some(t + 1)]
                .into_iter()
                .flatten()
            {
                assert!(
                    mean_abs(front.frame(t), orig(nb)) > err,
                    "episode {i} front frame {t} looks like frame {nb}"
                );
            }
        }
    }
}

#[test]
fn lerobot_v30_fixture_reads_back_with_every_value_equal() {
    check_fixture("v30", Version::V30);
}

#[test]
fn lerobot_v21_fixture_reads_back_with_every_value_equal() {
    check_fixture("v21", Version::V21);
}

/// The same frames written by lerobot 0.3.3, 0.4.4, 0.6.1 and 0.7.1, 0.3.3's made v2.0, and
/// 0.6.1's with its video in HEVC, VP9 and MPEG-4 (tests/fixtures/lerobot_writers,
/// generate_lerobot_writer_fixtures.py).
#[test]
fn every_lerobot_writers_dataset_reads_back_with_every_value_equal() {
    let dir = fixtures().join("lerobot_writers");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let root = entry.unwrap().path();
        if !root.is_dir() {
            continue;
        }
        let name = root.file_name().unwrap().to_string_lossy().into_owned();
        // v2.0 is read as v2.1 is (its global stats.json in place of per-episode statistics).
        let version = if name == "lerobot-0.3.3" || name == "handmade-v2.0" {
            Version::V21
        } else {
            Version::V30
        };
        check_dataset(&root, &dir.join("expected.json"), version);
        let ds = LeRobotDataset::open(&root).unwrap();
        let action = ds.features.iter().find(|f| f.key == "action").unwrap();
        assert_eq!(
            action.value_names().unwrap(),
            ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
            "{name}: the names dict"
        );
        seen.push(name);
    }
    seen.sort();
    assert_eq!(
        seen,
        [
            "codec-hevc",
            "codec-mpeg4",
            "codec-vp9",
            "handmade-v2.0",
            "lerobot-0.3.3",
            "lerobot-0.4.4",
            "lerobot-0.6.1",
            "lerobot-0.7.1"
        ]
    );
}

#[test]
fn a_task_index_missing_from_the_tasks_table_is_an_error_not_an_empty_task() {
    use arrow_array::{Int64Array, RecordBatch, StringArray};
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let src = fixtures().join("lerobot_v30");
    for f in ["meta/info.json", "meta/stats.json"] {
        std::fs::create_dir_all(root.join(f).parent().unwrap()).unwrap();
        std::fs::copy(src.join(f), root.join(f)).unwrap();
    }
    for d in [
        "data/chunk-000",
        "meta/episodes/chunk-000",
        "videos/observation.images.front/chunk-000",
    ] {
        std::fs::create_dir_all(root.join(d)).unwrap();
        for e in std::fs::read_dir(src.join(d)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), root.join(d).join(e.file_name())).unwrap();
        }
    }
    // A tasks table with only the first task: episode 1 uses task 1.
    let batch = RecordBatch::try_from_iter([
        (
            "task_index",
            Arc::new(Int64Array::from(vec![0i64])) as arrow_array::ArrayRef,
        ),
        (
            "task",
            Arc::new(StringArray::from(vec!["pick up the red block"])) as arrow_array::ArrayRef,
        ),
    ])
    .unwrap();
    let f = std::fs::File::create(root.join("meta/tasks.parquet")).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(f, batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    ds.read_episode(0).unwrap();
    let e = ds.read_episode(1).unwrap_err().to_string();
    assert!(
        e.contains("task_index 1 is not in the tasks table (1 tasks)"),
        "{e}"
    );
}
