//! LeRobot datasets as build sources: a RoboCOIN-shaped bimanual dataset written by lerobot
//! 0.3.3's own v2.1 writer (tests/fixtures/generate_robocoin_fixture.py), mapped by
//! manifests/robocoin_cobot_magic.toml. Every mapped value is checked against the values the
//! generator handed lerobot, with the expected deltas worked out here independently (rotations
//! through quaternions, not the rotation matrices the mapper uses).

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

mod common;

use std::path::{Path, PathBuf};

use common::{assert_lerobot_loads, build, copy_dir, one_dataset_mixture, repo};
use lerobot::LeRobotDataset;
use serde_json::Value;

type Quat = [f64; 4]; // w, x, y, z

fn quat_rpy(r: f64, p: f64, y: f64) -> Quat {
    // Extrinsic x, then y, then z: q = qz(y) * qy(p) * qx(r).
    let (cr, sr) = ((r / 2.0).cos(), (r / 2.0).sin());
    let (cp, sp) = ((p / 2.0).cos(), (p / 2.0).sin());
    let (cy, sy) = ((y / 2.0).cos(), (y / 2.0).sin());
    [
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    ]
}

fn mul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

fn rpy_of(q: Quat) -> [f64; 3] {
    let [w, x, y, z] = q;
    [
        (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y)),
        (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin(),
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)),
    ]
}

/// The rotation from pose a to pose b in a's frame, R_a^T R_b, as roll, pitch, yaw.
fn relative(a: &[f64], b: &[f64]) -> [f64; 3] {
    let qa = quat_rpy(a[0], a[1], a[2]);
    let qb = quat_rpy(b[0], b[1], b[2]);
    rpy_of(mul([qa[0], -qa[1], -qa[2], -qa[3]], qb))
}

#[test]
fn robocoin_shaped_bimanual_data_maps_both_arms_from_consecutive_poses() {
    let dir = tempfile::tempdir().unwrap();
    let mixture = one_dataset_mixture(
        dir.path(),
        "robocoin_cobot_magic.toml",
        &repo().join("tests/fixtures/robocoin_like"),
    );
    let out = dir.path().join("corpus");
    build(&mixture, None, &out, true);
    let root = out.join("robocoin_cobot_magic");
    let report = lerobot::validate::validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("tests/fixtures/robocoin_like.expected.json"))
            .unwrap(),
    )
    .unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let info = &ds.info;
    for cam in ["primary", "wrist_left", "wrist_right"] {
        assert!(
            info.features
                .contains_key(&format!("observation.images.{cam}")),
            "{cam}"
        );
    }
    // The manifest lists no state names (RoboCOIN's state width varies between datasets of
    // one robot); the dataset's own come through.
    let source = LeRobotDataset::open(&repo().join("tests/fixtures/robocoin_like")).unwrap();
    assert_eq!(
        info.features["observation.state"]["names"],
        source.info.features["observation.state"]["names"]
    );
    assert_eq!(
        info.features["observation.state"]["names"][6],
        "left_gripper_open"
    );
    let eps = expected["episodes"].as_array().unwrap();
    assert_eq!(ds.num_episodes(), eps.len());
    let mut crossed = false;
    for (i, want) in eps.iter().enumerate() {
        let ep = ds.read_episode(i).unwrap();
        let n = want["length"].as_u64().unwrap() as usize;
        assert_eq!(ep.length, n);
        assert_eq!(ep.tasks, vec![want["task"].as_str().unwrap().to_string()]);
        // The commanded pose and gripper are slices of the 26-wide action, as VLAFlow reads
        // them: left position [7:10], rotation [10:13], gripper [6]; right [20:23], [23:26], [19].
        let action: Vec<Vec<f64>> = serde_json::from_value(want["action"].clone()).unwrap();
        let state: Vec<Vec<f64>> = serde_json::from_value(want["state"].clone()).unwrap();
        let (a, m) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        let s = &ep.numeric["observation.state"];
        let at = |t: usize, slot: usize| a.values.get_f64(t * 14 + slot);
        let valid = |t: usize, slot: usize| m.values.get_f64(t * 14 + slot) == 1.0;
        let mut clipped = false;
        for t in 0..n {
            for j in 0..26 {
                assert_eq!(
                    s.values.get_f64(t * 26 + j),
                    state[t][j],
                    "state ep {i} t {t}"
                );
            }
            for (arm, base, pose_at, grip_at) in [("left", 0, 7, 6), ("right", 7, 20, 19)] {
                // The gripper opening as commanded, 1 = open, clipped to [0, 1], on every frame.
                assert!(valid(t, base + 6));
                let g = action[t][grip_at];
                clipped |= !(0.0..=1.0).contains(&g);
                assert_eq!(
                    at(t, base + 6),
                    g.clamp(0.0, 1.0),
                    "{arm} gripper ep {i} t {t}"
                );
                if t + 1 == n {
                    for k in 0..6 {
                        assert!(!valid(t, base + k), "the last frame has no next pose");
                        assert_eq!(at(t, base + k), 0.0);
                    }
                    continue;
                }
                for k in 0..3 {
                    assert!(valid(t, base + k));
                    let d = action[t + 1][pose_at + k] - action[t][pose_at + k];
                    assert!(
                        (at(t, base + k) - d).abs() < 1e-6,
                        "{arm} translation {k} ep {i} t {t}"
                    );
                }
                let r = relative(
                    &action[t][pose_at + 3..pose_at + 6],
                    &action[t + 1][pose_at + 3..pose_at + 6],
                );
                for k in 0..3 {
                    assert!(valid(t, base + 3 + k));
                    assert!(
                        (at(t, base + 3 + k) - r[k]).abs() < 1e-5,
                        "{arm} rotation {k} ep {i} t {t}: {} vs {}",
                        at(t, base + 3 + k),
                        r[k]
                    );
                }
                // Where the left yaw wraps from +pi to -pi the delta is small, not -2 pi.
                if arm == "left" && action[t][12] > 3.0 && action[t + 1][12] < -3.0 {
                    crossed = true;
                    assert!(
                        at(t, 5).abs() < 0.1,
                        "yaw delta {} across the wrap",
                        at(t, 5)
                    );
                }
            }
        }
        assert!(
            clipped,
            "the fixture's gripper commands leave [0, 1] somewhere"
        );
    }
    assert!(crossed, "the fixture's left yaw crosses pi somewhere");
    let prov: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/oxemix.json")).unwrap())
            .unwrap();
    assert_eq!(prov["source"]["format"], "lerobot");
    assert_eq!(prov["source"]["version"], "v2.1");
}

fn build_robocoin(dir: &Path, data: &Path) -> (PathBuf, Value) {
    let mixture = one_dataset_mixture(dir, "robocoin_cobot_magic.toml", data);
    let out = dir.join("corpus");
    let summary = build(&mixture, None, &out, false);
    (out, serde_json::to_value(summary).unwrap())
}

