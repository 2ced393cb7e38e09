//! Faults: a writer killed at any point leaves nothing that looks complete, and corrupt or
//! truncated files give errors naming the file, never a panic.

#![allow(clippy::unwrap_used)]

mod common;

use common::{copy_dir, files};

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use lerobot::LeRobotDataset;

/// Every file without the `.partial` suffix is whole: parquet files have their footer and read
/// to the end, MP4 files open and report every frame.
fn assert_complete_files_are_whole(root: &Path) {
    for f in files(root) {
        let name = f.to_string_lossy();
        if name.ends_with(".partial") {
            continue;
        }
        if name.ends_with(".parquet") {
            lerobot::read_parquet(&f).unwrap_or_else(|e| panic!("{e}"));
        } else if name.ends_with(".mp4") {
            let mut r = video::Mp4Reader::open(&f).unwrap_or_else(|e| panic!("{e}"));
            assert!(!r.frame_times().unwrap().is_empty(), "{name}");
        } else if name.ends_with(".json") {
            serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&f).unwrap())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
}

#[test]
fn a_writer_killed_at_any_point_leaves_no_file_that_looks_complete() {
    let bin = env!("CARGO_BIN_EXE_oxemix");
    // Kill points measured from the moment the first data file appears. A kill can land between
    // two files (none in progress); most land during one, and every one must leave only whole
    // files beside the unfinished ones.
    let mut caught_writing = 0;
    for (k, delay_ms) in [0u64, 200, 450, 700].into_iter().enumerate() {
        let dir = tempfile::tempdir().unwrap();
        let mut child = Command::new(bin)
            .args([
                "bench",
                "write",
                "--episodes",
                "150",
                "--frames",
                "40",
                "--cameras",
                "2",
            ])
            .args([
                "--height",
                "64",
                "--width",
                "64",
                "--data-file-size-mb",
                "0.002",
                "--video-file-size-mb",
                "0.02",
            ])
            .arg("--out")
            .arg(dir.path())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let dataset = dir.path().join("dataset");
        for _ in 0..2000 {
            if dataset.join("data").exists() || child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(delay_ms));
        let finished = child.try_wait().unwrap().is_some();
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        assert!(
            !finished,
            "kill {k}: the writer finished before it was killed; give it more work"
        );
        assert!(
            !dataset.join("meta/info.json").exists(),
            "kill {k}: an info.json next to an unfinished dataset"
        );
        let partial = files(&dataset)
            .iter()
            .filter(|f| f.to_string_lossy().ends_with(".partial"))
            .count();
        caught_writing += usize::from(partial > 0);
        assert_complete_files_are_whole(&dataset);
    }
    assert!(
        caught_writing >= 2,
        "only {caught_writing} of 4 kills caught a file being written"
    );
}

#[test]
fn corrupt_and_truncated_files_are_errors_never_panics() {
    let fixture = Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures/lerobot_v30");
    let names: Vec<PathBuf> = files(&fixture)
        .into_iter()
        .map(|f| f.strip_prefix(&fixture).unwrap().to_path_buf())
        .collect();
    let mut errors = 0;
    for name in &names {
        for damage in ["truncate", "flip", "empty"] {
            let dir = tempfile::tempdir().unwrap();
            let root = dir.path().join("ds");
            copy_dir(&fixture, &root);
            let path = root.join(name);
            let mut bytes = std::fs::read(&path).unwrap();
            match damage {
                "truncate" => bytes.truncate(bytes.len() * 2 / 3),
                "flip" => {
                    let n = bytes.len();
                    for i in [n / 3, n / 2, n * 3 / 4] {
                        bytes[i] ^= 0x5a;
                    }
                }
                _ => bytes.clear(),
            }
            std::fs::write(&path, &bytes).unwrap();
            let what = format!("{} ({damage})", name.display());
            let outcome = std::panic::catch_unwind(|| {
                let report = lerobot::validate::validate(&root);
                let read = LeRobotDataset::open(&root).and_then(|ds| {
                    (0..ds.num_episodes()).try_for_each(|i| ds.read_episode(i).map(drop))
                });
                (report, read)
            });
            let (report, read) = outcome.unwrap_or_else(|_| panic!("{what}: panicked"));
            if let Err(e) = &read {
                errors += 1;
                assert!(
                    e.path.starts_with(&root),
                    "{what}: error names {} ({e})",
                    e.path.display()
                );
            }
            // Damage the checker must see: everything but a flipped byte inside compressed pixels.
            if damage != "flip" || !name.to_string_lossy().ends_with(".mp4") {
                assert!(
                    !report.ok() || read.is_err(),
                    "{what}: neither the checker nor the reader noticed"
                );
            }
        }
    }
    assert!(
        errors > names.len(),
        "most damage should surface as read errors ({errors})"
    );
}
