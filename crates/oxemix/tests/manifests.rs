//! Every shipped manifest loads (source manifests and mixtures), and every RLDS source manifest
//! fits the recorded feature structure of its dataset (manifests/schemas/<name>.txt, as TFDS
//! prints it): keys exist, cameras are images, widths add up (3 + 3 + 1 per arm, names = state
//! width). The few RLDS datasets whose structure could not be recorded are named below; a new
//! RLDS manifest without a recorded schema fails this test.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use ingest::rlds::tfds::parse_feature_repr;
use lerobot::format::Info;
use oxemix::manifest::lerobot_source::{column_names, leaves_of, state_names};
use oxemix::manifest::SourceManifest;

/// RLDS datasets without a recorded feature structure, and what checks them instead.
const NOT_RECORDED: &[(&str, &str)] = &[
    // OpenVLA's re-export of Bridge V2, not in the TFDS catalog; its fixture
    // (tests/fixtures/rlds/bridge_like) is written by TFDS with the same keys and shapes and
    // rlds_mapping.rs maps it.
    ("bridge_orig", "tests/fixtures/rlds/bridge_like"),
];

#[test]
fn manifests_with_recorded_schemas_fit_them() {
    let dir = Path::new(
        &std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
    )
    .join("../../manifests");
    let mut checked = Vec::new();
    let mut rlds = Vec::new();
    let mut lerobot = Vec::new();
    let mut mixtures = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let text = std::fs::read_to_string(&p).unwrap();
        if text.lines().any(|l| l.trim() == "[mixture]") {
            // A mixture manifest: every mixture it names selects entries whose manifests load.
            let file =
                oxemix::manifest::mixture::MixtureFile::load(&p).unwrap_or_else(|e| panic!("{e}"));
            let mut names: Vec<Option<&str>> = vec![None];
            names.extend(file.mixture_names().into_iter().map(Some));
            for name in names {
                let sel = file.select(name).unwrap_or_else(|e| panic!("{e}"));
                assert!(!sel.entries.is_empty(), "{}: {name:?}", p.display());
            }
            mixtures += 1;
            continue;
        }
        let m = SourceManifest::load(&p).unwrap_or_else(|e| panic!("{e}"));
        if text.lines().any(|l| l.trim() == r#"source = "lerobot""#) {
            if let Some(name) = check_lerobot(&dir, &m) {
                lerobot.push(name);
            }
            continue;
        }
        if !text.lines().any(|l| l.trim() == r#"source = "rlds""#) {
            continue; // MCAP sources: checked against recordings made by the mcap writers
        }
        rlds.push(m.name.clone());
        let schema = dir.join("schemas").join(format!("{}.txt", m.name));
        if !schema.exists() {
            assert!(
                NOT_RECORDED.iter().any(|(n, _)| *n == m.name),
                "{}: no recorded feature structure in manifests/schemas/{}.txt",
                p.display(),
                m.name
            );
            continue;
        }
        let tree = parse_feature_repr(&std::fs::read_to_string(&schema).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", schema.display()));
        m.check_against(&tree.leaves())
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(!m.cameras.is_empty(), "{}: no camera", p.display());
        checked.push(m.name.clone());
    }
    assert!(
        mixtures >= 2,
        "manifests/sample.toml and manifests/oxemix.toml"
    );
    // Every RoboCOIN robot's manifest, against the info.json of one of its datasets.
    lerobot.sort();
    assert_eq!(
        lerobot,
        [
            "robocoin_agibot_g1",
            "robocoin_cobot_magic",
            "robocoin_galaxea_r1_lite",
            "robocoin_galbot_g1",
            "robocoin_leju_kuavo",
            "robocoin_split_aloha"
        ]
    );
    // DROID (physical and unitless), the OXE datasets of SPEC section 4, furniture_bench and
    // iamlab_cmu_pickup_insert.
    assert_eq!(rlds.len(), 28, "RLDS manifests: {rlds:?}");
    assert_eq!(
        checked.len(),
        rlds.len() - NOT_RECORDED.len(),
        "checked against a recorded schema: {checked:?}"
    );
}

