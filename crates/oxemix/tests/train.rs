//! `oxemix train` on the bundled sample corpus (RLDS, LeRobot and MCAP sources), built,
//! verbalized and given latents by a small V-JEPA 2: what the trainer reads is the corpus's
//! data; every paradigm's loss falls; checkpoints evaluate with `--eval`; a run killed after a
//! checkpoint and resumed equals one that was not.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use lerobot::LeRobotDataset;
use serde_json::Value;
use train::data::{Corpus, CorpusOptions, Language};

/// The sample corpus with descriptions and 4-token, 48-wide latents (offset 2).
fn corpus(dir: &Path) -> PathBuf {
    let corpus = dir.join("corpus");
    common::verbalized_sample(&corpus);
    common::small_latents(&corpus);
    corpus
}

const SMALL: &[&str] = &[
    "--dim",
    "64",
    "--heads",
    "4",
    "--depth",
    "2",
    "--context-depth",
    "1",
    "--batch",
    "8",
    "--lr-context",
    "1e-3",
    "--lr-expert",
    "1e-3",
    "--warmup",
    "4",
    "--text-len",
    "32",
    "--description-len",
    "48",
    "--json",
];

fn train_args<'a>(
    corpus: &'a str,
    out: &'a str,
    paradigm: &'a str,
    steps: &'a str,
) -> Vec<&'a str> {
    let mut a = vec![
        "train",
        "--corpus",
        corpus,
        "--out",
        out,
        "--paradigm",
        paradigm,
        "--steps",
        steps,
    ];
    a.extend_from_slice(SMALL);
    a
}

fn metrics(run: &Path) -> (Vec<Value>, Vec<Value>) {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    lines.into_iter().partition(|v| v.get("eval").is_none())
}

#[test]
fn trains_every_paradigm_on_the_sample_corpus() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = corpus(dir.path());
    let c = corpus.to_str().unwrap();

    // What the trainer reads is the corpus: the actions of a frame normalised with the global
    // q01/q99 (worked out here from the parquet and oxemix.json), the mask, the latent rows.
    let opened = Corpus::open(CorpusOptions {
        corpus: corpus.clone(),
        holdout: 0.2,
        eval_samples: 64,
        language: Language::Auto,
        seed: 0,
    })
    .unwrap();
    let stats: Value =
        serde_json::from_str(&std::fs::read_to_string(corpus.join("oxemix.json")).unwrap())
            .unwrap();
    let q = |k: &str, s: usize| stats["stats"]["action"][k][s].as_f64().unwrap();
    let ds = LeRobotDataset::open(&corpus.join("bridge_orig")).unwrap();
    let ep = ds.read_episode_data(1).unwrap();
    let (action, mask) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
    let sample = opened.frame_sample("bridge_orig", 1, 2).unwrap();
    for k in 0..16 {
        for s in 0..14 {
            let (got, m) = (sample.actions[k * 14 + s] as f64, sample.mask[k * 14 + s]);
            let f = 2 + k;
            if f >= ep.length {
                assert_eq!((got, m), (0.0, 0.0), "step {k} is past the episode's end");
                continue;
            }
            let valid = mask.values.get_f64(f * 14 + s) != 0.0;
            assert_eq!(m, if valid { 1.0 } else { 0.0 });
            let a = action.values.get_f64(f * 14 + s);
            let want = if !valid {
                0.0
            } else if s == 6 || s == 13 {
                a
            } else {
                (2.0 * (a - q("q01", s)) / (q("q99", s) - q("q01", s) + 1e-6) - 1.0)
                    .clamp(-1.0, 1.0)
            };
            assert!(
                (got - want).abs() < 1e-6,
                "step {k} slot {s}: {got} vs {want}"
            );
        }
    }
    assert_eq!(sample.task, ep.task(2));
    assert_eq!(sample.description, ep.strings["annotation.action_text"][2]);
    assert!(!sample.description.is_empty());
    assert_eq!(sample.z_cur.len(), 4 * 48);
    let later = opened.frame_sample("bridge_orig", 1, 4).unwrap();
    assert_eq!(
        sample.z_fut.as_ref().unwrap(),
        &later.z_cur,
        "the future latent is the one 2 frames on"
    );
    let last = opened
        .frame_sample("bridge_orig", 1, ep.length - 1)
        .unwrap();
    assert!(last.z_fut.is_none(), "no future past the episode's end");
    // DROID has no physical units: its description is the integer form.
    let droid = opened.frame_sample("droid", 0, 0).unwrap();
    assert!(
        droid
            .description
            .split(' ')
            .all(|w| w.parse::<u32>().is_ok()),
        "{}",
        droid.description
    );

    // A dataset without latents, or with a damaged shard, is an error naming it.
    let lat = corpus.join("droid/latents");
    std::fs::rename(&lat, corpus.join("droid/latents.away")).unwrap();
    let out = common::run_oxemix(&train_args(
        c,
        dir.path().join("x").to_str().unwrap(),
        "pi",
        "2",
    ));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("no latents for droid")
            && err.contains("oxemix latents"),
        "{err}"
    );
    std::fs::rename(corpus.join("droid/latents.away"), &lat).unwrap();
    let shard = lat.join("shard-00000.safetensors");
    let good = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &good[..good.len() / 2]).unwrap();
    let out = common::run_oxemix(&train_args(
        c,
        dir.path().join("y").to_str().unwrap(),
        "pi",
        "2",
    ));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("shard-00000.safetensors"),
        "{err}"
    );
    std::fs::write(&shard, &good).unwrap();
    // A language paradigm on datasets without that description form is refused: DROID has no
    // physical units, so no text form.
    let z = dir.path().join("z");
    let mut args = train_args(c, z.to_str().unwrap(), "lpi", "2");
    args.extend(["--language", "text"]);
    let out = common::run_oxemix(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("droid") && err.contains("verbalize"),
        "{err}"
    );

    // Every paradigm: the loss falls by at least 1.5x within 40 steps (mean of the first 5
    // against the last 5; 1.8x to 2.2x here), and the run evaluates and checkpoints.
    for paradigm in ["pi", "lpi", "wpi", "lwpi"] {
        let run = dir.path().join(format!("run-{paradigm}"));
        let r = run.to_str().unwrap();
        let out: Value = serde_json::from_str(
            common::ok(common::run_oxemix(&train_args(c, r, paradigm, "40"))).trim(),
        )
        .unwrap();
        assert_eq!(out["steps"], 40);
        let (steps, evals) = metrics(&run);
        assert_eq!(steps.len(), 40);
        let mean = |s: &[Value]| {
            s.iter().map(|v| v["loss"].as_f64().unwrap()).sum::<f64>() / s.len() as f64
        };
        let (first, last) = (mean(&steps[..5]), mean(&steps[35..]));
        eprintln!("{paradigm}: loss {first:.3} -> {last:.3}");
        assert!(last < first / 1.5, "{paradigm}: loss {first} -> {last}");
        let lang = paradigm.starts_with('l');
        let lat = paradigm.contains('w');
        assert_eq!(steps[0].get("language").is_some(), lang, "{paradigm}");
        assert_eq!(steps[0].get("latent").is_some(), lat, "{paradigm}");
        let e = &evals.last().unwrap()["eval"];
        assert!(e["action_mse"].as_f64().unwrap().is_finite());
        assert_eq!(e.get("latent_cosine_distance").is_some(), lat);
        assert_eq!(e.get("language_ce").is_some(), lang);
        // `--eval` on the run alone gives what the run logged at its last step.
        let again: Value = serde_json::from_str(
            common::ok(common::run_oxemix(&["train", "--eval", r, "--json"])).trim(),
        )
        .unwrap();
        assert_eq!(again["step"], 40);
        assert_eq!(&again["eval"], e, "{paradigm}");
    }
}

