//! MCAP recordings written by the real writer (mcap + mcap-ros2-support,
//! tests/fixtures/generate_mcap_fixture.py; mcap in DROID's JSON layout,
//! generate_droid_mcap_fixture.py): every message decodes from CDR or JSON to the values the
//! generator handed the writer, in zstd- and lz4-compressed chunks alike; topics and rates come
//! out right; a bad chunk CRC, a truncated file, a message that does not match its schema and a
//! stamp that goes backwards are errors naming the file and the place.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use ingest::mcap::{decode, read_messages, summarize, Decoded};
use serde_json::Value;

fn dir() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../tests/fixtures/mcap")
}

fn ns(stamp: &Value) -> u64 {
    stamp["sec"].as_u64().unwrap() * 1_000_000_000 + stamp["nanosec"].as_u64().unwrap()
}

#[test]
fn every_message_decodes_to_what_was_written() {
    let expected: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("robot.expected.json")).unwrap())
            .unwrap();
    for file in ["robot_zstd.mcap", "robot_lz4.mcap", "robot_plain.mcap"] {
        let msgs = read_messages(&dir().join(file)).unwrap();
        assert_eq!(msgs.len(), expected.len(), "{file}");
        for (m, e) in msgs.iter().zip(&expected) {
            assert_eq!(m.topic, e["topic"].as_str().unwrap());
            assert_eq!(m.log_time_ns, e["log_time"].as_u64().unwrap());
            let w = &e["message"];
            match &m.value {
                Decoded::JointState {
                    names,
                    position,
                    velocity,
                    effort,
                } => {
                    assert_eq!(m.stamp_ns, Some(ns(&w["header"]["stamp"])));
                    assert_eq!(
                        names,
                        &serde_json::from_value::<Vec<String>>(w["name"].clone()).unwrap()
                    );
                    assert_eq!(
                        position,
                        &serde_json::from_value::<Vec<f64>>(w["position"].clone()).unwrap()
                    );
                    assert_eq!(
                        velocity,
                        &serde_json::from_value::<Vec<f64>>(w["velocity"].clone()).unwrap()
                    );
                    assert!(effort.is_empty());
                }
                Decoded::Pose {
                    position,
                    orientation,
                } => {
                    let p = &w["pose"]["position"];
                    let o = &w["pose"]["orientation"];
                    assert_eq!(
                        position,
                        &[
                            p["x"].as_f64().unwrap(),
                            p["y"].as_f64().unwrap(),
                            p["z"].as_f64().unwrap()
                        ]
                    );
                    assert_eq!(
                        orientation,
                        &[
                            o["x"].as_f64().unwrap(),
                            o["y"].as_f64().unwrap(),
                            o["z"].as_f64().unwrap(),
                            o["w"].as_f64().unwrap()
                        ]
                    );
                }
                Decoded::Float32(v) => assert_eq!(*v as f64, w["data"].as_f64().unwrap()),
                Decoded::Image { format, data } => {
                    assert_eq!(format, "jpeg");
                    assert_eq!(data.len() as u64, w["data"]["jpeg_bytes"].as_u64().unwrap());
                    let (h, wd, px) = ingest::rlds::decode_image(data).unwrap();
                    assert_eq!((h, wd, px.len()), (48, 64, 48 * 64 * 3));
                }
                Decoded::Fields(_) => panic!("a CDR message decoded as JSON fields"),
            }
        }
    }
}

