//! RLDS datasets written by tensorflow-datasets, mapped through the shipped manifests into the
//! 14-D action space, give what OpenVLA's transforms prescribe on the same values. Expected
//! values are worked out here from TFDS's own reading (tests/fixtures/rlds/*.expected.json),
//! independently of the mapper (rotations through quaternions rather than matrices).

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use ingest::rlds::tfds::TfdsFeature;
use lerobot::writer::WriterOptions;
use lerobot::LeRobotDataset;
use oxemix::manifest::SourceManifest;
use serde_json::Value;

fn root() -> PathBuf {
    Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../..")
}

fn expected(name: &str) -> Vec<Value> {
    let text =
        std::fs::read_to_string(root().join(format!("tests/fixtures/rlds/{name}.expected.json")))
            .unwrap();
    serde_json::from_str::<Value>(&text).unwrap()["episodes"]
        .as_array()
        .unwrap()
        .clone()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

/// Converts a fixture through a manifest and reads the result back as LeRobot episodes.
fn convert(fixture: &str, manifest: &str, dir: &Path) -> Vec<lerobot::Episode> {
    let out = dir.join(fixture);
    oxemix::corpus::convert::convert_rlds(
        &root().join("tests/fixtures/rlds").join(fixture),
        &root().join("manifests").join(manifest),
        &out,
        WriterOptions::default(),
        None,
        false,
        |_, _| {},
    )
    .unwrap();
    assert!(lerobot::validate::validate(&out).ok());
    let ds = LeRobotDataset::open(&out).unwrap();
    (0..ds.num_episodes())
        .map(|i| ds.read_episode(i).unwrap())
        .collect()
}

fn row(ep: &lerobot::Episode, key: &str, t: usize) -> Vec<f32> {
    ep.frame(t).f32s(key).unwrap().to_vec()
}

type Quat = [f64; 4]; // w, x, y, z

fn qmul(a: Quat, b: Quat) -> Quat {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Extrinsic x-y-z (roll, pitch, yaw) as a quaternion: q = qz(yaw) qy(pitch) qx(roll).
fn quat(r: f64, p: f64, y: f64) -> Quat {
    let h = |a: f64| ((a / 2.0).cos(), (a / 2.0).sin());
    let (cr, sr) = h(r);
    let (cp, sp) = h(p);
    let (cy, sy) = h(y);
    qmul(
        qmul([cy, 0.0, 0.0, sy], [cp, 0.0, sp, 0.0]),
        [cr, sr, 0.0, 0.0],
    )
}

fn quat_to_rpy(q: Quat) -> [f64; 3] {
    let [w, x, y, z] = q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

fn close(a: f32, b: f64, tol: f64, what: &str) {
    assert!((a as f64 - b).abs() <= tol, "{what}: {a} vs expected {b}");
}

#[test]
fn every_shipped_manifest_loads_and_the_fixture_ones_fit_their_features_json() {
    let mut names = Vec::new();
    for e in std::fs::read_dir(root().join("manifests")).unwrap() {
        let p = e.unwrap().path();
        let is_mixture = || {
            std::fs::read_to_string(&p)
                .unwrap()
                .lines()
                .any(|l| l.trim() == "[mixture]")
        };
        if p.extension().is_some_and(|x| x == "toml") && !is_mixture() {
            SourceManifest::load(&p).unwrap_or_else(|e| panic!("{e}"));
            names.push(p.file_stem().unwrap().to_string_lossy().to_string());
        }
    }
    for (fixture, manifest) in [
        ("bridge_like", "bridge_orig"),
        ("fractal_like", "fractal20220817_data"),
        ("droid_like", "droid"),
        (
            "austin_buds_like",
            "austin_buds_dataset_converted_externally_to_rlds",
        ),
        ("taco_like", "taco_play"),
    ] {
        assert!(names.contains(&manifest.to_string()));
        let ds = ingest::rlds::RldsDataset::open(&root().join("tests/fixtures/rlds").join(fixture))
            .unwrap();
        let m = SourceManifest::load(&root().join(format!("manifests/{manifest}.toml"))).unwrap();
        m.check_against(&ds.leaves).unwrap();
        assert!(ds
            .leaves
            .iter()
            .any(|l| matches!(l.feature, TfdsFeature::Image { .. })));
    }
}

#[test]
fn a_manifest_key_missing_from_features_json_is_named_with_its_line() {
    let ds =
        ingest::rlds::RldsDataset::open(&root().join("tests/fixtures/rlds/bridge_like")).unwrap();
    let text = std::fs::read_to_string(root().join("manifests/bridge_orig.toml"))
        .unwrap()
        .replace("image_1", "image_9");
    let m = SourceManifest::parse(Path::new("bridge_orig.toml"), &text).unwrap();
    let e = m.check_against(&ds.leaves).unwrap_err().to_string();
    let line = text.lines().position(|l| l.contains("image_9")).unwrap() + 1;
    assert_eq!(e, format!("bridge_orig.toml:{line}: key 'steps/observation/image_9' is not in the dataset's features.json"));
    let wide = std::fs::read_to_string(root().join("manifests/bridge_orig.toml"))
        .unwrap()
        .replace("state[0:3]", "state[0:4]");
    let m = SourceManifest::parse(Path::new("b.toml"), &wide).unwrap();
    assert!(m
        .check_against(&ds.leaves)
        .unwrap_err()
        .to_string()
        .contains("translation takes 3 values"));
}

/// Bridge as OpenVLA's `bridge_orig_dataset_transform` reads it: the first step of every
/// trajectory dropped, actions relabelled from the reached state (here with the manifest's own
/// relative rotation; the mixtures' Euler difference is checked in tests/mixtures.rs), the
/// commanded gripper binarised.
#[test]
fn bridge_actions_are_state_deltas_with_relative_rotations_and_binarised_gripper() {
    let dir = tempfile::tempdir().unwrap();
    let eps = convert("bridge_like", "bridge_orig.toml", dir.path());
    let exp = expected("bridge_like");
    assert_eq!(eps.len(), exp.len());
    for (e, (ep, x)) in eps.iter().zip(&exp).enumerate() {
        // Step s of the record is frame s - 1 of the episode.
        let state = &x["steps/observation/state"].as_array().unwrap()[1..];
        let act = &x["steps/action"].as_array().unwrap()[1..];
        let n = ep.length;
        assert_eq!(n, state.len(), "episode {e}: the first step is dropped");
        assert_eq!(
            ep.tasks,
            vec![x["steps/language_instruction"][0]
                .as_str()
                .unwrap()
                .to_string()]
        );
        // OpenVLA's binarize_gripper_actions over the kept steps: in between takes the next
        // definite state, a trailing run the last raw value.
        let mut grip: Vec<f64> = act.iter().map(|a| f(&a[6])).collect();
        let mut next = *grip.last().unwrap();
        for g in grip.iter_mut().rev() {
            if *g > 0.95 {
                *g = 1.0;
            } else if *g < 0.05 {
                *g = 0.0;
            } else {
                *g = next;
            }
            next = *g;
        }
        for t in 0..n {
            let a = row(ep, "action", t);
            let m = row(ep, "mask.action", t);
            let at = format!("episode {e} frame {t}");
            assert_eq!(&m[..7], &[0.0; 7], "{at}: left arm unused");
            assert_eq!(&a[..7], &[0.0; 7], "{at}");
            assert_eq!(a[13] as f64, grip[t] as f32 as f64, "{at}");
            assert_eq!(m[13], 1.0);
            if t + 1 == n {
                assert_eq!(&m[7..13], &[0.0; 6], "{at}: no next state, masked");
                assert_eq!(&a[7..13], &[0.0; 6], "{at}");
                continue;
            }
            assert_eq!(&m[7..13], &[1.0; 6], "{at}");
            for j in 0..3 {
                let d = f(&state[t + 1][j]) - f(&state[t][j]);
                assert_eq!(a[7 + j], d as f32, "{at} translation {j}");
            }
            let s = |k: usize, j: usize| f(&state[k][3 + j]);
            let qa = quat(s(t, 0), s(t, 1), s(t, 2));
            let qb = quat(s(t + 1, 0), s(t + 1, 1), s(t + 1, 2));
            let rel = quat_to_rpy(qmul([qa[0], -qa[1], -qa[2], -qa[3]], qb));
            for j in 0..3 {
                close(a[10 + j], rel[j], 1e-5, &format!("{at} rotation {j}"));
            }
        }
        let st = row(ep, "observation.state", 0);
        let want: Vec<f32> = state[0]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| f(v) as f32)
            .collect();
        assert_eq!(st, want, "episode {e}: the state of the record's step 1");
    }
}

#[test]
fn rt1_actions_are_world_vector_rotation_delta_and_absolute_gripper() {
    let dir = tempfile::tempdir().unwrap();
    let eps = convert("fractal_like", "fractal20220817_data.toml", dir.path());
    let exp = expected("fractal_like");
    for (e, (ep, x)) in eps.iter().zip(&exp).enumerate() {
        let wv = x["steps/action/world_vector"].as_array().unwrap();
        let rd = x["steps/action/rotation_delta"].as_array().unwrap();
        let gc = x["steps/action/gripper_closedness_action"]
            .as_array()
            .unwrap();
        // rel2abs by hand: -1 opens, +1 closes, 0 keeps; before the first command, the opposite.
        let cmds: Vec<f64> = gc.iter().map(|g| f(&g[0])).collect();
        let first_open = cmds
            .iter()
            .find(|&&c| c.abs() > 0.1)
            .map(|&c| c < 0.0)
            .unwrap_or(false);
        let mut open = !first_open;
        for (t, c) in cmds.iter().enumerate() {
            if *c < -0.1 {
                open = true;
            } else if *c > 0.1 {
                open = false;
            }
            let a = row(ep, "action", t);
            let at = format!("episode {e} step {t}");
            for j in 0..3 {
                assert_eq!(a[7 + j], f(&wv[t][j]) as f32, "{at}");
                assert_eq!(a[10 + j], f(&rd[t][j]) as f32, "{at}");
            }
            assert_eq!(a[13], if open { 1.0 } else { 0.0 }, "{at} gripper");
            assert_eq!(
                row(ep, "mask.action", t),
                [[0.0f32; 7], [1.0; 7]].concat(),
                "{at}"
            );
        }
        assert_eq!(
            ep.tasks[0],
            x["steps/observation/natural_language_instruction"][0]
                .as_str()
                .unwrap()
        );
        assert_eq!(row(ep, "observation.state", 0).len(), 8);
    }
}

/// DROID in physical units: each of the linear and angular parts of the normalised
/// cartesian_velocity scaled down to norm 1 where longer, times 0.075 m or 0.15 rad (DROID's IK
/// controller), the gripper 1 - gripper_position; an episode with an empty first instruction
/// takes language_instruction_2. The unitless manifest keeps the command as stored.
#[test]
fn droid_actions_are_the_ik_controllers_steps_and_inverted_gripper_position() {
    let dir = tempfile::tempdir().unwrap();
    let eps = convert("droid_like", "droid.toml", dir.path());
    let exp = expected("droid_like");
    for (e, (ep, x)) in eps.iter().zip(&exp).enumerate() {
        let v = x["steps/action_dict/cartesian_velocity"]
            .as_array()
            .unwrap();
        let g = x["steps/action_dict/gripper_position"].as_array().unwrap();
        for t in 0..ep.length {
            let a = row(ep, "action", t);
            for (part, max_step) in [(0..3, 0.075), (3..6, 0.15)] {
                let raw: Vec<f64> = part.clone().map(|j| f(&v[t][j])).collect();
                let norm = (raw[0] * raw[0] + raw[1] * raw[1] + raw[2] * raw[2]).sqrt();
                for (i, j) in part.enumerate() {
                    let want = raw[i] / norm.max(1.0) * max_step;
                    assert!(
                        (a[7 + j] as f64 - want).abs() < 1e-6,
                        "episode {e} step {t} slot {j}: {} vs {want}",
                        a[7 + j]
                    );
                }
            }
            // OpenVLA computes 1 - gripper_position in float32 on the stored float32 value.
            assert_eq!(
                a[13],
                (1.0 - f(&g[t][0]) as f32 as f64) as f32,
                "episode {e} step {t} gripper"
            );
        }
        assert_eq!(ep.images.len(), 3, "primary, secondary and wrist");
        let first = x["steps/language_instruction"][0].as_str().unwrap();
        let want = if first.is_empty() {
            x["steps/language_instruction_2"][0].as_str().unwrap()
        } else {
            first
        };
        assert!(!want.is_empty());
        assert_eq!(ep.task(0), want, "episode {e}");
    }
    assert!(
        exp.iter().any(|x| x["steps/language_instruction"][0] == ""),
        "the fixture has an episode without a first instruction"
    );
    let info = LeRobotDataset::open(&dir.path().join("droid_like")).unwrap();
    assert!(info
        .features
        .iter()
        .any(|f| f.key == "observation.images.wrist"));

    let dir = tempfile::tempdir().unwrap();
    let eps = convert("droid_like", "droid_unitless.toml", dir.path());
    for (e, (ep, x)) in eps.iter().zip(&exp).enumerate() {
        let v = x["steps/action_dict/cartesian_velocity"]
            .as_array()
            .unwrap();
        assert_eq!(v.len(), ep.length);
        for (t, vt) in v.iter().enumerate() {
            let a = row(ep, "action", t);
            for j in 0..6 {
                assert_eq!(a[7 + j], f(&vt[j]) as f32, "episode {e} step {t}");
            }
        }
    }
}

/// OpenVLA's austin_buds_dataset_transform: action[:6] as is, the gripper clipped to [0, 1] and
/// inverted (1 = open); the state as stored (24 wide), the step-level language.
#[test]
fn austin_buds_actions_invert_the_clipped_gripper() {
    let dir = tempfile::tempdir().unwrap();
    let eps = convert(
        "austin_buds_like",
        "austin_buds_dataset_converted_externally_to_rlds.toml",
        dir.path(),
    );
    let exp = expected("austin_buds_like");
    assert_eq!(eps.len(), exp.len());
    let mut grips = std::collections::BTreeSet::new();
    for (e, (ep, x)) in eps.iter().zip(&exp).enumerate() {
        let act = x["steps/action"].as_array().unwrap();
        for (t, a_src) in act.iter().enumerate() {
            let at = format!("episode {e} step {t}");
            let a = row(ep, "action", t);
            for j in 0..6 {
                assert_eq!(a[7 + j], f(&a_src[j]) as f32, "{at}");
            }
            let g = 1.0 - f(&a_src[6]).clamp(0.0, 1.0);
            assert_eq!(a[13], g as f32, "{at} gripper");
            grips.insert((g * 10.0).round() as i64);
            assert_eq!(
                row(ep, "mask.action", t),
                [[0.0f32; 7], [1.0; 7]].concat(),
                "{at}"
            );
            let state = row(ep, "observation.state", t);
            let want = x["steps/observation/state"][t].as_array().unwrap();
            assert_eq!(state.len(), 24);
            for (j, v) in want.iter().enumerate() {
                assert_eq!(state[j], f(v) as f32, "{at} state {j}");
            }
        }
        assert_eq!(
            ep.tasks[0],
            x["steps/language_instruction"][0].as_str().unwrap()
        );
        assert!(ep.images.contains_key("observation.images.wrist"));
    }
    assert!(
        grips.len() >= 3,
        "open, closed and in-between grippers: {grips:?}"
    );
}

/// OpenVLA's taco_play_dataset_transform, in metres and radians: the action is rel_actions_world
/// scaled back by CALVIN's documented step sizes, its gripper (-1 close,
/// +1 open) clipped to [0, 1]; robot_obs as the state; the observation-level language.
#[test]
fn taco_play_actions_are_rel_actions_world_with_a_clipped_gripper() {
    let dir = tempfile::tempdir().unwrap();
    let eps = convert("taco_like", "taco_play.toml", dir.path());
    let exp = expected("taco_like");
    assert_eq!(eps.len(), exp.len());
    for (e, (ep, x)) in eps.iter().zip(&exp).enumerate() {
        let rel = x["steps/action/rel_actions_world"].as_array().unwrap();
        for (t, r) in rel.iter().enumerate() {
            let at = format!("episode {e} step {t}");
            let a = row(ep, "action", t);
            // CALVIN's scale undone: 1 unit is 0.02 m of translation, 0.05 rad of rotation.
            for j in 0..6 {
                let unit = if j < 3 { 0.02 } else { 0.05 };
                assert_eq!(a[7 + j], (f(&r[j]) * unit) as f32, "{at}");
            }
            assert_eq!(a[13], f(&r[6]).clamp(0.0, 1.0) as f32, "{at} gripper");
            assert_eq!(row(ep, "observation.state", t).len(), 15);
        }
        assert_eq!(
            ep.tasks[0],
            x["steps/observation/natural_language_instruction"][0]
                .as_str()
                .unwrap()
        );
        let cams: Vec<&String> = ep.images.keys().collect();
        assert_eq!(
            cams,
            ["observation.images.primary", "observation.images.wrist"]
        );
    }
}
