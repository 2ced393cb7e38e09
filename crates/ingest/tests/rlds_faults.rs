//! Faults in RLDS shards give errors naming the shard, the byte offset and episode, and the
//! reason; the other episodes still come through.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use ingest::rlds::example::{self, BytesList, Example, Features, FloatList, Kind};
use ingest::rlds::tfrecord::{encode_record, TfRecordReader};
use ingest::rlds::{RldsDataset, RldsError};
use prost::Message;

fn bridge() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures/rlds/bridge_like")
}

/// The records of the first shard, and a dataset handle.
fn records() -> (RldsDataset, Vec<Vec<u8>>) {
    let ds = RldsDataset::open(&bridge()).unwrap();
    let shard = &ds.shards("train").unwrap()[0];
    let bytes = std::fs::read(shard).unwrap();
    let recs: Vec<Vec<u8>> = TfRecordReader::new(&bytes[..])
        .map(|r| r.unwrap().data)
        .collect();
    assert!(recs.len() >= 2);
    (ds, recs)
}

fn read(ds: &RldsDataset, bytes: Vec<u8>) -> Vec<Result<usize, RldsError>> {
    ds.episodes_from(PathBuf::from("bad-shard.tfrecord"), &bytes[..])
        .map(|e| e.map(|e| e.steps))
        .collect::<Vec<_>>()
}

fn modify(
    record: &[u8],
    f: impl FnOnce(&mut std::collections::HashMap<String, example::Feature>),
) -> Vec<u8> {
    let mut map = example::decode(record).unwrap();
    f(&mut map);
    Example {
        features: Some(Features { feature: map }),
    }
    .encode_to_vec()
}

#[test]
fn a_flipped_byte_fails_its_episode_by_crc_and_the_next_still_reads() {
    let (ds, recs) = records();
    let mut bytes: Vec<u8> = recs.iter().flat_map(|r| encode_record(r)).collect();
    bytes[12 + recs[0].len() / 2] ^= 0x40;
    let got = read(&ds, bytes);
    let e = got[0].as_ref().unwrap_err();
    assert_eq!(e.to_string(), format!("bad-shard.tfrecord (episode 0 of the shard): byte 0: record of {} bytes fails its data CRC", recs[0].len()));
    assert!(e.recoverable);
    assert!(got[1].is_ok(), "{:?}", got[1]);
}

#[test]
fn a_truncated_shard_ends_with_an_error_after_the_whole_episodes() {
    let (ds, recs) = records();
    let bytes: Vec<u8> = recs.iter().flat_map(|r| encode_record(r)).collect();
    let cut = bytes.len() - recs.last().unwrap().len() / 2;
    let got = read(&ds, bytes[..cut].to_vec());
    assert_eq!(got.len(), recs.len());
    assert!(got[..recs.len() - 1].iter().all(Result::is_ok));
    let e = got.last().unwrap().as_ref().unwrap_err();
    assert!(
        e.to_string()
            .contains("the file ends inside a record (data)"),
        "{e}"
    );
    assert!(!e.recoverable);
}

#[test]
fn a_record_that_is_not_an_example_is_skipped_with_its_offset() {
    let (ds, recs) = records();
    let junk = b"\xff\xff\xff\xff this is not a protobuf".to_vec();
    let mut bytes = encode_record(&junk);
    bytes.extend(encode_record(&recs[0]));
    let got = read(&ds, bytes);
    let e = got[0].as_ref().unwrap_err();
    assert!(
        e.to_string().starts_with(
            "bad-shard.tfrecord: byte 0 (episode 0 of the shard): not a tf.train.Example"
        ),
        "{e}"
    );
    assert!(got[1].is_ok());
}

#[test]
fn a_shape_that_disagrees_with_features_json_names_the_feature() {
    let (ds, recs) = records();
    let bad = modify(&recs[0], |m| {
        if let Some(Kind::FloatList(l)) = m.get_mut("steps/action").and_then(|f| f.kind.as_mut()) {
            l.value.pop();
        }
    });
    let mut bytes = encode_record(&bad);
    let second = encode_record(&recs[1]);
    bytes.extend(&second);
    let got = read(&ds, bytes);
    let e = got[0].as_ref().unwrap_err().to_string();
    assert!(e.contains("feature 'steps/action': holds"), "{e}");
    assert!(e.contains("features.json says"), "{e}");
    assert!(got[1].is_ok());
}

#[test]
fn a_missing_feature_and_a_wrong_list_type_are_named() {
    let (ds, recs) = records();
    let missing = modify(&recs[0], |m| {
        m.remove("steps/observation/state");
    });
    let wrong = modify(&recs[0], |m| {
        m.insert(
            "steps/action".into(),
            example::Feature {
                kind: Some(Kind::BytesList(BytesList {
                    value: vec![b"x".to_vec()],
                })),
            },
        );
    });
    let mut bytes = encode_record(&missing);
    bytes.extend(encode_record(&wrong));
    let got = read(&ds, bytes);
    assert!(got[0]
        .as_ref()
        .unwrap_err()
        .to_string()
        .contains("feature 'steps/observation/state' is missing"));
    assert!(got[1].as_ref().unwrap_err().to_string().contains(
        "feature 'steps/action': stored as a bytes list, features.json declares float32"
    ));
}

#[test]
fn an_image_that_does_not_decode_is_an_error_for_that_image() {
    let (ds, recs) = records();
    let bad = modify(&recs[0], |m| {
        if let Some(Kind::BytesList(l)) = m
            .get_mut("steps/observation/image_0")
            .and_then(|f| f.kind.as_mut())
        {
            let n = l.value[1].len();
            l.value[1].truncate(n / 4);
        }
    });
    let ep = ds
        .episodes_from(PathBuf::from("s"), &encode_record(&bad)[..])
        .next()
        .unwrap()
        .unwrap();
    let ingest::rlds::TfData::Bytes(images) = &ep.values["steps/observation/image_0"].data else {
        panic!()
    };
    assert!(ingest::rlds::decode_image(&images[0]).is_ok());
    let e = ingest::rlds::decode_image(&images[1]).unwrap_err();
    assert!(e.starts_with("undecodable image"), "{e}");
}

#[test]
fn nan_values_arrive_as_they_are_stored_for_the_mapper_to_reject() {
    let (ds, recs) = records();
    let bad = modify(&recs[0], |m| {
        m.insert("steps/reward".into(), {
            let steps = match &m["steps/is_first"].kind {
                Some(Kind::Int64List(l)) => l.value.len(),
                _ => 0,
            };
            let mut v = vec![0.0f32; steps];
            v[0] = f32::NAN;
            example::Feature {
                kind: Some(Kind::FloatList(FloatList { value: v })),
            }
        });
    });
    let ep = ds
        .episodes_from(PathBuf::from("s"), &encode_record(&bad)[..])
        .next()
        .unwrap()
        .unwrap();
    let ingest::rlds::TfData::F32(r) = &ep.values["steps/reward"].data else {
        panic!()
    };
    assert!(r[0].is_nan());
}