#[test]
fn a_declared_shape_the_data_contradicts_is_reported_and_the_data_believed() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("robocoin");
    copy_dir(&repo().join("tests/fixtures/robocoin_like"), &data);
    // As RoboCOIN's R1_Lite card does: declare a wider vector than the parquet holds.
    let info_path = data.join("meta/info.json");
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]["eef_sim_pose_action"]["shape"] = serde_json::json!([18]);
    std::fs::write(&info_path, info.to_string()).unwrap();
    let (out, summary) = build_robocoin(dir.path(), &data);
    assert_eq!(summary["episodes"], 3);
    let prov: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("robocoin_cobot_magic/meta/oxemix.json")).unwrap(),
    )
    .unwrap();
    let notes = prov["source"]["notes"].as_array().unwrap();
    assert_eq!(notes.len(), 1, "{notes:?}");
    let note = notes[0].as_str().unwrap();
    assert!(
        note.contains("eef_sim_pose_action") && note.contains("[18]") && note.contains("using 12"),
        "{note}"
    );
}

#[test]
fn a_missing_video_or_a_parquet_without_a_declared_column_costs_only_its_episode() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("robocoin");
    copy_dir(&repo().join("tests/fixtures/robocoin_like"), &data);
    let video = data.join("videos/chunk-000/observation.images.cam_high_rgb/episode_000001.mp4");
    std::fs::remove_file(&video).unwrap();
    // Episode 2's parquet loses a column info.json declares.
    let pq = data.join("data/chunk-000/episode_000002.parquet");
    let file = std::fs::File::open(&pq).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<arrow_array::RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let keep: Vec<usize> = (0..schema.fields().len())
        .filter(|&i| schema.field(i).name() != "gripper_open_scale_action")
        .collect();
    let trimmed: Vec<arrow_array::RecordBatch> =
        batches.iter().map(|b| b.project(&keep).unwrap()).collect();
    let out = std::fs::File::create(&pq).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(out, trimmed[0].schema(), None).unwrap();
    for b in &trimmed {
        w.write(b).unwrap();
    }
    w.close().unwrap();

    let (out, summary) = build_robocoin(dir.path(), &data);
    assert_eq!(summary["episodes"], 1, "{summary}");
    assert_eq!(summary["quarantined"], 2, "{summary}");
    let q = std::fs::read_to_string(out.join("robocoin_cobot_magic/meta/oxemix_quarantine.jsonl"))
        .unwrap();
    let lines: Vec<Value> = q
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines[0]["episode"], 1);
    assert!(
        lines[0]["reason"]
            .as_str()
            .unwrap()
            .contains("episode_000001.mp4"),
        "{q}"
    );
    assert_eq!(lines[1]["episode"], 2);
    let reason = lines[1]["reason"].as_str().unwrap();
    assert!(
        reason.contains("episode_000002.parquet") && reason.contains("gripper_open_scale_action"),
        "{q}"
    );
    let report = lerobot::validate::validate(&out.join("robocoin_cobot_magic"));
    assert!(report.problems.is_empty(), "{:?}", report.problems);
}

#[test]
fn inspect_lists_an_mcap_files_topics_schemas_counts_and_rates() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_oxemix"))
        .arg("inspect")
        .arg(repo().join("tests/fixtures/mcap/robot_zstd.mcap"))
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "mcap");
    let topics = v["topics"].as_array().unwrap();
    assert_eq!(topics.len(), 4);
    assert_eq!(topics[3]["topic"], "/joint_states");
    assert_eq!(topics[3]["schema"], "sensor_msgs/msg/JointState");
    assert_eq!(topics[3]["messages"], 40);
}

/// `inspect` says which of the conventions lerobot accepts a LeRobot dataset uses: where its
/// tasks are, where its video spans end, its codecs and which optional files it lacks; and a
/// v2.1 dataset without `episodes_stats.jsonl` still converts (the statistics are recomputed).
#[test]
fn inspect_shows_a_lerobot_datasets_conventions_and_missing_files_are_recomputed() {
    let inspect = |root: &Path| -> Value {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_oxemix"))
            .arg("inspect")
            .arg(root)
            .arg("--json")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let v30 = inspect(&repo().join("tests/fixtures/lerobot_v30"));
    let c = &v30["conventions"];
    assert!(
        c["tasks"].as_str().unwrap().starts_with("tasks.parquet"),
        "{c}"
    );
    assert_eq!(
        c["video_span_end"],
        "to_timestamp = from + n / fps (lerobot's writer)"
    );
    assert!(c["codecs"]["observation.images.front"].is_string(), "{c}");
    assert_eq!(c["missing_optional_files"], serde_json::json!([]));

    let dir = tempfile::tempdir().unwrap();
    let v21 = dir.path().join("v21");
    common::copy_dir(&repo().join("tests/fixtures/lerobot_v21"), &v21);
    std::fs::remove_file(v21.join("meta/episodes_stats.jsonl")).unwrap();
    let c = inspect(&v21)["conventions"].clone();
    assert_eq!(c["tasks"], "meta/tasks.jsonl");
    assert_eq!(
        c["missing_optional_files"],
        serde_json::json!(["meta/episodes_stats.jsonl"])
    );
    let out = dir.path().join("out");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_oxemix"))
        .args([
            "convert",
            v21.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report = lerobot::validate::validate(&out);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
}

/// The latest message of `topic` at or before `t` (ns), by header stamp where there is one.
fn held<'a>(msgs: &'a [Value], topic: &str, t: u64) -> &'a Value {
    let time = |m: &Value| {
        let s = &m["message"]["header"]["stamp"];
        if s.is_null() {
            m["log_time"].as_u64().unwrap()
        } else {
            s["sec"].as_u64().unwrap() * 1_000_000_000 + s["nanosec"].as_u64().unwrap()
        }
    };
    msgs.iter()
        .rev()
        .find(|m| m["topic"] == topic && time(m) <= t)
        .unwrap()
}

#[test]
fn mcap_recordings_resample_onto_the_frame_grid_and_map_into_14d() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("recordings");
    std::fs::create_dir_all(&data).unwrap();
    let fixtures = repo().join("tests/fixtures/mcap");
    std::fs::copy(fixtures.join("robot_zstd.mcap"), data.join("a.mcap")).unwrap();
    std::fs::copy(fixtures.join("robot_lz4.mcap"), data.join("b.mcap")).unwrap();
    std::fs::copy(
        fixtures.join("../mcap_faults/out_of_order.mcap"),
        data.join("c.mcap"),
    )
    .unwrap();
    let mixture = one_dataset_mixture(dir.path(), "mcap_example.toml", &data);
    let out = dir.path().join("corpus");
    let summary = build(&mixture, None, &out, false);
    assert_eq!((summary.episodes, summary.quarantined), (2, 1));
    let root = out.join("mcap_example");
    let q = std::fs::read_to_string(root.join("meta/oxemix_quarantine.jsonl")).unwrap();
    assert!(
        q.contains("c.mcap") && q.contains("/ee_pose") && q.contains("before the previous one"),
        "{q}"
    );
    let report = lerobot::validate::validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);

    let msgs: Vec<Value> = serde_json::from_str(
        &std::fs::read_to_string(fixtures.join("robot.expected.json")).unwrap(),
    )
    .unwrap();
    let t_base: u64 = 1_700_000_000_000_000_000;
    // Every topic has a message from the camera's first (t0 + 10 ms) to the camera's last
    // (t0 + 1810 ms): 10 frames at 5 fps.
    let t0 = t_base + 10_000_000;
    let ds = LeRobotDataset::open(&root).unwrap();
    for e in 0..2 {
        let ep = ds.read_episode(e).unwrap();
        assert_eq!(ep.length, 10);
        let (a, m) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        let s = &ep.numeric["observation.state"];
        for k in 0..10 {
            let t = t0 + k as u64 * 200_000_000;
            let joints = held(&msgs, "/joint_states", t);
            for j in 0..7 {
                let want = joints["message"]["position"][j].as_f64().unwrap();
                assert!(
                    (s.values.get_f64(k * 7 + j) - want).abs() < 1e-6,
                    "state frame {k}"
                );
            }
            let g = held(&msgs, "/gripper", t)["message"]["data"]
                .as_f64()
                .unwrap();
            assert_eq!(a.values.get_f64(k * 14 + 13), g, "gripper frame {k}");
            if k == 9 {
                assert_eq!(
                    m.values.get_f64(k * 14 + 7),
                    0.0,
                    "the last frame has no next pose"
                );
                continue;
            }
            let pose = |t: u64| {
                let p = &held(&msgs, "/ee_pose", t)["message"]["pose"];
                let q = &p["orientation"];
                let f = |v: &Value| v.as_f64().unwrap();
                (
                    [
                        f(&p["position"]["x"]),
                        f(&p["position"]["y"]),
                        f(&p["position"]["z"]),
                    ],
                    rotation_of_quaternion(f(&q["x"]), f(&q["y"]), f(&q["z"]), f(&q["w"])),
                )
            };
            let ((p0, r0), (p1, r1)) = (pose(t), pose(t + 200_000_000));
            for i in 0..3 {
                assert!(
                    (a.values.get_f64(k * 14 + 7 + i) - (p1[i] - p0[i])).abs() < 1e-6,
                    "translation {i} frame {k}"
                );
            }
            // The relative rotation R0^T R1, as extrinsic x-y-z angles.
            let r = |i: usize, j: usize| (0..3).map(|m| r0[m][i] * r1[m][j]).sum::<f64>();
            let rpy = [
                r(2, 1).atan2(r(2, 2)),
                -r(2, 0).clamp(-1.0, 1.0).asin(),
                r(1, 0).atan2(r(0, 0)),
            ];
            for (i, want) in rpy.iter().enumerate() {
                let got = a.values.get_f64(k * 14 + 10 + i);
                assert!(
                    (got - want).abs() < 1e-6,
                    "rotation {i} frame {k}: {got} vs {want}"
                );
                assert!(
                    want.abs() > 1e-4,
                    "the fixture's hand turns about every axis"
                );
            }
        }
        let cam = &ep.images["observation.images.primary"];
        assert_eq!((cam.height, cam.width, cam.frames()), (48, 64, 10));
    }
}

