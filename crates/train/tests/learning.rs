//! Training works: on a synthetic task whose actions are a fixed function of the latent, the
//! model learns them to a stated error; a resumed run equals an uninterrupted one bit for bit.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::sync::Arc;

use candle_core::Device;
use train::data::Source;
use train::model::Paradigm;
use train::run::{train, Observation, Policy};

fn run(dir: &Path, cfg: &train::RunConfig, resume: bool) -> train::run::Summary {
    let src = Arc::new(common::Synthetic::new(64));
    train(dir, cfg, src, resume, &Device::Cpu, &mut |_| {}).unwrap()
}

/// 300 steps of 16 samples (x4 replicas) of a 2-block, 32-wide model: the held-out action MSE
/// after 4 Euler steps falls from about 1.3 (untrained) to about 0.033, a fifth of what
/// predicting zeros scores (about 0.17); the future latent (the current one negated) is
/// predicted to a cosine distance of about 0.002.
#[test]
fn learns_a_known_function_of_the_latent() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::run_config(Paradigm::Wpi, 300, 3e-3);
    let src = common::Synthetic::new(64);
    let eval = src.eval_samples().unwrap();
    let (mut sq, mut n) = (0f64, 0f64);
    for s in &eval {
        for (a, m) in s.actions.iter().zip(&s.mask) {
            sq += (*m * a * a) as f64;
            n += *m as f64;
        }
    }
    let zeros = sq / n;
    let s = run(&dir.path().join("run"), &cfg, false);
    let e = s.eval.unwrap();
    let first: f64 = s.history[..10].iter().map(|m| m.action).sum::<f64>() / 10.0;
    let last: f64 = s.history[290..].iter().map(|m| m.action).sum::<f64>() / 10.0;
    eprintln!("eval {e:?}; predicting zeros: {zeros}; flow loss {first} -> {last}");
    assert!(
        e.action_mse < 0.05,
        "held-out action MSE {} (predicting zeros: {zeros})",
        e.action_mse
    );
    assert!(
        e.action_mse < zeros / 3.0,
        "held-out action MSE {} vs zeros {zeros}",
        e.action_mse
    );
    assert!(e.latent_cosine_distance.unwrap() < 0.02, "{e:?}");
    assert!(last < first / 5.0, "flow loss {first} -> {last}");

    // The inference API loads the checkpoint and reproduces what evaluation computed.
    let policy = Policy::load(&dir.path().join("run"), &Device::Cpu).unwrap();
    assert_eq!(policy.step, 300);
    let sample = &eval[0];
    let chunk = policy.predict(&observe(sample), 1).unwrap();
    let err: f64 = (0..16)
        .flat_map(|k| (7..14).map(move |s| (k, s)))
        .map(|(k, s)| (chunk[k][s] as f64 - sample.actions[k * 14 + s] as f64).powi(2))
        .sum::<f64>()
        / (16.0 * 7.0);
    assert!(err < 0.1, "predict() error {err}");
    assert!(
        policy
            .predict(
                &Observation {
                    latent: Some(&sample.z_cur[1..]),
                    ..observe(sample)
                },
                1
            )
            .is_err(),
        "a latent of the wrong size is refused"
    );
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// A run stopped after its step-4 checkpoint (with a half-written step-8 checkpoint and log
/// lines past step 4 left behind, as a kill leaves them) and resumed equals the uninterrupted
/// run: the same parameters, optimiser moments and log, byte for byte. Every paradigm.
#[test]
fn a_resumed_run_equals_an_uninterrupted_one_bit_for_bit() {
    for paradigm in [Paradigm::Pi, Paradigm::Lpi, Paradigm::Wpi, Paradigm::Lwpi] {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = common::run_config(paradigm, 8, 1e-3);
        cfg.save_every = 4;
        cfg.eval_every = 4;
        cfg.batch = 4;
        let a = dir.path().join("a");
        run(&a, &cfg, false);
        let b = dir.path().join("b");
        let copy = |from: &Path, to: &Path| {
            std::fs::create_dir_all(to).unwrap();
            for e in std::fs::read_dir(from).unwrap() {
                let e = e.unwrap();
                if e.path().is_file() {
                    std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
                }
            }
        };
        copy(&a, &b);
        copy(
            &a.join("checkpoints/step-00000004"),
            &b.join("checkpoints/step-00000004"),
        );
        std::fs::write(b.join("latest"), "step-00000004").unwrap();
        std::fs::create_dir_all(b.join("checkpoints/step-00000008.partial")).unwrap();
        std::fs::write(
            b.join("checkpoints/step-00000008.partial/model.safetensors"),
            b"half",
        )
        .unwrap();
        let resumed = run(&b, &cfg, true);
        assert_eq!(resumed.first_step, 4);
        assert_eq!(resumed.history.len(), 4);
        for f in ["model.safetensors", "optimizer.safetensors", "state.json"] {
            let p = format!("checkpoints/step-00000008/{f}");
            assert!(
                bytes(&a.join(&p)) == bytes(&b.join(&p)),
                "{}: {p} differs",
                paradigm.name()
            );
        }
        assert_eq!(
            String::from_utf8(bytes(&a.join("metrics.jsonl"))).unwrap(),
            String::from_utf8(bytes(&b.join("metrics.jsonl"))).unwrap(),
            "{}",
            paradigm.name()
        );
        // A finished run resumed does nothing; other settings are refused; a new run will not
        // overwrite an old one.
        let again = run(&b, &cfg, true);
        assert!(again.history.is_empty());
        let mut other = cfg.clone();
        other.optim.lr_expert = 2e-3;
        let src = Arc::new(common::Synthetic::new(4));
        let e = train(&b, &other, src.clone(), true, &Device::Cpu, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("optim") && e.contains("config.json"), "{e}");
        let e = train(&b, &cfg, src, false, &Device::Cpu, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("already holds a run"), "{e}");
    }
}

