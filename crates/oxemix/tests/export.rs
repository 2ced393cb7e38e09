//! `oxemix export`: a corpus in LeRobot v2.1 reads back equal to the corpus, row for row and
//! packet for packet, and openpi's norm stats hold what `oxemix train` normalises with. (That
//! lerobot 0.3.3 loads the export frame for frame as lerobot 0.6.1 loads the corpus is
//! crates/python/tests/test_export.py.)

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;

use corpus::norm::{NormMode, Normalization};
use corpus::space::{ACTION_DIM, GRIPPER_SLOTS};
use lerobot::LeRobotDataset;
use oxemix::corpus::export::{export_openpi_stats, export_v21};
use oxemix::corpus::progress::Report;
use serde_json::Value;

/// Every episode of `exported` (v2.1) holds what the same episode of `source` (v3.0) does: its
/// rows, its tasks, and for every camera the same packets.
fn assert_same_dataset(source: &Path, exported: &Path, copied: bool) {
    let a = LeRobotDataset::open(source).unwrap();
    let b = LeRobotDataset::open(exported).unwrap();
    assert_eq!(b.version, lerobot::Version::V21);
    assert_eq!(a.num_episodes(), b.num_episodes());
    assert_eq!(a.tasks, b.tasks);
    let fps = a.fps();
    for i in 0..a.num_episodes() {
        let (ea, eb) = (
            a.read_episode_data(i).unwrap(),
            b.read_episode_data(i).unwrap(),
        );
        assert_eq!(
            ea.numeric,
            eb.numeric,
            "episode {i} of {}",
            exported.display()
        );
        assert_eq!(ea.strings, eb.strings);
        assert_eq!(ea.images, eb.images);
        assert_eq!((ea.tasks, ea.frame_tasks), (eb.tasks, eb.frame_tasks));
        let (ra, rb) = (&a.episodes[i], &b.episodes[i]);
        assert_eq!(rb.length, ra.length);
        for (key, span) in &ra.videos {
            let from = (span.from_timestamp * fps.as_f64()).round() as u64;
            let theirs = &rb.videos[key];
            assert_eq!(theirs.from_timestamp, 0.0);
            if copied {
                assert_eq!(
                    video::packets_of(&span.path, fps, from, ra.length).unwrap(),
                    video::packets_of(&theirs.path, fps, 0, ra.length).unwrap(),
                    "episode {i} camera {key}"
                );
            }
        }
    }
}

#[test]
fn a_corpus_exported_to_v21_reads_back_row_for_row_and_packet_for_packet() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::verbalized_sample(&corpus);
    let out = dir.path().join("v21");
    let summary = export_v21(&corpus, &out, &Report::none()).unwrap();
    let manifest = corpus::CorpusManifest::read(&corpus).unwrap();
    let with_episodes: Vec<_> = manifest
        .datasets
        .iter()
        .filter(|d| d.episodes > 0)
        .collect();
    assert_eq!(summary.datasets.len(), with_episodes.len());
    for d in &summary.datasets {
        assert_eq!(d.written.videos_reencoded, 0, "{}: {:?}", d.name, d.written);
        assert!(d.written.videos_copied > 0, "{}", d.name);
        let root = out.join(&d.name);
        assert_same_dataset(&corpus.join(&d.name), &root, true);
        let info: Value =
            serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap())
                .unwrap();
        for key in ["data_files_size_in_mb", "video_files_size_in_mb"] {
            assert!(info.get(key).is_none(), "{key} is v3.0's");
        }
        assert_eq!(
            info["total_videos"], d.written.videos_copied,
            "{}: one video per camera and episode",
            d.name
        );
        // Every line of episodes_stats.jsonl has lerobot 0.3.3's five statistics, cameras as
        // (3, 1, 1).
        let stats = std::fs::read_to_string(root.join("meta/episodes_stats.jsonl")).unwrap();
        assert_eq!(stats.lines().count() as u64, d.written.episodes);
        for line in stats.lines() {
            let v: Value = serde_json::from_str(line).unwrap();
            for (key, s) in v["stats"].as_object().unwrap() {
                let names: Vec<&str> = s.as_object().unwrap().keys().map(|k| k.as_str()).collect();
                assert_eq!(names, ["min", "max", "mean", "std", "count"], "{key}");
                if key.starts_with("observation.images.") {
                    assert_eq!(s["mean"].as_array().unwrap().len(), 3);
                    assert!(s["mean"][0][0][0].is_number(), "{key}: {}", s["mean"]);
                }
            }
        }
        for kept in [
            "meta/modality.json",
            "meta/stats.json",
            "meta/stats_gr00t.json",
        ] {
            assert_eq!(
                std::fs::read(root.join(kept)).unwrap(),
                std::fs::read(corpus.join(&d.name).join(kept)).unwrap()
            );
        }
    }
    let record: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("export.json")).unwrap()).unwrap();
    assert_eq!(record["to"], "lerobot-v2.1");
    assert_eq!(record["corpus"]["mixture"], manifest.mixture.as_str());
    // A second export into the same directory is refused, and leaves it as it was.
    let before = common::tree(&out);
    let again = export_v21(&corpus, &out, &Report::none()).unwrap_err();
    assert!(again.to_string().contains("is not empty"), "{again}");
    assert_eq!(common::tree(&out), before);
    // A v2.1 dataset is not exported again, and nothing is written for it.
    let twice = dir.path().join("twice");
    let refused = export_v21(
        &out.join(&summary.datasets[0].name),
        &twice,
        &Report::none(),
    )
    .unwrap_err()
    .to_string();
    assert!(refused.contains("is a LeRobot v2.1 dataset"), "{refused}");
    assert!(!twice.exists());
}