/// The rotation matrix of the unit quaternion (x, y, z, w).
fn rotation_of_quaternion(x: f64, y: f64, z: f64, w: f64) -> [[f64; 3]; 3] {
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Copies an MCAP recording, leaving out the messages `drop` picks.
fn copy_mcap_without(from: &Path, to: &Path, drop: impl Fn(&str, u64) -> bool) {
    copy_mcap_edited(from, to, |topic, t, data| {
        (!drop(topic, t)).then(|| data.to_vec())
    });
}

/// Copies an MCAP recording with each message's payload replaced by what `edit` returns (none:
/// the message is left out).
fn copy_mcap_edited(from: &Path, to: &Path, edit: impl Fn(&str, u64, &[u8]) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(from).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(to).unwrap())).unwrap();
    let mut channels = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let Some(data) = edit(&m.channel.topic, m.log_time, &m.data) else {
            continue;
        };
        let id = *channels.entry(m.channel.topic.clone()).or_insert_with(|| {
            let s = m.channel.schema.as_ref().unwrap();
            let schema = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
            w.add_channel(
                schema,
                &m.channel.topic,
                &m.channel.message_encoding,
                &Default::default(),
            )
            .unwrap()
        });
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        w.write_to_known_channel(&header, &data).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn a_topic_that_falls_silent_refuses_its_recording_rather_than_holding_a_stale_value() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("recordings");
    std::fs::create_dir_all(&data).unwrap();
    let fixtures = repo().join("tests/fixtures/mcap");
    std::fs::copy(fixtures.join("robot_zstd.mcap"), data.join("a.mcap")).unwrap();
    // No /gripper message for a second in the middle: more than 3 frames at 5 fps.
    let t0: u64 = 1_700_000_000_000_000_000;
    copy_mcap_without(
        &fixtures.join("robot_zstd.mcap"),
        &data.join("b.mcap"),
        |topic, t| topic == "/gripper" && t > t0 + 500_000_000 && t < t0 + 1_500_000_000,
    );
    let mixture = one_dataset_mixture(dir.path(), "mcap_example.toml", &data);
    let out = dir.path().join("corpus");
    let summary = build(&mixture, None, &out, false);
    assert_eq!((summary.episodes, summary.quarantined), (1, 1));
    let q = std::fs::read_to_string(out.join("mcap_example/meta/oxemix_quarantine.jsonl")).unwrap();
    assert!(
        q.contains("b.mcap") && q.contains("/gripper has no message in the 0.600 s before frame"),
        "{q}"
    );
}

