//! `oxemix init SOURCE`: a source manifest to start from, written from what the source holds
//! (its keys, shapes, names, frame rate and cameras, as `oxemix inspect` sees them). What the
//! data cannot say, how its action maps into the 14-D space, is a guess the manifest marks and
//! the user checks: a 7-wide action read as `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, else
//! deltas of the first 3-wide position. The result parses and fits the source as written, so a
//! user edits a manifest that already loads instead of starting from a blank file.

use std::fmt::Write as _;
use std::path::Path;

use ingest::rlds::tfds::{Leaf, TfdsFeature};

use crate::{SourceKind, CAMERA_ROLES};

/// What a source is, as `init` reads it.
struct Seen {
    kind: SourceKind,
    name: String,
    /// The rate the source declares (LeRobot), if it does.
    fps: Option<f64>,
    robot_type: Option<String>,
    leaves: Vec<Leaf>,
    /// The names a LeRobot feature's `names` gives, by key.
    names: std::collections::BTreeMap<String, Vec<String>>,
}

fn see(path: &Path) -> anyhow::Result<Seen> {
    let dir_name = |p: &Path| {
        let p = if p
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with(char::is_numeric))
        {
            // A TFDS version directory (`bridge/1.0.0`): the dataset is its parent.
            p.parent().unwrap_or(p)
        } else {
            p
        };
        p.file_stem()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "my_dataset".into())
    };
    if path.join("meta/info.json").is_file() {
        let ds = lerobot::LeRobotDataset::open(path)?;
        return Ok(Seen {
            kind: SourceKind::LeRobot,
            name: dir_name(path),
            fps: Some(ds.fps().as_f64()),
            robot_type: ds.info.robot_type.clone(),
            leaves: crate::lerobot_source::leaves(&ds),
            names: crate::lerobot_source::column_names(&ds.features),
        });
    }
    if path.join("features.json").is_file() {
        let ds = ingest::rlds::RldsDataset::open(path)?;
        return Ok(Seen {
            kind: SourceKind::Rlds,
            name: dir_name(path),
            fps: None,
            robot_type: None,
            leaves: ds.leaves.clone(),
            names: Default::default(),
        });
    }
    let files = crate::mcap_source::episode_files(path).map_err(|e| {
        anyhow::anyhow!(
            "{}: neither a LeRobot dataset (meta/info.json), a TFDS dataset version directory (features.json) nor MCAP recordings ({e})",
            path.display()
        )
    })?;
    let first = files
        .first()
        .ok_or_else(|| anyhow::anyhow!("{}: no recordings", path.display()))?;
    Ok(Seen {
        kind: SourceKind::Mcap,
        name: dir_name(path),
        fps: None,
        robot_type: None,
        leaves: crate::mcap_source::leaves(first).map_err(anyhow::Error::msg)?,
        names: Default::default(),
    })
}

/// A per-step numeric leaf's width (1 for a scalar), if it is a vector or a scalar.
fn width(l: &Leaf) -> Option<usize> {
    match &l.feature {
        TfdsFeature::Tensor { shape, .. } if l.per_step => match shape.as_slice() {
            [] => Some(1),
            [Some(n)] => Some(*n),
            _ => None,
        },
        _ => None,
    }
}

fn is_image(l: &Leaf) -> bool {
    l.per_step && matches!(l.feature, TfdsFeature::Image { .. })
}

/// The TOML string `s`, quoted (a JSON string is a TOML basic string).
fn q(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())
}

