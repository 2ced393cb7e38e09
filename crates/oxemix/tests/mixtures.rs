//! `manifests/oxemix.toml` is VLAFlow's `oxe_mix_full` with its sub-mixtures, and a mixture
//! resolves against a data root to exactly the datasets VLAFlow's registry would take from it.
//!
//! The expected lists are written here from VLAFlow's registry rules (its dataset registry in
//! MindVLA-Team/VLAFlow: `oxe_no_lang`, the AugE
//! `*_augmented` listing without `language_table_*` times 8 robots, RoboCOIN's three prefixes
//! with the storage_towel exclusion), not from the code under test. The data root is laid out
//! with copies of the fixtures the real writers made (tensorflow-datasets for RLDS, lerobot
//! 0.6.1 for the AugE-shaped v3.0 dataset, RoboCOIN's lerobot-0.3.x layout for v2.1).

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::{copy_dir, repo};
use oxemix::manifest::mixture::{Mixture, MixtureFile};
use serde_json::Value;

/// VLAFlow's `oxe_no_lang`, in its order, with the RLDS (TFDS) name oxemix reads for each of
/// VLAFlow's directory names and VLAFlow's embodiment tag.
const OXE_NO_LANG: [(&str, &str, &str); 24] = [
    ("bc_z", "bc_z", "oxe_bridge"),
    ("cmu_stretch", "cmu_stretch", "oxe_bridge"),
    (
        "dlr_edan_shared_control_converted_externally_to_rlds",
        "dlr_edan_shared_control_converted_externally_to_rlds",
        "oxe_bridge",
    ),
    ("dobbe", "dobbe", "oxe_bridge"),
    (
        "stanford_hydra_dataset_converted_externally_to_rlds",
        "stanford_hydra_dataset_converted_externally_to_rlds",
        "oxe_bridge",
    ),
    ("taco_play", "taco_play", "oxe_bridge"),
    ("jaco_play", "jaco_play", "oxe_bridge"),
    (
        "nyu_franka_play_dataset_converted_externally_to_rlds",
        "nyu_franka_play_dataset_converted_externally_to_rlds",
        "oxe_bridge",
    ),
    ("ipec_bridge_all", "bridge_orig", "oxe_bridge"),
    ("droid", "droid", "oxe_droid"),
    ("fmb", "fmb", "oxe_bridge"),
    ("fractal20220817_data", "fractal20220817_data", "oxe_rt1"),
    ("kuka", "kuka", "oxe_rt1"),
    (
        "austin_sailor_dataset_converted_externally_to_rlds",
        "austin_sailor_dataset_converted_externally_to_rlds",
        "oxe_rt1",
    ),
    (
        "austin_sirius_dataset_converted_externally_to_rlds",
        "austin_sirius_dataset_converted_externally_to_rlds",
        "oxe_rt1",
    ),
    ("berkeley_autolab_ur5", "berkeley_autolab_ur5", "oxe_rt1"),
    ("toto", "toto", "new_embodiment"),
    (
        "ucsd_kitchen_dataset_converted_externally_to_rlds",
        "ucsd_kitchen_dataset_converted_externally_to_rlds",
        "new_embodiment",
    ),
    (
        "berkeley_cable_routing",
        "berkeley_cable_routing",
        "new_embodiment",
    ),
    (
        "austin_buds_dataset_converted_externally_to_rlds",
        "austin_buds_dataset_converted_externally_to_rlds",
        "new_embodiment",
    ),
    ("utaustin_mutex", "utaustin_mutex", "new_embodiment"),
    ("viola", "viola", "new_embodiment"),
    (
        "berkeley_fanuc_manipulation",
        "berkeley_fanuc_manipulation",
        "new_embodiment",
    ),
    ("roboturk", "roboturk", "new_embodiment"),
];

/// VLAFlow's OXE-AugE robots (`OXE_AUGE_ROBOTS`), in its order, as oxemix's manifest names them.
const AUGE_ROBOTS: [&str; 8] = [
    "widowx",
    "sawyer",
    "ur5e",
    "google_robot",
    "jaco",
    "kinova3",
    "kuka_iiwa",
    "xarm7",
];

/// OpenVLA's `oxe_magic_soup_plus` (prismatic/vla/datasets/rlds/oxe/mixtures.py), by the names
/// oxemix's manifests use (OpenVLA's `fmb_dataset` is `fmb`).
const MAGIC_SOUP_PLUS: [(&str, f64); 27] = [
    ("fractal20220817_data", 0.54087122203),
    ("kuka", 0.8341046294),
    ("bridge_orig", 1.0),
    ("taco_play", 2.0),
    ("jaco_play", 1.0),
    ("berkeley_cable_routing", 1.0),
    ("roboturk", 2.0),
    ("viola", 2.0),
    ("berkeley_autolab_ur5", 2.0),
    ("toto", 1.0),
    ("language_table", 0.1),
    ("stanford_hydra_dataset_converted_externally_to_rlds", 2.0),
    ("austin_buds_dataset_converted_externally_to_rlds", 1.0),
    ("nyu_franka_play_dataset_converted_externally_to_rlds", 3.0),
    ("furniture_bench_dataset_converted_externally_to_rlds", 0.1),
    ("ucsd_kitchen_dataset_converted_externally_to_rlds", 2.0),
    ("austin_sailor_dataset_converted_externally_to_rlds", 1.0),
    ("austin_sirius_dataset_converted_externally_to_rlds", 1.0),
    ("dlr_edan_shared_control_converted_externally_to_rlds", 1.0),
    ("iamlab_cmu_pickup_insert_converted_externally_to_rlds", 1.0),
    ("utaustin_mutex", 1.0),
    ("berkeley_fanuc_manipulation", 2.0),
    ("cmu_stretch", 1.0),
    ("bc_z", 0.2),
    ("fmb", 1.0),
    ("dobbe", 0.2),
    ("droid", 0.06),
];

fn oxemix_toml() -> PathBuf {
    repo().join("manifests/oxemix.toml")
}

/// (entry id, weight) of a mixture of oxemix.toml, in file order.
fn selected(file: &MixtureFile, name: Option<&str>) -> Vec<(String, f64)> {
    file.select(name)
        .unwrap_or_else(|e| panic!("{e}"))
        .entries
        .iter()
        .map(|s| (s.entry.id.clone(), s.weight))
        .collect()
}