/// DROID's own MCAP layout (JSON messages, base64 JPEG cameras), written by the mcap writer as
/// DROID's collection code writes it: one frame per /robot_state message, the joint state and
/// gripper as state, consecutive cartesian poses as translation and relative rotation (the roll
/// wraps through +-pi between two steps: a raw subtraction would see 2 pi), 1 - gripper_position.
#[test]
fn droid_mcap_trajectories_map_one_frame_per_timestep() {
    let dir = tempfile::tempdir().unwrap();
    let fixtures = repo().join("tests/fixtures/mcap_droid");
    let mixture = one_dataset_mixture(dir.path(), "droid_mcap.toml", &fixtures);
    let out = dir.path().join("corpus");
    let summary = build(&mixture, None, &out, true);
    assert_eq!((summary.episodes, summary.frames), (2, 45));
    let root = out.join("droid_mcap");
    let report = lerobot::validate::validate(&root);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures.join("droid.expected.json")).unwrap(),
    )
    .unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let mut wrapped = false;
    for (e, name) in ["traj_a.mcap", "traj_b.mcap"].iter().enumerate() {
        let steps = expected[name].as_array().unwrap();
        let ep = ds.read_episode(e).unwrap();
        assert_eq!(ep.length, steps.len(), "{name}: one frame per timestep");
        let (a, m, s) = (
            &ep.numeric["action"],
            &ep.numeric["mask.action"],
            &ep.numeric["observation.state"],
        );
        let nums = |v: &Value| -> Vec<f64> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        };
        for (k, step) in steps.iter().enumerate() {
            let joints = nums(&step["joint_positions"]);
            let grip = step["gripper_position"].as_f64().unwrap();
            for (j, want) in joints.iter().chain([grip].iter()).enumerate() {
                assert!(
                    (s.values.get_f64(k * 8 + j) - want).abs() < 1e-6,
                    "{name} state {k}.{j}"
                );
            }
            assert!(
                (a.values.get_f64(k * 14 + 13) - (1.0 - grip)).abs() < 1e-6,
                "{name} gripper {k}"
            );
            for slot in 0..7 {
                assert_eq!(
                    m.values.get_f64(k * 14 + slot),
                    0.0,
                    "the left arm is masked"
                );
            }
            if k + 1 == steps.len() {
                assert_eq!(
                    m.values.get_f64(k * 14 + 7),
                    0.0,
                    "the last frame has no next pose"
                );
                assert_eq!(m.values.get_f64(k * 14 + 13), 1.0);
                continue;
            }
            let (c0, c1) = (
                nums(&step["cartesian_position"]),
                nums(&steps[k + 1]["cartesian_position"]),
            );
            for i in 0..3 {
                assert!(
                    (a.values.get_f64(k * 14 + 7 + i) - (c1[i] - c0[i])).abs() < 1e-6,
                    "{name} translation {k}.{i}"
                );
            }
            let rel = relative(&c0[3..6], &c1[3..6]);
            for i in 0..3 {
                let got = a.values.get_f64(k * 14 + 10 + i);
                assert!(
                    (got - rel[i]).abs() < 1e-5,
                    "{name} rotation {k}.{i}: {got} vs {}",
                    rel[i]
                );
                assert!(
                    got.abs() < 0.1,
                    "{name} rotation {k}.{i} is a small step, {got}"
                );
            }
            wrapped |= (c1[3] - c0[3]).abs() > 6.0;
        }
        for cam in ["observation.images.primary", "observation.images.secondary"] {
            let c = &ep.images[cam];
            assert_eq!(
                (c.height, c.width, c.frames()),
                (24, 32, steps.len()),
                "{name} {cam}"
            );
        }
    }
    assert!(wrapped, "the fixture's roll crosses +-pi");
    // `oxemix inspect` lists the JSON topics as decoded.
    let out = common::run_oxemix(&[
        "inspect",
        fixtures.join("traj_a.mcap").to_str().unwrap(),
        "--json",
    ]);
    let v: Value = serde_json::from_str(&common::ok(out)).unwrap();
    let topics = v["topics"].as_array().unwrap();
    assert_eq!(topics.len(), 4);
    assert!(
        topics
            .iter()
            .all(|t| t["supported"] == true && t["message_encoding"] == "json"),
        "{topics:?}"
    );
}

/// A DROID trajectory with one /robot_state message that is not JSON is quarantined naming the
/// file, the topic and the reason; the other trajectory comes through, though one of its /action
/// messages is broken too (the manifest never reads /action, so it is never decoded).
#[test]
fn a_json_message_that_does_not_parse_costs_only_its_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("recordings");
    std::fs::create_dir_all(&data).unwrap();
    let fixtures = repo().join("tests/fixtures/mcap_droid");
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures.join("droid.expected.json")).unwrap(),
    )
    .unwrap();
    let unread_time = expected["traj_a.mcap"][3]["log_time"].as_u64().unwrap();
    copy_mcap_edited(
        &fixtures.join("traj_a.mcap"),
        &data.join("traj_a.mcap"),
        |topic, t, d| {
            Some(if topic == "/action" && t == unread_time {
                b"{\"data\": [1, 2".to_vec()
            } else {
                d.to_vec()
            })
        },
    );
    let bad_time = expected["traj_b.mcap"][7]["log_time"].as_u64().unwrap();
    copy_mcap_edited(
        &fixtures.join("traj_b.mcap"),
        &data.join("traj_b.mcap"),
        |topic, t, d| {
            Some(if topic == "/robot_state" && t == bad_time {
                b"{\"data\": [1, 2".to_vec()
            } else {
                d.to_vec()
            })
        },
    );
    let mixture = one_dataset_mixture(dir.path(), "droid_mcap.toml", &data);
    let out = dir.path().join("corpus");
    let summary = build(&mixture, None, &out, false);
    assert_eq!((summary.episodes, summary.quarantined), (1, 1));
    let q = std::fs::read_to_string(out.join("droid_mcap/meta/oxemix_quarantine.jsonl")).unwrap();
    assert!(
        q.contains("traj_b.mcap")
            && q.contains("/robot_state")
            && q.contains(&bad_time.to_string())
            && q.contains("not JSON"),
        "{q}"
    );
}

/// One recording split into episodes by marker messages (`[episode] marker`): the session holds
/// the sample recording three times over at other times, after a few messages before the first
/// marker; it becomes three episodes, each equal, value for value and frame for frame, to the
/// sample recording built on its own.
#[test]
fn episode_markers_split_a_recording_into_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let one = dir.path().join("one");
    std::fs::create_dir_all(&one).unwrap();
    std::fs::copy(
        repo().join("tests/fixtures/mcap/robot_zstd.mcap"),
        one.join("robot.mcap"),
    )
    .unwrap();
    let reference_mix = one_dataset_mixture(&one, "mcap_example.toml", &one);
    build(&reference_mix, None, &dir.path().join("reference"), true);

    let split = dir.path().join("split");
    std::fs::create_dir_all(&split).unwrap();
    let text = std::fs::read_to_string(repo().join("manifests/mcap_example.toml")).unwrap();
    let manifest = split.join("markers.toml");
    std::fs::write(
        &manifest,
        format!("{text}\n[episode]\nmarker = \"/episode_marker\"\n"),
    )
    .unwrap();
    std::fs::write(
        split.join("mixture.toml"),
        format!(
            "[mixture]\nname = \"m\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\n",
            manifest.display(),
            repo().join("tests/fixtures/mcap_markers").display()
        ),
    )
    .unwrap();
    let summary = build(
        &split.join("mixture.toml"),
        None,
        &dir.path().join("corpus"),
        true,
    );
    assert_eq!((summary.episodes, summary.quarantined), (3, 0));

    let reference = LeRobotDataset::open(&dir.path().join("reference/mcap_example")).unwrap();
    let want = reference.read_episode(0).unwrap();
    let got = LeRobotDataset::open(&dir.path().join("corpus/mcap_example")).unwrap();
    for e in 0..3 {
        let ep = got.read_episode(e).unwrap();
        assert_eq!(ep.length, want.length, "episode {e}");
        for key in ["action", "mask.action", "observation.state"] {
            assert_eq!(ep.numeric[key], want.numeric[key], "episode {e} {key}");
        }
        let (a, b) = (
            &ep.images["observation.images.primary"],
            &want.images["observation.images.primary"],
        );
        assert_eq!(
            (a.height, a.width, a.frames()),
            (b.height, b.width, b.frames())
        );
    }

    // A recording without a marker stops the build before any work, naming it.
    let bare = dir.path().join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    std::fs::copy(one.join("robot.mcap"), bare.join("robot.mcap")).unwrap();
    std::fs::write(
        split.join("bare.toml"),
        format!(
            "[mixture]\nname = \"b\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\n",
            manifest.display(),
            bare.display()
        ),
    )
    .unwrap();
    let out = common::run_oxemix(&[
        "build",
        "--manifest",
        split.join("bare.toml").to_str().unwrap(),
        "--out",
        dir.path().join("bare-out").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("robot.mcap") && err.contains("/episode_marker"),
        "{err}"
    );
}

