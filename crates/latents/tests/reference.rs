//! The candle V-JEPA 2 encoder against HuggingFace transformers' `VJEPA2Model` on the same
//! weights (tests/fixtures/latents/generate_vjepa2_reference.py): small random configurations
//! with more than one tubelet, a single frame, a non-square token grid and untouched RoPE dims.

#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use latents::preprocess::{preprocess, Pipeline};
use latents::{avg_pool_tokens, Config, Encoder};

fn fixtures() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures/latents")
}

fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    let diff = (a - b)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    let norm = b
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    (diff / norm).sqrt()
}

fn case(name: &str) -> (Encoder, HashMap<String, Tensor>) {
    let dir = fixtures().join(name);
    let config: Config =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let enc = Encoder::load(
        config,
        &dir.join("model.safetensors"),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    let io = candle_core::safetensors::load(dir.join("io.safetensors"), &Device::Cpu).unwrap();
    (enc, io)
}

#[test]
fn the_encoder_matches_transformers_within_1e4_relative_error() {
    for name in ["two_tubelets", "single_frame_non_square", "three_tubelets"] {
        let (enc, io) = case(name);
        let out = enc.forward(&io["pixel_values_videos"]).unwrap();
        let want = &io["last_hidden_state"];
        assert_eq!(out.dims(), want.dims(), "{name}");
        let e = rel_err(&out, want);
        assert!(e < 1e-4, "{name}: relative error {e:e}");
        eprintln!("{name}: relative error {e:e}");
    }
}

#[test]
fn avg_pool4_averages_every_four_adjacent_tokens() {
    let (enc, io) = case("two_tubelets");
    let out = enc.forward(&io["pixel_values_videos"]).unwrap();
    let pooled = avg_pool_tokens(&out, 4).unwrap();
    assert_eq!(pooled.dims(), &[2, 2, 48]);
    assert!(rel_err(&pooled, &io["pooled4"]) < 1e-4);
    assert!(
        avg_pool_tokens(&out, 3).is_err(),
        "8 tokens do not pool by 3"
    );
}

#[test]
fn a_missing_or_misshapen_tensor_is_an_error_naming_it() {
    let dir = fixtures().join("two_tubelets");
    let config: Config =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let mut tensors =
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let name = "encoder.layer.1.attention.key.weight";
    let removed = tensors.remove(name).unwrap();
    let path = tmp.path().join("missing.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let err = Encoder::load(config.clone(), &path, DType::F32, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("missing.safetensors") && err.contains(name),
        "{err}"
    );
    tensors.insert(name.to_string(), removed.narrow(0, 0, 10).unwrap());
    let path = tmp.path().join("misshapen.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let err = Encoder::load(config.clone(), &path, DType::F32, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains(name) && err.contains("shape"), "{err}");
    let err = Encoder::load(
        config,
        &tmp.path().join("nope.safetensors"),
        DType::F32,
        &Device::Cpu,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("nope.safetensors"), "{err}");
}

#[test]
fn presets_have_upstreams_shapes() {
    let l = Config::vit_large();
    assert_eq!(
        (
            l.hidden_size,
            l.num_hidden_layers,
            l.num_attention_heads,
            l.mlp_hidden()
        ),
        (1024, 24, 16, 4096)
    );
    assert_eq!(l.rope_segment(), 20);
    let h = Config::vit_huge();
    assert_eq!(
        (
            h.hidden_size,
            h.head_dim(),
            h.mlp_hidden(),
            h.rope_segment()
        ),
        (1280, 80, 5120, 26)
    );
    let g = Config::vit_giant();
    assert_eq!(
        (g.hidden_size, g.num_attention_heads, g.mlp_hidden()),
        (1408, 22, 6144)
    );
    assert_eq!(Config::vit_giant_384().crop_size, 384);
    assert!(Config::preset("vitl").is_some() && Config::preset("vit-x").is_none());
}

/// `--preprocess hf` against transformers' `VJEPA2VideoProcessor` (crop 32) on three fixed images
/// (downscaled 5.6x, 2x, and upscaled): within 0.05 of its normalised pixels, about 3 of 255
/// levels (the processor resizes uint8 and rounds; this stays in f32).
#[test]
fn hf_preprocessing_matches_transformers_video_processor() {
    let path = fixtures().join("hf_preprocess/images.safetensors");
    let t = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    for i in 0..3 {
        let img = &t[&format!("image{i}")];
        let (h, w, _) = img.dims3().unwrap();
        let frame: Vec<u8> = img.flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<f32> = t[&format!("expected{i}")]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got = preprocess(&frame, h, w, 32, Pipeline::Hf);
        assert_eq!(got.len(), want.len());
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!("image {i} ({w}x{h}): largest difference {worst}");
        assert!(worst < 0.05, "image {i}: largest difference {worst}");
        // The robot pipeline is another transform: it is not what the processor makes.
        let robot = preprocess(&frame, h, w, 32, Pipeline::Robot);
        let off = robot
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        if w != h {
            assert!(off > 0.05, "image {i}: robot pipeline within {off}");
        }
    }
}

#[test]
fn robot_preprocessing_matches_torch() {
    let t = candle_core::safetensors::load(fixtures().join("preprocess.safetensors"), &Device::Cpu)
        .unwrap();
    let frame: Vec<u8> = t["frame"].flatten_all().unwrap().to_vec1().unwrap();
    let want: Vec<f32> = t["robot_32"].flatten_all().unwrap().to_vec1().unwrap();
    let got = preprocess(&frame, 36, 64, 32, Pipeline::Robot);
    assert_eq!(got.len(), want.len());
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "largest difference {worst}");
}

#[test]
fn seeded_weights_are_the_same_however_made_and_count_vitls_flops() {
    let mut c = Config::vit_large();
    (
        c.hidden_size,
        c.num_hidden_layers,
        c.num_attention_heads,
        c.crop_size,
    ) = (32, 2, 4, 32);
    let x = Tensor::randn(0f32, 1f32, (2, 1, 3, 32, 32), &Device::Cpu).unwrap();
    let a = Encoder::seeded(c.clone(), 7, DType::F32, &Device::Cpu).unwrap();
    let b = Encoder::seeded(c.clone(), 7, DType::F32, &Device::Cpu).unwrap();
    let other = Encoder::seeded(c.clone(), 8, DType::F32, &Device::Cpu).unwrap();
    let (ya, yb, yo) = (
        a.forward(&x).unwrap(),
        b.forward(&x).unwrap(),
        other.forward(&x).unwrap(),
    );
    assert_eq!(rel_err(&ya, &yb), 0.0);
    assert!(rel_err(&yo, &ya) > 0.1, "another seed, other weights");
    let f = Config::vit_large().forward_flops(1) / 1e9;
    assert!((160.0..164.0).contains(&f), "ViT-L at 256 px: {f} GFLOP");
}