fn model_bytes(run: &Path, step: &str) -> Vec<u8> {
    std::fs::read(run.join(format!("checkpoints/{step}/model.safetensors"))).unwrap()
}

#[test]
fn a_killed_run_resumes_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = corpus(dir.path());
    let c = corpus.to_str().unwrap();
    let full = dir.path().join("full");
    let mut args = train_args(c, full.to_str().unwrap(), "lwpi", "30");
    args.extend(["--save-every", "10", "--eval-every", "10"]);
    common::ok(common::run_oxemix(&args));

    // The same run, SIGKILLed once its step-10 checkpoint is written, then resumed.
    let killed = dir.path().join("killed");
    let mut args = train_args(c, killed.to_str().unwrap(), "lwpi", "30");
    args.extend(["--save-every", "10", "--eval-every", "10"]);
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_oxemix"))
        .args(&args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let latest = killed.join("latest");
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(&latest)
        .map(|s| s.trim() != "step-00000010")
        .unwrap_or(true)
    {
        assert!(t0.elapsed().as_secs() < 300, "no checkpoint appeared");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let (steps, _) = metrics(&killed);
    assert!(steps.len() < 30, "the run finished before it was killed");
    // Settings other than the run's are refused.
    let mut other = args.clone();
    other.push("--resume");
    other.extend(["--seed", "9"]);
    let out = common::run_oxemix(&other);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("seed"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    args.push("--resume");
    let out: Value = serde_json::from_str(common::ok(common::run_oxemix(&args)).trim()).unwrap();
    assert!(out["first_step"].as_u64().unwrap() >= 10);
    assert_eq!(out["steps"], 30);
    assert!(model_bytes(&full, "step-00000030") == model_bytes(&killed, "step-00000030"));
    assert_eq!(
        std::fs::read_to_string(full.join("metrics.jsonl")).unwrap(),
        std::fs::read_to_string(killed.join("metrics.jsonl")).unwrap()
    );
}