fn auge_mixture(dir: &Path, fps: Option<u32>, robots: &[&str]) -> PathBuf {
    let mut text = String::from("[mixture]\nname = \"auge\"\n");
    for r in robots {
        text += &format!(
            "\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{}\"\nname = \"toto_auge_{r}\"\ngroup = \"OXE-AugE\"\n{}",
            repo().join(format!("manifests/oxe_auge_{r}.toml")).display(),
            repo().join("tests/fixtures/auge_like").display(),
            fps.map_or(String::new(), |f| format!("fps = {f}\n")),
        );
    }
    let path = dir.join(format!("auge-{}.toml", robots.join("-")));
    std::fs::write(&path, text).unwrap();
    path
}

/// An OXE-AugE-shaped dataset written by lerobot's own writer, built once per rendered robot
/// with that robot's manifest: its camera, its joints as state, translation and the relative
/// rotation of consecutive quaternion poses (the UR5e's yaw crosses +-pi), the gripper masked; the
/// mixture entry sets the rate. A dataset at another rate than its entry says, and a robot the
/// dataset has no rendering of, stop the build naming the file.
#[test]
fn oxe_auge_renderings_map_from_each_robots_own_poses() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("corpus");
    let summary = build(
        &auge_mixture(dir.path(), Some(15), &["ur5e", "xarm7"]),
        None,
        &out,
        true,
    );
    assert_eq!((summary.episodes, summary.quarantined), (6, 0));
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("tests/fixtures/auge_like.expected.json")).unwrap(),
    )
    .unwrap();
    let mut crossed = false;
    for (robot, joints) in [("ur5e", 6usize), ("xarm7", 7)] {
        let root = out.join(format!("toto_auge_{robot}"));
        let report = lerobot::validate::validate(&root);
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        let ds = LeRobotDataset::open(&root).unwrap();
        assert_eq!(ds.fps().as_whole(), Some(15));
        for (e, rec) in expected["episodes"].as_array().unwrap().iter().enumerate() {
            let ep = ds.read_episode(e).unwrap();
            let n = rec["length"].as_u64().unwrap() as usize;
            assert_eq!(ep.length, n);
            assert_eq!(ep.task(0), rec["task"].as_str().unwrap());
            let want = &rec["robots"][robot];
            let row = |k: &str, t: usize| -> Vec<f64> {
                want[k][t]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            };
            let (a, m, s) = (
                &ep.numeric["action"],
                &ep.numeric["mask.action"],
                &ep.numeric["observation.state"],
            );
            assert_eq!(s.width(), joints + 1);
            for t in 0..n {
                let j = row("joints", t);
                for (i, v) in j.iter().enumerate() {
                    assert_eq!(
                        s.values.get_f64(t * (joints + 1) + i),
                        *v,
                        "{robot} ep {e} state {t}.{i}"
                    );
                }
                // No gripper: its direction is not known, and VLAFlow reads none either.
                assert_eq!(
                    (a.values.get_f64(t * 14 + 13), m.values.get_f64(t * 14 + 13)),
                    (0.0, 0.0),
                    "{robot} gripper {t}"
                );
                if t + 1 == n {
                    assert_eq!(
                        m.values.get_f64(t * 14 + 7),
                        0.0,
                        "the last frame has no next pose"
                    );
                    continue;
                }
                let (p0, p1) = (row("ee_pose", t), row("ee_pose", t + 1));
                for i in 0..3 {
                    let got = a.values.get_f64(t * 14 + 7 + i);
                    assert!(
                        (got - (p1[i] - p0[i])).abs() < 1e-6,
                        "{robot} translation {t}.{i}"
                    );
                }
                // Stored x, y, z, w; the helpers here take w, x, y, z.
                let wxyz = |p: &[f64]| [p[6], p[3], p[4], p[5]];
                let q0 = wxyz(&p0);
                let rel = rpy_of(mul([q0[0], -q0[1], -q0[2], -q0[3]], wxyz(&p1)));
                for i in 0..3 {
                    let got = a.values.get_f64(t * 14 + 10 + i);
                    assert!(
                        (got - rel[i]).abs() < 1e-5,
                        "{robot} rotation {t}.{i}: {got} vs {}",
                        rel[i]
                    );
                    assert!(
                        got.abs() < 0.1,
                        "{robot} rotation {t}.{i} is one small step: {got}"
                    );
                }
                crossed |= p0[6] * p1[6] < 0.0 || (p0[5] - p1[5]).abs() > 1.0;
            }
            let cam = &ep.images["observation.images.primary"];
            assert_eq!((cam.height, cam.width, cam.frames()), (64, 64, n));
        }
    }
    assert!(
        crossed,
        "the UR5e's yaw crosses +-pi somewhere in the fixture"
    );

    // Without the entry's rate, the manifest's 10 fps disagrees with the dataset's 15.
    let bad = common::run_oxemix(&[
        "build",
        "--manifest",
        auge_mixture(dir.path(), None, &["ur5e"]).to_str().unwrap(),
        "--out",
        dir.path().join("bad").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("15 fps") && err.contains("fps = 15"),
        "{err}"
    );
    // The source robot (Panda, toto's own) has no rendering of its own in the dataset.
    let bad = common::run_oxemix(&[
        "build",
        "--manifest",
        auge_mixture(dir.path(), Some(15), &["panda"])
            .to_str()
            .unwrap(),
        "--out",
        dir.path().join("bad2").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success()
            && err.contains("oxe_auge_panda.toml:")
            && err.contains("observation.images.panda"),
        "{err}"
    );
}

/// Every OXE-AugE manifest fits the columns the AugE builder writes for its robot (its camera,
/// `observation.R.joints` of the robot's joint count + 1, `observation.R.ee_pose` [7]; joint
/// counts from the builder's ROBOT_JOINT_NUMBERS), and gets the width right.
#[test]
fn every_oxe_auge_manifest_fits_its_robots_columns() {
    use ingest::rlds::tfds::{Leaf, TensorEncoding, TfDtype, TfdsFeature};
    let tensor = |key: String, n: usize| Leaf {
        key,
        per_step: true,
        feature: TfdsFeature::Tensor {
            shape: vec![Some(n)],
            dtype: TfDtype::Float32,
            encoding: TensorEncoding::None,
        },
    };
    let robots = [
        ("panda", 7),
        ("ur5e", 6),
        ("widowX", 6),
        ("xarm7", 7),
        ("jaco", 6),
        ("kuka_iiwa", 7),
        ("kinova3", 7),
        ("sawyer", 7),
        ("google_robot", 7),
    ];
    for (robot, joints) in robots {
        let leaves = vec![
            Leaf {
                key: "task".into(),
                per_step: true,
                feature: TfdsFeature::Text,
            },
            Leaf {
                key: format!("observation.images.{robot}"),
                per_step: true,
                feature: TfdsFeature::Image {
                    shape: vec![Some(256), Some(256), Some(3)],
                    dtype: TfDtype::Uint8,
                    format: None,
                },
            },
            tensor(format!("observation.{robot}.joints"), joints + 1),
            tensor(format!("observation.{robot}.ee_pose"), 7),
        ];
        let path = repo().join(format!("manifests/oxe_auge_{}.toml", robot.to_lowercase()));
        let m = oxemix::manifest::SourceManifest::load(&path).unwrap();
        m.check_against(&leaves).unwrap_or_else(|e| panic!("{e}"));
        // A robot with one joint fewer than the manifest expects is caught.
        let mut short = leaves.clone();
        short[2] = tensor(format!("observation.{robot}.joints"), joints);
        assert!(m.check_against(&short).is_err(), "{robot}");
    }
}

/// `--rotation euler-difference`: every rotation a manifest derives from consecutive poses
/// becomes the per-angle difference of the poses' extrinsic x-y-z Euler angles, wrapped into
/// (-pi, pi], and the corpus says so. Checked on the AugE-shaped fixture, whose UR5e yaw crosses
/// +-pi (where a plain subtraction, VLAFlow's, jumps by 2 pi).
#[test]
fn the_euler_difference_build_takes_wrapped_angle_steps() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("corpus");
    oxemix::corpus::build::build(&oxemix::corpus::build::BuildOptions {
        strict: true,
        rotation: Some(oxemix::manifest::RotationDifference::EulerDifference),
        ..common::build_options(&auge_mixture(dir.path(), Some(15), &["ur5e"]), &out)
    })
    .unwrap();
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap()).unwrap();
    assert_eq!(manifest["rotation_difference"], "euler_difference");
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("tests/fixtures/auge_like.expected.json")).unwrap(),
    )
    .unwrap();
    let ds = LeRobotDataset::open(&out.join("toto_auge_ur5e")).unwrap();
    // Into (-pi, pi], worked out with atan2 rather than the mapper's remainder.
    let wrapped = |d: f64| d.sin().atan2(d.cos());
    let mut jumped = false;
    for (e, rec) in expected["episodes"].as_array().unwrap().iter().enumerate() {
        let ep = ds.read_episode(e).unwrap();
        let a = &ep.numeric["action"];
        let poses: Vec<Vec<f64>> = rec["robots"]["ur5e"]["ee_pose"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect()
            })
            .collect();
        for t in 0..poses.len() - 1 {
            let euler = |p: &[f64]| rpy_of([p[6], p[3], p[4], p[5]]);
            let (e0, e1) = (euler(&poses[t]), euler(&poses[t + 1]));
            for i in 0..3 {
                let got = a.values.get_f64(t * 14 + 10 + i);
                let want = wrapped(e1[i] - e0[i]);
                assert!(
                    (got - want).abs() < 1e-5,
                    "ep {e} step {t} angle {i}: {got} vs {want}"
                );
                jumped |= (e1[i] - e0[i]).abs() > std::f64::consts::PI;
            }
        }
    }
    assert!(
        jumped,
        "some step's plain difference jumps by 2 pi in the fixture"
    );
}