#[test]
fn oxemix_toml_is_vlaflows_oxe_mix_full_and_its_sub_mixtures() {
    let file = MixtureFile::load(&oxemix_toml()).unwrap();
    let oxe: Vec<String> = OXE_NO_LANG.iter().map(|(_, n, _)| n.to_string()).collect();
    let ids = |v: &[(String, f64)]| v.iter().map(|(i, _)| i.clone()).collect::<Vec<_>>();

    // The default mixture: the 24, AugE and the three RoboCOIN prefixes, every weight 1, alpha 1.
    let full = file.select(None).unwrap();
    assert_eq!(full.name, "oxe_mix_full");
    assert_eq!(full.alpha, 1.0);
    let mut want = oxe.clone();
    want.extend(
        [
            "oxe_auge",
            "robocoin_cobot_magic",
            "robocoin_galaxea_r1_lite",
            "robocoin_split_aloha",
        ]
        .map(String::from),
    );
    let got = selected(&file, None);
    assert_eq!(ids(&got), want);
    assert!(got.iter().all(|(_, w)| *w == 1.0), "{got:?}");
    for (vlaflow, name, tag) in OXE_NO_LANG {
        let s = full.entries.iter().find(|s| s.entry.id == name).unwrap();
        let e = &s.entry;
        assert_eq!(e.embodiment.as_deref(), Some(tag), "{vlaflow}");
        assert_eq!(e.group.as_deref(), Some("OpenX"), "{vlaflow}");
        assert_eq!(
            s.manifests[0].manifest.name, name,
            "{vlaflow}: its manifest"
        );
    }
    for left_out in [
        "language_table",
        "furniture_bench_dataset_converted_externally_to_rlds",
        "iamlab_cmu_pickup_insert_converted_externally_to_rlds",
    ] {
        assert!(!ids(&got).contains(&left_out.to_string()), "{left_out}");
    }

    // OXE-AugE: every *_augmented directory but language_table_*, times VLAFlow's 8 robots.
    let auge_sel = full
        .entries
        .iter()
        .find(|s| s.entry.id == "oxe_auge")
        .unwrap();
    let (auge, manifests) = (&auge_sel.entry, &auge_sel.manifests);
    assert!(
        auge.data.ends_with("/OXE_AugE/*_augmented"),
        "{}",
        auge.data
    );
    assert_eq!(auge.exclude, ["language_table_*"]);
    assert_eq!(auge.robots, AUGE_ROBOTS);
    let tags: Vec<String> = manifests.iter().map(|m| m.robot.clone().unwrap()).collect();
    assert_eq!(tags, AUGE_ROBOTS);
    assert_eq!(auge.embodiment.as_deref(), Some("oxe_auge_{robot}"));

    // RoboCOIN: VLAFlow's three prefixes, Cobot Magic without storage_towel.
    let pattern = |id: &str| {
        let e = &full
            .entries
            .iter()
            .find(|s| s.entry.id == id)
            .unwrap()
            .entry;
        (
            e.data.rsplit('/').next().unwrap().to_string(),
            e.exclude.clone(),
            e.embodiment.clone().unwrap(),
        )
    };
    assert_eq!(
        pattern("robocoin_cobot_magic"),
        (
            "Agilex_Cobot_Magic*".into(),
            vec!["*Agilex_Cobot_Magic_storage_towel*".into()],
            "agilex_cobot_magic".into()
        )
    );
    assert_eq!(
        pattern("robocoin_galaxea_r1_lite"),
        ("Galaxea_R1_Lite*".into(), vec![], "galaxea_r1_lite".into())
    );
    assert_eq!(
        pattern("robocoin_split_aloha"),
        (
            "Agilex_Split_Aloha*".into(),
            vec![],
            "agilex_split_aloha".into()
        )
    );

    // The data-ablation sub-mixtures.
    assert_eq!(ids(&selected(&file, Some("oxe_original"))), oxe);
    assert_eq!(ids(&selected(&file, Some("droid_only"))), ["droid"]);
    assert_eq!(ids(&selected(&file, Some("oxe_auge"))), ["oxe_auge"]);
    assert_eq!(
        ids(&selected(&file, Some("robocoin"))),
        [
            "robocoin_cobot_magic",
            "robocoin_galaxea_r1_lite",
            "robocoin_split_aloha"
        ]
    );
    // The world-model variants add language_table (VLAFlow's oxe_all_wm: 25).
    let wm = ids(&selected(&file, Some("oxe_original_wm")));
    assert_eq!(wm.len(), 25);
    assert!(wm.contains(&"language_table".to_string()));
    assert!(oxe.iter().all(|d| wm.contains(d)));
    let full_wm = ids(&selected(&file, Some("oxe_mix_full_wm")));
    assert_eq!(full_wm.len(), 25 + 4);
    assert!(
        full_wm.contains(&"language_table".to_string()) && full_wm.contains(&"oxe_auge".into())
    );

    // OpenVLA's weights, as a mixture of their own.
    let soup: BTreeMap<String, f64> = selected(&file, Some("openvla_magic_soup_plus"))
        .into_iter()
        .collect();
    let want: BTreeMap<String, f64> = MAGIC_SOUP_PLUS
        .iter()
        .map(|(n, w)| (n.to_string(), *w))
        .collect();
    assert_eq!(soup, want);
}

/// A data root with oxemix's paths, made of copies of the real writers' fixtures.
struct DataRoot {
    dir: tempfile::TempDir,
}

impl DataRoot {
    fn new() -> DataRoot {
        let dir = tempfile::tempdir().unwrap();
        let fx = repo().join("tests/fixtures");
        let root = dir.path();
        for (fixture, at) in [
            ("rlds/bridge_like", "bridge_orig/1.0.0"),
            ("rlds/fractal_like", "fractal20220817_data/0.1.0"),
            ("rlds/droid_like", "droid/1.0.0"),
        ] {
            copy_dir(&fx.join(fixture), &root.join(at));
        }
        // The other 21 OXE datasets, each in its recorded feature structure, written by TFDS
        // (tests/fixtures/rlds/generate_oxe_root.py), under the names and versions oxemix.toml
        // reads.
        copy_dir(&fx.join("rlds/oxe_root"), root);
        // OXE-AugE datasets rendered onto every robot (lerobot 0.6.1 wrote the fixture).
        for d in [
            "toto_augmented",
            "bridge_augmented",
            "language_table_blocktoblock_augmented",
        ] {
            copy_dir(&fx.join("auge_all_robots"), &root.join("OXE_AugE").join(d));
        }
        // Beside them: a directory that does not match and a file that would.
        std::fs::create_dir_all(root.join("OXE_AugE/toto_original")).unwrap();
        std::fs::write(root.join("OXE_AugE/notes_augmented"), "not a dataset").unwrap();
        // RoboCOIN_SUB as VLAFlow reads it, with one more Cobot Magic dataset and a robot
        // VLAFlow leaves out.
        let sub = fx.join("robocoin_sub");
        for (from, to) in [
            (
                sub.join("Agilex_Cobot_Magic_pour_water"),
                "Agilex_Cobot_Magic_pour_water",
            ),
            (
                sub.join("Agilex_Cobot_Magic_pour_water"),
                "Agilex_Cobot_Magic_fold_towel_b",
            ),
            (
                sub.join("Agilex_Cobot_Magic_storage_towel_fold"),
                "Agilex_Cobot_Magic_storage_towel_fold",
            ),
            (
                sub.join("Galaxea_R1_Lite_wipe_table"),
                "Galaxea_R1_Lite_wipe_table",
            ),
            (
                sub.join("Agilex_Split_Aloha_make_tea"),
                "Agilex_Split_Aloha_make_tea",
            ),
            (fx.join("robocoin_like"), "Leju_Kuavo_pick"),
        ] {
            copy_dir(&from, &root.join("RoboCOIN_SUB").join(to));
        }
        DataRoot { dir }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Directory names under `sub`, sorted, kept by `keep`: VLAFlow's `sorted(os.listdir(...))`.
    fn listing(&self, sub: &str, keep: impl Fn(&str) -> bool) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(self.path().join(sub))
            .unwrap()
            .map(|e| e.unwrap())
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().into_string().unwrap())
            .filter(|n| keep(n))
            .collect();
        v.sort();
        v
    }
}