#[test]
fn an_episode_that_does_not_start_on_a_keyframe_is_re_encoded_and_its_data_kept() {
    // lerobot 0.6.1's fixture, its camera encoded again as one stream (as a converter that
    // encodes a whole file at once writes it), with keyframes only where x264 sees a scene cut:
    // episode 2 of its three starts inside a group of pictures.
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("one_stream");
    common::copy_dir(&common::repo().join("tests/fixtures/lerobot_v30"), &src);
    let key = "observation.images.front";
    let ds = LeRobotDataset::open(&src).unwrap();
    let file = ds.episodes[0].videos[key].path.clone();
    let frames: Vec<_> = (0..ds.num_episodes())
        .map(|i| ds.read_camera(i, key).unwrap())
        .collect();
    let config = video::EncoderConfig {
        gop: 1000,
        ..video::EncoderConfig::h264()
    };
    let partial = dir.path().join("stream.mp4");
    let mut mp4 = video::Mp4Writer::create(
        &partial,
        frames[0].width,
        frames[0].height,
        ds.fps(),
        &config,
    )
    .unwrap();
    for f in &frames {
        for i in 0..f.frames() {
            mp4.push_rgb(f.frame(i)).unwrap();
        }
    }
    mp4.finish().unwrap();
    drop(ds);
    std::fs::rename(&partial, &file).unwrap();
    let info_path = src.join("meta/info.json");
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"][key]["info"]["video.codec"] = "h264".into();
    std::fs::write(&info_path, serde_json::to_vec_pretty(&info).unwrap()).unwrap();
    let out = dir.path().join("v21");
    let summary = export_v21(&src, &out, &Report::none()).unwrap();
    let written = &summary.datasets[0].written;
    assert_eq!(written.episodes, 3);
    assert!(written.videos_reencoded >= 1, "{written:?}");
    assert_eq!(
        written.videos_copied + written.videos_reencoded,
        3,
        "{written:?}"
    );
    assert!(
        written.reencoded[0].contains("not a keyframe"),
        "{written:?}"
    );
    assert_same_dataset(&src, &out, false);
    // The re-encoded frames are the source's within the codec's loss.
    let (a, b) = (
        LeRobotDataset::open(&src).unwrap(),
        LeRobotDataset::open(&out).unwrap(),
    );
    for i in 0..a.num_episodes() {
        for key in a.episodes[i].videos.keys() {
            let (fa, fb) = (
                a.read_camera(i, key).unwrap(),
                b.read_camera(i, key).unwrap(),
            );
            assert_eq!(fa.frames(), fb.frames());
            let mse = fa
                .pixels
                .iter()
                .zip(&fb.pixels)
                .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
                .sum::<f64>()
                / fa.pixels.len() as f64;
            let psnr = 10.0 * (255.0f64.powi(2) / mse.max(1e-12)).log10();
            assert!(psnr > 30.0, "episode {i} {key}: PSNR {psnr:.1} dB");
        }
    }
    // Not a corpus, so no export.json: the output is the one dataset.
    assert!(!out.join("export.json").exists());
}

