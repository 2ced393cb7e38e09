//! `oxemix latents` on the built sample corpus with a small V-JEPA 2 (the two-tubelet reference
//! weights, 32 px crops, 4 tokens a frame): every indexed row holds the encoder's output for its
//! frame computed independently here, futures point `--offset` frames ahead or are null past the
//! episode's end, shards split where asked, and a second run changes nothing.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::Int64Type;
use arrow_array::Array;
use candle_core::{DType, Device, Tensor};
use latents::preprocess::{preprocess, Pipeline};
use latents::{Config, Encoder};
use lerobot::LeRobotDataset;
use oxemix::annotate::latents::{latents_corpus, LatentsOptions, Pool};

fn repo() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../..")
}

fn options(corpus: &Path, pool: Pool) -> LatentsOptions {
    let dir = repo().join("tests/fixtures/latents/two_tubelets");
    let config: Config =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    LatentsOptions {
        corpus: corpus.to_path_buf(),
        weights: dir.join("model.safetensors"),
        config,
        offset: 2,
        view: "primary".into(),
        stride: 1,
        pool,
        dtype: DType::F32,
        batch: 3,
        device: Device::Cpu,
        pipeline: Pipeline::Robot,
        shard_rows: 16,
        report: Default::default(),
    }
}

#[test]
fn latents_are_the_encoders_output_and_futures_point_offset_frames_ahead() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    let mut mixture = std::fs::read_to_string(repo().join("manifests/sample.toml")).unwrap();
    mixture = mixture.replace("\"../tests/", &format!("\"{}/tests/", repo().display()));
    mixture = mixture.replace(
        "manifest = \"",
        &format!("manifest = \"{}/manifests/", repo().display()),
    );
    let mpath = dir.path().join("sample.toml");
    std::fs::write(&mpath, mixture).unwrap();
    common::build(&mpath, Some("bridge_rt_1"), &corpus, true);
    let o = options(&corpus, Pool::None);
    let summary = latents_corpus(&o).unwrap();
    assert_eq!(
        summary.encoded,
        43 + 29,
        "every frame of bridge_orig (its 6 episodes less their all-zero first steps) and fractal20220817_data"
    );

    let root = corpus.join("bridge_orig");
    let lat = root.join("latents");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(lat.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["offset"], 2);
    assert_eq!(meta["tokens_per_frame"], 4);
    // The weights by file name and hash: no directory of the machine that made them.
    assert_eq!(meta["weights"], "model.safetensors");
    let hash = meta["weights_hash"].as_str().unwrap();
    assert!(
        hash.len() >= 64
            && hash[hash.len() - 64..]
                .bytes()
                .all(|b| b.is_ascii_hexdigit()),
        "{hash}"
    );
    let shards: Vec<Tensor> = (0..4)
        .map(|i| lat.join(format!("shard-{i:05}.safetensors")))
        .take_while(|p| p.is_file())
        .map(|p| candle_core::safetensors::load(&p, &Device::Cpu).unwrap()["latents"].clone())
        .collect();
    assert_eq!(shards.len(), 3, "43 rows in shards of 16");
    assert_eq!(shards[0].dims(), &[16, 4, 48]);
    assert_eq!(shards[2].dims(), &[11, 4, 48]);

    let batch = lerobot::read_parquet(&lat.join("index.parquet"))
        .unwrap()
        .remove(0);
    let col = |n: &str| {
        batch
            .column_by_name(n)
            .unwrap()
            .as_primitive::<Int64Type>()
            .clone()
    };
    let (ep, fr, sh, row) = (
        col("episode_index"),
        col("frame_index"),
        col("shard"),
        col("row"),
    );
    let (ffr, fsh, frow) = (
        col("future_frame_index"),
        col("future_shard"),
        col("future_row"),
    );
    assert_eq!(batch.num_rows(), 43);

    let ds = LeRobotDataset::open(&root).unwrap();
    let enc = Encoder::load(o.config.clone(), &o.weights, DType::F32, &Device::Cpu).unwrap();
    let lookup = |s: i64, r: i64| shards[s as usize].get(r as usize).unwrap();
    for i in 0..batch.num_rows() {
        let (e, t) = (ep.value(i) as usize, fr.value(i) as usize);
        let len = ds.episodes[e].length as usize;
        if t + 2 < len {
            assert_eq!(ffr.value(i) as usize, t + 2);
            // The future row is the row of frame t + 2.
            let j = (0..batch.num_rows())
                .find(|&j| ep.value(j) as usize == e && fr.value(j) as usize == t + 2)
                .unwrap();
            assert_eq!((fsh.value(i), frow.value(i)), (sh.value(j), row.value(j)));
        } else {
            assert!(
                ffr.is_null(i) && fsh.is_null(i) && frow.is_null(i),
                "episode {e} frame {t}: no future"
            );
        }
        if i % 7 == 0 {
            let cam = ds.read_camera(e, "observation.images.primary").unwrap();
            let x = preprocess(
                cam.frame(t),
                cam.height as usize,
                cam.width as usize,
                32,
                Pipeline::Robot,
            );
            let x = Tensor::from_vec(x, (1, 1, 3, 32, 32), &Device::Cpu).unwrap();
            let want = enc.forward(&x).unwrap().get(0).unwrap();
            let got = lookup(sh.value(i), row.value(i));
            let err = (&got - &want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(err < 1e-4, "episode {e} frame {t}: {err}");
        }
    }

    // Python reads them back with safetensors and pyarrow alone.
    match std::env::var("OXEMIX_PYTHON") {
        Ok(py) => {
            let out = std::process::Command::new(&py)
                .arg(repo().join("tests/python/read_latents.py"))
                .arg(&root)
                .arg("2")
                .output()
                .unwrap();
            let text = format!(
                "{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            assert!(
                out.status.success() && text.starts_with("ok 43 4 48"),
                "{text}"
            );
        }
        Err(_) if std::env::var("OXEMIX_SKIP_PYTHON").as_deref() == Ok("1") => {}
        Err(_) => {
            panic!("OXEMIX_PYTHON is not set (scripts/test sets it; OXEMIX_SKIP_PYTHON=1 skips)")
        }
    }

    // The same settings again: nothing to do. Pooled latents are another set.
    let again = latents_corpus(&o).unwrap();
    assert_eq!(again.encoded, 0);
    assert!(again.datasets.iter().all(|d| d.unchanged));
    let pooled = latents_corpus(&options(&corpus, Pool::Avg4)).unwrap();
    assert_eq!(pooled.encoded, 72);
    let shard = lat.join("shard-00000.safetensors");
    let mode = |p: &Path| {
        use std::os::unix::fs::PermissionsExt;
        std::fs::metadata(p).unwrap().permissions().mode() & 0o777
    };
    assert_eq!(
        mode(&shard),
        mode(&lat.join("index.parquet")),
        "shards have the mode of every other file (safetensors' writer makes them 0600)"
    );
    let t = candle_core::safetensors::load(&shard, &Device::Cpu).unwrap();
    assert_eq!(
        t["latents"].dims(),
        &[16, 1, 48],
        "4 tokens averaged into 1"
    );
    assert!(!root.join("latents.partial").exists());
    let report = lerobot::validate::validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    docs_snippet_reads_bf16_latents(&corpus);
}

