//! Datasets oxemix writes load in the real Python `lerobot` (0.6.x), every item and frame, and
//! read back in oxemix with every numeric value equal.
//!
//! The Python side runs `tests/python/check_lerobot_load.py` with the interpreter named by
//! `OXEMIX_PYTHON` (`scripts/test` sets it up). Without it the test fails, unless
//! `OXEMIX_SKIP_PYTHON=1` says to skip the lerobot half on purpose.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use lerobot::writer::{write_dataset, DatasetSpec, WriterOptions};
use lerobot::Episode;
use lerobot::LeRobotDataset;
use oxemix::bench::synthetic::{self, SyntheticSpec};
use serde_json::json;
use video::{EncoderConfig, FrameRate};

fn spec(frames: usize, cameras: &[&str], height: u32, width: u32) -> SyntheticSpec {
    SyntheticSpec {
        frames,
        cameras: cameras
            .iter()
            .map(|c| format!("observation.images.{c}"))
            .collect(),
        height,
        width,
        state_dim: 6,
    }
}

struct Written {
    root: PathBuf,
    episodes: Vec<Episode>,
}

/// Writes a dataset of episodes with the given lengths, plus the expectations file the Python
/// check reads: sampled frames with their action, task and original pixels (and neighbours).
fn write(
    dir: &Path,
    name: &str,
    lengths: &[usize],
    cams: &[&str],
    h: u32,
    w: u32,
    options: WriterOptions,
) -> Written {
    write_at(
        dir,
        name,
        lengths,
        cams,
        h,
        w,
        options,
        FrameRate::whole(10).unwrap(),
    )
}

#[allow(clippy::too_many_arguments)]
fn write_at(
    dir: &Path,
    name: &str,
    lengths: &[usize],
    cams: &[&str],
    h: u32,
    w: u32,
    options: WriterOptions,
    fps: FrameRate,
) -> Written {
    let root = dir.join(name);
    let episodes: Vec<Episode> = lengths
        .iter()
        .enumerate()
        .map(|(e, &n)| synthetic::episode(&spec(n, cams, h, w), e))
        .collect();
    let ds_spec = DatasetSpec::from_episode(&episodes[0], fps, Some("synthetic".into()));
    write_dataset(&root, ds_spec, options, &episodes).unwrap();

    let mut pixels = Vec::new();
    let mut samples = Vec::new();
    let mut index = 0usize;
    for ep in &episodes {
        for t in [0, ep.length / 2, ep.length - 1] {
            let mut cameras = serde_json::Map::new();
            for (key, cam) in &ep.images {
                let mut offsets = Vec::new();
                for tt in [
                    Some(t),
                    t.checked_sub(1),
                    (t + 1 < ep.length).then_some(t + 1),
                ]
                .into_iter()
                .flatten()
                {
                    offsets.push(pixels.len());
                    pixels.extend_from_slice(cam.frame(tt));
                }
                cameras.insert(key.clone(), json!(offsets));
            }
            samples.push(json!({
                "index": index + t,
                "task": ep.task(t),
                "action": ep.frame(t).f32s("action").unwrap(),
                "cameras": cameras,
            }));
        }
        index += ep.length;
    }
    std::fs::write(dir.join(format!("{name}.pixels.bin")), &pixels).unwrap();
    std::fs::write(
        dir.join(format!("{name}.expected.json")),
        serde_json::to_string(&json!({"pixels": format!("{name}.pixels.bin"), "samples": samples}))
            .unwrap(),
    )
    .unwrap();
    Written { root, episodes }
}

fn assert_reads_back_equal(w: &Written) {
    let ds = LeRobotDataset::open(&w.root).unwrap();
    assert_eq!(ds.num_episodes(), w.episodes.len());
    for (i, orig) in w.episodes.iter().enumerate() {
        let got = ds.read_episode(i).unwrap();
        assert_eq!(got.length, orig.length);
        assert_eq!(got.numeric, orig.numeric, "episode {i} numeric features");
        assert_eq!(got.tasks, orig.tasks);
        assert_eq!(got.frame_tasks, orig.frame_tasks);
        for (key, cam) in &orig.images {
            let back = &got.images[key];
            assert_eq!((back.height, back.width), (cam.height, cam.width));
            let mad = back
                .pixels
                .iter()
                .zip(&cam.pixels)
                .map(|(a, b)| (*a as f64 - *b as f64).abs())
                .sum::<f64>()
                / cam.pixels.len() as f64;
            assert!(
                mad < 10.0,
                "episode {i} camera {key}: mean abs pixel error {mad}"
            );
        }
    }
}

