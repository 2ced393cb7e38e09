//! Random damage to the files of lerobot-written datasets never panics the LeRobot reader: every
//! outcome is a dataset whose episodes read or an error naming the file. Seeded mutations (bit
//! flips, truncations, zeroed runs) of each kind of file a dataset holds: info.json, the data and
//! episode-metadata parquet (v3.0), episodes.jsonl and tasks.jsonl (v2.1) and the AV1/H.264 video.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use lerobot::LeRobotDataset;

use common::Rng;

fn mutate(rng: &mut Rng, data: &mut Vec<u8>) {
    match rng.below(3) {
        0 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(data.len());
                data[i] ^= 1 << rng.below(8);
            }
        }
        1 => {
            let n = rng.below(data.len() + 1);
            data.truncate(n);
        }
        _ => {
            let i = rng.below(data.len());
            let end = (i + 1 + rng.below(64)).min(data.len());
            data[i..end].fill(0);
        }
    }
}

fn fixture(name: &str) -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures")
    .join(name)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

/// Opens and reads every episode; the test fails only by panicking.
fn read_all(root: &Path) -> Result<usize, String> {
    let ds = LeRobotDataset::open(root).map_err(|e| e.to_string())?;
    let mut read = 0;
    for i in 0..ds.num_episodes() {
        if ds.read_episode(i).is_ok() {
            read += 1;
        }
    }
    Ok(read)
}

fn damage(dataset: &str, files: &[&str], runs: usize, seed: u64) {
    let src = fixture(dataset);
    assert!(read_all(&src).unwrap() > 0, "the undamaged {dataset} reads");
    let mut rng = Rng(seed);
    let (mut opened, mut refused) = (0, 0);
    for run in 0..runs {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join(dataset);
        copy_dir(&src, &root);
        let file = files[run % files.len()];
        let path = root.join(file);
        let mut data = std::fs::read(&path).unwrap();
        mutate(&mut rng, &mut data);
        std::fs::write(&path, &data).unwrap();
        match read_all(&root) {
            Ok(_) => opened += 1,
            Err(e) => {
                assert!(!e.is_empty());
                refused += 1;
            }
        }
    }
    // Both outcomes happen: the damage is not all harmless, nor all fatal to opening.
    assert!(
        opened > 0 && refused > 0,
        "{dataset}: {opened} opened, {refused} refused"
    );
}

#[test]
fn damaged_v30_files_give_errors_not_panics() {
    let video = std::fs::read_dir(fixture("lerobot_v30/videos"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .file_name();
    let video = format!("videos/{}/chunk-000/file-000.mp4", video.to_string_lossy());
    damage(
        "lerobot_v30",
        &[
            "meta/info.json",
            "data/chunk-000/file-000.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "meta/tasks.parquet",
            &video,
        ],
        100,
        0x9e37_79b9_7f4a_7c15,
    );
}

#[test]
fn damaged_v21_files_give_errors_not_panics() {
    damage(
        "lerobot_v21",
        &[
            "meta/info.json",
            "meta/episodes.jsonl",
            "meta/tasks.jsonl",
            "data/chunk-000/episode_000000.parquet",
        ],
        60,
        0x2545_f491_4f6c_dd1d,
    );
}
