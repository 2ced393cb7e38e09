//! Datasets as lerobot's own writers leave them, release after release, read the way lerobot
//! reads them: the same frames written by lerobot 0.3.3 (v2.1), 0.4.4, 0.6.1 and 0.7.1 (v3.0),
//! each with a float64 vector, an int64 counter and names given as a dict; 0.3.3's made a v2.0
//! dataset (a global stats.json, no per-episode statistics); and 0.6.1's with its video
//! re-encoded in HEVC, VP9 and MPEG-4 as third-party converters leave it
//! (`tests/fixtures/lerobot_writers`, written by `generate_lerobot_writer_fixtures.py`).
//!
//! Each is inspected, converted, validated, and loaded back by lerobot 0.6.1 and by the newest
//! lerobot, 0.7.1 (`scripts/setup-lerobot-newest`), and every frame either returns is compared
//! with what lerobot returns for the source (0.3.3 for v2.x, which later releases do not read;
//! 0.6.1 otherwise): every numeric value and task exactly, with its dtype; each camera frame
//! within a stated PSNR (`tests/python/lerobot_frames.py`).

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use serde_json::Value;

/// The lowest PSNR a re-encoded camera frame may have against the source's, in dB: AV1 at
/// convert's default CRF 30 from HEVC, VP9 or MPEG-4 (measured 35.7 to 36.9 dB) ...
const REENCODED_VIDEO_PSNR: f64 = 33.0;
/// ... and from a PNG image feature, which convert stores as AV1 video (measured 27.6 dB: these
/// frames are a sharp square on a gradient).
const IMAGE_AS_VIDEO_PSNR: f64 = 26.0;

fn writers() -> PathBuf {
    common::repo().join("tests/fixtures/lerobot_writers")
}

/// An interpreter named by `var` (set by scripts/test); `None` only under OXEMIX_SKIP_PYTHON=1.
fn interpreter(var: &str, script: &str) -> Option<String> {
    common::python()?;
    Some(std::env::var(var).unwrap_or_else(|_| {
        panic!("{var} is not set: run scripts/test, or set it to the python {script} prints")
    }))
}

fn oxemix(args: &[&str]) -> std::process::Output {
    common::run_oxemix(args)
}

/// `lerobot_frames.py ARGS` run by `py` (its long-lived `--serve` process), its result.
fn frames(py: &str, args: &[&str], hf: &Path) -> Value {
    let reply = common::served(
        py,
        "lerobot_frames.py",
        &serde_json::json!({"args": args, "hf_home": hf}),
    );
    assert!(
        reply["error"].is_null(),
        "lerobot_frames.py {args:?} ({py}): {}",
        reply["error"]
    );
    reply["ok"].clone()
}

fn check_writer(name: &str, source_version: &str, codec: &str, video_psnr: Option<f64>) {
    check_source(&writers().join(name), source_version, codec, video_psnr);
}

fn check_source(source: &Path, source_version: &str, codec: &str, video_psnr: Option<f64>) {
    let name = source.file_name().unwrap().to_string_lossy().into_owned();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("converted");
    let (src, o) = (source.to_str().unwrap(), out.to_str().unwrap());

    // What inspect says of it, before anything is converted.
    let report: Value =
        serde_json::from_str(&common::ok(oxemix(&["inspect", src, "--json"]))).unwrap();
    assert_eq!(report["codebase_version"], source_version, "{report}");
    assert_eq!(
        report["conventions"]["codecs"]["observation.images.front"], codec,
        "{report}"
    );

    let summary: Value =
        serde_json::from_str(&common::ok(oxemix(&["convert", src, "--out", o, "--json"]))).unwrap();
    assert_eq!(summary["episodes"], 3, "{summary}");
    assert_eq!(summary["frames"], 36, "{summary}");
    assert_eq!(summary["skipped"], serde_json::json!([]), "{summary}");
    let validated = oxemix(&["validate", o]);
    assert!(
        validated.status.success(),
        "{}",
        String::from_utf8_lossy(&validated.stdout)
    );
    // (validate holds a dataset without stats.json to be an error: lerobot's training needs
    // it; the conversion writes it.)
    if source_version == "v3.0" && source.join("meta/stats.json").exists() {
        let validated = oxemix(&["validate", src]);
        assert!(
            validated.status.success(),
            "lerobot's own writer's dataset: {}",
            String::from_utf8_lossy(&validated.stdout)
        );
    }

    let Some(lerobot) = common::python() else {
        eprintln!("OXEMIX_SKIP_PYTHON=1: the lerobot half is skipped");
        return;
    };
    let newest = interpreter(
        "OXEMIX_LEROBOT_NEWEST_PYTHON",
        "scripts/setup-lerobot-newest",
    )
    .unwrap();
    let reader_of_source = if source_version.starts_with("v2") {
        interpreter("OXEMIX_LEROBOT_V21_PYTHON", "scripts/setup-lerobot-v21").unwrap()
    } else {
        lerobot.clone()
    };
    let hf = dir.path().join("hf");
    let npz = |what: &str| dir.path().join(format!("{what}.npz"));
    let p = |path: &Path| path.to_str().unwrap().to_string();
    frames(&reader_of_source, &["dump", src, &p(&npz("source"))], &hf);
    for (release, py) in [("0.6.1", &lerobot), ("0.7.1", &newest)] {
        let got = npz(release);
        let read = frames(py, &["dump", o, &p(&got)], &hf);
        assert_eq!(read["frames"], 36, "lerobot {release}: {read}");
        let lowest = frames(
            &lerobot,
            &[
                "compare",
                &p(&npz("source")),
                &p(&got),
                &IMAGE_AS_VIDEO_PSNR.to_string(),
            ],
            &hf,
        );
        // The video camera: copied or decoded to the same pixels (null: equal), or re-encoded
        // within its bound.
        let front = &lowest["observation.images.front"];
        match video_psnr {
            None => assert!(front.is_null(), "{name}, lerobot {release}: {lowest}"),
            Some(bound) => assert!(
                front.as_f64().is_some_and(|db| db >= bound),
                "{name}, lerobot {release}: {lowest}"
            ),
        }
        eprintln!("{name}, lerobot {release}: lowest PSNR {lowest}");
    }
}

