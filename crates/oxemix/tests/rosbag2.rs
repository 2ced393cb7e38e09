//! ROS 2 recordings as `ros2 bag record` leaves them (`tests/fixtures/rosbag2`, written by the
//! rosbags writer from the sample MCAP recording's messages by
//! `tests/fixtures/generate_rosbag2_fixture.py`): a rosbag2 directory, whole or split into two
//! files, is one recording, beside a plain `.mcap` file in the same source directory.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    common::repo().join("tests/fixtures")
}

#[test]
fn a_rosbag2_directory_whole_or_split_is_one_recording() {
    let plain = ingest::mcap::read_messages(&fixtures().join("mcap/robot_plain.mcap")).unwrap();
    for bag in ["whole", "split"] {
        let dir = fixtures().join("rosbag2").join(bag);
        assert!(ingest::mcap::rosbag2::is_rosbag2(&dir));
        let got = ingest::mcap::read_messages(&dir).unwrap();
        assert_eq!(got, plain, "{bag}: not the recording that was written");
    }
    let parts = ingest::mcap::rosbag2::files(&fixtures().join("rosbag2/split")).unwrap();
    let names: Vec<_> = parts
        .iter()
        .map(|p| p.file_name().unwrap().to_owned())
        .collect();
    assert_eq!(names, ["split_0.mcap", "split_1.mcap"]);
    // Summaries merge over the files.
    let whole = ingest::mcap::summarize(&fixtures().join("rosbag2/whole")).unwrap();
    let split = ingest::mcap::summarize(&fixtures().join("rosbag2/split")).unwrap();
    assert_eq!(whole, split);
}

/// The data and video a one-dataset build of `data` with the sample's MCAP manifest writes.
fn built(dir: &Path, data: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mixture = common::one_dataset_mixture(dir, "mcap_example.toml", data);
    let out = dir.join("out");
    let summary = common::build(&mixture, None, &out, true);
    assert_eq!(summary.datasets[0].episodes, 3);
    let mut t = common::tree(&out.join("mcap_example"));
    t.retain(|k, _| k.starts_with("data/") || k.starts_with("videos/"));
    t
}

#[test]
fn a_source_directory_mixes_rosbag2_recordings_and_mcap_files() {
    // Three recordings either way, of the same messages: the sample's three .mcap files, and
    // here one .mcap file, one whole rosbag2 directory and one split in two.
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let from_mcap = built(a.path(), &fixtures().join("mcap"));
    let from_rosbag2 = built(b.path(), &fixtures().join("rosbag2"));
    assert_eq!(
        from_mcap.keys().collect::<Vec<_>>(),
        from_rosbag2.keys().collect::<Vec<_>>()
    );
    for (k, v) in &from_mcap {
        assert!(from_rosbag2[k] == *v, "{k} differs");
    }
    // A source that is itself a rosbag2 directory is that one recording.
    let c = tempfile::tempdir().unwrap();
    let mixture = common::one_dataset_mixture(
        c.path(),
        "mcap_example.toml",
        &fixtures().join("rosbag2/split"),
    );
    let summary = common::build(&mixture, None, &c.path().join("out"), true);
    assert_eq!(summary.datasets[0].episodes, 1);
}

#[test]
fn inspect_lists_a_rosbag2_directory_like_a_file() {
    let dir = fixtures().join("rosbag2");
    let text = common::ok(common::run_oxemix(&["inspect", dir.to_str().unwrap()]));
    assert!(text.contains("(3 recordings)"), "{text}");
    assert!(
        text.contains("split (rosbag2, MCAP: split_0.mcap, split_1.mcap)"),
        "{text}"
    );
    assert!(text.contains("whole (rosbag2, MCAP: whole.mcap)"), "{text}");
    assert!(text.contains("robot_plain.mcap (MCAP)"), "{text}");
    assert!(text.contains("/ee_pose"), "{text}");
    let one = common::ok(common::run_oxemix(&[
        "inspect",
        dir.join("split").to_str().unwrap(),
    ]));
    assert!(one.contains("sensor_msgs/msg/JointState"), "{one}");
}

#[test]
fn a_rosbag2_metadata_that_points_outside_is_refused_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    common::copy_dir(&fixtures().join("rosbag2/whole"), &bag);
    let meta = bag.join("metadata.yaml");
    let text = std::fs::read_to_string(&meta).unwrap();
    std::fs::write(&meta, text.replace("- whole.mcap", "- ../../whole.mcap")).unwrap();
    let err = ingest::mcap::read_messages(&bag).unwrap_err().to_string();
    assert!(
        err.contains("metadata.yaml") && err.contains("not a file inside"),
        "{err}"
    );
    // A listed part that is missing is an error naming it.
    std::fs::write(&meta, text.replace("- whole.mcap", "- gone.mcap")).unwrap();
    let err = ingest::mcap::read_messages(&bag).unwrap_err().to_string();
    assert!(err.contains("gone.mcap"), "{err}");
}
