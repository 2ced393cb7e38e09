//! The model against the same model written in PyTorch (`tests/python/trainer_torch.py`): on the
//! same parameters and batch, candle's losses equal torch's to 1e-5 and every parameter's
//! gradient matches torch autograd's to 1e-4 (relative L2), for every paradigm.
//!
//! Runs `tests/python/check_train_torch.py` with the interpreter named by `OXEMIX_PYTHON`
//! (`scripts/test` sets it up: lerobot's virtualenv has torch); without it the test fails, unless
//! `OXEMIX_SKIP_PYTHON=1` says to skip it on purpose.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::json;
use train::data::{make_batch, Source};
use train::model::{Model, Paradigm, CHUNK};
use train::rng::Rng;
use train::run::Stage;

fn python() -> Option<String> {
    if std::env::var("OXEMIX_SKIP_PYTHON").as_deref() == Ok("1") {
        return None;
    }
    Some(std::env::var("OXEMIX_PYTHON").unwrap_or_else(|_| {
        panic!("OXEMIX_PYTHON is not set: run scripts/test, or set OXEMIX_SKIP_PYTHON=1 to skip the torch check on purpose")
    }))
}

fn ids(v: &[u32], rows: usize) -> Tensor {
    let v: Vec<i64> = v.iter().map(|&x| x as i64).collect();
    let n = v.len();
    Tensor::from_vec(v, (rows, n / rows), &Device::Cpu).unwrap()
}

fn f32s(v: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
}

#[test]
fn losses_and_gradients_equal_torch_autograd() {
    let Some(py) = python() else {
        eprintln!("OXEMIX_SKIP_PYTHON=1: torch check skipped");
        return;
    };
    let script = Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/python/check_train_torch.py");
    let control = (Paradigm::Pi, true, "pi + current latent");
    let all = [
        (Paradigm::Pi, false, "pi"),
        (Paradigm::Lpi, false, "lpi"),
        (Paradigm::Wpi, false, "wpi"),
        (Paradigm::Lwpi, false, "lwpi"),
        control,
    ];
    for (paradigm, current_latent, label) in all {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = common::model_config(paradigm);
        cfg.heads = 4;
        cfg.current_latent = current_latent;
        if paradigm.language() {
            // A context deeper than the expert: the blocks past the shared ones serve the
            // language head alone.
            cfg.context_depth = cfg.depth + 1;
        }
        let model = Model::new(cfg.clone(), 11, &Device::Cpu).unwrap();
        let src = common::Synthetic::new(0);
        let mut rng = Rng::new(8);
        let mut samples: Vec<_> = (0..3)
            .map(|_| src.train_sample(&mut rng).unwrap())
            .collect();
        samples[1].z_fut = None; // one sample without a future latent
        samples[2].task = "a much longer task than the text length holds".into();
        let batch = make_batch(&cfg, &samples, 4, &mut Rng::new(9));
        let mut weights = Stage::Pretrain.weights();
        weights.action = 0.7;
        let losses = model.losses(&batch, weights).unwrap();
        let grads = losses.total.backward().unwrap();

        let params: HashMap<String, Tensor> = model.params.tensors().into_iter().collect();
        candle_core::safetensors::save(&params, dir.path().join("params.safetensors")).unwrap();
        let g: HashMap<String, Tensor> = model
            .params
            .vars
            .iter()
            .map(|(k, (_, v))| (k.clone(), grads.get(v.as_tensor()).unwrap().clone()))
            .collect();
        candle_core::safetensors::save(&g, dir.path().join("grads.safetensors")).unwrap();
        let (b, n) = (batch.b, batch.b * batch.replicas);
        let z = [b, cfg.latent_tokens, cfg.latent_dim];
        let mut tensors = vec![
            ("text", ids(&batch.text, b)),
            ("description", ids(&batch.description, b)),
            (
                "image",
                f32s(&batch.image, &[b, cfg.image_tokens(), cfg.patch_dim()]),
            ),
            ("has_future", f32s(&batch.has_future, &[b])),
            ("actions", f32s(&batch.actions, &[b, CHUNK, 14])),
            ("mask", f32s(&batch.mask, &[b, CHUNK, 14])),
            ("t", f32s(&batch.t, &[n])),
            ("noise", f32s(&batch.noise, &[n, CHUNK, 14])),
        ];
        if cfg.reads_latents() {
            tensors.push(("z_cur", f32s(&batch.z_cur, &z)));
        }
        if paradigm.latent() {
            tensors.push(("z_fut", f32s(&batch.z_fut, &z)));
        }
        let t: HashMap<String, Tensor> = tensors
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        candle_core::safetensors::save(&t, dir.path().join("batch.safetensors")).unwrap();
        let scalar = |t: &Option<Tensor>| t.as_ref().map(|t| t.to_scalar::<f32>().unwrap() as f64);
        let config = json!({
            "model": cfg,
            "replicas": batch.replicas,
            "weights": weights,
            "losses": {
                "total": losses.total.to_scalar::<f32>().unwrap(),
                "action": losses.action.to_scalar::<f32>().unwrap(),
                "latent": scalar(&losses.latent),
                "language": scalar(&losses.language),
            },
        });
        std::fs::write(dir.path().join("config.json"), config.to_string()).unwrap();
        let out = std::process::Command::new(&py)
            .arg(&script)
            .arg(dir.path())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{}: {stdout}{}",
            label,
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!("{label}: {stdout}");
    }
}