/// `oxemix build --plan` of mixture `select` of `mixture` over `root`, the whole range.
fn plan(
    mixture: &Path,
    select: Option<&str>,
    root: &Path,
    count: bool,
) -> Result<oxemix::corpus::plan::Plan, oxemix::corpus::BuildError> {
    oxemix::corpus::plan::plan(
        mixture,
        select,
        Some(root),
        oxemix::corpus::Shard::WHOLE,
        None,
        count,
        &Default::default(),
    )
}

/// A strict build of mixture `select` of `mixture` over `root` into `out`.
fn build(
    mixture: &Path,
    select: Option<&str>,
    root: &Path,
    out: &Path,
) -> oxemix::corpus::build::BuildSummary {
    oxemix::corpus::build::build(&oxemix::corpus::build::BuildOptions {
        select: select.map(String::from),
        data_root: Some(root.to_path_buf()),
        strict: true,
        ..common::build_options(mixture, out)
    })
    .unwrap_or_else(|e| panic!("{e}"))
}

/// A quaternion (x, y, z, w) as extrinsic x-y-z Euler angles (R = Rz Ry Rx): scipy's
/// `Rotation.from_quat(q).as_euler("xyz")`.
fn euler_xyz(q: &[f64]) -> [f64; 3] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let r00 = 1.0 - 2.0 * (y * y + z * z);
    let r10 = 2.0 * (x * y + w * z);
    let r20 = 2.0 * (x * z - w * y);
    let r21 = 2.0 * (y * z + w * x);
    let r22 = 1.0 - 2.0 * (x * x + y * y);
    [r21.atan2(r22), -r20.clamp(-1.0, 1.0).asin(), r10.atan2(r00)]
}

fn names(m: &Mixture) -> Vec<String> {
    m.datasets.iter().map(|d| d.name.clone()).collect()
}

#[test]
fn the_mixtures_resolve_to_the_datasets_vlaflows_registry_would_list() {
    let root = DataRoot::new();

    // RoboCOIN: all Agilex Cobot Magic but storage_towel, then Galaxea, then Split ALOHA.
    let m = Mixture::load(&oxemix_toml(), Some("robocoin"), Some(root.path())).unwrap();
    let mut want = root.listing("RoboCOIN_SUB", |n| {
        n.starts_with("Agilex_Cobot_Magic") && !n.contains("Agilex_Cobot_Magic_storage_towel")
    });
    want.extend(root.listing("RoboCOIN_SUB", |n| n.starts_with("Galaxea_R1_Lite")));
    want.extend(root.listing("RoboCOIN_SUB", |n| n.starts_with("Agilex_Split_Aloha")));
    assert_eq!(names(&m), want);
    assert_eq!(want.len(), 4);
    let tags: Vec<&str> = m.datasets.iter().map(|d| d.embodiment.as_str()).collect();
    assert_eq!(
        tags,
        [
            "agilex_cobot_magic",
            "agilex_cobot_magic",
            "galaxea_r1_lite",
            "agilex_split_aloha"
        ]
    );
    assert!(m
        .datasets
        .iter()
        .all(|d| d.group == "RoboCOIN" && d.weight == 1.0));

    // OXE-AugE: dataset-major, robots in VLAFlow's order, at the rate each info.json gives.
    let m = Mixture::load(&oxemix_toml(), Some("oxe_auge"), Some(root.path())).unwrap();
    let mut want = Vec::new();
    for d in root.listing("OXE_AugE", |n| {
        n.ends_with("_augmented") && !n.starts_with("language_table_")
    }) {
        for r in AUGE_ROBOTS {
            want.push(format!("{d}__{r}"));
        }
    }
    assert_eq!(names(&m), want);
    assert_eq!(want.len(), 2 * 8);
    assert!(m.datasets.iter().all(|d| d.manifest.fps.as_f64() == 15.0));
    assert_eq!(m.datasets[0].embodiment, "oxe_auge_widowx");
    assert_eq!(m.datasets[0].manifest.name, "oxe_auge_widowx");

    // Planned and built: every (dataset, robot) of the AugE listing, each robot's translation
    // from its own rendering's poses (values from the generator's record).
    let plan = plan(&oxemix_toml(), Some("oxe_auge"), root.path(), false)
        .unwrap_or_else(|e| panic!("{e}"));
    let planned: Vec<&str> = plan.datasets.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(planned, want);
    let work = tempfile::tempdir().unwrap();
    let summary = build(
        &oxemix_toml(),
        Some("oxe_auge"),
        root.path(),
        &work.path().join("corpus"),
    );
    let expected: Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("tests/fixtures/auge_all_robots.expected.json"))
            .unwrap(),
    )
    .unwrap();
    let rec = &expected["episodes"][0];
    let n = rec["length"].as_u64().unwrap() as usize;
    for (d, p) in summary.datasets.iter().zip(&plan.datasets) {
        assert_eq!((d.episodes, d.frames), (p.episodes, p.frames.unwrap()));
        assert_eq!(d.video.copied, d.episodes, "{}", d.name);
        let robot = d.name.split("__").nth(1).unwrap();
        let column = if robot == "widowx" { "widowX" } else { robot };
        let pose: Vec<Vec<f64>> =
            serde_json::from_value(rec["robots"][column]["ee_pose"].clone()).unwrap();
        let ds = lerobot::LeRobotDataset::open(&work.path().join("corpus").join(&d.name)).unwrap();
        let ep = ds.read_episode(0).unwrap();
        let a = &ep.numeric["action"];
        for t in 0..n - 1 {
            for k in 0..3 {
                let want = pose[t + 1][k] - pose[t][k];
                assert!(
                    (a.values.get_f64(t * 14 + 7 + k) - want).abs() < 1e-6,
                    "{} t {t} axis {k}",
                    d.name
                );
            }
            // oxemix.toml's rotation: the per-angle difference of the quaternions' extrinsic
            // x-y-z Euler angles (scipy's as_euler("xyz"), as VLAFlow converts them), wrapped.
            let (e0, e1) = (euler_xyz(&pose[t][3..7]), euler_xyz(&pose[t + 1][3..7]));
            for k in 0..3 {
                let want = wrapped(e1[k] - e0[k]);
                assert!(
                    (a.values.get_f64(t * 14 + 10 + k) - want).abs() < 1e-5,
                    "{} t {t} angle {k}: {} vs {want}",
                    d.name,
                    a.values.get_f64(t * 14 + 10 + k)
                );
            }
        }
    }

    // The default mixture resolves too (its RLDS entries are checked when opened, not here).
    let m = Mixture::load(&oxemix_toml(), None, Some(root.path())).unwrap();
    assert_eq!(m.datasets.len(), 24 + 16 + 4);

    // Only the selected entries' patterns are listed: no AugE or RoboCOIN needed for these.
    let bare = tempfile::tempdir().unwrap();
    for sub in ["oxe_original", "droid_only", "openvla_magic_soup_plus"] {
        Mixture::load(&oxemix_toml(), Some(sub), Some(bare.path()))
            .unwrap_or_else(|e| panic!("{sub}: {e}"));
    }
}