/// DROID's JSON layout (tests/fixtures/generate_droid_mcap_fixture.py): every /robot_state and
/// /action message decodes to the numbers handed to the writer, stamped with its timestep's
/// time; the cameras' base64 JPEGs decode to 32x24 images.
#[test]
fn droid_json_messages_decode_to_what_was_written() {
    let fixtures = dir().join("../mcap_droid");
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures.join("droid.expected.json")).unwrap(),
    )
    .unwrap();
    let steps = expected["traj_b.mcap"].as_array().unwrap();
    let msgs = read_messages(&fixtures.join("traj_b.mcap")).unwrap();
    assert_eq!(
        msgs.len(),
        steps.len() * 4,
        "state, action and two cameras a step"
    );
    let nums = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (mut states, mut images) = (0, 0);
    for m in &msgs {
        let k = steps
            .iter()
            .position(|s| s["log_time"].as_u64().unwrap() == m.log_time_ns)
            .unwrap();
        assert_eq!(
            m.stamp_ns,
            Some(m.log_time_ns),
            "the JSON timestamp is the step's time"
        );
        match (&m.topic[..], &m.value) {
            ("/robot_state", Decoded::Fields(f)) => {
                assert_eq!(f["joint_positions"], nums(&steps[k]["joint_positions"]));
                assert_eq!(
                    f["cartesian_position"],
                    nums(&steps[k]["cartesian_position"])
                );
                assert_eq!(
                    f["gripper_position"],
                    vec![steps[k]["gripper_position"].as_f64().unwrap()]
                );
                assert_eq!(f["joint_velocities"].len(), 7);
                states += 1;
            }
            ("/action", Decoded::Fields(f)) => assert_eq!(f["data"], nums(&steps[k]["action"])),
            (t, Decoded::Image { format, data }) if t.starts_with("/camera/") => {
                assert_eq!(format, "jpeg");
                let (h, w, _) = ingest::rlds::decode_image(data).unwrap();
                assert_eq!((h, w), (24, 32));
                images += 1;
            }
            (t, v) => panic!("{t}: {v:?}"),
        }
    }
    assert_eq!((states, images), (steps.len(), 2 * steps.len()));
}

#[test]
fn topics_schemas_counts_and_rates() {
    let topics = summarize(&dir().join("robot_zstd.mcap")).unwrap();
    let by: Vec<(&str, &str, u64)> = topics
        .iter()
        .map(|t| (t.topic.as_str(), t.schema.as_str(), t.messages))
        .collect();
    assert_eq!(
        by,
        [
            (
                "/camera/color/compressed",
                "sensor_msgs/msg/CompressedImage",
                10
            ),
            ("/ee_pose", "geometry_msgs/msg/PoseStamped", 30),
            ("/gripper", "std_msgs/msg/Float32", 20),
            ("/joint_states", "sensor_msgs/msg/JointState", 40),
        ]
    );
    for (t, hz) in topics.iter().zip([5.0, 15.0, 10.0, 20.0]) {
        assert!((t.rate_hz - hz).abs() < 0.01, "{}: {}", t.topic, t.rate_hz);
        assert!(t.supported && t.message_encoding == "cdr" && t.schema_encoding == "ros2msg");
    }
}