/// VLAFlow's RoboCOIN part of OXEMix: `manifests/oxemix.toml`'s `robocoin` mixture built over a
/// RoboCOIN_SUB laid out as VLAFlow's scripts/gen_robocoin_modality.py expects it (lerobot 0.3.3
/// wrote it: tests/fixtures/generate_robocoin_fixture.py). The Cobot Magic and Split ALOHA
/// actions come from the 26-wide `action` slices, Galaxea's poses from eef_sim_pose_action and
/// its grippers from the 14-wide `action` [12], [13]; storage_towel stays out; the cameras are
/// the RoboCOIN_SUB names (`cam_head_*`). Each value is worked out here from the values the
/// generator handed lerobot, rotations through quaternions.
///
/// The rotations are VLAFlow's per-angle Euler difference, wrapped into (-pi, pi], which
/// oxemix.toml's mixtures ask for; `--rotation relative` gives the relative rotation instead.
#[test]
fn robocoin_sub_builds_as_vlaflows_registry_reads_it() {
    use oxemix::manifest::RotationDifference;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    let fixtures = repo().join("tests/fixtures/robocoin_sub");
    copy_dir(&fixtures, &root.join("RoboCOIN_SUB"));
    for (rotation, dir_name) in [
        (None, "corpus"),
        (Some(RotationDifference::Relative), "corpus_relative"),
    ] {
        robocoin_sub_corpus(&root, &fixtures, &dir.path().join(dir_name), rotation);
    }
    refuses_a_galaxea_action_without_a_gripper(&root);
}

/// Wraps an angle into (-pi, pi].
fn wrapped(a: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let r = (a + pi).rem_euclid(2.0 * pi) - pi;
    if r <= -pi {
        r + 2.0 * pi
    } else {
        r
    }
}