/// A source manifest for the dataset at `path` (LeRobot, TFDS/RLDS or MCAP): every field it
/// can read filled in, the action's mapping guessed and marked for checking.
pub fn skeleton(path: &Path) -> anyhow::Result<String> {
    let seen = see(path)?;
    let leaves = &seen.leaves;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "# A source manifest written by `oxemix init {}` from what the dataset holds.\n\
         # Check every line marked CHECK, then build it through a mixture (docs/MANIFESTS.md).",
        path.display()
    );
    let _ = writeln!(t, "\n[dataset]\nname = {}", q(&seen.name));
    let _ = writeln!(t, "source = {}", q(seen.kind.name()));
    match seen.fps {
        Some(f) => {
            let _ = writeln!(t, "fps = {f}");
        }
        None => {
            let _ = writeln!(
                t,
                "fps = 10                      # CHECK: the dataset's control rate (its metadata does not say)"
            );
        }
    }
    let _ = writeln!(
        t,
        "robot_type = {}",
        q(seen.robot_type.as_deref().unwrap_or("unknown"))
    );
    let _ = writeln!(
        t,
        "units = \"physical\"            # CHECK: physical (metres, radians per step), joint or unitless"
    );
    let _ = writeln!(
        t,
        "reproduces = \"written by oxemix init; no upstream transform yet\""
    );

    // The instruction: LeRobot's task, else a per-step text key that looks like one.
    let text: Vec<&Leaf> = leaves
        .iter()
        .filter(|l| l.per_step && matches!(l.feature, TfdsFeature::Text))
        .collect();
    let language = match seen.kind {
        SourceKind::LeRobot => Some("task".to_string()),
        _ => text
            .iter()
            .find(|l| l.key.contains("language") || l.key.contains("instruction"))
            .map(|l| l.key.clone()),
    };
    if let Some(key) = &language {
        let _ = writeln!(t, "\n[language]\nkey = {}", q(key));
    }

    let images: Vec<&Leaf> = leaves.iter().filter(|l| is_image(l)).collect();
    if !images.is_empty() {
        let _ = writeln!(t, "\n[cameras]");
        let mut free: Vec<&str> = CAMERA_ROLES.to_vec();
        for l in &images {
            let wristy = ["wrist", "hand", "gripper"]
                .iter()
                .any(|w| l.key.contains(w));
            let prefer: &[&str] = if wristy {
                &["wrist", "wrist_2", "primary", "secondary"]
            } else {
                &["primary", "secondary"]
            };
            let role = prefer
                .iter()
                .copied()
                .find(|r| free.contains(r))
                .or_else(|| free.first().copied());
            match role {
                Some(r) => {
                    free.retain(|x| *x != r);
                    let _ = writeln!(t, "{r} = {}", q(&l.key));
                }
                None => {
                    let _ = writeln!(t, "# (no camera role left) = {}", q(&l.key));
                }
            }
        }
    }

    let numeric: Vec<(&Leaf, usize)> = leaves
        .iter()
        .filter_map(|l| width(l).map(|w| (l, w)))
        .collect();
    let is_action = |l: &Leaf| {
        let k = l.key.to_lowercase();
        k == "action" || k.ends_with("/action") || k.ends_with(".action")
    };
    let state = numeric.iter().find(|(l, w)| {
        *w > 1 && !is_action(l) && (l.key.contains("state") || l.key.contains("position"))
    });
    if let Some((l, w)) = state {
        let _ = writeln!(t, "\n[state]\nkeys = [{}]", q(&l.key));
        if let Some(names) = seen.names.get(&l.key).filter(|n| n.len() == *w) {
            let names: Vec<String> = names.iter().map(|n| q(n)).collect();
            let _ = writeln!(t, "names = [{}]", names.join(", "));
        }
    }

    let _ = writeln!(t, "\n[arm.right]");
    let action = numeric.iter().find(|(l, w)| is_action(l) && *w >= 7);
    if let Some((l, w)) = action {
        let k = &l.key;
        let _ = writeln!(
            t,
            "# CHECK: a guess, reading {k} ({w} wide) as [dx, dy, dz, droll, dpitch, dyaw, gripper].\n\
             # Derive deltas from poses instead with {{ delta_of = \"POSE[0:3]\" }} and\n\
             # {{ relative_rotation_of = \"POSE[3:6]\" }} (docs/MANIFESTS.md, \"Slots\")."
        );
        let _ = writeln!(t, "translation = {}", q(&format!("{k}[0:3]")));
        let _ = writeln!(t, "rotation = {}", q(&format!("{k}[3:6]")));
        let _ = writeln!(t, "gripper = {}", q(&format!("{k}[6]")));
    } else {
        // No action of the usual shape: the deltas of a pose, where the data has one.
        let named = |w: usize, words: &[&str]| {
            numeric
                .iter()
                .find(|(l, n)| *n == w && words.iter().all(|x| l.key.contains(x)))
                .map(|(l, _)| l.key.clone())
        };
        let position = named(3, &["pose", "position"])
            .or_else(|| named(3, &["position"]))
            .or_else(|| {
                numeric
                    .iter()
                    .find(|(_, w)| *w >= 3)
                    .map(|(l, _)| format!("{}[0:3]", l.key))
            })
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: no per-step numeric feature 3 or more wide to map an action from; write the manifest by hand (docs/MANIFESTS.md)",
                    path.display()
                )
            })?;
        let _ = writeln!(
            t,
            "# CHECK: a guess, the action as the step-to-step change of the pose {position}\n\
             # (docs/MANIFESTS.md, \"Slots\")."
        );
        let _ = writeln!(t, "translation = {{ delta_of = {} }}", q(&position));
        if let Some(rpy) = named(3, &["rpy"]) {
            let _ = writeln!(t, "rotation = {{ relative_rotation_of = {} }}", q(&rpy));
        }
        if let Some(g) = named(1, &["gripper"]) {
            let _ = writeln!(t, "gripper = {}", q(&g));
        }
    }
    let others: Vec<String> = numeric
        .iter()
        .map(|(l, w)| format!("#   {} ({w})", l.key))
        .collect();
    let _ = writeln!(
        t,
        "\n# The numeric keys the dataset holds (width):\n{}",
        others.join("\n")
    );
    Ok(t)
}
