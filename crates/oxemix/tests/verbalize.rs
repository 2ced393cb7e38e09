//! `oxemix verbalize` on the built sample corpus: the descriptions of a Bridge-shaped fixture
//! episode equal strings worked out independently (numpy, from the parquet values and the
//! corpus's q01/q99); the result validates; a second run changes nothing; a run killed at any
//! stage of its swap is finished by the next; unphysical datasets get integers only.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::{copy_dir, ok, run_oxemix, tree};
use lerobot::LeRobotDataset;
use serde_json::Value;

fn oxemix(args: &[&str]) -> String {
    ok(run_oxemix(args))
}

fn built_sample(dir: &Path) -> PathBuf {
    let out = dir.join("corpus");
    let sample = Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../manifests/sample.toml");
    oxemix(&[
        "build",
        "--manifest",
        sample.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    out
}

fn strings(root: &Path, episode: usize, key: &str) -> Vec<String> {
    let ds = LeRobotDataset::open(root).unwrap();
    ds.read_episode_data(episode).unwrap().strings[key].clone()
}

/// Bridge fixture episode 0 (9 frames: its all-zero first step dropped, as OpenVLA's transform
/// does), the sample corpus's statistics, 5-degree rotations: computed by an independent numpy
/// implementation of SPEC section 6 from the parquet values and oxemix.json's q01/q99 (the
/// fixture's random actions reach past them, so clipping shows).
const BRIDGE_EPISODE_0: [&str; 9] = [
    "move back 136 cm, move up 208 cm, move right 14 cm, tilt right 195 degrees, tilt back 100 degrees, rotate counterclockwise 110 degrees, open gripper.",
    "move back 102 cm, move up 173 cm, move left 16 cm, tilt right 30 degrees, tilt back 115 degrees, rotate counterclockwise 60 degrees, open gripper.",
    "move back 88 cm, move up 36 cm, move left 152 cm, tilt left 130 degrees, tilt back 115 degrees, rotate counterclockwise 210 degrees, open gripper.",
    "move back 66 cm, move down 41 cm, move left 116 cm, tilt left 175 degrees, tilt back 95 degrees, rotate counterclockwise 330 degrees, open gripper.",
    "move back 110 cm, move up 45 cm, move right 42 cm, tilt left 85 degrees, tilt back 100 degrees, rotate counterclockwise 175 degrees, open gripper.",
    "move back 127 cm, move up 233 cm, move left 138 cm, tilt left 55 degrees, tilt back 20 degrees, rotate counterclockwise 75 degrees, open gripper.",
    "move back 79 cm, move up 53 cm, move left 204 cm, tilt left 135 degrees, rotate counterclockwise 5 degrees, open gripper.",
    "move forward 58 cm, move up 108 cm, move left 46 cm, tilt left 135 degrees, tilt back 55 degrees, rotate clockwise 10 degrees, open gripper.",
    // The last frame: its translation and rotation are masked (no next state), the gripper is not.
    "open gripper.",
];

#[test]
fn the_sample_corpus_gets_both_forms_validates_and_a_second_run_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = built_sample(dir.path());
    let summary: Value = serde_json::from_str(&oxemix(&[
        "verbalize",
        "--corpus",
        corpus.to_str().unwrap(),
        "--json",
    ]))
    .unwrap();
    // The sample: Bridge 43 (its first steps dropped), RT-1 29, DROID, RoboCOIN and MCAP.
    assert_eq!(summary["frames"], 168);
    for d in [
        "bridge_orig",
        "fractal20220817_data",
        "droid",
        "robocoin_cobot_magic",
        "mcap_example",
    ] {
        let report = lerobot::validate::validate(&corpus.join(d));
        assert!(report.problems.is_empty(), "{d}: {:?}", report.problems);
    }
    let bridge = corpus.join("bridge_orig");
    assert_eq!(
        strings(&bridge, 0, "annotation.action_text"),
        BRIDGE_EPISODE_0
    );

    // The integer form: the valid slots of the chunk, time-major, 1000 bins of the normalised
    // value; frame 8 (the last) has only its gripper (value 1, binary, bin 999).
    // Normalised as the trainer normalises by default: with the dataset's own valid-slot
    // q01/q99 (recorded in meta/oxemix.json, and checked here against the exact quantiles of
    // the parquet's valid values to the histograms' bound, 1e-4 of the range).
    let ints = strings(&bridge, 0, "annotation.action_int");
    assert_eq!(ints[8], "999");
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(bridge.join("meta/oxemix.json")).unwrap())
            .unwrap();
    let ds = LeRobotDataset::open(&bridge).unwrap();
    let mut valid = vec![Vec::new(); 14];
    for e in 0..ds.num_episodes() {
        let ep = ds.read_episode_data(e).unwrap();
        let (a, mk) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        for i in 0..ep.length * 14 {
            if mk.values.get_f64(i) != 0.0 {
                valid[i % 14].push(a.values.get_f64(i));
            }
        }
    }
    let q = |k: &str, s: usize| m["verbalize"][k][s].as_f64().unwrap();
    for s in (0..13).filter(|&s| s != 6 && !valid[s].is_empty()) {
        let mut v = valid[s].clone();
        v.sort_by(f64::total_cmp);
        let range = v[v.len() - 1] - v[0];
        for (k, p) in [("q01", 0.01), ("q99", 0.99)] {
            let h = (v.len() - 1) as f64 * p;
            let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
            let exact = v[lo] + (h - lo as f64) * (v[hi] - v[lo]);
            assert!(
                (q(k, s) - exact).abs() <= 1e-4 * range.max(1e-12),
                "slot {s} {k}: {} vs {exact}",
                q(k, s)
            );
        }
    }
    let ep = ds.read_episode_data(0).unwrap();
    let (a, mk) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
    let mut want = Vec::new();
    for t in 7..9 {
        for s in 0..14 {
            if mk.values.get_f64(t * 14 + s) != 0.0 {
                let v = a.values.get_f64(t * 14 + s);
                let n = if s == 13 {
                    if v >= 0.5 {
                        1.0
                    } else {
                        0.0
                    }
                } else {
                    2.0 * (v - q("q01", s)) / (q("q99", s) - q("q01", s) + 1e-6) - 1.0
                };
                want.push(
                    (((n.clamp(-1.0, 1.0) + 1.0) / 2.0 * 1000.0).floor() as u32)
                        .min(999)
                        .to_string(),
                );
            }
        }
    }
    assert_eq!(ints[7], want.join(" "));
    for s in &ints {
        let back = oxemix::annotate::verbalize::parse_int(s, 1000).unwrap();
        assert!(back.iter().all(|v| (-1.0..=1.0).contains(v)));
    }

    // DROID's manifest declares normalised velocities (not physical): integers only.
    let droid = corpus.join("droid");
    assert!(strings(&droid, 0, "annotation.action_text")
        .iter()
        .all(String::is_empty));
    assert!(strings(&droid, 0, "annotation.action_int")
        .iter()
        .all(|s| !s.is_empty()));
    let prov: Value =
        serde_json::from_str(&std::fs::read_to_string(droid.join("meta/oxemix.json")).unwrap())
            .unwrap();
    assert!(
        prov["verbalize"]["action_text"]
            .as_str()
            .unwrap()
            .starts_with("empty"),
        "{prov}"
    );

    // Idempotent: the same options again change no byte.
    let before = tree(&corpus);
    let again: Value = serde_json::from_str(&oxemix(&[
        "verbalize",
        "--corpus",
        corpus.to_str().unwrap(),
        "--json",
    ]))
    .unwrap();
    assert_eq!(again["frames"], 0);
    assert_eq!(tree(&corpus), before);

    // Other options rewrite the columns in place of the old ones (LAP's 10-degree step).
    oxemix(&[
        "verbalize",
        "--corpus",
        corpus.to_str().unwrap(),
        "--rot-step",
        "10",
        "--int-levels",
        "1001",
    ]);
    let text = strings(&bridge, 0, "annotation.action_text");
    assert_eq!(
        text[6],
        // roll 132.8 -> 130 (135 at the 5-degree step), pitch 1.0 -> 0, yaw 7.4 -> 10 (5)
        "move back 79 cm, move up 53 cm, move left 204 cm, tilt left 130 degrees, rotate counterclockwise 10 degrees, open gripper."
    );
    assert_eq!(strings(&bridge, 0, "annotation.action_int")[8], "1000");
    let report = lerobot::validate::validate(&bridge);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    // Both arms of the bimanual dataset with --bimanual; single-arm data stays right-arm only.
    oxemix(&[
        "verbalize",
        "--corpus",
        corpus.to_str().unwrap(),
        "--bimanual",
    ]);
    let robocoin = strings(
        &corpus.join("robocoin_cobot_magic"),
        0,
        "annotation.action_text",
    );
    assert!(
        robocoin[0].starts_with("Left arm: ") && robocoin[0].contains(". Right arm: "),
        "{}",
        robocoin[0]
    );
    assert_eq!(
        strings(&bridge, 0, "annotation.action_text")[8],
        "open gripper."
    );
    // The corpus-wide statistics instead of each dataset's (`--stats corpus`): recorded, and
    // they are oxemix.json's; the text form is clipped with those in both runs.
    let dataset_q01 = m["verbalize"]["q01"][7].clone();
    oxemix(&[
        "verbalize",
        "--corpus",
        corpus.to_str().unwrap(),
        "--stats",
        "corpus",
    ]);
    let prov: Value =
        serde_json::from_str(&std::fs::read_to_string(bridge.join("meta/oxemix.json")).unwrap())
            .unwrap();
    let global: Value =
        serde_json::from_str(&std::fs::read_to_string(corpus.join("oxemix.json")).unwrap())
            .unwrap();
    assert_eq!(prov["verbalize"]["options"]["stats"], "corpus");
    assert_eq!(
        prov["verbalize"]["q01"][7],
        global["stats"]["action"]["q01"][7]
    );
    assert_ne!(prov["verbalize"]["q01"][7], dataset_q01);
    for r in [&prov, &m] {
        assert_eq!(
            r["verbalize"]["text_clip"]["q99"],
            global["stats"]["action"]["q99"]
        );
    }
    let report = lerobot::validate::validate(&bridge);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    // The videos were linked, never rewritten.
    for (k, v) in tree(&corpus) {
        if k.ends_with(".mp4") {
            assert_eq!(&v, &before[&k], "{k}");
        }
    }
}