#[test]
fn a_bad_chunk_crc_a_truncated_file_and_backward_stamps_are_errors_naming_the_place() {
    let tmp = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(dir().join("robot_zstd.mcap")).unwrap();
    // A flipped byte inside the first chunk's compressed records.
    let mut bad = bytes.clone();
    bad[200] ^= 0x55;
    let p = tmp.path().join("bad_crc.mcap");
    std::fs::write(&p, &bad).unwrap();
    let err = read_messages(&p).unwrap_err().to_string();
    assert!(
        err.contains("bad_crc.mcap") && err.contains("corruption"),
        "{err}"
    );
    // In uncompressed chunks the chunk's CRC catches it.
    let mut plain = std::fs::read(dir().join("robot_plain.mcap")).unwrap();
    plain[2080] ^= 0x55; // inside a joint name
    let p = tmp.path().join("bad_crc_plain.mcap");
    std::fs::write(&p, &plain).unwrap();
    let err = read_messages(&p).unwrap_err().to_string();
    assert!(
        err.contains("bad_crc_plain.mcap") && err.contains("CRC"),
        "{err}"
    );
    // Cut in the middle.
    let p = tmp.path().join("truncated.mcap");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let err = read_messages(&p).unwrap_err().to_string();
    assert!(
        err.contains("truncated.mcap") && err.contains("record after message"),
        "{err}"
    );
    // A header stamp earlier than the previous one on its topic.
    let err = read_messages(&dir().join("../mcap_faults/out_of_order.mcap"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("/ee_pose") && err.contains("before the previous one"),
        "{err}"
    );
}

#[test]
fn a_message_that_does_not_match_its_schema_is_an_error_not_a_panic() {
    // A Float32 payload read as a JointState, a JointState whose name count overruns the
    // message, and a payload with bytes left over.
    let float = [0u8, 1, 0, 0, 0, 0, 128, 63];
    let err = decode("sensor_msgs/msg/JointState", &float)
        .unwrap()
        .unwrap_err();
    assert!(err.contains("bytes"), "{err}");
    let mut js = vec![0u8, 1, 0, 0];
    js.extend(1i32.to_le_bytes());
    js.extend(2u32.to_le_bytes());
    js.extend(1u32.to_le_bytes());
    js.push(0);
    js.extend([0u8; 3]);
    js.extend(1_000_000u32.to_le_bytes()); // a million names
    let err = decode("sensor_msgs/msg/JointState", &js)
        .unwrap()
        .unwrap_err();
    assert!(err.contains("1000000 elements"), "{err}");
    let mut long = float.to_vec();
    long.extend([0u8; 8]);
    let err = decode("std_msgs/msg/Float32", &long).unwrap().unwrap_err();
    assert!(err.contains("left over"), "{err}");
    assert!(
        decode("nav_msgs/msg/Odometry", &float).is_none(),
        "other types are skipped"
    );
    assert!(decode("std_msgs/msg/Float32", &[1, 2]).unwrap().is_err());
}

/// The byte offset of a file's first chunk record (opcode 0x06), walking the records after the
/// 8-byte magic.
fn first_chunk(bytes: &[u8]) -> usize {
    let mut at = 8;
    while bytes[at] != 0x06 {
        at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
    }
    at
}

/// A chunk header declaring an absurd uncompressed size (what cargo-fuzz found made the `mcap`
/// crate panic with a capacity overflow) is an error naming the chunk, for every entry point.
#[test]
fn a_chunk_declaring_a_huge_size_is_an_error_not_a_panic() {
    let mut bytes = std::fs::read(dir().join("robot_zstd.mcap")).unwrap();
    let at = first_chunk(&bytes);
    // uncompressed_size sits after the start and end times.
    bytes[at + 9 + 16..at + 9 + 24].copy_from_slice(&(u64::MAX / 3).to_le_bytes());
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("huge.mcap");
    std::fs::write(&path, &bytes).unwrap();
    for result in [
        read_messages(&path).map(|_| ()),
        summarize(&path).map(|_| ()),
        ingest::mcap::topic_log_times(&path, "/gripper").map(|_| ()),
    ] {
        let e = result.unwrap_err().to_string();
        assert!(
            e.contains("huge.mcap")
                && e.contains(&format!("chunk at byte {at}"))
                && e.contains("uncompressed bytes"),
            "{e}"
        );
    }
}

/// A record inside an uncompressed chunk claiming an absurd length (what cargo-fuzz found next:
/// the `mcap` crate allocates it without bound, or subtracts it from the chunk's remainder and
/// overflows) is an error naming the chunk, not a panic or an abort.
#[test]
fn a_record_inside_a_chunk_claiming_a_huge_length_is_an_error() {
    let mut bytes = std::fs::read(dir().join("robot_plain.mcap")).unwrap();
    let at = first_chunk(&bytes);
    let body = at + 9;
    let name_len = u32::from_le_bytes(bytes[body + 28..body + 32].try_into().unwrap()) as usize;
    assert_eq!(name_len, 0, "an uncompressed chunk");
    bytes[body + 24..body + 28].copy_from_slice(&0u32.to_le_bytes()); // no CRC to check
    let records = body + 32 + name_len + 8;
    bytes[records + 1..records + 9].copy_from_slice(&(u64::MAX / 4).to_le_bytes());
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("inner.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let e = read_messages(&path).unwrap_err().to_string();
    assert!(
        e.contains("inner.mcap") && e.contains("runs past the chunk's end"),
        "{e}"
    );
}