fn robocoin_sub_corpus(
    root: &Path,
    fixtures: &Path,
    out: &Path,
    rotation: Option<oxemix::manifest::RotationDifference>,
) {
    let euler = rotation.is_none();
    let summary = oxemix::corpus::build::build(&oxemix::corpus::build::BuildOptions {
        select: Some("robocoin".into()),
        data_root: Some(root.to_path_buf()),
        strict: true,
        rotation,
        ..common::build_options(&repo().join("manifests/oxemix.toml"), out)
    })
    .unwrap_or_else(|e| panic!("{e}"));
    let names: Vec<&str> = summary.datasets.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "Agilex_Cobot_Magic_pour_water",
            "Galaxea_R1_Lite_wipe_table",
            "Agilex_Split_Aloha_make_tea"
        ]
    );
    // (pose column, its left and right offsets, the action column's gripper indices, cameras).
    type Layout = (
        &'static str,
        [usize; 2],
        [usize; 2],
        &'static [&'static str],
    );
    let agilex: Layout = (
        "action",
        [7, 20],
        [6, 19],
        &["primary", "wrist_left", "wrist_right"],
    );
    let galaxea: Layout = (
        "eef_sim_pose_action",
        [0, 6],
        [12, 13],
        &["primary", "secondary", "wrist_left", "wrist_right"],
    );
    for (name, (pose_key, pose_at, grip_at, cameras)) in [
        ("Agilex_Cobot_Magic_pour_water", agilex),
        ("Galaxea_R1_Lite_wipe_table", galaxea),
        ("Agilex_Split_Aloha_make_tea", agilex),
    ] {
        let want: Value = serde_json::from_str(
            &std::fs::read_to_string(fixtures.join(format!("{name}.expected.json"))).unwrap(),
        )
        .unwrap();
        let want = &want["episodes"][0];
        let action: Vec<Vec<f64>> = serde_json::from_value(want["action"].clone()).unwrap();
        let pose: Vec<Vec<f64>> = serde_json::from_value(want[pose_key].clone()).unwrap();
        let ds = LeRobotDataset::open(&out.join(name)).unwrap();
        let prov: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(name).join("meta/oxemix.json")).unwrap(),
        )
        .unwrap();
        for cam in cameras {
            let key = format!("observation.images.{cam}");
            assert!(ds.info.features.contains_key(&key), "{name}: {cam}");
            let from = prov["cameras"][&key].as_str().unwrap();
            assert!(
                from.contains(if cam.ends_with("ary") {
                    "cam_head_"
                } else {
                    "_wrist_rgb"
                }),
                "{name}: {cam} from {}",
                prov["cameras"][&key]
            );
        }
        let ep = ds.read_episode(0).unwrap();
        let n = want["length"].as_u64().unwrap() as usize;
        assert_eq!(ep.length, n);
        let (a, m) = (&ep.numeric["action"], &ep.numeric["mask.action"]);
        let at = |t: usize, slot: usize| a.values.get_f64(t * 14 + slot);
        let valid = |t: usize, slot: usize| m.values.get_f64(t * 14 + slot) == 1.0;
        for t in 0..n {
            for arm in 0..2 {
                let base = 7 * arm;
                assert!(valid(t, base + 6));
                let g = action[t][grip_at[arm]].clamp(0.0, 1.0);
                assert_eq!(at(t, base + 6), g, "{name} gripper {arm} t {t}");
                if t + 1 == n {
                    assert!((0..6).all(|k| !valid(t, base + k) && at(t, base + k) == 0.0));
                    continue;
                }
                let p = pose_at[arm];
                for k in 0..3 {
                    let d = pose[t + 1][p + k] - pose[t][p + k];
                    assert!(valid(t, base + k) && (at(t, base + k) - d).abs() < 1e-6);
                }
                let (a0, a1) = (&pose[t][p + 3..p + 6], &pose[t + 1][p + 3..p + 6]);
                let r = if euler {
                    [0, 1, 2].map(|k| wrapped(a1[k] - a0[k]))
                } else {
                    relative(a0, a1)
                };
                for k in 0..3 {
                    assert!(
                        valid(t, base + 3 + k) && (at(t, base + 3 + k) - r[k]).abs() < 1e-5,
                        "{name} rotation {arm}/{k} t {t} (euler {euler}): {} vs {}",
                        at(t, base + 3 + k),
                        r[k]
                    );
                }
            }
        }
    }
    let corpus: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap()).unwrap();
    let tags: Vec<&str> = corpus["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["embodiment"].as_str().unwrap())
        .collect();
    assert_eq!(
        tags,
        [
            "agilex_cobot_magic",
            "galaxea_r1_lite",
            "agilex_split_aloha"
        ]
    );

    assert_eq!(
        corpus["rotation_difference"],
        if euler {
            "euler_difference"
        } else {
            "relative"
        }
    );
}

/// A Galaxea dataset whose `action` names no gripper opening is refused before any work, naming
/// the manifest's line and the dataset.
fn refuses_a_galaxea_action_without_a_gripper(root: &Path) {
    let info_path = root.join("RoboCOIN_SUB/Galaxea_R1_Lite_wipe_table/meta/info.json");
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]["action"]["names"][12] = "left_gripper_position".into();
    std::fs::write(&info_path, info.to_string()).unwrap();
    let err = oxemix::corpus::plan::plan(
        &repo().join("manifests/oxemix.toml"),
        Some("robocoin"),
        Some(root),
        oxemix::corpus::Shard::WHOLE,
        None,
        false,
        &Default::default(),
    )
    .unwrap_err()
    .to_string();
    let manifest =
        std::fs::read_to_string(repo().join("manifests/robocoin_galaxea_r1_lite.toml")).unwrap();
    let line = manifest
        .lines()
        .position(|l| l.contains("action[left_gripper_open]"))
        .unwrap()
        + 1;
    assert!(
        err.contains(&format!("robocoin_galaxea_r1_lite.toml:{line}:"))
            && err.contains("no value named 'left_gripper_open'")
            && err.contains("Galaxea_R1_Lite_wipe_table"),
        "{err}"
    );
}

/// A LeRobot source's AV1 video is copied, not re-encoded: every output packet of every camera
/// and episode is byte for byte the source's (a v2.1 dataset with a file per episode, and a v3.0
/// one whose files hold several), the summary and `oxemix.json` count the copied episodes,
/// `info.json` declares the stream as the source's, and lerobot 0.6.1 loads the result. With
/// `reencode` every episode is encoded instead.
#[test]
fn lerobot_sources_video_is_copied_packet_for_packet() {
    let dir = tempfile::tempdir().unwrap();
    let robocoin = one_dataset_mixture(
        dir.path(),
        "robocoin_cobot_magic.toml",
        &repo().join("tests/fixtures/robocoin_like"),
    );
    let auge = auge_mixture(dir.path(), Some(15), &["ur5e"]);
    let mut roots = Vec::new();
    for (mixture, name) in [
        (&robocoin, "robocoin_cobot_magic"),
        (&auge, "toto_auge_ur5e"),
    ] {
        let out = dir.path().join(format!("copy-{name}"));
        let summary = build(mixture, None, &out, true);
        let d = &summary.datasets[0];
        assert_eq!((d.video.copied, d.video.encoded), (d.episodes, 0), "{name}");
        let corpus: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap())
                .unwrap();
        assert_eq!(corpus["datasets"][0]["video"]["copied"], d.episodes);
        let built = LeRobotDataset::open(&out.join(name)).unwrap();
        let prov: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(name).join("meta/oxemix.json")).unwrap(),
        )
        .unwrap();
        let source =
            LeRobotDataset::open(Path::new(prov["source"]["path"].as_str().unwrap())).unwrap();
        let fps = built.fps();
        let mut packets = 0;
        for f in built.features.iter().filter(|f| f.is_video()) {
            let from_key = prov["cameras"][&f.key].as_str().unwrap();
            let src_info = &source.info.features[from_key]["info"];
            let info = &built.info.features[&f.key]["info"];
            for k in ["video.codec", "video.pix_fmt", "video.g", "video.crf"] {
                assert_eq!(info[k], src_info[k], "{name} {} {k}", f.key);
            }
            for (i, rec) in built.episodes.iter().enumerate() {
                let span = &rec.videos[&f.key];
                let s = &source.episodes[i].videos[from_key];
                let at = |t: f64| (t * fps.as_f64()).round() as u64;
                let ours = video::packets_of(&span.path, fps, at(span.from_timestamp), rec.length)
                    .unwrap();
                let theirs =
                    video::packets_of(&s.path, fps, at(s.from_timestamp), rec.length).unwrap();
                assert_eq!(
                    ours.len() as u64,
                    rec.length,
                    "{name} {} episode {i}",
                    f.key
                );
                assert!(
                    ours[0].1,
                    "{name} {} episode {i} starts on a keyframe",
                    f.key
                );
                assert!(
                    ours == theirs,
                    "{name} {} episode {i}: packets differ",
                    f.key
                );
                packets += ours.len();
            }
        }
        assert!(packets > 0);
        let report = lerobot::validate::validate(&out.join(name));
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        roots.push(out.join(name));

        // `oxemix convert` takes the same path: every episode copied, the packets the source's.
        let converted = dir.path().join(format!("convert-{name}"));
        let c = oxemix::corpus::convert::convert(
            Path::new(prov["source"]["path"].as_str().unwrap()),
            &converted,
            lerobot::writer::WriterOptions::default(),
            None,
            false,
            false,
            |_, _| {},
        )
        .unwrap();
        assert_eq!((c.video.copied, c.video.encoded), (c.episodes, 0), "{name}");
        let conv = LeRobotDataset::open(&converted).unwrap();
        for (i, rec) in conv.episodes.iter().enumerate() {
            for (key, span) in &rec.videos {
                let s = &source.episodes[i].videos[key];
                let at = |t: f64| (t * fps.as_f64()).round() as u64;
                assert!(
                    video::packets_of(&span.path, fps, at(span.from_timestamp), rec.length)
                        .unwrap()
                        == video::packets_of(&s.path, fps, at(s.from_timestamp), rec.length)
                            .unwrap(),
                    "convert {name} {key} episode {i}"
                );
            }
        }
        // (The lerobot check reads action chunks; OXE-AugE has no action column.)
        if conv.features.iter().any(|f| f.key == "action") {
            roots.push(converted);
        }

        // --reencode: every episode encoded by oxemix's encoder.
        let again = dir.path().join(format!("reencode-{name}"));
        let summary = oxemix::corpus::build::build(&oxemix::corpus::build::BuildOptions {
            reencode: true,
            strict: true,
            ..common::build_options(mixture, &again)
        })
        .unwrap();
        let d = &summary.datasets[0];
        assert_eq!((d.video.copied, d.video.encoded), (0, d.episodes), "{name}");
    }
    // The copied datasets load in lerobot 0.6.1, every item.
    assert_lerobot_loads(dir.path(), &roots);
}