#[test]
fn lerobot_0_3_3s_v2_1_dataset_converts_and_reads_the_same_in_lerobot_0_6_and_0_7() {
    check_writer("lerobot-0.3.3", "v2.1", "av1", None);
}

/// A v2.0 dataset as lerobot wrote them before per-episode statistics (meta/stats.json, no
/// episodes_stats.jsonl), which lerobot 0.3.3 still loads: made from 0.3.3's by hand
/// (generate_lerobot_writer_fixtures.py v20), as no release on PyPI writes v2.0.
#[test]
fn a_v2_0_dataset_converts_and_reads_the_same_in_lerobot_0_6_and_0_7() {
    check_writer("handmade-v2.0", "v2.0", "av1", None);
}

#[test]
fn lerobot_0_4_4s_dataset_converts_and_reads_the_same_in_lerobot_0_6_and_0_7() {
    check_writer("lerobot-0.4.4", "v3.0", "av1", None);
}

#[test]
fn lerobot_0_6_1s_dataset_converts_and_reads_the_same_in_lerobot_0_6_and_0_7() {
    check_writer("lerobot-0.6.1", "v3.0", "av1", None);
}

#[test]
fn lerobot_0_7_1s_dataset_converts_and_reads_the_same_in_lerobot_0_6_and_0_7() {
    check_writer("lerobot-0.7.1", "v3.0", "av1", None);
}

/// A v3.0 dataset without its optional meta/stats.json (a partial download, or a converter
/// that leaves it to lerobot): inspect says it is missing, convert computes it, and the rest is
/// as above.
#[test]
fn a_dataset_without_its_stats_json_converts_with_the_statistics_computed() {
    let dir = tempfile::tempdir().unwrap();
    let source = dir.path().join("without-stats");
    common::copy_dir(&writers().join("lerobot-0.6.1"), &source);
    std::fs::remove_file(source.join("meta/stats.json")).unwrap();
    let s = source.to_str().unwrap();
    let report: Value =
        serde_json::from_str(&common::ok(oxemix(&["inspect", s, "--json"]))).unwrap();
    assert_eq!(
        report["conventions"]["missing_optional_files"],
        serde_json::json!(["meta/stats.json"]),
        "{report}"
    );
    check_source(&source, "v3.0", "av1", None);
    let out = dir.path().join("converted");
    common::ok(oxemix(&["convert", s, "--out", out.to_str().unwrap()]));
    let stats: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap())
            .unwrap();
    let want: Value = serde_json::from_str(
        &std::fs::read_to_string(writers().join("lerobot-0.6.1/meta/stats.json")).unwrap(),
    )
    .unwrap();
    // The action's min and max, as lerobot's writer computed them from the same frames.
    for k in ["min", "max"] {
        assert_eq!(stats["action"][k], want["action"][k], "action {k}");
    }
}

#[test]
fn hevc_vp9_and_mpeg4_video_is_re_encoded_within_its_bound() {
    for codec in ["hevc", "vp9", "mpeg4"] {
        check_writer(
            &format!("codec-{codec}"),
            "v3.0",
            codec,
            Some(REENCODED_VIDEO_PSNR),
        );
    }
}