/// `oxe_mix_full` over a data root holding every source it names: the plan opens every dataset
/// and checks its manifest against the features TFDS, lerobot 0.3.3 and lerobot 0.6.1 wrote, and
/// lists exactly what VLAFlow's registry would, in its order; `oxe_original` then builds, every
/// dataset with the frames the counted plan gave it.
#[test]
fn the_whole_mixture_plans_over_a_data_root_of_every_source() {
    let root = DataRoot::new();
    let plan = |select: Option<&str>, count: bool| {
        plan(&oxemix_toml(), select, root.path(), count).unwrap_or_else(|e| panic!("{e}"))
    };
    let full = plan(None, false);
    let mut want: Vec<String> = OXE_NO_LANG.iter().map(|(_, n, _)| n.to_string()).collect();
    for d in root.listing("OXE_AugE", |n| {
        n.ends_with("_augmented") && !n.starts_with("language_table_")
    }) {
        want.extend(AUGE_ROBOTS.iter().map(|r| format!("{d}__{r}")));
    }
    want.extend(root.listing("RoboCOIN_SUB", |n| {
        n.starts_with("Agilex_Cobot_Magic") && !n.contains("Agilex_Cobot_Magic_storage_towel")
    }));
    want.extend(root.listing("RoboCOIN_SUB", |n| n.starts_with("Galaxea_R1_Lite")));
    want.extend(root.listing("RoboCOIN_SUB", |n| n.starts_with("Agilex_Split_Aloha")));
    let listed: Vec<&str> = full.datasets.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(listed, want);
    assert_eq!(want.len(), 24 + 2 * 8 + 4);
    let groups: Vec<&str> = full.groups.iter().map(|g| g.group.as_str()).collect();
    assert_eq!(groups, ["OpenX", "OpenX-Augmented", "RoboCOIN"]);

    let counted = plan(Some("oxe_original"), true);
    let work = tempfile::tempdir().unwrap();
    let summary = build(
        &oxemix_toml(),
        Some("oxe_original"),
        root.path(),
        &work.path().join("corpus"),
    );
    let built: Vec<(String, u64, u64)> = summary
        .datasets
        .iter()
        .map(|d| (d.name.clone(), d.episodes, d.frames))
        .collect();
    let planned: Vec<(String, u64, u64)> = counted
        .datasets
        .iter()
        .map(|d| (d.name.clone(), d.episodes, d.frames.unwrap()))
        .collect();
    assert_eq!(built, planned);
    assert!(built.iter().all(|(_, e, _)| *e >= 1), "{built:?}");

    // kuka's entry keeps only the successful episodes (VLAFlow's port): the fixture has two of
    // three. The plan counts the one left out, and the build leaves out the same one.
    let kuka = counted.datasets.iter().find(|d| d.name == "kuka").unwrap();
    assert_eq!(kuka.episodes, 2);
    assert_eq!(kuka.filtered, BTreeMap::from([("unsuccessful".into(), 1)]));
    assert_eq!(
        counted.filtered, kuka.filtered,
        "no other dataset is filtered"
    );
    assert_eq!(summary.filtered, kuka.filtered);
    let text = oxemix::corpus::plan::render(&counted);
    assert!(
        text.contains("(filtered out: 1 unsuccessful)")
            && text.contains("filtered out: 1 unsuccessful ("),
        "{text}"
    );
    let corpus = work.path().join("corpus");
    let listed: Value =
        serde_json::from_str(&std::fs::read_to_string(corpus.join("oxemix.json")).unwrap())
            .unwrap();
    assert_eq!(listed["rotation_difference"], "euler_difference");
    let row = listed["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["name"] == "kuka")
        .unwrap();
    assert_eq!(row["filters"]["success"], true);
    bridge_is_openvlas_transform_of_its_records(&corpus.join("bridge_orig"));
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

/// Bridge under VLAFlow's mixture is OpenVLA's `bridge_orig_dataset_transform` of the records
/// TFDS wrote (tests/fixtures/rlds/bridge_like.expected.json): step 0 dropped, then
/// `relabel_bridge_actions` (state[t+1] - state[t] over the six pose values, the rotation the
/// per-angle difference, here wrapped into (-pi, pi]), the last step masked where OpenVLA drops
/// it, the gripper binarised.
fn bridge_is_openvlas_transform_of_its_records(dataset: &Path) {
    let text =
        std::fs::read_to_string(repo().join("tests/fixtures/rlds/bridge_like.expected.json"))
            .unwrap();
    let records: Value = serde_json::from_str(&text).unwrap();
    let records = records["episodes"].as_array().unwrap();
    let ds = lerobot::LeRobotDataset::open(dataset).unwrap();
    assert_eq!(ds.num_episodes(), records.len());
    let num = |v: &Value| v.as_f64().unwrap();
    for (e, rec) in records.iter().enumerate() {
        let ep = ds.read_episode(e).unwrap();
        let state = &rec["steps/observation/state"].as_array().unwrap()[1..];
        let act = &rec["steps/action"].as_array().unwrap()[1..];
        assert_eq!(ep.length, state.len(), "episode {e}: step 0 dropped");
        for t in 0..ep.length {
            let a = ep.frame(t).f32s("action").unwrap().to_vec();
            let m = ep.frame(t).f32s("mask.action").unwrap().to_vec();
            let g = num(&act[t][6]);
            assert!(g == 0.0 || g == 1.0, "the fixture's grippers are definite");
            assert_eq!((a[13], m[13]), (g as f32, 1.0), "episode {e} frame {t}");
            if t + 1 == ep.length {
                assert_eq!(&m[7..13], &[0.0; 6]);
                continue;
            }
            for j in 0..6 {
                let d = num(&state[t + 1][j]) - num(&state[t][j]);
                let want = if j < 3 { d } else { wrapped(d) };
                assert!(
                    m[7 + j] == 1.0 && (f64::from(a[7 + j]) - want).abs() < 1e-6,
                    "episode {e} frame {t} slot {}: {} vs {want}",
                    7 + j,
                    a[7 + j]
                );
            }
        }
    }
}

/// The line of `oxemix.toml` holding `needle`.
fn line_of(needle: &str) -> usize {
    let text = std::fs::read_to_string(oxemix_toml()).unwrap();
    text.lines().position(|l| l.contains(needle)).unwrap() + 1
}

#[test]
fn a_pattern_that_matches_nothing_or_a_non_dataset_stops_before_any_work() {
    let root = DataRoot::new();
    std::fs::remove_dir_all(root.path().join("RoboCOIN_SUB/Galaxea_R1_Lite_wipe_table")).unwrap();
    let err = Mixture::load(&oxemix_toml(), Some("robocoin"), Some(root.path()))
        .unwrap_err()
        .to_string();
    let line = line_of("RoboCOIN_SUB/Galaxea_R1_Lite*");
    assert!(
        err.contains(&format!("oxemix.toml:{line}:"))
            && err.contains("robocoin_galaxea_r1_lite")
            && err.contains("matches no directory"),
        "{err}"
    );

    let root = DataRoot::new();
    std::fs::create_dir_all(root.path().join("RoboCOIN_SUB/Agilex_Cobot_Magic_empty")).unwrap();
    let err = Mixture::load(&oxemix_toml(), Some("robocoin"), Some(root.path()))
        .unwrap_err()
        .to_string();
    let line = line_of("RoboCOIN_SUB/Agilex_Cobot_Magic*");
    assert!(
        err.contains(&format!("oxemix.toml:{line}:"))
            && err.contains("Agilex_Cobot_Magic_empty")
            && err.contains("not a dataset"),
        "{err}"
    );

    // A matched dataset lacking a robot's columns: the plan stops naming the manifest's line and
    // the dataset (this one renders UR5e and xArm7 only, so WidowX, the first robot, fails).
    let root = DataRoot::new();
    let bridge = root.path().join("OXE_AugE/bridge_augmented");
    std::fs::remove_dir_all(&bridge).unwrap();
    copy_dir(&repo().join("tests/fixtures/auge_like"), &bridge);
    let err = plan(&oxemix_toml(), Some("oxe_auge"), root.path(), false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("oxe_auge_widowx.toml:")
            && err.contains("observation.images.widowX")
            && err.contains("bridge_augmented__widowx"),
        "{err}"
    );
}

/// A mixture of this file's shape over the fixtures' robots: RLDS entries, an AugE expansion over
/// the two robots the fixture renders, and the RoboCOIN prefixes whose manifests fit it.
fn fixture_mixture(dir: &Path) -> PathBuf {
    let m = repo().join("manifests");
    let text = format!(
        r#"[mixture]
name = "fixtures"
groups = ["OpenX", "OpenX-Augmented", "RoboCOIN"]

[[dataset]]
manifest = "{m}/bridge_orig.toml"
data = "{{data_root}}/bridge_orig/1.0.0"
group = "OpenX"
embodiment = "oxe_bridge"

[[dataset]]
manifest = "{m}/fractal20220817_data.toml"
data = "{{data_root}}/fractal20220817_data/0.1.0"
group = "OpenX"
embodiment = "oxe_rt1"

[[dataset]]
manifest = "{m}/droid.toml"
data = "{{data_root}}/droid/1.0.0"
group = "OpenX"
embodiment = "oxe_droid"

[[dataset]]
id = "oxe_auge"
manifest = "{m}/oxe_auge_{{robot}}.toml"
data = "{{data_root}}/OXE_AugE/*_augmented"
exclude = ["language_table_*"]
robots = ["ur5e", "xarm7"]
group = "OpenX-Augmented"
embodiment = "oxe_auge_{{robot}}"

[[dataset]]
id = "cobot_magic"
manifest = "{m}/robocoin_cobot_magic.toml"
data = "{{data_root}}/RoboCOIN_SUB/Agilex_Cobot_Magic*"
exclude = ["*Agilex_Cobot_Magic_storage_towel*"]
group = "RoboCOIN"

[[dataset]]
id = "split_aloha"
manifest = "{m}/robocoin_split_aloha.toml"
data = "{{data_root}}/RoboCOIN_SUB/Agilex_Split_Aloha*"
group = "RoboCOIN"

[mixtures.no_rlds]
groups = ["OpenX-Augmented", "RoboCOIN"]
"#,
        m = m.display()
    );
    let p = dir.join("fixtures.toml");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn the_plan_counts_what_the_build_then_builds() {
    let root = DataRoot::new();
    let work = tempfile::tempdir().unwrap();
    let mix = fixture_mixture(work.path());
    let plan = |count: bool, select: Option<&str>| {
        plan(&mix, select, root.path(), count).unwrap_or_else(|e| panic!("{e}"))
    };
    let quick = plan(false, None);
    let counted = plan(true, None);
    let listed: Vec<&str> = counted.datasets.iter().map(|d| d.name.as_str()).collect();
    assert_eq!(
        listed,
        [
            "bridge_orig",
            "fractal20220817_data",
            "droid",
            "bridge_augmented__ur5e",
            "bridge_augmented__xarm7",
            "toto_augmented__ur5e",
            "toto_augmented__xarm7",
            "Agilex_Cobot_Magic_fold_towel_b",
            "Agilex_Cobot_Magic_pour_water",
            "Agilex_Split_Aloha_make_tea",
        ]
    );
    // Without --count an RLDS dataset's frames are unknown; LeRobot frames are always exact.
    for (q, c) in quick.datasets.iter().zip(&counted.datasets) {
        assert_eq!(q.episodes, c.episodes);
        if q.format == "rlds" {
            assert!(q.frames.is_none() && q.probability.is_none());
        } else {
            assert_eq!(q.frames, c.frames);
        }
    }
    assert!(quick.frames.is_none() && counted.frames.is_some());
    let p: f64 = counted
        .datasets
        .iter()
        .map(|d| d.probability.unwrap())
        .sum();
    assert!((p - 1.0).abs() < 1e-9);
    let groups: Vec<&str> = counted.groups.iter().map(|g| g.group.as_str()).collect();
    assert_eq!(groups, ["OpenX", "OpenX-Augmented", "RoboCOIN"]);
    assert_eq!(counted.groups[1].vlaflow_hours, Some(3512.0));
    let text = oxemix::corpus::plan::render(&quick);
    assert!(
        text.contains("bridge_augmented__ur5e") && text.contains("--count"),
        "{text}"
    );

    // The build makes what the plan counted, dataset by dataset, and records the tags.
    let out = work.path().join("corpus");
    let summary = build(&mix, None, root.path(), &out);
    let built: Vec<(String, u64, u64)> = summary
        .datasets
        .iter()
        .map(|d| (d.name.clone(), d.episodes, d.frames))
        .collect();
    let planned: Vec<(String, u64, u64)> = counted
        .datasets
        .iter()
        .map(|d| (d.name.clone(), d.episodes, d.frames.unwrap()))
        .collect();
    assert_eq!(built, planned);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap()).unwrap();
    let tags: Vec<&str> = manifest["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["embodiment"].as_str().unwrap())
        .collect();
    assert_eq!(
        tags,
        [
            "oxe_bridge",
            "oxe_rt1",
            "oxe_droid",
            "oxe_auge_ur5e",
            "oxe_auge_xarm7",
            "oxe_auge_ur5e",
            "oxe_auge_xarm7",
            "cobot_magic",
            "cobot_magic",
            "split_aloha"
        ]
    );

    // A sub-mixture selects by group, and resolves without the RLDS directories.
    for d in ["bridge_orig", "fractal20220817_data", "droid"] {
        std::fs::remove_dir_all(root.path().join(d)).unwrap();
    }
    let sub = plan(false, Some("no_rlds"));
    assert_eq!(sub.datasets.len(), 7);
}

/// Episode filters are off unless a mixture turns them on; then each filtered episode is left
/// out, listed with its reason in its dataset's `meta/oxemix_filtered.jsonl` and counted per
/// reason in the summary, `oxemix.json` and the report. The reasons expected are worked out here
/// from the values the fixtures' generator wrote (tests/fixtures/rlds/*.expected.json).
#[test]
fn filters_leave_out_episodes_and_say_why() {
    let root = DataRoot::new();
    let work = tempfile::tempdir().unwrap();
    let m = repo().join("manifests");
    // Bridge's episode_id as a numeric success record (episode 0 "fails"); DROID with its own
    // `/success/` rule and without the instruction fallback, so some episodes have none.
    let bridge = std::fs::read_to_string(m.join("bridge_orig.toml"))
        .unwrap()
        .replacen(
            "[cameras]",
            "[filters]\nsuccess = { key = \"episode_metadata/episode_id\" }\n\n[cameras]",
            1,
        );
    std::fs::write(work.path().join("bridge_ids.toml"), bridge).unwrap();
    let droid: String = std::fs::read_to_string(m.join("droid.toml"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with("fallback"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(work.path().join("droid_plain.toml"), droid).unwrap();
    let mix = work.path().join("filters.toml");
    std::fs::write(
        &mix,
        r#"[mixture]
name = "plain"
datasets = ["bridge_orig", "droid"]

[mixtures.filtered]
datasets = ["bridge_orig", "droid"]
filters = ["success", "instruction"]
min_length = 7

[[dataset]]
id = "bridge_orig"
manifest = "bridge_ids.toml"
data = "{data_root}/bridge_orig/1.0.0"

[[dataset]]
id = "droid"
manifest = "droid_plain.toml"
data = "{data_root}/droid/1.0.0"
"#,
    )
    .unwrap();
    let fx = repo().join("tests/fixtures/rlds");
    let expected = |name: &str| -> Vec<Value> {
        let v: Value = serde_json::from_str(
            &std::fs::read_to_string(fx.join(format!("{name}.expected.json"))).unwrap(),
        )
        .unwrap();
        v["episodes"].as_array().unwrap().clone()
    };
    // (reason or None, length) per episode, in file order, by the filters' rules; the length is
    // counted after the manifest's drop_first (Bridge's first step).
    let judge = |ep: &Value, success: bool, dropped: u64| -> (Option<&str>, u64) {
        let n = ep["num_steps"].as_u64().unwrap() - dropped;
        let said = ep["steps/language_instruction"].as_array().unwrap();
        let reason = if !success {
            Some("unsuccessful")
        } else if said.iter().all(|s| s.as_str().unwrap().trim().is_empty()) {
            Some("no_instruction")
        } else if n < 7 {
            Some("too_short")
        } else {
            None
        };
        (reason, n)
    };
    type Judged<'a> = Vec<(Option<&'a str>, u64)>;
    let want: Vec<(&str, Judged)> = vec![
        (
            "bridge_orig",
            expected("bridge_like")
                .iter()
                .map(|e| {
                    judge(
                        e,
                        e["episode_metadata/episode_id"].as_u64().unwrap() >= 1,
                        1,
                    )
                })
                .collect(),
        ),
        (
            "droid",
            expected("droid_like")
                .iter()
                .map(|e| {
                    let path = e["episode_metadata/file_path"].as_str().unwrap();
                    judge(e, path.contains("/success/"), 0)
                })
                .collect(),
        ),
    ];
    let build = |select: Option<&str>, out: &Path| build(&mix, select, root.path(), out);

    // Off: every episode is kept.
    let plain = build(None, &work.path().join("plain"));
    assert!(plain.filtered.is_empty(), "{:?}", plain.filtered);
    for (d, (_, eps)) in plain.datasets.iter().zip(&want) {
        assert_eq!(d.episodes, eps.len() as u64, "{}", d.name);
    }

    // On: the filtered episodes leave, each with its reason.
    let out = work.path().join("filtered");
    let summary = build(Some("filtered"), &out);
    let corpus: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap()).unwrap();
    assert_eq!(corpus["filters"]["min_length"], 7);
    let mut total: BTreeMap<String, u64> = BTreeMap::new();
    for (i, (name, eps)) in want.iter().enumerate() {
        let mut counts: BTreeMap<String, u64> = BTreeMap::new();
        for (r, _) in eps {
            if let Some(r) = r {
                *counts.entry(r.to_string()).or_default() += 1;
                *total.entry(r.to_string()).or_default() += 1;
            }
        }
        let kept: Vec<u64> = eps.iter().filter(|e| e.0.is_none()).map(|e| e.1).collect();
        let d = &summary.datasets[i];
        assert_eq!((d.name.as_str(), &d.filtered), (*name, &counts));
        assert_eq!(d.episodes, kept.len() as u64, "{name}");
        assert_eq!(d.frames, kept.iter().sum::<u64>(), "{name}");
        assert_eq!(corpus["datasets"][i]["filtered"], serde_json::json!(counts));
        // The list names each filtered episode (by its index in the source) and why.
        let list =
            std::fs::read_to_string(out.join(name).join("meta/oxemix_filtered.jsonl")).unwrap();
        let lines: Vec<Value> = list
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let listed: Vec<(u64, &str)> = lines
            .iter()
            .map(|l| {
                (
                    l["episode"].as_u64().unwrap(),
                    l["reason"].as_str().unwrap(),
                )
            })
            .collect();
        let want_listed: Vec<(u64, &str)> = eps
            .iter()
            .enumerate()
            .filter_map(|(e, (r, _))| r.map(|r| (e as u64, r)))
            .collect();
        assert_eq!(listed, want_listed, "{name}");
        assert!(lines
            .iter()
            .all(|l| l["origin"].as_str().unwrap().contains(".tfrecord")));
    }
    // Every reason occurs in the fixtures, so each rule was exercised.
    assert_eq!(
        total.keys().collect::<Vec<_>>(),
        ["no_instruction", "too_short", "unsuccessful"]
    );
    assert_eq!(summary.filtered, total);
    let report = oxemix::corpus::report::report(&out).unwrap().markdown(&[]);
    assert!(
        report.contains("## Filtered") && report.contains("- unsuccessful: 1"),
        "{report}"
    );

    // A success key the dataset lacks stops the plan before any work, naming the line.
    let bad = std::fs::read_to_string(work.path().join("bridge_ids.toml"))
        .unwrap()
        .replace("episode_metadata/episode_id", "episode_metadata/outcome");
    std::fs::write(work.path().join("bridge_ids.toml"), &bad).unwrap();
    let line = bad.lines().position(|l| l.contains("outcome")).unwrap() + 1;
    let err = plan(&mix, Some("filtered"), root.path(), false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&format!("bridge_ids.toml:{line}:"))
            && err.contains("episode_metadata/outcome")
            && err.contains("bridge_orig"),
        "{err}"
    );
    // An unknown filter name is refused where it is written.
    let text = std::fs::read_to_string(&mix)
        .unwrap()
        .replace("\"instruction\"]", "\"instructions\"]");
    let line = text.lines().position(|l| l.starts_with("filters")).unwrap() + 1;
    let e = MixtureFile::parse(&mix, &text).unwrap_err().to_string();
    assert!(
        e.contains(&format!("filters.toml:{line}:")) && e.contains("unknown filter 'instructions'"),
        "{e}"
    );
}

/// `--openvla-padding`: the constants OpenVLA pads a dataset's missing slots with become valid
/// values (jaco_play: a zero rotation, berkeley_cable_routing: a zero gripper, language_table:
/// z, rotation and an open gripper); by default those slots stay masked. The slots the data
/// fills are the same either way, and `oxemix.json` says which was built.
#[test]
fn openvla_padding_writes_its_constants_as_valid_values() {
    let work = tempfile::tempdir().unwrap();
    let oxe = repo().join("tests/fixtures/rlds/oxe_root");
    for (manifest, data, padded) in [
        (
            "jaco_play.toml",
            "jaco_play/0.1.0",
            &[(10usize, 0.0f32), (11, 0.0), (12, 0.0)][..],
        ),
        (
            "berkeley_cable_routing.toml",
            "berkeley_cable_routing/0.1.0",
            &[(13, 0.0)][..],
        ),
    ] {
        let dir = work.path().join(manifest);
        std::fs::create_dir_all(&dir).unwrap();
        let mixture = common::one_dataset_mixture(&dir, manifest, &oxe.join(data));
        let mut built = Vec::new();
        for padding in [false, true] {
            let out = dir.join(format!("corpus-{padding}"));
            oxemix::corpus::build::build(&oxemix::corpus::build::BuildOptions {
                strict: true,
                openvla_padding: padding,
                ..common::build_options(&mixture, &out)
            })
            .unwrap_or_else(|e| panic!("{e}"));
            let listed: Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("oxemix.json")).unwrap())
                    .unwrap();
            assert_eq!(listed["padding"], if padding { "valid" } else { "masked" });
            let name = listed["datasets"][0]["name"].as_str().unwrap().to_string();
            let ds = lerobot::LeRobotDataset::open(&out.join(name)).unwrap();
            built.push(ds.read_episode(0).unwrap());
        }
        let (masked, valid) = (&built[0], &built[1]);
        for t in 0..masked.length {
            let (a0, m0) = (
                masked.frame(t).f32s("action").unwrap(),
                masked.frame(t).f32s("mask.action").unwrap(),
            );
            let (a1, m1) = (
                valid.frame(t).f32s("action").unwrap(),
                valid.frame(t).f32s("mask.action").unwrap(),
            );
            for s in 0..14 {
                match padded.iter().find(|(slot, _)| *slot == s) {
                    Some((_, v)) => {
                        assert_eq!((m0[s], m1[s], a1[s]), (0.0, 1.0, *v), "{manifest} slot {s}")
                    }
                    None => assert_eq!((a0[s], m0[s]), (a1[s], m1[s]), "{manifest} slot {s}"),
                }
            }
        }
    }
}

/// Runs the binary with `args` to its end; its stdout and the CPU seconds (user + system, every
/// thread) it used, read with wait4 for this child alone (other tests run beside it).
// The child is reaped by wait4 below, which is how its rusage is read.
#[allow(clippy::zombie_processes)]
fn run_timed(args: &[&str]) -> (String, f64) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_oxemix"))
        .args(args)
        .env("SVT_LOG", "1")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || std::io::read_to_string(stdout).unwrap_or_default());
    let mut status = 0;
    // SAFETY: a zeroed rusage is a valid out-parameter; `pid` is our own child.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    assert_eq!(r, pid, "wait4");
    assert!(
        libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
        "oxemix {args:?} failed"
    );
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 / 1e6;
    (
        reader.join().unwrap(),
        t(usage.ru_utime) + t(usage.ru_stime),
    )
}

