//! `oxemix build` and `oxemix merge` on the bundled sample (three TFDS-written RLDS fixtures):
//! the corpus is valid and its statistics right; the output is the same whatever `--jobs`,
//! whether the build was killed and resumed, and whether it ran as shards that were merged;
//! bad episodes are quarantined (or stop a `--strict` build) with errors naming the place.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{copy_dir, files, ok, repo, run_oxemix as oxemix, tree};
use lerobot::stats::exact_quantile;
use lerobot::LeRobotDataset;
use serde_json::Value;

fn sample() -> PathBuf {
    repo().join("manifests/sample.toml")
}

fn build(out: &Path, extra: &[&str]) -> String {
    build_mixture(&sample(), out, extra)
}

/// `oxemix build --manifest MIXTURE --out OUT --json EXTRA...`, required to succeed.
fn build_mixture(manifest: &Path, out: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "build",
        "--manifest",
        manifest.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    ok(oxemix(&args))
}

fn assert_same_tree(a: &Path, b: &Path) {
    let (ta, tb) = (tree(a), tree(b));
    assert_eq!(
        ta.keys().collect::<Vec<_>>(),
        tb.keys().collect::<Vec<_>>(),
        "{} and {} hold different files",
        a.display(),
        b.display()
    );
    for (k, v) in &ta {
        assert!(
            v == &tb[k],
            "{k} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

fn corpus_manifest(root: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(root.join("oxemix.json")).unwrap()).unwrap()
}

/// Valid (mask 1) action values per slot of one dataset, read back from its parquet files.
fn valid_actions(root: &Path) -> Vec<Vec<f64>> {
    let ds = LeRobotDataset::open(root).unwrap();
    let mut slots = vec![Vec::new(); 14];
    for i in 0..ds.num_episodes() {
        let ep = ds.read_episode_data(i).unwrap();
        let (a, m) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        for f in 0..ep.length {
            for (d, slot) in slots.iter_mut().enumerate() {
                if m.values.get_f64(f * 14 + d) != 0.0 {
                    slot.push(a.values.get_f64(f * 14 + d));
                }
            }
        }
    }
    slots
}

#[test]
fn the_sample_corpus_is_valid_and_its_statistics_and_probabilities_are_right() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("corpus");
    let summary: Value = serde_json::from_str(&build(&out, &[])).unwrap();
    assert_eq!(summary["episodes"], 20);
    assert_eq!(summary["quarantined"], 0);
    assert!(
        !out.join(".oxemix").exists(),
        "the work directory is removed"
    );

    let m = corpus_manifest(&out);
    assert_eq!(m["mixture"], "sample");
    assert!(m["manifest_hash"].as_str().unwrap().starts_with("sha256:"));
    let datasets = m["datasets"].as_array().unwrap();
    let names: Vec<&str> = datasets
        .iter()
        .map(|d| d["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "bridge_orig",
            "fractal20220817_data",
            "droid",
            "robocoin_cobot_magic",
            "mcap_example"
        ]
    );
    // p_i = w_i n_i / sum (alpha 1); sample.toml weighs droid 2.
    assert_eq!(datasets[3]["group"], "RoboCOIN");
    assert_eq!(datasets[2]["group"], "DROID");
    assert_eq!(datasets[4]["group"], "MCAP");
    // Which statistics the per-embodiment normalisation takes, recorded per dataset: min/max
    // for RoboCOIN (VLAFlow's choice for its group), q01/q99 for the others.
    for d in datasets {
        let want = if d["group"] == "RoboCOIN" {
            "min/max"
        } else {
            "q01/q99"
        };
        assert_eq!(d["stats_kind"], want, "{}", d["name"]);
    }
    let wn: Vec<f64> = datasets
        .iter()
        .map(|d| d["weight"].as_f64().unwrap() * d["frames"].as_f64().unwrap())
        .collect();
    let total: f64 = wn.iter().sum();
    for (d, wn) in datasets.iter().zip(&wn) {
        let p = d["probability"].as_f64().unwrap();
        assert!((p - wn / total).abs() < 1e-12, "{}: {p}", d["name"]);
        let root = out.join(d["path"].as_str().unwrap());
        let report = lerobot::validate::validate(&root);
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        let info = lerobot::read_info(&root).unwrap();
        assert_eq!(d["frames"].as_u64().unwrap(), info.total_frames);
        assert_eq!(d["episodes"].as_u64().unwrap(), info.total_episodes);
        let hours = info.total_frames as f64 / info.fps / 3600.0;
        assert!((d["hours"].as_f64().unwrap() - hours).abs() < 1e-12);
    }
    assert_eq!(
        m["totals"]["frames"].as_f64().unwrap(),
        wn.iter()
            .zip(datasets)
            .map(|(_, d)| d["frames"].as_f64().unwrap())
            .sum::<f64>()
    );

    // Corpus-wide q01/q99 per slot over every valid value, against an exact computation.
    let per_dataset: Vec<Vec<Vec<f64>>> = datasets
        .iter()
        .map(|d| valid_actions(&out.join(d["path"].as_str().unwrap())))
        .collect();
    let stats = &m["stats"]["action"];
    assert_eq!(stats["quantile_method"], "merged");
    for slot in 0..14 {
        let mut all: Vec<f64> = per_dataset.iter().flat_map(|d| d[slot].clone()).collect();
        assert_eq!(stats["count"][slot].as_u64().unwrap() as usize, all.len());
        if all.is_empty() {
            assert!(stats["q01"][slot].is_null(), "slot {slot} is never valid");
            continue;
        }
        all.sort_by(f64::total_cmp);
        let range = all[all.len() - 1] - all[0];
        assert_eq!(stats["min"][slot].as_f64().unwrap(), all[0]);
        assert_eq!(stats["max"][slot].as_f64().unwrap(), all[all.len() - 1]);
        let mean = all.iter().sum::<f64>() / all.len() as f64;
        assert!((stats["mean"][slot].as_f64().unwrap() - mean).abs() < 1e-9);
        for (key, q) in [("q01", 0.01), ("q99", 0.99)] {
            let exact = exact_quantile(&all, q);
            let got = stats[key][slot].as_f64().unwrap();
            assert!(
                (got - exact).abs() <= 6.2e-5 * range + 1e-12,
                "slot {slot} {key}: {got} vs exact {exact} (range {range})"
            );
        }
    }
    // Only the bimanual dataset fills the left arm.
    assert_eq!(
        stats["count"][0].as_u64().unwrap(),
        32 - 3,
        "RoboCOIN's frames but each episode's last"
    );
    assert!(stats["count"][7].as_u64().unwrap() > 0);

    // VLAFlow's option: min over datasets of their q01, max of their q99.
    let vla = dir.path().join("vlaflow");
    build(&vla, &["--global-quantiles", "min-max-of-datasets"]);
    let stats = corpus_manifest(&vla)["stats"]["action"].clone();
    assert_eq!(stats["quantile_method"], "min_max_of_datasets");
    for slot in 0..14 {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        let mut bound: f64 = 0.0;
        for d in &per_dataset {
            let mut v = d[slot].clone();
            if v.is_empty() {
                continue;
            }
            v.sort_by(f64::total_cmp);
            lo = lo.min(exact_quantile(&v, 0.01));
            hi = hi.max(exact_quantile(&v, 0.99));
            bound = bound.max(6.2e-5 * (v[v.len() - 1] - v[0]) + 1e-12);
        }
        assert!(
            (stats["q01"][slot].as_f64().unwrap() - lo).abs() <= bound,
            "slot {slot}"
        );
        assert!(
            (stats["q99"][slot].as_f64().unwrap() - hi).abs() <= bound,
            "slot {slot}"
        );
    }

    // A named sub-mixture and alpha.
    let sub = dir.path().join("sub");
    build(&sub, &["--mixture", "bridge_rt_1", "--alpha", "0"]);
    let m = corpus_manifest(&sub);
    assert_eq!(m["mixture"], "bridge_rt_1");
    assert_eq!(m["datasets"].as_array().unwrap().len(), 2);
    assert_eq!(m["datasets"][0]["probability"], 0.5);
    assert!(!sub.join("droid").exists());
}

#[test]
fn shards_merged_equal_a_one_machine_build_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let one = dir.path().join("one");
    build(&one, &["--jobs", "1"]);
    let two = dir.path().join("two");
    build(&two, &["--jobs", "2"]);
    assert_same_tree(&one, &two);

    let shards: Vec<PathBuf> = (0..3)
        .map(|i| dir.path().join(format!("shard{i}")))
        .collect();
    for (i, s) in shards.iter().enumerate() {
        build(s, &["--shard", &format!("{i}/3"), "--jobs", "2"]);
        assert_eq!(corpus_manifest(s)["shard"]["index"], i as u64);
    }
    let merged = dir.path().join("merged");
    // Any order of arguments; the shards' own order decides.
    ok(oxemix(&[
        "merge",
        shards[2].to_str().unwrap(),
        shards[0].to_str().unwrap(),
        shards[1].to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]));
    assert_same_tree(&one, &merged);
    // Into the finished corpus again, or into what an unfinished merge left (as a full disk
    // would): refused, each with the way out.
    let again = |out: &Path| {
        let r = oxemix(&[
            "merge",
            shards[0].to_str().unwrap(),
            shards[1].to_str().unwrap(),
            shards[2].to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!r.status.success());
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    assert!(again(&merged).contains("it holds a corpus"));
    let unfinished = dir.path().join("unfinished");
    common::copy_dir(&merged.join("bridge_orig"), &unfinished.join("bridge_orig"));
    let err = again(&unfinished);
    assert!(
        err.contains("an unfinished merge") && err.contains("remove it"),
        "{err}"
    );

    // A missing shard, a shard given twice, or a shard of another mixture is refused.
    let err = oxemix(&[
        "merge",
        shards[0].to_str().unwrap(),
        shards[1].to_str().unwrap(),
        "--out",
        dir.path().join("m2").to_str().unwrap(),
    ]);
    assert!(!err.status.success());
    assert!(
        String::from_utf8_lossy(&err.stderr).contains("all 3 shards"),
        "{err:?}"
    );
    let err = oxemix(&[
        "merge",
        shards[0].to_str().unwrap(),
        shards[0].to_str().unwrap(),
        shards[1].to_str().unwrap(),
        "--out",
        dir.path().join("m3").to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&err.stderr).contains("every shard of the build exactly once"),
        "{err:?}"
    );
    let sub = dir.path().join("sub");
    build(&sub, &["--mixture", "bridge_rt_1", "--shard", "1/3"]);
    let err = oxemix(&[
        "merge",
        shards[0].to_str().unwrap(),
        sub.to_str().unwrap(),
        shards[2].to_str().unwrap(),
        "--out",
        dir.path().join("m4").to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&err.stderr).contains("another mixture"),
        "{err:?}"
    );
}

/// merge writes each dataset with the settings its shards were built with (not defaults of its
/// own), so shards built with `--crf 40` and small video files merge into the one-machine build
/// with the same flags; shards built with different settings are refused, naming both files.
#[test]
fn merge_keeps_the_shards_encoding_and_refuses_shards_that_disagree() {
    let dir = tempfile::tempdir().unwrap();
    let flags = ["--crf", "40", "--video-file-size-mb", "0.05", "--jobs", "2"];
    let one = dir.path().join("one");
    build(&one, &flags);
    let shards: Vec<PathBuf> = (0..2)
        .map(|i| dir.path().join(format!("shard{i}")))
        .collect();
    for (i, s) in shards.iter().enumerate() {
        let shard = format!("{i}/2");
        let mut args = vec!["--shard", shard.as_str()];
        args.extend_from_slice(&flags);
        build(s, &args);
    }
    let merged = dir.path().join("merged");
    ok(oxemix(&[
        "merge",
        shards[0].to_str().unwrap(),
        shards[1].to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]));
    assert_same_tree(&one, &merged);
    let info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(merged.join("bridge_orig/meta/info.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(info["video_files_size_in_mb"], 0.05);
    let camera = info["features"]
        .as_object()
        .unwrap()
        .values()
        .find(|f| f["dtype"] == "video")
        .unwrap();
    assert_eq!(camera["info"]["video.crf"], 40);

    // A second shard 1 built with the default crf does not merge with shard 0.
    let other = dir.path().join("shard1-crf30");
    build(
        &other,
        &[
            "--shard",
            "1/2",
            "--video-file-size-mb",
            "0.05",
            "--jobs",
            "2",
        ],
    );
    let err = oxemix(&[
        "merge",
        shards[0].to_str().unwrap(),
        other.to_str().unwrap(),
        "--out",
        dir.path().join("m").to_str().unwrap(),
    ]);
    assert!(!err.status.success());
    let stderr = String::from_utf8_lossy(&err.stderr);
    assert!(
        stderr.contains("other settings") && stderr.contains("video.crf 40 vs 30"),
        "{stderr}"
    );
}

fn count_parts(out: &Path) -> usize {
    let parts = out.join(".oxemix/parts");
    if !parts.exists() {
        return 0;
    }
    files(&parts)
        .iter()
        .filter(|f| f.file_name().is_some_and(|n| n == "part.json"))
        .count()
}

#[test]
fn a_build_killed_at_any_point_and_resumed_equals_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("reference");
    build(&reference, &["--jobs", "1"]);
    // Kill points: right after the start, after some parts, and once assembly has begun.
    type Ready = Box<dyn Fn(&Path) -> bool>;
    let points: Vec<(&str, Ready)> = vec![
        ("at the start", Box::new(|o: &Path| o.exists())),
        ("after 1 part", Box::new(|o: &Path| count_parts(o) >= 1)),
        ("after 7 parts", Box::new(|o: &Path| count_parts(o) >= 7)),
        (
            "while assembling",
            Box::new(|o: &Path| o.join("bridge_orig/meta").exists()),
        ),
    ];
    let mut interrupted = 0;
    for (what, ready) in &points {
        let out = dir.path().join(what.replace(' ', "_"));
        let mut child = Command::new(env!("CARGO_BIN_EXE_oxemix"))
            .args([
                "build",
                "--manifest",
                sample().to_str().unwrap(),
                "--jobs",
                "1",
                "--json",
            ])
            .arg("--out")
            .arg(&out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let mut finished = false;
        for _ in 0..200_000 {
            if ready(&out) {
                break;
            }
            if child.try_wait().unwrap().is_some() {
                finished = true;
                break;
            }
            std::thread::sleep(Duration::from_micros(50));
        }
        finished |= child.try_wait().unwrap().is_some();
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        if !finished && !out.join("oxemix.json").exists() {
            interrupted += 1;
            // Without --resume the directory is refused, not overwritten.
            let refused = oxemix(&[
                "build",
                "--manifest",
                sample().to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ]);
            if out.join(".oxemix/build.json").exists() {
                assert!(!refused.status.success(), "{what}");
                assert!(
                    String::from_utf8_lossy(&refused.stderr).contains("--resume"),
                    "{what}"
                );
                // Resuming with other settings is refused too.
                let other = oxemix(&[
                    "build",
                    "--manifest",
                    sample().to_str().unwrap(),
                    "--out",
                    out.to_str().unwrap(),
                    "--resume",
                    "--crf",
                    "40",
                ]);
                assert!(
                    String::from_utf8_lossy(&other.stderr).contains("other settings"),
                    "{what}: {other:?}"
                );
            }
        }
        build(&out, &["--resume", "--jobs", "2"]);
        assert_same_tree(&reference, &out);
    }
    assert!(
        interrupted >= 2,
        "only {interrupted} kill points hit a running build"
    );
    // A resume of a finished build has nothing to do and says so.
    let again: Value = serde_json::from_str(&build(&reference, &["--resume"])).unwrap();
    assert_eq!(again["prepared_now"], 0);
    assert_eq!(again["episodes"], 20);
}

/// A mixture of one bridge-shaped dataset whose data lies at `data`.
fn bridge_mixture(dir: &Path, data: &Path) -> PathBuf {
    let path = dir.join("mixture.toml");
    std::fs::write(
        &path,
        format!(
            "[mixture]\nname = \"bad\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\n",
            repo().join("manifests/bridge_orig.toml").display(),
            data.display()
        ),
    )
    .unwrap();
    path
}

#[test]
fn bad_episodes_are_quarantined_with_their_place_and_strict_stops_at_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("bridge");
    copy_dir(&repo().join("tests/fixtures/rlds/bridge_like"), &data);
    // Shard 1: one byte of the first record's data flipped (its CRC fails). Shard 2: cut in the
    // middle of its second record.
    let s1 = data.join("bridge_like-train.tfrecord-00001-of-00003");
    let mut bytes = std::fs::read(&s1).unwrap();
    bytes[100] ^= 0x40;
    std::fs::write(&s1, bytes).unwrap();
    let s2 = data.join("bridge_like-train.tfrecord-00002-of-00003");
    let bytes = std::fs::read(&s2).unwrap();
    std::fs::write(&s2, &bytes[..bytes.len() - 1000]).unwrap();

    let mixture = bridge_mixture(dir.path(), &data);
    let out = dir.path().join("corpus");
    let text = ok(oxemix(&[
        "build",
        "--manifest",
        mixture.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]));
    let summary: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(summary["episodes"], 4, "{text}");
    assert_eq!(summary["quarantined"], 2, "{text}");
    let q = std::fs::read_to_string(out.join("bridge_orig/meta/oxemix_quarantine.jsonl")).unwrap();
    let lines: Vec<Value> = q
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[0]["episode"], 2);
    assert!(
        lines[0]["origin"]
            .as_str()
            .unwrap()
            .contains("tfrecord-00001-of-00003"),
        "{q}"
    );
    assert!(lines[0]["reason"].as_str().unwrap().contains("CRC"), "{q}");
    assert_eq!(lines[1]["episode"], 5);
    assert!(
        lines[1]["origin"]
            .as_str()
            .unwrap()
            .contains("tfrecord-00002-of-00003"),
        "{q}"
    );
    assert_eq!(corpus_manifest(&out)["datasets"][0]["quarantined"], 2);
    let report = lerobot::validate::validate(&out.join("bridge_orig"));
    assert!(report.problems.is_empty(), "{:?}", report.problems);

    // The report lists the composition and what was left out, and draws it.
    let md = ok(oxemix(&["report", out.to_str().unwrap()]));
    assert!(md.contains("| bridge_orig | OXE | 4 |"), "{md}");
    assert!(md.contains("2 episode(s) left out"), "{md}");
    assert!(
        md.contains("bridge_orig episode 5:") && md.contains("tfrecord-00002-of-00003"),
        "{md}"
    );
    let svg = std::fs::read_to_string(out.join("report.composition.svg")).unwrap();
    assert!(
        svg.starts_with("<svg")
            && svg.trim_end().ends_with("</svg>")
            && svg.contains("\nbridge_orig\n")
    );
    assert_eq!(
        std::fs::read_to_string(out.join("report.md")).unwrap(),
        md.split("\nreport:").next().unwrap()
    );

    let strict = dir.path().join("strict");
    let out = oxemix(&[
        "build",
        "--manifest",
        mixture.to_str().unwrap(),
        "--out",
        strict.to_str().unwrap(),
        "--strict",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("tfrecord-00001-of-00003") && err.contains("--strict"),
        "{err}"
    );
    assert!(!strict.join("oxemix.json").exists());

    // A manifest whose keys the data lacks stops the build before any work, naming both.
    let other = dir.path().join("other.toml");
    std::fs::write(
        &other,
        format!(
            "[mixture]\nname = \"x\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\n",
            repo().join("manifests/droid.toml").display(),
            data.display()
        ),
    )
    .unwrap();
    let out = oxemix(&[
        "build",
        "--manifest",
        other.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("droid.toml:"), "{err}");
}

#[test]
fn a_fractional_frame_rate_survives_sharding_merging_and_reporting() {
    // OXE's dobbe runs at 3.75 Hz: a Bridge-shaped dataset given that rate by its mixture entry.
    let dir = tempfile::tempdir().unwrap();
    let mixture = dir.path().join("mixture.toml");
    std::fs::write(
        &mixture,
        format!(
            "[mixture]\nname = \"slow\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\nfps = 3.75\n",
            repo().join("manifests/bridge_orig.toml").display(),
            repo().join("tests/fixtures/rlds/bridge_like").display()
        ),
    )
    .unwrap();
    let run = |out: &Path, extra: &[&str]| -> Value {
        serde_json::from_str(&build_mixture(&mixture, out, extra)).unwrap()
    };
    let whole = dir.path().join("whole");
    let summary = run(&whole, &[]);
    let d = &summary["datasets"][0];
    assert_eq!(d["fps"], serde_json::json!(3.75), "{summary}");
    let frames = d["frames"].as_f64().unwrap();
    assert!((d["hours"].as_f64().unwrap() - frames / 3.75 / 3600.0).abs() < 1e-12);

    let root = whole.join("bridge_orig");
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["fps"], serde_json::json!(3.75));
    let report = lerobot::validate::validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.fps(), video::FrameRate::new(15, 4).unwrap());
    assert_eq!(corpus_manifest(&whole)["datasets"][0]["fps"], 3.75);

    // Two shards merged give the same bytes, so the rate read back from each shard's
    // oxemix.json is the one the whole build used.
    let shards: Vec<PathBuf> = (0..2)
        .map(|i| dir.path().join(format!("shard{i}")))
        .collect();
    for (i, s) in shards.iter().enumerate() {
        run(s, &["--shard", &format!("{i}/2")]);
    }
    let merged = dir.path().join("merged");
    ok(oxemix(&[
        "merge",
        shards[0].to_str().unwrap(),
        shards[1].to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]));
    assert_same_tree(&whole, &merged);
    let text = ok(oxemix(&["report", whole.to_str().unwrap()]));
    assert!(text.contains("bridge_orig"), "{text}");
}

/// Off a terminal a build reports progress as lines: `--progress plain` every
/// `--progress-interval` seconds (episodes, rate, elapsed, ETA), `--progress json` as JSON
/// objects; by default a `--json` build prints none, and its stdout is the summary alone.
/// `oxemix convert` does the same for LeRobot and RLDS sources.
#[test]
fn progress_off_a_terminal_is_lines_of_text_or_json() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args: Vec<String> = [
            "build",
            "--manifest",
            sample().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--jobs",
            "1",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        args.extend(extra.iter().map(|s| s.to_string()));
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let r = oxemix(&refs);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        (
            String::from_utf8_lossy(&r.stdout).into_owned(),
            String::from_utf8_lossy(&r.stderr).into_owned(),
        )
    };
    let (_, err) = run(
        "plain",
        &["--progress", "plain", "--progress-interval", "0.05"],
    );
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("oxemix build: "))
        .collect();
    assert!(!lines.is_empty(), "no progress line in:\n{err}");
    assert!(
        lines.iter().all(|l| l.contains("elapsed")
            && (l.starts_with("oxemix build: prepare ") && l.contains(" episodes (")
                || l.starts_with("oxemix build: assemble ") && l.contains(" datasets ("))),
        "{lines:?}"
    );
    // Each stage's last line is printed when it ends, however short the build.
    assert!(
        lines
            .iter()
            .any(|l| l.contains("prepare 20/20 episodes (100%)"))
            && lines
                .iter()
                .any(|l| l.contains("assemble 5/5 datasets (100%)")),
        "{lines:?}"
    );
    let (out, err) = run(
        "json",
        &[
            "--json",
            "--progress",
            "json",
            "--progress-interval",
            "0.05",
        ],
    );
    serde_json::from_str::<Value>(&out).expect("stdout is the summary alone");
    let objects: Vec<Value> = err
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!objects.is_empty(), "no JSON progress in:\n{err}");
    // One schema for every command's progress (docs/PROGRESS.md).
    for o in &objects {
        assert_eq!(o["schema"], "oxemix-progress/1", "{o}");
        assert_eq!(o["command"], "build", "{o}");
        assert!(["progress", "finish"].contains(&o["event"].as_str().unwrap()));
        let (done, total) = (o["done"].as_u64().unwrap(), o["total"].as_u64().unwrap());
        match o["stage"].as_str().unwrap() {
            "prepare" => assert!(total == 20 && done <= 20 && o["unit"] == "episodes", "{o}"),
            // The sample's five datasets.
            "assemble" => assert!(total == 5 && done <= 5 && o["unit"] == "datasets", "{o}"),
            other => panic!("stage {other}: {o}"),
        }
    }
    let last = objects.last().unwrap();
    assert!(
        last["event"] == "finish" && last["stage"] == "assemble",
        "{last}"
    );
    let (_, err) = run("quiet", &["--json"]);
    assert!(
        !err.contains("oxemix build: ") && !err.contains("\"stage\""),
        "{err}"
    );
}
