//! A dataset's `meta/oxemix.json`: where its data came from and how it was mapped into the 14-D
//! space. `oxemix build` writes it with every dataset (the same on every shard, with the
//! dataset's video counts), `merge` carries it over, `convert` writes the part that applies to
//! a plain conversion; the trainer reads which slots were derived from poses.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::manifest::VideoCounts;
use crate::CorpusError;

/// Its path inside a dataset.
pub const PROVENANCE_PATH: &str = "meta/oxemix.json";

/// The whole of a dataset's `meta/oxemix.json`. Fields are written in this order; keys this
/// version does not know are kept ([`Provenance::other`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// `oxemix VERSION`, the tool that wrote it.
    pub tool: String,
    /// The source as its kind describes it: always `format` (`rlds`, `lerobot`, `mcap`) and
    /// `path`, then what that kind records (an RLDS dataset's name, version and split, a
    /// LeRobot dataset's codebase version and the notes its metadata needed, an MCAP source's
    /// episode markers and resampling).
    pub source: Value,
    /// The source manifest, and (a build) the hash of the mixture and every manifest.
    pub manifest: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub manifest_hash: Option<String>,
    /// The manifest's dataset name and the OpenVLA/Octo transform it reproduces.
    pub dataset: String,
    pub reproduces: String,
    /// Whether the actions are in physical units (m, rad) rather than joint or unitless ones.
    pub physical_units: bool,
    /// Output camera feature -> the source key it was read from.
    pub cameras: BTreeMap<String, String>,
    /// The source keys `observation.state` was read from (a build).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<Vec<String>>,
    /// The 14-D action's layout (a build).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<ActionLayout>,
    /// Episodes a convert skipped, and why.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skipped: Option<Value>,
    /// How many episodes kept their source's video and how many were encoded (a build).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video: Option<VideoCounts>,
    /// How `oxemix verbalize` described its actions (its options and the statistics it
    /// normalised with); absent before it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub verbalize: Option<Value>,
    /// Anything else, kept as read.
    #[serde(flatten)]
    pub other: serde_json::Map<String, Value>,
}

/// The 14-D action of a built dataset, as `meta/oxemix.json` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionLayout {
    /// The 14 slots' names (`corpus::space::ACTION_NAMES`).
    pub names: Vec<String>,
    /// The validity mask's feature (`mask.action`).
    pub mask: String,
    pub gripper_slots: Vec<usize>,
    /// The slots derived from consecutive poses; absent in datasets built before it was
    /// recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from_poses: Option<Vec<usize>>,
    /// What each of the 14 slots holds, in slot order; absent in datasets built before it was
    /// recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slots: Option<Vec<crate::slots::SlotSemantics>>,
}

impl Provenance {
    /// Reads `root`'s `meta/oxemix.json`: an error naming the file if it is not there or not
    /// of this form.
    pub fn read(root: &Path) -> Result<Provenance, CorpusError> {
        let path = root.join(PROVENANCE_PATH);
        let text = std::fs::read_to_string(&path).map_err(|e| CorpusError::new(&path, e))?;
        serde_json::from_str(&text).map_err(|e| CorpusError::new(&path, e))
    }

    /// As the JSON the LeRobot writer stores.
    pub fn to_value(&self) -> Value {
        serde_json::to_value(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_provenance_reads_back_as_written_keeping_what_it_does_not_know() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let text = r#"{"tool": "oxemix 0.1.0", "source": {"format": "rlds", "path": "bridge"},
            "manifest": "manifests/bridge_orig.toml", "manifest_hash": "sha256:00",
            "dataset": "bridge_orig", "reproduces": "bridge_orig_dataset_transform",
            "physical_units": true, "cameras": {"observation.images.primary": "image_0"},
            "state": ["state"], "action": {"names": ["x"], "mask": "mask.action",
            "gripper_slots": [6, 13], "from_poses": [0, 1, 2]},
            "video": {"copied": 0, "encoded": 3}, "verbalize": {"options": {"stats": "dataset"}},
            "later": 1}"#;
        std::fs::create_dir_all(dir.path().join("meta")).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(dir.path().join(PROVENANCE_PATH), text).unwrap_or_else(|e| panic!("{e}"));
        let p = Provenance::read(dir.path()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(p.source["format"], "rlds");
        assert_eq!(
            p.action.as_ref().and_then(|a| a.from_poses.clone()),
            Some(vec![0, 1, 2])
        );
        assert_eq!(p.other["later"], 1);
        let again: Value = serde_json::from_str(text).unwrap_or_default();
        assert_eq!(p.to_value(), again);
        let e = Provenance::read(&dir.path().join("none"))
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("meta/oxemix.json")));
    }
}