#[test]
fn a_run_killed_at_any_stage_is_finished_by_the_next() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = built_sample(dir.path());
    // The reference: an uninterrupted run on a copy.
    let reference = dir.path().join("reference");
    copy_dir(&corpus, &reference);
    oxemix(&["verbalize", "--corpus", reference.to_str().unwrap()]);
    let work = corpus.join(".oxemix-verbalize/bridge_orig");
    let stage = |name: &str| {
        std::fs::create_dir_all(&work).unwrap();
        copy_dir(&reference.join("bridge_orig"), &work.join(name));
    };
    type Crash<'a> = (&'a str, Box<dyn Fn() + 'a>);
    let states: Vec<Crash> = vec![
        // Killed while staging: a partial copy, no marker. The dataset is as it was.
        (
            "staging",
            Box::new(|| {
                stage("new");
                std::fs::remove_dir_all(work.join("new/data")).unwrap();
            }),
        ),
        // Killed after the marker, before the swap.
        (
            "staged",
            Box::new(|| {
                stage("new");
                std::fs::write(work.join("staged"), "complete\n").unwrap();
            }),
        ),
        // Killed between the two renames: the dataset is only under `old`.
        (
            "half-swapped",
            Box::new(|| {
                stage("new");
                std::fs::write(work.join("staged"), "complete\n").unwrap();
                std::fs::rename(corpus.join("bridge_orig"), work.join("old")).unwrap();
            }),
        ),
    ];
    for (what, make) in &states {
        make();
        if *what == "staging" {
            // Until the next run the dataset is as it was: no descriptions declared, valid.
            let info = std::fs::read_to_string(corpus.join("bridge_orig/meta/info.json")).unwrap();
            assert!(!info.contains("annotation.action_text"));
            assert!(lerobot::validate::validate(&corpus.join("bridge_orig"))
                .problems
                .is_empty());
        }
        oxemix(&["verbalize", "--corpus", corpus.to_str().unwrap()]);
        assert!(!corpus.join(".oxemix-verbalize").exists(), "{what}");
        assert_eq!(tree(&corpus), tree(&reference), "{what}");
    }
}

#[test]
fn parse_turns_either_form_back_into_numbers() {
    let v: Value = serde_json::from_str(&oxemix(&[
        "verbalize",
        "--parse",
        "move forward 12 cm, move up 8 cm, close gripper.",
    ]))
    .unwrap();
    assert_eq!(v["form"], "text");
    assert_eq!(v["right"]["translation_m"][0], 0.12);
    assert_eq!(v["right"]["translation_m"][2], 0.08);
    assert_eq!(v["right"]["gripper"], 0.0);
    let v: Value = serde_json::from_str(&oxemix(&["verbalize", "--parse", "0 999 500"])).unwrap();
    assert_eq!(v["form"], "int");
    let n = |i: usize| v["normalized"][i].as_f64().unwrap();
    assert!(
        (n(0) + 0.999).abs() < 1e-12
            && (n(1) - 0.999).abs() < 1e-12
            && (n(2) - 0.001).abs() < 1e-12
    );
    let out = run_oxemix(&["verbalize", "--parse", "move sideways 3 cm."]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("move sideways 3 cm"));
}