/// Each slot's valid values (mask.action 1) over every episode of the dataset at `root`.
fn valid_values(root: &Path) -> Vec<Vec<f64>> {
    let ds = LeRobotDataset::open(root).unwrap();
    let mut out = vec![Vec::new(); ACTION_DIM];
    for i in 0..ds.num_episodes() {
        let ep = ds.read_episode_data(i).unwrap();
        let (a, m) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        for k in 0..ep.length * ACTION_DIM {
            if m.values.get_f64(k) != 0.0 {
                out[k % ACTION_DIM].push(a.values.get_f64(k));
            }
        }
    }
    out
}

#[test]
fn openpi_norm_stats_hold_the_statistics_oxemix_trains_with() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::build(
        &common::repo().join("manifests/sample.toml"),
        None,
        &corpus,
        true,
    );
    for mode in [NormMode::Dataset, NormMode::Embodiment, NormMode::Corpus] {
        let out = dir.path().join(format!("assets-{mode:?}"));
        let summary = export_openpi_stats(&corpus, &out, mode).unwrap();
        let norm = Normalization::open(&corpus, mode).unwrap();
        let mut covered = 0;
        for asset in &summary.assets {
            let text =
                std::fs::read_to_string(out.join(&asset.asset_id).join("norm_stats.json")).unwrap();
            let v: Value = serde_json::from_str(&text).unwrap();
            let actions = &v["norm_stats"]["actions"];
            let get = |k: &str| -> Vec<f64> {
                actions[k]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            };
            let stats = norm.get(&asset.datasets[0]).unwrap();
            // The group's values, read from the data.
            let mut values = vec![Vec::new(); ACTION_DIM];
            for name in &asset.datasets {
                for (d, v) in valid_values(&corpus.join(name)).into_iter().enumerate() {
                    values[d].extend(v);
                }
                covered += 1;
            }
            for (d, values) in values.iter().enumerate() {
                if asset.unfilled_slots.contains(&d) {
                    assert_eq!(
                        (get("mean")[d], get("std")[d], get("q01")[d], get("q99")[d]),
                        (0.0, 1.0, -1.0, 1.0)
                    );
                    continue;
                }
                assert_eq!(
                    (get("q01")[d], get("q99")[d]),
                    (stats.low[d], stats.high[d])
                );
                let n = values.len() as f64;
                let mean = values.iter().sum::<f64>() / n;
                let var = values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
                let tol = 1e-9 * (1.0 + mean.abs());
                assert!((get("mean")[d] - mean).abs() < tol, "{mode:?} slot {d}");
                assert!(
                    (get("std")[d] - var.sqrt()).abs() < 1e-6 * (1.0 + var.sqrt()),
                    "{mode:?} slot {d}: {} vs {}",
                    get("std")[d],
                    var.sqrt()
                );
                assert!(!GRIPPER_SLOTS.contains(&d) || get("q99")[d] <= 1.0);
            }
            let state = &v["norm_stats"]["state"];
            match asset.state_width {
                Some(w) => assert_eq!(state["mean"].as_array().unwrap().len(), w),
                None => assert!(state.is_null() && asset.state_left_out.is_some()),
            }
        }
        assert_eq!(
            covered,
            norm.datasets.len(),
            "{mode:?}: every dataset in one asset"
        );
        let record: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("export.json")).unwrap())
                .unwrap();
        assert_eq!(record["normalization"], serde_json::to_value(mode).unwrap());
    }
}