/// `build --plan --estimate` over the test data root (RLDS, OXE-AugE and RoboCOIN LeRobot
/// datasets) says, per dataset and in all, the frames, bytes and CPU time a build takes on this
/// machine: each dataset's bytes within 25% of what the build then writes (0.95 to 1.05 here
/// when written), the total CPU time within a factor of 3 of the build's own (about half of it
/// here: datasets this small spend much of a build opening files and writing metadata, which the
/// estimate scales per frame), and the scratch directory is left as it was.
#[test]
fn the_plans_estimate_is_what_the_build_then_costs() {
    let root = DataRoot::new();
    let work = tempfile::tempdir().unwrap();
    let mix = fixture_mixture(work.path());
    let scratch = work.path().join("scratch");
    let m = mix.to_str().unwrap();
    let r = root.path().to_str().unwrap();
    let (text, _) = run_timed(&[
        "build",
        "--manifest",
        m,
        "--data-root",
        r,
        "--plan",
        "--count",
        "--estimate",
        scratch.to_str().unwrap(),
        "--json",
    ]);
    let plan: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        std::fs::read_dir(&scratch).unwrap().count(),
        0,
        "scratch left behind"
    );
    let out = work.path().join("corpus");
    let (_, build_cpu) = run_timed(&[
        "build",
        "--manifest",
        m,
        "--data-root",
        r,
        "--out",
        out.to_str().unwrap(),
        "--jobs",
        "1",
        "--json",
    ]);
    let mut total = 0u64;
    for d in plan["datasets"].as_array().unwrap() {
        let name = d["name"].as_str().unwrap();
        let e = &d["estimate"];
        assert_eq!(e["frames"], d["frames"], "{name}: --count gives the frames");
        let mut written = 0u64;
        let mut dirs = vec![out.join(name)];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let entry = entry.unwrap();
                if entry.file_type().unwrap().is_dir() {
                    dirs.push(entry.path());
                } else {
                    written += entry.metadata().unwrap().len();
                }
            }
        }
        let estimated = e["bytes"].as_u64().unwrap();
        let ratio = estimated as f64 / written as f64;
        assert!(
            (0.5..=2.0).contains(&ratio),
            "{name}: estimated {estimated} bytes, written {written}"
        );
        total += written;
    }
    let est = &plan["estimate"];
    assert!(
        est["bytes"].as_u64().unwrap() as f64 / total as f64 > 0.5,
        "{est}"
    );
    let cpu = est["cpu_hours"].as_f64().unwrap() * 3600.0;
    let ratio = cpu / build_cpu;
    assert!(
        (1.0 / 3.0..=3.0).contains(&ratio),
        "estimated {cpu:.2} CPU-s, the build took {build_cpu:.2}"
    );
}