/// Re-encodes episode `episode`'s video of every camera of the v2.1 dataset `data` with the
/// ffmpeg command into H.264 with the extra `args`.
fn transcode_to_h264(data: &Path, episode: usize, args: &[&str]) {
    let videos = data.join("videos/chunk-000");
    for cam in std::fs::read_dir(&videos).unwrap() {
        let mp4 = cam
            .unwrap()
            .path()
            .join(format!("episode_{episode:06}.mp4"));
        let h264 = mp4.with_extension("h264.mp4");
        let out = std::process::Command::new("ffmpeg")
            .args(["-loglevel", "error", "-y", "-i"])
            .arg(&mp4)
            .args([
                "-c:v", "libx264", "-pix_fmt", "yuv420p", "-g", "2", "-bf", "0",
            ])
            .args(args)
            .arg(&h264)
            .output()
            .expect("the ffmpeg command (scripts/setup-system installs it)");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::rename(&h264, &mp4).unwrap();
    }
}

/// Builds the RoboCOIN-shaped `data`; returns the dataset's root and its video files per camera
/// and episode, after checking that the episodes listed in `copied` hold the source's packets.
fn build_and_compare(dir: &Path, data: &Path, copied: &[usize]) -> (PathBuf, Vec<Vec<PathBuf>>) {
    std::fs::create_dir_all(dir).unwrap();
    let mixture = one_dataset_mixture(dir, "robocoin_cobot_magic.toml", data);
    let out = dir.join("corpus");
    let summary = build(&mixture, None, &out, true);
    let d = &summary.datasets[0];
    assert_eq!(
        (d.episodes, d.video.copied, d.video.encoded),
        (3, copied.len() as u64, 3 - copied.len() as u64)
    );
    let root = out.join("robocoin_cobot_magic");
    let built = LeRobotDataset::open(&root).unwrap();
    let source = LeRobotDataset::open(data).unwrap();
    let prov: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/oxemix.json")).unwrap())
            .unwrap();
    let fps = built.fps();
    let mut files = Vec::new();
    for f in built.features.iter().filter(|f| f.is_video()) {
        assert_eq!(
            built.info.features[&f.key]["info"]["video.codec"],
            source.info.features[prov["cameras"][&f.key].as_str().unwrap()]["info"]["video.codec"]
        );
        files.push(
            built
                .episodes
                .iter()
                .map(|r| r.videos[&f.key].path.clone())
                .collect(),
        );
        for &i in copied {
            let span = &built.episodes[i].videos[&f.key];
            let from = (span.from_timestamp * fps.as_f64()).round() as u64;
            let n = built.episodes[i].length;
            let ours = video::packets_of(&span.path, fps, from, n).unwrap();
            let src_key = prov["cameras"][&f.key].as_str().unwrap();
            let s = &source.episodes[i].videos[src_key];
            let theirs = video::packets_of(&s.path, fps, 0, n).unwrap();
            assert!(ours == theirs, "{} episode {i}", f.key);
        }
    }
    assert!(lerobot::validate::validate(&root).problems.is_empty());
    assert_lerobot_loads(dir, std::slice::from_ref(&root));
    (root, files)
}

/// An episode whose video is not in the codec its dataset declares (episode 1 re-encoded to
/// H.264 by the ffmpeg command, in an AV1 dataset) is encoded in the dataset's codec, the others
/// copied byte for byte. In an H.264 dataset whose episode 1 has other codec parameters (another
/// profile), every episode is copied and that one's packets start a new video file, as do the
/// next episode's. lerobot 0.6.1 loads both.
#[test]
fn an_episode_that_cannot_be_copied_as_declared_is_encoded_and_other_streams_start_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("av1");
    copy_dir(&repo().join("tests/fixtures/robocoin_like"), &data);
    transcode_to_h264(&data, 1, &[]);
    build_and_compare(&dir.path().join("a"), &data, &[0, 2]);

    let data = dir.path().join("h264");
    copy_dir(&repo().join("tests/fixtures/robocoin_like"), &data);
    for e in [0, 2] {
        transcode_to_h264(&data, e, &["-profile:v", "high"]);
    }
    transcode_to_h264(&data, 1, &["-profile:v", "baseline"]);
    let info_path = data.join("meta/info.json");
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    for (_, f) in info["features"].as_object_mut().unwrap() {
        if f["dtype"] == "video" {
            f["info"]["video.codec"] = "h264".into();
        }
    }
    std::fs::write(&info_path, info.to_string()).unwrap();
    let (_, files) = build_and_compare(&dir.path().join("b"), &data, &[0, 1, 2]);
    for cam in &files {
        assert!(cam[0] != cam[1] && cam[1] != cam[2], "{cam:?}");
    }
}
