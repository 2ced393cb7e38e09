//! RLDS datasets written by tensorflow-datasets' own builder (tests/fixtures/rlds, made by
//! generate_rlds_fixtures.py) decode in oxemix exactly as TFDS itself reads them: every numeric
//! and text value of every step, the stored image bytes bit for bit, and decoded pixels within
//! JPEG-decoder rounding of TensorFlow's.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use ingest::rlds::{decode_image, RldsDataset, RldsEpisode, TfData};
use serde_json::Value;
use sha2::{Digest, Sha256};

fn fixtures() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures/rlds")
}

fn read_all(name: &str) -> (RldsDataset, Vec<RldsEpisode>) {
    let ds = RldsDataset::open(&fixtures().join(name)).unwrap();
    let mut episodes = Vec::new();
    for shard in ds.shards("train").unwrap() {
        for ep in ds.read_shard(&shard).unwrap() {
            episodes.push(ep.unwrap());
        }
    }
    (ds, episodes)
}

fn flat(v: &Value, out: &mut Vec<f64>) {
    match v {
        Value::Array(a) => a.iter().for_each(|x| flat(x, out)),
        Value::Bool(b) => out.push(*b as u8 as f64),
        Value::Number(n) => out.push(n.as_f64().unwrap()),
        other => panic!("not numeric: {other}"),
    }
}

/// Checks every episode against TFDS's reading; returns how many first frames were PNG.
fn check(name: &str, shards: usize) -> usize {
    let mut pngs = 0;
    let (ds, episodes) = read_all(name);
    assert_eq!(ds.shards("train").unwrap().len(), shards);
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join(format!("{name}.expected.json"))).unwrap(),
    )
    .unwrap();
    let pixels = std::fs::read(fixtures().join(format!("{name}.pixels.bin"))).unwrap();
    let exp_eps = expected["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), exp_eps.len(), "{name}: episode count");
    for (i, (ep, exp)) in episodes.iter().zip(exp_eps).enumerate() {
        let n = exp["num_steps"].as_u64().unwrap() as usize;
        assert_eq!(ep.steps, n, "{name} episode {i}: steps");
        let keys: Vec<&String> = exp
            .as_object()
            .unwrap()
            .keys()
            .filter(|k| *k != "num_steps")
            .collect();
        assert_eq!(
            keys.len(),
            ep.values.len(),
            "{name} episode {i}: every key, no more"
        );
        for key in keys {
            let want = &exp[key.as_str()];
            let got = ep
                .values
                .get(key.as_str())
                .unwrap_or_else(|| panic!("{name} episode {i}: no {key}"));
            let at = format!("{name} episode {i} {key}");
            if let Some(hashes) = want.get("sha256") {
                let TfData::Bytes(images) = &got.data else {
                    panic!("{at}: not bytes")
                };
                let ours: Vec<String> = images
                    .iter()
                    .map(|b| format!("{:x}", Sha256::digest(b)))
                    .collect();
                let theirs: Vec<String> = hashes
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|h| h.as_str().unwrap().to_string())
                    .collect();
                assert_eq!(ours, theirs, "{at}: stored image bytes");
                let shape: Vec<usize> = want["shape"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|d| d.as_u64().unwrap() as usize)
                    .collect();
                let (h, w, rgb) = decode_image(&images[0]).unwrap();
                assert_eq!([h as usize, w as usize, 3], shape[..], "{at}: decoded size");
                let off = want["first_frame_offset"].as_u64().unwrap() as usize;
                let tf = &pixels[off..off + rgb.len()];
                // JPEG leaves the IDCT and chroma upsampling to the decoder: TensorFlow's libjpeg
                // (fast integer IDCT by default) and oxemix's (zune-jpeg) differ by about 2 levels
                // on average and more at sharp edges. The stored bytes above are exact.
                let diffs: Vec<i32> = rgb
                    .iter()
                    .zip(tf)
                    .map(|(a, b)| (*a as i32 - *b as i32).abs())
                    .collect();
                let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
                let max = *diffs.iter().max().unwrap();
                if images[0].starts_with(b"\x89PNG") {
                    pngs += 1;
                    assert_eq!(max, 0, "{at}: PNG pixels must be exact");
                } else {
                    assert!(mean < 3.0 && max <= 32, "{at}: pixels differ from TensorFlow's by {mean:.2} on average, {max} at most");
                }
                continue;
            }
            match &got.data {
                TfData::Bytes(strings) => {
                    let ours: Vec<String> = strings
                        .iter()
                        .map(|b| String::from_utf8(b.clone()).unwrap())
                        .collect();
                    let theirs: Vec<String> = match want {
                        Value::Array(a) => {
                            a.iter().map(|s| s.as_str().unwrap().to_string()).collect()
                        }
                        Value::String(s) => vec![s.clone()],
                        other => panic!("{at}: {other}"),
                    };
                    assert_eq!(ours, theirs, "{at}");
                }
                data => {
                    let mut theirs = Vec::new();
                    flat(want, &mut theirs);
                    let ours: Vec<f64> = match data {
                        TfData::F32(v) => v.iter().map(|&x| x as f64).collect(),
                        TfData::F64(v) => v.clone(),
                        TfData::I64(v) => v.iter().map(|&x| x as f64).collect(),
                        TfData::U8(v) => v.iter().map(|&x| f64::from(x)).collect(),
                        TfData::Bytes(_) => unreachable!(),
                    };
                    assert_eq!(ours, theirs, "{at}");
                    let per_step: usize = got.shape.iter().skip(1).product();
                    if key.starts_with("steps/") {
                        assert_eq!(got.shape[0], n, "{at}: leading dimension");
                        assert_eq!(ours.len(), n * per_step, "{at}: shape {:?}", got.shape);
                    }
                }
            }
        }
    }
    pngs
}

