//! `oxemix train` on the bundled sample corpus (RLDS, LeRobot and MCAP sources), built,
//! verbalized and given latents by a small V-JEPA 2: what the trainer reads is the corpus's
//! data; every paradigm's loss falls; checkpoints evaluate with `--eval`; a run killed after a
//! checkpoint and resumed equals one that was not.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use lerobot::LeRobotDataset;
use serde_json::Value;
use train::data::{Corpus, CorpusOptions, Language, NormMode};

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
    "--context-dim",
    "32",
    "--image-size",
    "16",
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

fn options(corpus: &Path, latents: bool, normalization: NormMode) -> CorpusOptions {
    CorpusOptions {
        corpus: corpus.to_path_buf(),
        holdout: 0.2,
        eval_samples: 64,
        language: Language::Auto,
        seed: 0,
        image_size: 16,
        latents,
        latent_pool: 1,
        normalization,
        chunk_timing: Default::default(),
    }
}

/// The valid values of each action slot of a dataset, read from its parquet.
fn valid_values(root: &Path) -> Vec<Vec<f64>> {
    let ds = LeRobotDataset::open(root).unwrap();
    let mut out = vec![Vec::new(); 14];
    for e in 0..ds.num_episodes() {
        let ep = ds.read_episode_data(e).unwrap();
        let (action, mask) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        for i in 0..ep.length * 14 {
            if mask.values.get_f64(i) != 0.0 {
                out[i % 14].push(action.values.get_f64(i));
            }
        }
    }
    out
}

/// numpy's default quantile (linear interpolation between order statistics).
fn exact_quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let h = (v.len() - 1) as f64 * q;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    v[lo] + (h - lo as f64) * (v[hi] - v[lo])
}

