//! Random damage to real RLDS records never panics the framing or the Example decoding: every
//! outcome is an episode or an error naming the place. (A stable-toolchain stand-in for a
//! coverage-guided fuzzer: thousands of seeded mutations of TFDS-written records.)

#![allow(clippy::unwrap_used)]

// The seeded damage generator the LeRobot reader's damage tests use too (the lower crate keeps it).
#[path = "../../lerobot/tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};

use ingest::rlds::tfrecord::{encode_record, TfRecordReader};
use ingest::rlds::RldsDataset;

use common::Rng;

fn mutate(rng: &mut Rng, data: &mut Vec<u8>) {
    match rng.below(5) {
        0 => {
            let i = rng.below(data.len());
            data[i] ^= 1 << rng.below(8);
        }
        1 => {
            let n = rng.below(data.len() + 1);
            data.truncate(n);
        }
        2 => {
            let i = rng.below(data.len());
            let b = rng.next() as u8;
            data.insert(i, b);
        }
        3 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(data.len());
                data[i] = rng.next() as u8;
            }
        }
        _ => {
            let i = rng.below(data.len());
            let n = rng.below(64).min(data.len() - i);
            data.drain(i..i + n);
        }
    }
}

#[test]
fn mutated_records_and_shards_never_panic() {
    for name in ["bridge_like", "fractal_like", "droid_like"] {
        let dir = Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../tests/fixtures/rlds")
        .join(name);
        let ds = RldsDataset::open(&dir).unwrap();
        let shard = std::fs::read(&ds.shards("train").unwrap()[0]).unwrap();
        let records: Vec<Vec<u8>> = TfRecordReader::new(&shard[..])
            .map(|r| r.unwrap().data)
            .collect();
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        let (mut ok, mut errors) = (0, 0);
        for round in 0..600 {
            // Damage inside a record's payload (re-framed, so the Example decoder sees it) ...
            let mut rec = records[round % records.len()].clone();
            if rec.is_empty() {
                continue;
            }
            mutate(&mut rng, &mut rec);
            for r in ds.episodes_from(PathBuf::from("fuzz"), &encode_record(&rec)[..]) {
                match r {
                    Ok(_) => ok += 1,
                    Err(e) => {
                        assert!(e.to_string().starts_with("fuzz"), "{e}");
                        errors += 1;
                    }
                }
            }
            // ... and to the framed shard bytes themselves.
            let mut raw = shard.clone();
            mutate(&mut rng, &mut raw);
            for r in ds.episodes_from(PathBuf::from("fuzz"), &raw[..]) {
                match r {
                    Ok(_) => ok += 1,
                    Err(_) => errors += 1,
                }
            }
        }
        assert!(
            errors > 100,
            "{name}: the mutations should mostly be caught ({ok} ok, {errors} errors)"
        );
    }
}