#[test]
fn bridge_like_rlds_decodes_exactly_as_tfds_reads_it() {
    assert_eq!(check("bridge_like", 3), 0);
}

#[test]
fn fractal_like_rlds_with_action_dicts_and_png_in_a_jpeg_feature_decodes_exactly() {
    // Half the episodes carry PNG bytes in a feature declared jpeg: sniffed, decoded exactly.
    assert_eq!(check("fractal_like", 2), 2);
}

#[test]
fn austin_buds_like_rlds_with_png_cameras_decodes_exactly() {
    // Both cameras of all three episodes are PNG: their pixels must be exact.
    assert_eq!(check("austin_buds_like", 2), 6);
}

#[test]
fn taco_like_rlds_with_a_three_way_action_dict_decodes_exactly() {
    assert_eq!(check("taco_like", 2), 0);
}

#[test]
fn droid_like_rlds_with_float64_and_zlib_tensors_decodes_exactly() {
    assert_eq!(check("droid_like", 2), 0);
}

#[test]
fn parallel_shard_reading_gives_the_sequential_order_for_any_thread_count() {
    let (ds, sequential) = read_all("bridge_like");
    let order: Vec<(usize, u64)> = sequential
        .iter()
        .map(|e| (e.index_in_shard, e.offset))
        .collect();
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let got = pool
            .install(|| {
                ds.par_map_split("train", |e| {
                    e.map(|e| (e.shard, e.index_in_shard, e.offset, e.values.len()))
                })
            })
            .unwrap();
        let got: Vec<_> = got.into_iter().map(Result::unwrap).collect();
        assert_eq!(
            got.iter().map(|g| (g.1, g.2)).collect::<Vec<_>>(),
            order,
            "{threads} threads"
        );
        assert_eq!(
            got.iter().map(|g| g.0.clone()).collect::<Vec<_>>(),
            sequential
                .iter()
                .map(|e| e.shard.clone())
                .collect::<Vec<_>>()
        );
    }
}