#[test]
fn trains_every_paradigm_on_the_sample_corpus() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = corpus(dir.path());
    let c = corpus.to_str().unwrap();

    // What the trainer reads is the corpus: the actions of a frame normalised with its
    // dataset's own valid-slot q01/q99 (worked out here from the parquet), the mask, the
    // frame of the primary camera, the latent rows.
    let opened = Corpus::open(options(&corpus, true, NormMode::Dataset)).unwrap();
    let root = corpus.join("bridge_orig");
    let values = valid_values(&root);
    let stats = opened.normalization.get("bridge_orig").unwrap();
    for s in (0..14).filter(|s| *s != 6 && *s != 13 && !values[*s].is_empty()) {
        let range = values[s].iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - values[s].iter().cloned().fold(f64::INFINITY, f64::min);
        for (got, q) in [(stats.low[s], 0.01), (stats.high[s], 0.99)] {
            let want = exact_quantile(&values[s], q);
            assert!(
                (got - want).abs() <= 1e-4 * range.max(1e-12),
                "slot {s} q{q}: {got} vs {want}"
            );
        }
    }
    let ds = LeRobotDataset::open(&root).unwrap();
    let ep = ds.read_episode_data(1).unwrap();
    let (action, mask) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
    let sample = opened.frame_sample("bridge_orig", 1, 2).unwrap().unwrap();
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
                if a >= 0.5 {
                    1.0
                } else {
                    0.0
                }
            } else {
                (2.0 * (a - stats.low[s]) / (stats.high[s] - stats.low[s] + 1e-6) - 1.0)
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
    // The image is frame 2 of the episode's primary camera, scaled to 16 x 16.
    let camera = ds.read_camera(1, "observation.images.primary").unwrap();
    let full = camera.frame(2);
    let (h, w) = (camera.height as usize, camera.width as usize);
    assert_eq!(sample.image.len(), 16 * 16 * 3);
    let mean = |v: &[u8]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    assert!(
        (mean(&sample.image) - mean(full)).abs() < 3.0,
        "the {w}x{h} frame's mean {} vs the scaled image's {}",
        mean(full),
        mean(&sample.image)
    );
    let other = opened.frame_sample("bridge_orig", 1, 0).unwrap().unwrap();
    assert_ne!(other.image, sample.image, "another frame, another image");
    let later = opened.frame_sample("bridge_orig", 1, 4).unwrap().unwrap();
    assert_eq!(
        sample.z_fut.as_ref().unwrap(),
        &later.z_cur,
        "the future latent is the one 2 frames on"
    );
    let last = opened
        .frame_sample("bridge_orig", 1, ep.length - 1)
        .unwrap()
        .unwrap();
    assert!(last.z_fut.is_none(), "no future past the episode's end");
    // DROID has no physical units: its description is the integer form.
    let droid = opened.frame_sample("droid", 0, 0).unwrap().unwrap();
    assert!(
        droid
            .description
            .split(' ')
            .all(|w| w.parse::<u32>().is_ok()),
        "{}",
        droid.description
    );

    // pi and lpi never read the latents: with every latents directory moved away they train;
    // wpi, lwpi and the current-latent control need them.
    let away = dir.path().join("latents-away");
    std::fs::create_dir_all(&away).unwrap();
    let names: Vec<String> = opened.split_summary().into_iter().map(|d| d.0).collect();
    for n in &names {
        std::fs::rename(corpus.join(n).join("latents"), away.join(n)).unwrap();
    }
    for paradigm in ["pi", "lpi"] {
        let run = dir.path().join(format!("bare-{paradigm}"));
        common::ok(common::run_oxemix(&train_args(
            c,
            run.to_str().unwrap(),
            paradigm,
            "2",
        )));
    }
    let x = dir.path().join("x");
    for (paradigm, extra) in [
        ("wpi", None),
        ("lwpi", None),
        ("pi", Some("--current-latent")),
    ] {
        let mut args = train_args(c, x.to_str().unwrap(), paradigm, "2");
        args.extend(extra);
        let out = common::run_oxemix(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success()
                && err.contains("no latents for")
                && err.contains("oxemix latents"),
            "{paradigm} {extra:?}: {err}"
        );
    }
    for n in &names {
        std::fs::rename(away.join(n), corpus.join(n).join("latents")).unwrap();
    }

    // A dataset without latents, or with a damaged shard, is an error naming it.
    let lat = corpus.join("droid/latents");
    std::fs::rename(&lat, corpus.join("droid/latents.away")).unwrap();
    let out = common::run_oxemix(&train_args(
        c,
        dir.path().join("x").to_str().unwrap(),
        "wpi",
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
        "wpi",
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

/// A checkpoint's model bytes; the file has the mode of the run's config.json (safetensors'
/// writer makes its files 0600).
fn model_bytes(run: &Path, step: &str) -> Vec<u8> {
    use std::os::unix::fs::PermissionsExt;
    let path = run.join(format!("checkpoints/{step}/model.safetensors"));
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(
        mode(&path),
        mode(&run.join("config.json")),
        "{}",
        path.display()
    );
    std::fs::read(path).unwrap()
}

fn strs(a: &[String]) -> Vec<&str> {
    a.iter().map(String::as_str).collect()
}

/// A corpus of the sample's Bridge dataset alone (another dataset to fine-tune on).
fn bridge_only(corpus: &Path, out: &Path) {
    common::copy_dir(&corpus.join("bridge_orig"), &out.join("bridge_orig"));
    let mut m: Value =
        serde_json::from_str(&std::fs::read_to_string(corpus.join("oxemix.json")).unwrap())
            .unwrap();
    let list = m["datasets"].as_array_mut().unwrap();
    list.retain(|d| d["name"] == "bridge_orig");
    list[0]["probability"] = 1.0.into();
    std::fs::write(out.join("oxemix.json"), m.to_string()).unwrap();
}

/// Pre-train then fine-tune, as every transfer result of the paper: a small lwpi run
/// pre-trained on the sample corpus, fine-tuned with `--init` on Bridge alone at 1 : 0.1 : 0.
/// The fine-tune starts from the pre-trained weights (its first logged loss is the pre-trained
/// model's loss on the fine-tune's first batch under the fine-tune's weights), warms up for 2%
/// of its steps, may drop heads (wpi from lwpi), refuses a checkpoint that does not fit, and a
/// fine-tune killed after a checkpoint and resumed equals one that was not, bit for bit.
#[test]
fn fine_tunes_from_a_pretrained_run_and_resumes_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = corpus(dir.path());
    let c = corpus.to_str().unwrap();
    let pre = dir.path().join("pre");
    common::ok(common::run_oxemix(&train_args(
        c,
        pre.to_str().unwrap(),
        "lwpi",
        "10",
    )));
    let bridge = dir.path().join("bridge");
    bridge_only(&corpus, &bridge);
    let b = bridge.to_str().unwrap();
    let finetune = |out: &Path| {
        let mut a: Vec<String> = train_args(b, out.to_str().unwrap(), "lwpi", "100")
            .into_iter()
            .map(String::from)
            .collect();
        let w = a.iter().position(|x| x == "--warmup").unwrap();
        a.drain(w..w + 2);
        for x in [
            "--init",
            pre.to_str().unwrap(),
            "--stage",
            "finetune",
            "--save-every",
            "10",
            "--eval-every",
            "50",
        ] {
            a.push(x.to_string());
        }
        a
    };
    let full = dir.path().join("full");
    common::ok(common::run_oxemix(&strs(&finetune(&full))));
    let cfg: train::RunConfig =
        serde_json::from_str(&std::fs::read_to_string(full.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        (cfg.weights.action, cfg.weights.latent, cfg.weights.language),
        (1.0, 0.1, 0.0)
    );
    assert_eq!(cfg.optim.warmup, 2, "2% of 100 steps");
    let init = cfg.init.clone().unwrap();
    assert_eq!((init.checkpoint.as_str(), init.step), ("step-00000010", 10));
    assert!(init.dropped.is_empty(), "{:?}", init.dropped);
    // `--init RUN` without the size flags fine-tunes a model of RUN's shape (it once built the
    // default-sized model and failed on the first tensor).
    let bare = dir.path().join("bare");
    let bare_s = bare.to_str().unwrap();
    common::ok(common::run_oxemix(&[
        "train",
        "--corpus",
        b,
        "--out",
        bare_s,
        "--paradigm",
        "lwpi",
        "--steps",
        "2",
        "--init",
        pre.to_str().unwrap(),
        "--batch",
        "2",
    ]));
    let shaped: train::RunConfig =
        serde_json::from_str(&std::fs::read_to_string(bare.join("config.json")).unwrap()).unwrap();
    let pre_cfg: train::RunConfig =
        serde_json::from_str(&std::fs::read_to_string(pre.join("config.json")).unwrap()).unwrap();
    let shape = |m: &train::ModelConfig| {
        (
            m.dim,
            m.heads,
            m.depth,
            m.context_dim,
            m.context_depth,
            m.mlp_ratio,
            m.image_size,
        )
    };
    assert_eq!(shape(&shaped.model), shape(&pre_cfg.model));
    // The first step's loss is the pre-trained model's on that batch.
    let (_, pre_model, _) = train::run::load_run(&pre, &candle_core::Device::Cpu).unwrap();
    let source = Corpus::open(cfg.data.clone().unwrap()).unwrap();
    let batch =
        train::data::training_batch(&source, &cfg.model, cfg.batch, cfg.replicas, cfg.seed, 0)
            .unwrap();
    let want = pre_model.losses(&batch, cfg.weights).unwrap().total;
    let want = want.to_scalar::<f32>().unwrap() as f64;
    let (steps, _) = metrics(&full);
    let got = steps[0]["loss"].as_f64().unwrap();
    assert!(
        (got - want).abs() <= 1e-6 * want.abs().max(1.0),
        "first fine-tune loss {got}, pre-trained model's {want}"
    );

    // wpi from the lwpi checkpoint drops the language head; an lwpi with wider MLPs, or one
    // from a pi checkpoint, does not fit, and the error names the parameter.
    let wpi = dir.path().join("wpi");
    let mut args = train_args(b, wpi.to_str().unwrap(), "wpi", "2");
    // (`--latent-pool auto` pools as the lwpi run pooled: the latent positions are per token)
    args.extend(["--init", pre.to_str().unwrap()]);
    common::ok(common::run_oxemix(&args));
    let w: Value =
        serde_json::from_str(&std::fs::read_to_string(wpi.join("config.json")).unwrap()).unwrap();
    let dropped = w["init"]["dropped"].to_string();
    assert!(dropped.contains("context.description_pos"), "{dropped}");
    // No --stage: --init takes the fine-tuning weights, 1 : 0.1 : 0.
    assert_eq!(w["stage"], "finetune");
    assert_eq!(
        w["weights"],
        serde_json::json!({"action": 1.0, "latent": 0.1, "language": 0.0})
    );
    // The runs record the latents they read: the corpus's encoder hash, camera and offset.
    let meta: Value = serde_json::from_str(
        &std::fs::read_to_string(bridge.join("bridge_orig/latents/meta.json")).unwrap(),
    )
    .unwrap();
    let source = serde_json::json!({
        "weights_hash": meta["weights_hash"],
        "camera": "observation.images.primary",
        "offset": 2,
    });
    assert!(meta["weights_hash"]
        .as_str()
        .unwrap()
        .starts_with("sha256:"));
    assert_eq!(w["model"]["latent_source"], source);
    assert_eq!(
        serde_json::to_value(cfg.model.latent_source.as_ref().unwrap()).unwrap(),
        source
    );

    // Latents made with another offset than the pre-trained run's are refused, naming both;
    // a fine-tune that reads no latents records and checks none.
    let moved = dir.path().join("offset-3");
    bridge_only(&bridge, &moved);
    let moved_meta = moved.join("bridge_orig/latents/meta.json");
    let mut m = meta.clone();
    m["offset"] = 3.into();
    std::fs::write(&moved_meta, m.to_string()).unwrap();
    let refused = dir.path().join("refused");
    let mut args = train_args(
        moved.to_str().unwrap(),
        refused.to_str().unwrap(),
        "wpi",
        "2",
    );
    args.extend(["--init", pre.to_str().unwrap()]);
    let out = common::run_oxemix(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("--init")
            && err.contains("offset 2, camera observation.images.primary")
            && err.contains("offset 3, camera observation.images.primary"),
        "{err}"
    );
    assert!(!refused.join("config.json").exists());
    let pi_ft = dir.path().join("pi-ft");
    let mut args = train_args(moved.to_str().unwrap(), pi_ft.to_str().unwrap(), "pi", "2");
    args.extend(["--init", pre.to_str().unwrap()]);
    common::ok(common::run_oxemix(&args));
    let p: Value =
        serde_json::from_str(&std::fs::read_to_string(pi_ft.join("config.json")).unwrap()).unwrap();
    assert!(p["model"].get("latent_source").is_none(), "{}", p["model"]);

    // The paper's "w/o PT" rows: the fine-tuning weights and warmup from random weights; not
    // with --init.
    let scratch = dir.path().join("scratch");
    let mut args: Vec<&str> = train_args(b, scratch.to_str().unwrap(), "lwpi", "50");
    let w = args.iter().position(|x| *x == "--warmup").unwrap();
    args.drain(w..w + 2);
    args.extend(["--stage", "finetune-scratch"]);
    common::ok(common::run_oxemix(&args));
    let sc: train::RunConfig =
        serde_json::from_str(&std::fs::read_to_string(scratch.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(sc.stage, train::Stage::FinetuneScratch);
    assert_eq!(
        (sc.weights.action, sc.weights.latent, sc.weights.language),
        (1.0, 0.1, 0.0)
    );
    assert_eq!(sc.optim.warmup, 1, "2% of 50 steps");
    assert!(sc.init.is_none());
    let no = dir.path().join("no");
    let mut args = train_args(b, no.to_str().unwrap(), "lwpi", "2");
    args.extend([
        "--stage",
        "finetune-scratch",
        "--init",
        pre.to_str().unwrap(),
    ]);
    let out = common::run_oxemix(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("finetune-scratch") && err.contains("--init"),
        "{err}"
    );
    let bad = dir.path().join("bad");
    let mut args = train_args(b, bad.to_str().unwrap(), "lwpi", "2");
    args.extend(["--init", pre.to_str().unwrap(), "--mlp-ratio", "2"]);
    let out = common::run_oxemix(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--init") && err.contains("the model needs"),
        "{err}"
    );
    // A language run whose integer descriptions were verbalised with other statistics than its
    // own normalisation is refused, naming both.
    let other_stats = dir.path().join("other-stats");
    let mut args = train_args(c, other_stats.to_str().unwrap(), "lpi", "2");
    args.extend(["--normalization", "embodiment"]);
    let out = common::run_oxemix(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--stats dataset") && err.contains("embodiment"),
        "{err}"
    );
    let pi = dir.path().join("pi");
    common::ok(common::run_oxemix(&train_args(
        c,
        pi.to_str().unwrap(),
        "pi",
        "2",
    )));
    let bad2 = dir.path().join("bad2");
    let mut args = train_args(b, bad2.to_str().unwrap(), "lwpi", "2");
    args.extend(["--init", pi.to_str().unwrap()]);
    let out = common::run_oxemix(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no tensor '") && err.contains("this model needs"),
        "{err}"
    );

    // The same fine-tune, SIGKILLed once its step-10 checkpoint is written, then resumed.
    let killed = dir.path().join("killed");
    let args = finetune(&killed);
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
    assert!(steps.len() < 100, "the run finished before it was killed");
    // Settings other than the run's are refused, before the corpus is read: with its data
    // files moved away, the refusal is still the one that names the setting.
    let mut other = args.clone();
    other.push("--resume".into());
    other.extend(["--seed".into(), "9".into()]);
    let data = bridge.join("bridge_orig/data");
    let aside = bridge.join("bridge_orig/data.aside");
    std::fs::rename(&data, &aside).unwrap();
    let out = common::run_oxemix(&strs(&other));
    std::fs::rename(&aside, &data).unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("seed: 0 in the run, 9 now"),
        "the refusal names the setting and both values: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut args = args;
    args.push("--resume".into());
    let out: Value =
        serde_json::from_str(common::ok(common::run_oxemix(&strs(&args))).trim()).unwrap();
    assert!(out["first_step"].as_u64().unwrap() >= 10);
    assert_eq!(out["steps"], 100);
    assert!(model_bytes(&full, "step-00000100") == model_bytes(&killed, "step-00000100"));
    assert_eq!(
        std::fs::read_to_string(full.join("metrics.jsonl")).unwrap(),
        std::fs::read_to_string(killed.join("metrics.jsonl")).unwrap()
    );
    // More --steps on a resume extend the finished run from its last checkpoint.
    let at = args.iter().position(|a| a == "--steps").unwrap();
    // (150 steps would derive another warmup, 3, than the run's 2: a resume keeps the run's.)
    args[at + 1] = "150".into();
    let out: Value =
        serde_json::from_str(common::ok(common::run_oxemix(&strs(&args))).trim()).unwrap();
    assert_eq!(out["first_step"], 100, "{out}");
    assert_eq!(out["steps"], 150, "{out}");
    let (steps, _) = metrics(&killed);
    assert_eq!(steps.len(), 150);
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(killed.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["optim"]["steps"], 150);
    assert_eq!(config["optim"]["warmup"], 2);
}

/// Bridge's centimetre steps and DROID's unit velocities side by side: each dataset's
/// normalised actions span [-1, 1] with its own statistics (with one corpus-wide set, Bridge's
/// would not); the run records every dataset's statistics in `config.json`, and predictions come
/// back in the units of the dataset asked for. VLAFlow's per-embodiment merge is the option.
#[test]
fn each_dataset_is_normalised_with_its_own_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::verbalized_sample(&corpus);
    let opened = Corpus::open(options(&corpus, false, NormMode::Dataset)).unwrap();
    let pooled = Corpus::open(options(&corpus, false, NormMode::Corpus)).unwrap();
    let span = |stats: &train::data::SlotStats, v: &[f64], s: usize| {
        let n: Vec<f64> = v.iter().map(|&a| stats.normalize(s, a)).collect();
        (
            n.iter().cloned().fold(f64::INFINITY, f64::min),
            n.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        )
    };
    let mut squashed = 0;
    for name in ["bridge_orig", "droid"] {
        let values = valid_values(&corpus.join(name));
        let stats = opened.normalization.get(name).unwrap();
        assert_eq!(stats.group, name);
        for s in (0..14).filter(|&s| s != 6 && s != 13) {
            let v = &values[s];
            let distinct = v.iter().any(|&x| x != v[0]);
            if v.is_empty() || !distinct {
                continue;
            }
            let (lo, hi) = span(stats, v, s);
            assert!(lo <= -0.99 && hi >= 0.99, "{name} slot {s}: [{lo}, {hi}]");
            let (plo, phi) = span(pooled.normalization.get(name).unwrap(), v, s);
            if phi - plo < 1.0 {
                squashed += 1;
            }
        }
    }
    assert!(
        squashed > 0,
        "the fixture should show corpus-wide statistics squashing a dataset"
    );
    // VLAFlow's option: DROID and the MCAP recordings share the embodiment tag "franka", so
    // they share the minimum of their q01s and the maximum of their q99s; RoboCOIN is min/max,
    // unclipped.
    let tagged = Corpus::open(options(&corpus, false, NormMode::Embodiment)).unwrap();
    let (d, m) = (
        opened.normalization.get("droid").unwrap(),
        opened.normalization.get("mcap_example").unwrap(),
    );
    let t = tagged.normalization.get("droid").unwrap();
    assert_eq!(t, tagged.normalization.get("mcap_example").unwrap());
    assert_eq!(t.group, "franka");
    for s in 0..14 {
        if d.low[s].is_finite() && m.low[s].is_finite() {
            assert_eq!(t.low[s], d.low[s].min(m.low[s]));
            assert_eq!(t.high[s], d.high[s].max(m.high[s]));
        }
    }
    let r = tagged.normalization.get("robocoin_cobot_magic").unwrap();
    assert!(r.kind == "min/max" && !r.clip, "{r:?}");

    // A run records the statistics; predictions come back in each dataset's units.
    let run = dir.path().join("run");
    let mut args = train_args(corpus.to_str().unwrap(), run.to_str().unwrap(), "pi", "3");
    args.extend(["--eval-every", "3"]);
    common::ok(common::run_oxemix(&args));
    let policy = train::Policy::load(&run, &candle_core::Device::Cpu).unwrap();
    let norm = policy.config.normalization.as_ref().unwrap();
    assert_eq!(norm, &opened.normalization);
    let sample = opened.frame_sample("bridge_orig", 0, 0).unwrap().unwrap();
    let obs = |dataset| train::Observation {
        image: &sample.image,
        instruction: &sample.task,
        latent: None,
        dataset,
    };
    let raw = policy.predict(&obs(None), 7).unwrap();
    for name in ["bridge_orig", "droid"] {
        let stats = norm.get(name).unwrap();
        let units = policy.predict(&obs(Some(name)), 7).unwrap();
        for k in 0..16 {
            for s in 0..14 {
                let want = if stats.has(s) {
                    stats.denormalize(s, raw[k][s] as f64) as f32
                } else {
                    raw[k][s]
                };
                assert_eq!(units[k][s], want, "{name} step {k} slot {s}");
            }
        }
    }
    let e = policy
        .predict(&obs(Some("nowhere")), 7)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nowhere") && e.contains("bridge_orig"), "{e}");
    // The held-out numbers come per dataset too.
    let (_, evals) = metrics(&run);
    let per = &evals.last().unwrap()["eval"]["per_dataset"];
    assert!(per["bridge_orig"]["action_mse"].as_f64().is_some(), "{per}");

    // VLAFlow's chunk timing: each dataset records the slots it derives from consecutive poses;
    // on a LeRobot source's (RoboCOIN's) the chunk is [0, a_t, .., a_{t+14}], elsewhere (Bridge
    // from RLDS, MCAP) and on the other slots it is the stored one.
    let from_poses = |name: &str| {
        let meta: Value = serde_json::from_str(
            &std::fs::read_to_string(corpus.join(name).join("meta/oxemix.json")).unwrap(),
        )
        .unwrap();
        meta["action"]["from_poses"].clone()
    };
    assert_eq!(
        from_poses("robocoin_cobot_magic"),
        serde_json::json!([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12])
    );
    assert_eq!(
        from_poses("bridge_orig"),
        serde_json::json!([7, 8, 9, 10, 11, 12])
    );
    assert_eq!(from_poses("fractal20220817_data"), serde_json::json!([]));
    let mut later = options(&corpus, false, NormMode::Dataset);
    later.chunk_timing = train::ChunkTiming::Vlaflow;
    let later = Corpus::open(later).unwrap();
    let stats = opened.normalization.get("robocoin_cobot_magic").unwrap();
    let mut shifted = 0;
    for (name, frame) in [
        ("robocoin_cobot_magic", 0),
        ("robocoin_cobot_magic", 3),
        ("bridge_orig", 2),
        ("mcap_example", 1),
    ] {
        let a = opened.frame_sample(name, 0, frame).unwrap().unwrap();
        let b = later.frame_sample(name, 0, frame).unwrap().unwrap();
        for k in 0..16 {
            for s in 0..14 {
                let i = k * 14 + s;
                let moved = name == "robocoin_cobot_magic" && s != 6 && s != 13;
                let want = match (moved, k) {
                    (false, _) => (a.actions[i], a.mask[i]),
                    (true, 0) => (stats.normalize(s, 0.0) as f32, 1.0),
                    (true, _) => (a.actions[i - 14], a.mask[i - 14]),
                };
                assert_eq!(
                    (b.actions[i], b.mask[i]),
                    want,
                    "{name} frame {frame} step {k} slot {s}"
                );
                shifted += usize::from(moved && k > 0 && a.mask[i - 14] == 1.0);
            }
        }
    }
    assert!(shifted > 100, "{shifted}");
}

/// Every frame's description in the integer form, by (dataset, episode, frame).
fn integer_descriptions(corpus: &Path) -> Vec<((String, usize, usize), String)> {
    let m: Value =
        serde_json::from_str(&std::fs::read_to_string(corpus.join("oxemix.json")).unwrap())
            .unwrap();
    let mut out = Vec::new();
    for d in m["datasets"].as_array().unwrap() {
        let Some(path) = d["path"].as_str() else {
            continue;
        };
        let ds = LeRobotDataset::open(&corpus.join(path)).unwrap();
        for e in 0..ds.num_episodes() {
            let ep = ds.read_episode_data(e).unwrap();
            for (f, s) in ep.strings["annotation.action_int"].iter().enumerate() {
                out.push(((d["name"].as_str().unwrap().to_string(), e, f), s.clone()));
            }
        }
    }
    out
}

/// Without `--description-len`, `lpi` learns whole descriptions: the length is the corpus's
/// longest description (RoboCOIN's two-arm integers) plus BOS, rounded up to a multiple of 64,
/// and that description's tokens hold every byte. A length given that cuts some is kept, with
/// one warning that counts them.
#[test]
fn lpi_learns_whole_two_arm_integer_descriptions_by_default() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    common::verbalized_sample(&corpus);
    let all = integer_descriptions(&corpus);
    let ((dataset, episode, frame), longest) =
        all.iter().max_by_key(|(_, s)| s.len()).unwrap().clone();
    assert_eq!(dataset, "robocoin_cobot_magic");
    // Both arms of a chunk: far past the 127 bytes the old default of 128 positions held (the
    // sample's episodes are short, so its chunks hold fewer than 16 steps).
    assert!(longest.len() > 512, "{} bytes", longest.len());
    let whole_args = |out: &Path| -> Vec<String> {
        let mut a: Vec<String> =
            train_args(corpus.to_str().unwrap(), out.to_str().unwrap(), "lpi", "2")
                .into_iter()
                .map(String::from)
                .collect();
        let at = a.iter().position(|x| x == "--description-len").unwrap();
        a.drain(at..at + 2);
        a.extend(["--language".into(), "int".into()]);
        a
    };

    let run = dir.path().join("whole");
    let out = common::run_oxemix(&strs(&whole_args(&run)));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("warning"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cfg: train::RunConfig =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg.model.longest_description, Some(longest.len()));
    assert_eq!(
        cfg.model.description_len,
        (longest.len() + 1).div_ceil(64) * 64
    );
    let opened = Corpus::open(cfg.data.clone().unwrap()).unwrap();
    let sample = opened
        .frame_sample(&dataset, episode, frame)
        .unwrap()
        .unwrap();
    assert_eq!(sample.description, longest);
    let batch = train::data::make_batch(&cfg.model, &[sample], 1, &mut train::rng::Rng::new(0));
    let n = longest.len();
    assert_eq!(batch.description[0], train::model::BOS);
    let bytes: Vec<u8> = batch.description[1..=n].iter().map(|&t| t as u8).collect();
    assert_eq!(
        bytes,
        longest.as_bytes(),
        "every byte of the longest description"
    );
    assert!(batch.description[n + 1..]
        .iter()
        .all(|&t| t == train::model::PAD));
    // What the head learns: the description's bytes and EOS, one target a position from BOS.
    let targets = train::model::language_targets(&batch.description);
    let real: Vec<u32> = targets
        .iter()
        .copied()
        .filter(|&t| t != train::model::PAD)
        .collect();
    assert_eq!(real.len(), n + 1, "the description's bytes and EOS");
    assert_eq!(real[n], train::model::EOS);
    assert_eq!(
        real[..n].iter().map(|&t| t as u8).collect::<Vec<u8>>(),
        longest.as_bytes()
    );

    // An explicit length wins; the descriptions it cuts are counted once.
    let cut_run = dir.path().join("cut");
    let mut args = whole_args(&cut_run);
    args.extend(["--description-len".into(), "64".into()]);
    let out = common::run_oxemix(&strs(&args));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let cut = all.iter().filter(|(_, s)| s.len() > 63).count();
    assert!(cut > 0 && cut < all.len());
    let warning = format!(
        "warning: {cut} of {} descriptions are longer than the 63 bytes",
        all.len()
    );
    assert_eq!(err.matches(&warning).count(), 1, "{err}");
    assert_eq!(err.matches("warning").count(), 1, "{err}");
    let cfg: train::RunConfig =
        serde_json::from_str(&std::fs::read_to_string(cut_run.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg.model.description_len, 64);
    assert_eq!(cfg.model.longest_description, Some(longest.len()));
}