/// Checks a LeRobot source manifest against its dataset's recorded info.json
/// (manifests/schemas/<name>.json) when there is one, returning its name; the observation.state
/// names a build would carry over are the dataset's own. OXE-AugE's manifests have no recorded
/// info.json (the cards could not be read whole) and are checked against each robot's columns in
/// lerobot_sources.rs.
fn check_lerobot(dir: &Path, m: &SourceManifest) -> Option<String> {
    let path = dir.join("schemas").join(format!("{}.json", m.name));
    if !path.exists() {
        assert!(
            m.name.starts_with("oxe_auge_"),
            "{}: no recorded info.json in manifests/schemas/{}.json",
            m.path.display(),
            m.name
        );
        return None;
    }
    let info: Info = serde_json::from_str(&std::fs::read_to_string(&path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let features = info.feature_list().unwrap();
    let fitted = m
        .fit(&leaves_of(&features), &column_names(&features))
        .unwrap_or_else(|e| panic!("{e}"));
    if m.name == "robocoin_galaxea_r1_lite" {
        // The Hub's 18-wide action has the openings at [14] and [15] (RoboCOIN_SUB's at [12], [13]).
        let g = |arm: usize| {
            fitted.arms[arm]
                .as_ref()
                .unwrap()
                .gripper
                .as_ref()
                .unwrap()
                .key()
                .start
        };
        assert_eq!((g(0), g(1)), (14, 15));
        assert_eq!(
            fitted.cameras[0].1.key,
            "observation.images.cam_high_left_rgb"
        );
    }
    assert_eq!(info.fps, 30.0, "{}", path.display());
    assert_eq!(m.fps, video::FrameRate::whole(30).unwrap());
    let state = features
        .iter()
        .find(|f| f.key == "observation.state")
        .unwrap();
    let names = state_names(&features, m).unwrap_or_else(|| panic!("{}: state names", m.name));
    assert_eq!(names.len(), state.shape[0]);
    assert_eq!(serde_json::json!(names), state.names, "{}", m.name);
    Some(m.name.clone())
}

/// The slot semantics `meta/oxemix.json` records come from the manifests: what a pose
/// operation implies, what `[action]` declares for values taken as stored, and the units.
#[test]
fn each_manifest_says_what_its_slots_hold() {
    use corpus::slots::{Frame, Quantity, StepKind, Unit};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../manifests");
    let load = |name: &str| SourceManifest::load(&dir.join(format!("{name}.toml"))).unwrap();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") && !p.ends_with("oxemix.toml") {
            if let Ok(m) = SourceManifest::load(&p) {
                let s = m.slot_semantics();
                assert_eq!(s.len(), 14, "{}", p.display());
                let names: Vec<&str> = s.iter().map(|s| s.name.as_str()).collect();
                assert_eq!(names, corpus::space::ACTION_NAMES, "{}", p.display());
            }
        }
    }

    // Single-arm, as stored, declared: fractal's base-frame displacements.
    let s = load("fractal20220817_data").slot_semantics();
    assert!(s[..7]
        .iter()
        .all(|s| s.quantity == Quantity::None && s.padded.is_none()));
    assert_eq!(s[7].quantity, Quantity::Translation);
    assert_eq!(s[7].unit, Some(Unit::Metre));
    assert_eq!(s[7].kind, Some(StepKind::Delta));
    assert_eq!(s[7].frame, Some(Frame::Base));
    assert_eq!(s[10].unit, Some(Unit::Radian));
    assert_eq!(s[10].representation.as_deref(), Some("as_stored"));
    assert_eq!(s[13].quantity, Quantity::Gripper);
    assert_eq!(s[13].kind, Some(StepKind::Absolute));
    assert_eq!(s[13].representation.as_deref(), Some("binary"));
    assert_eq!(s[13].convention.as_deref(), Some("1 = open, 0 = closed"));
    assert!(!s[7].absolute() && s[13].absolute());

    // Derived from poses: Bridge's relative rotation is in the end effector's frame.
    let s = load("bridge_orig").slot_semantics();
    assert_eq!(s[7].kind, Some(StepKind::Delta));
    assert_eq!(s[7].frame, Some(Frame::Unknown));
    assert_eq!(s[10].frame, Some(Frame::EndEffector));
    assert_eq!(s[10].representation.as_deref(), Some("relative_rotation"));

    // Unitless commands and absolute targets.
    let s = load("ucsd_kitchen_dataset_converted_externally_to_rlds").slot_semantics();
    assert_eq!(s[7].unit, Some(Unit::Unitless));
    assert_eq!(s[7].kind, Some(StepKind::Absolute));
    assert!(s[7].absolute());

    // A planar key fills x and y; z, the rotation and the gripper are OpenVLA's padding, recorded
    // as such only where the build writes it.
    let m = load("language_table");
    let s = m.slot_semantics();
    assert_eq!(s[8].quantity, Quantity::Translation);
    assert_eq!(s[9].quantity, Quantity::None);
    assert_eq!(s[9].padded, None);
    let s = m.with_padding_valid(true).slot_semantics();
    assert_eq!(s[9].padded, Some(0.0));
    assert_eq!(s[13].padded, Some(1.0));
    assert_eq!(s[12].quantity, Quantity::None);

    // Bimanual, in the base frame.
    let s = load("robocoin_cobot_magic").slot_semantics();
    assert!(s.iter().all(|s| s.filled()));
    assert_eq!(s[0].frame, Some(Frame::Base));
    assert_eq!(s[3].frame, Some(Frame::EndEffector));
}