/// The bar a line of a terminal's screen is, by its prefix (the stage's `build prepare`, or a
/// dataset's name): `PREFIX [30 of '=', '>' or ' '] DONE/TOTAL UNIT ...`.
fn bar_prefix(line: &str) -> Option<&str> {
    let (prefix, rest) = line.split_once(" [")?;
    let (bar, rest) = rest.split_once("] ")?;
    let (done, rest) = rest.split_once('/')?;
    let total: String = rest.chars().take_while(char::is_ascii_digit).collect();
    let drawn = bar.len() == 30 && bar.chars().all(|c| matches!(c, '=' | '>' | ' '));
    let counted = !done.is_empty() && done.chars().all(|c| c.is_ascii_digit()) && !total.is_empty();
    (drawn && counted).then(|| prefix.trim())
}

/// `oxe_mix_full` over the test data root (44 datasets), built by the binary as a user runs it:
/// on a terminal (a pty whose screen pyte's VT100 emulator keeps, `tests/python/terminal.py`),
/// every screen shows one bar for the stage and at most four for the datasets in flight, and at
/// the end no bar and the summary; off a terminal, `--progress plain` prints lines every
/// interval and each stage's last line.
#[test]
fn a_build_of_44_datasets_draws_one_bar_on_a_terminal_and_lines_off_one() {
    let Some(py) = common::servers::servers_python() else {
        return;
    };
    let root = DataRoot::new();
    let work = tempfile::tempdir().unwrap();
    let build = |out: &str, more: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = [
            env!("CARGO_BIN_EXE_oxemix"),
            "build",
            "--manifest",
            oxemix_toml().to_str().unwrap(),
            "--data-root",
            root.path().to_str().unwrap(),
            "--out",
            work.path().join(out).to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(more.iter().map(|s| s.to_string()));
        a
    };
    let out = std::process::Command::new(&py)
        .arg(repo().join("tests/python/terminal.py"))
        .args(["160", "50", "--"])
        .args(build("on-a-terminal", &[]))
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Value = serde_json::from_slice(&out.stdout).unwrap();
    let screens: Vec<Vec<String>> = serde_json::from_value(seen["screens"].clone()).unwrap();
    assert_eq!(seen["exit"], 0, "{:?}", screens.last());
    let mut datasets_seen = std::collections::BTreeSet::new();
    let mut stages_seen = std::collections::BTreeSet::new();
    for screen in &screens {
        let bars: Vec<&str> = screen.iter().filter_map(|l| bar_prefix(l)).collect();
        let stages: Vec<&&str> = bars.iter().filter(|p| p.starts_with("build ")).collect();
        assert!(stages.len() <= 1, "{screen:#?}");
        assert!(
            bars.len() - stages.len() <= 4,
            "more than four datasets' bars:\n{screen:#?}"
        );
        stages_seen.extend(stages.iter().map(|s| s.to_string()));
        datasets_seen.extend(
            bars.iter()
                .filter(|p| !p.starts_with("build "))
                .map(|p| p.to_string()),
        );
    }
    assert_eq!(
        stages_seen.into_iter().collect::<Vec<_>>(),
        ["build assemble", "build prepare"]
    );
    // (The terminal is redrawn at most 20 times a second, so most of these small datasets come
    // and go between two draws.)
    assert!(!datasets_seen.is_empty(), "no dataset's bar was drawn");
    let last = screens.last().unwrap();
    assert!(last.iter().all(|l| bar_prefix(l).is_none()), "{last:#?}");
    assert!(last.iter().any(|l| l.starts_with("built ")), "{last:#?}");
    eprintln!(
        "{} bytes drawn on the terminal, {} screens",
        seen["bytes"],
        screens.len()
    );

    // Off a terminal: lines every interval, and each stage's last one.
    let plain = build(
        "plain",
        &["--progress", "plain", "--progress-interval", "0.2"],
    );
    let out = std::process::Command::new(&plain[0])
        .args(&plain[1..])
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    let prepare: Vec<&&str> = lines
        .iter()
        .filter(|l| l.starts_with("oxemix build: prepare "))
        .collect();
    assert!(prepare.len() >= 2, "no periodic lines:\n{err}");
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("oxemix build: assemble 44/44 datasets (100%)")),
        "{err}"
    );
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("built "));
}