#[test]
fn lerobot_loads_every_frame_oxemix_writes_and_oxemix_reads_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let av1 = write(
        dir.path(),
        "av1",
        &[17, 23, 9],
        &["primary", "wrist"],
        64,
        96,
        WriterOptions::default(),
    );
    let h264 = write(
        dir.path(),
        "h264",
        &[12, 15],
        &["primary"],
        64,
        80,
        WriterOptions {
            encoder: EncoderConfig::h264(),
            ..WriterOptions::default()
        },
    );
    // Cameras under 64 px high: libsvtav1 refuses them, the writer falls back to H.264.
    let small = write(
        dir.path(),
        "small",
        &[11, 6],
        &["wrist"],
        48,
        64,
        WriterOptions::default(),
    );
    // Tiny file limits: every episode starts a new data and video file.
    let rolled = write(
        dir.path(),
        "rolled",
        &[8, 13, 10],
        &["primary"],
        64,
        64,
        WriterOptions {
            data_files_size_in_mb: 0.001,
            video_files_size_in_mb: 0.001,
            chunks_size: 2,
            ..WriterOptions::default()
        },
    );
    assert!(
        rolled
            .root
            .join("data/chunk-001/file-000.parquet")
            .is_file(),
        "third episode in chunk 1"
    );
    assert!(rolled
        .root
        .join("videos/observation.images.primary/chunk-001/file-000.mp4")
        .is_file());
    // A rate that is not a whole number (OXE's dobbe runs at 3.75 Hz): info.json says 3.75, frame
    // i is at i / 3.75 s, and lerobot's timestamp checks and video decoding agree.
    let fractional = write_at(
        dir.path(),
        "fractional",
        &[9, 14],
        &["primary"],
        64,
        96,
        WriterOptions::default(),
        FrameRate::new(15, 4).unwrap(),
    );
    let info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fractional.root.join("meta/info.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(info["fps"], json!(3.75));
    assert_eq!(
        info["features"]["observation.images.primary"]["info"]["video.fps"],
        json!(3.75)
    );
    let av1_info = std::fs::read_to_string(av1.root.join("meta/info.json")).unwrap();
    assert!(
        av1_info.contains("\"fps\": 10,"),
        "whole rates stay integers"
    );
    let written = [&av1, &h264, &small, &rolled, &fractional];
    for w in written {
        assert_reads_back_equal(w);
    }
    // lerobot-written fixtures, converted by oxemix (v2.1 is upgraded to v3.0 on the way).
    let fixtures = Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures");
    let mut roots: Vec<PathBuf> = written.iter().map(|w| w.root.clone()).collect();
    for v in ["v30", "v21"] {
        let out = dir.path().join(format!("converted_{v}"));
        oxemix::corpus::convert::convert(
            &fixtures.join(format!("lerobot_{v}")),
            &out,
            WriterOptions::default(),
            None,
            false,
            false,
            |_, _| {},
        )
        .unwrap();
        roots.push(out);
    }
    // RLDS datasets written by tensorflow-datasets, mapped through the shipped manifests.
    for (fixture, manifest) in [("bridge_like", "bridge_orig"), ("droid_like", "droid")] {
        let out = dir.path().join(format!("rlds_{fixture}"));
        oxemix::corpus::convert::convert_rlds(
            &fixtures.join("rlds").join(fixture),
            &fixtures.join(format!("../../manifests/{manifest}.toml")),
            &out,
            WriterOptions::default(),
            None,
            false,
            |_, _| {},
        )
        .unwrap();
        roots.push(out);
    }
    // The bundled sample corpus, as `oxemix build` makes it (episodes assembled by packet copy),
    // with the action descriptions added by `oxemix verbalize`.
    let corpus = dir.path().join("corpus");
    let summary = common::verbalized_sample(&corpus);
    for d in &summary.datasets {
        roots.push(corpus.join(&d.name));
    }
    for root in &roots {
        let report = lerobot::validate::validate(root);
        assert!(
            report.problems.is_empty(),
            "{}: {:?}",
            root.display(),
            report.problems
        );
    }
    common::assert_lerobot_loads(dir.path(), &roots);
}