/// docs/LATENTS.md's Python snippet, run as it is (its `root` pointed at the corpus) on latents
/// stored in bf16, the default `--dtype`: it once failed on them (numpy has no bfloat16, and
/// pandas turned the nullable integer columns into floats).
fn docs_snippet_reads_bf16_latents(corpus: &Path) {
    let Ok(py) = std::env::var("OXEMIX_PYTHON") else {
        assert_eq!(
            std::env::var("OXEMIX_SKIP_PYTHON").as_deref(),
            Ok("1"),
            "OXEMIX_PYTHON is not set (scripts/test sets it; OXEMIX_SKIP_PYTHON=1 skips)"
        );
        return;
    };
    let o = LatentsOptions {
        dtype: DType::BF16,
        ..options(corpus, Pool::None)
    };
    latents_corpus(&o).unwrap();
    let docs = std::fs::read_to_string(repo().join("docs/LATENTS.md")).unwrap();
    let start = docs.find("```python\n").unwrap() + "```python\n".len();
    let snippet = &docs[start..start + docs[start..].find("```").unwrap()];
    let root = corpus.join("bridge_orig/latents");
    let snippet = snippet.replace(
        "root = \"corpus/bridge_orig/latents\"",
        &format!("root = {:?}", root.display().to_string()),
    );
    assert!(snippet.contains(&root.display().to_string()));
    let out = std::process::Command::new(&py)
        .arg("-c")
        .arg(&snippet)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Episode 0, frame 0, (tokens, hidden) of the two-tubelet encoder, with a future.
    assert_eq!(text.trim(), "0 0 (4, 48) False", "{text}");
}