fn observe(s: &train::Sample) -> Observation<'_> {
    Observation {
        image: &s.image,
        instruction: &s.task,
        latent: Some(&s.z_cur),
        dataset: None,
    }
}

/// The language head learns what it is taught: the synthetic description ("move forward." or
/// "move back.", by the sign the latent gives the first action slot) is written back, byte for
/// byte by greedy decoding, for held-out images it never saw (`lpi` sees the image, not the
/// latent).
#[test]
fn the_language_head_writes_the_description_a_latent_calls_for() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = common::run_config(Paradigm::Lpi, 300, 3e-3);
    // The paper's 0.1 weighs the language loss down against the actions; this test is about
    // the head, so it gets the full weight.
    cfg.weights.language = 1.0;
    run(&dir.path().join("run"), &cfg, false);
    let policy = Policy::load(&dir.path().join("run"), &Device::Cpu).unwrap();
    let eval = common::Synthetic::new(40).eval_samples().unwrap();
    let right = eval
        .iter()
        .filter(|s| policy.describe(&observe(s)).unwrap() == s.description)
        .count();
    for s in &eval {
        let got = policy.describe(&observe(s)).unwrap();
        if got != s.description {
            // The ones it misses have small deciding values (the sign is what it must learn).
            eprintln!(
                "{got:?} for {:?} (deciding value {:.3})",
                s.description,
                s.actions[15 * 14 + 7]
            );
        }
    }
    eprintln!("{right} of {} descriptions right", eval.len());
    // 37 of 40 here; guessing one of the two would get about 20.
    assert!(right >= 32, "{right} of {} descriptions right", eval.len());
    let wpi = common::run_config(Paradigm::Wpi, 1, 1e-3);
    run(&dir.path().join("wpi"), &wpi, false);
    let p = Policy::load(&dir.path().join("wpi"), &Device::Cpu).unwrap();
    assert!(
        p.describe(&observe(&eval[0])).is_err(),
        "wpi has no language head"
    );
}
