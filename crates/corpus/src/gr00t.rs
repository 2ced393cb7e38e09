//! Each dataset as GR00T-style loaders read it: `meta/modality.json`, which names every state
//! and action key's slice of a parquet column, each camera and each annotation, and
//! `meta/stats_gr00t.json`, the per-column statistics those loaders otherwise compute on their
//! first load by reading every data file.
//!
//! The loaders are VLAFlow's (`vlaflow/dataloader/gr00t_lerobot/datasets.py`,
//! `LeRobotSingleDataset`, the trainer of the paper the corpus comes from) and NVIDIA
//! Isaac-GR00T's (`gr00t/data/schema.py`, `gr00t/data/dataset.py`), which share the schema:
//!
//! - `state` and `action` map a subkey to `{start, end, original_key, absolute, rotation_type,
//!   dtype}`: the loader takes `original_key[start:end]` from the parquet for the key
//!   `action.<subkey>`, and past an episode's end repeats the last row (`absolute`) or fills 0;
//! - `video` maps a subkey to `{original_key}`, the camera's feature (key `video.<subkey>`);
//! - `annotation` maps a subkey to `{original_key}`, a parquet column (key
//!   `annotation.<subkey>`): `task_index` goes through `meta/tasks.parquet`, a string column is
//!   used as it is.
//!
//! A key is split at its first dot, so `annotation.human.action.task_description` is the
//! subkey `human.action.task_description` (the name GR00T's data configs use for the task).
//! The corpus's 14 action slots are 14 subkeys of `action` (`left_x` .. `right_gripper`), each
//! absolute or not as the dataset's manifest says ([`SlotSemantics::absolute`]); the validity
//! mask `mask.action` has no place in the schema and is left to the data config (a loader that
//! ignores it trains on the zeros of slots a dataset does not fill).
//!
//! `stats_gr00t.json` holds, for every numeric parquet column, `mean`, `std`, `min`, `max`,
//! `q01` and `q99` per dimension under `statistics`, with the cache stamp VLAFlow's loader
//! checks before it trusts the file (`__format_version` 2, `__cache_config` `{"schema_version":
//! 2, "mode": "abs"}`: actions used as stored). The values are the dataset's `meta/stats.json`:
//! moments exact, quantiles within 6.2e-5 of the column's range of numpy's (`lerobot::stats`).

use std::path::Path;

use lerobot::format::Info;
use serde_json::{json, Map, Value};

use crate::provenance::Provenance;
use crate::slots::SlotSemantics;
use crate::space::ACTION_NAMES;
use crate::CorpusError;

/// `modality.json`'s path inside a dataset.
pub const MODALITY_PATH: &str = "meta/modality.json";

/// `stats_gr00t.json`'s path inside a dataset.
pub const STATS_PATH: &str = "meta/stats_gr00t.json";

/// The annotation subkey GR00T's and VLAFlow's data configs read the task from.
pub const TASK_ANNOTATION: &str = "human.action.task_description";

/// The statistics a GR00T-style loader keeps per column.
const STATS: [&str; 6] = ["mean", "std", "min", "max", "q01", "q99"];

/// The feature keys of `info`'s features in their order, with each one's dtype and width.
fn features(info: &Map<String, Value>) -> impl Iterator<Item = (&str, &str, usize)> {
    info.iter().map(|(key, f)| {
        let dtype = f["dtype"].as_str().unwrap_or("");
        let width = f["shape"]
            .as_array()
            .map(|s| s.iter().filter_map(Value::as_u64).product::<u64>() as usize)
            .unwrap_or(1);
        (key.as_str(), dtype, width)
    })
}

/// A state or action entry: `original_key[start:end]`.
fn slice(original_key: &str, start: usize, end: usize, absolute: bool, dtype: &str) -> Value {
    json!({
        "start": start,
        "end": end,
        "original_key": original_key,
        "absolute": absolute,
        "rotation_type": null,
        "dtype": dtype,
    })
}

/// The state's subkeys: one per name where `observation.state` names each of its dimensions
/// with distinct names, else `state` for the whole vector.
fn state_entries(feature: &Value, width: usize) -> Map<String, Value> {
    let dtype = feature["dtype"].as_str().unwrap_or("float32");
    let names: Option<Vec<&str>> = feature["names"]
        .as_array()
        .and_then(|n| n.iter().map(Value::as_str).collect());
    let mut out = Map::new();
    match names {
        Some(names)
            if names.len() == width
                && names.iter().all(|n| !n.is_empty())
                && names
                    .iter()
                    .enumerate()
                    .all(|(i, n)| !names[..i].contains(n)) =>
        {
            for (i, n) in names.iter().enumerate() {
                out.insert(
                    n.to_string(),
                    slice("observation.state", i, i + 1, true, dtype),
                );
            }
        }
        _ => {
            out.insert(
                "state".into(),
                slice("observation.state", 0, width, true, dtype),
            );
        }
    }
    out
}

/// `meta/modality.json` of a corpus dataset with these features (`info.json`'s) and slots
/// (its provenance's; absent: every slot absolute, GR00T's default).
pub fn modality(features_of: &Map<String, Value>, slots: Option<&[SlotSemantics]>) -> Value {
    let mut state = Map::new();
    let mut action = Map::new();
    let mut video = Map::new();
    let mut annotation = Map::new();
    annotation.insert(
        TASK_ANNOTATION.into(),
        json!({"original_key": "task_index"}),
    );
    for (key, dtype, width) in features(features_of) {
        if key == "observation.state" {
            state = state_entries(&features_of[key], width);
        } else if key == "action" && width == ACTION_NAMES.len() {
            for (i, name) in ACTION_NAMES.iter().enumerate() {
                let absolute = slots
                    .and_then(|s| s.get(i))
                    .is_none_or(SlotSemantics::absolute);
                action.insert(name.to_string(), slice("action", i, i + 1, absolute, dtype));
            }
        } else if dtype == "video" || dtype == "image" {
            let subkey = key.strip_prefix("observation.images.").unwrap_or(key);
            video.insert(subkey.into(), json!({"original_key": key}));
        } else if dtype == "string" {
            let subkey = key.strip_prefix("annotation.").unwrap_or(key);
            annotation.insert(subkey.into(), json!({"original_key": key}));
        }
    }
    json!({
        "state": state,
        "action": action,
        "video": video,
        "annotation": annotation,
    })
}

/// `meta/stats_gr00t.json` from a dataset's features and `meta/stats.json`: every numeric
/// feature's statistics (cameras, images and strings are not parquet numbers).
pub fn stats(features_of: &Map<String, Value>, stats: &Map<String, Value>) -> Value {
    let mut out = Map::new();
    for (key, dtype, _) in features(features_of) {
        if matches!(dtype, "video" | "image" | "string") {
            continue;
        }
        let Some(s) = stats.get(key) else { continue };
        if STATS.iter().all(|k| s[*k].is_array()) {
            let entry: Map<String, Value> = STATS
                .iter()
                .map(|k| (k.to_string(), s[*k].clone()))
                .collect();
            out.insert(key.to_string(), Value::Object(entry));
        }
    }
    json!({
        "__format_version": 2,
        "__cache_config": {"schema_version": 2, "mode": "abs"},
        "statistics": out,
    })
}

/// Both files, as the LeRobot writer derives them when it finishes a corpus dataset
/// (`lerobot::writer::LeRobotWriter::set_derived_meta`).
pub fn derived_meta(
    info: &Info,
    stats_json: &Map<String, Value>,
    provenance: Option<&Value>,
) -> Vec<(&'static str, Value)> {
    let slots: Option<Vec<SlotSemantics>> = provenance
        .and_then(|p| p.get("action"))
        .and_then(|a| a.get("slots"))
        .and_then(|s| serde_json::from_value(s.clone()).ok());
    vec![
        (MODALITY_PATH, modality(&info.features, slots.as_deref())),
        (STATS_PATH, stats(&info.features, stats_json)),
    ]
}

/// Writes both files of the dataset at `root` from its `meta/info.json`, `meta/stats.json`
/// and `meta/oxemix.json` into `into` (the dataset itself, or a copy being made of it).
pub fn write(root: &Path, into: &Path) -> Result<(), CorpusError> {
    let read = |rel: &str| -> Result<Value, CorpusError> {
        let path = root.join(rel);
        let text = std::fs::read_to_string(&path).map_err(|e| CorpusError::new(&path, e))?;
        serde_json::from_str(&text).map_err(|e| CorpusError::new(&path, e))
    };
    let info_path = root.join("meta/info.json");
    let info: Info = serde_json::from_value(read("meta/info.json")?)
        .map_err(|e| CorpusError::new(&info_path, e))?;
    let stats_json = read("meta/stats.json")?;
    let empty = Map::new();
    let stats_json = stats_json.as_object().unwrap_or(&empty);
    let prov = Provenance::read(root).ok().map(|p| p.to_value());
    for (rel, value) in derived_meta(&info, stats_json, prov.as_ref()) {
        let path = into.join(rel);
        let text = serde_json::to_string_pretty(&value).map_err(|e| CorpusError::new(&path, e))?;
        lerobot::writer::write_atomic(&path, text.as_bytes())
            .map_err(|e| CorpusError::new(&path, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slots::{Quantity, StepKind, Unit};

    fn features_of(v: Value) -> Map<String, Value> {
        v.as_object().cloned().unwrap_or_default()
    }

    #[test]
    fn each_slot_camera_state_name_and_string_column_gets_its_key() {
        let f = features_of(json!({
            "action": {"dtype": "float32", "shape": [14], "names": null},
            "mask.action": {"dtype": "float32", "shape": [14], "names": null},
            "observation.state": {"dtype": "float32", "shape": [2], "names": ["x", "gripper"]},
            "observation.images.primary": {"dtype": "video", "shape": [8, 8, 3]},
            "timestamp": {"dtype": "float32", "shape": [1]},
            "task_index": {"dtype": "int64", "shape": [1]},
            "annotation.action_text": {"dtype": "string", "shape": [1]},
        }));
        let mut slots: Vec<SlotSemantics> = ACTION_NAMES
            .iter()
            .map(|n| SlotSemantics::unfilled(n))
            .collect();
        slots[7].quantity = Quantity::Translation;
        slots[7].unit = Some(Unit::Metre);
        slots[7].kind = Some(StepKind::Delta);
        let m = modality(&f, Some(&slots));
        let action = m["action"].as_object().cloned().unwrap_or_default();
        assert_eq!(action.len(), 14);
        assert_eq!(
            action.keys().collect::<Vec<_>>(),
            ACTION_NAMES.iter().collect::<Vec<_>>()
        );
        assert_eq!(m["action"]["right_x"]["start"], 7);
        assert_eq!(m["action"]["right_x"]["end"], 8);
        assert_eq!(m["action"]["right_x"]["absolute"], false);
        assert_eq!(m["action"]["left_x"]["absolute"], true);
        assert_eq!(m["action"]["left_x"]["original_key"], "action");
        assert_eq!(m["state"]["gripper"]["start"], 1);
        assert_eq!(m["state"]["gripper"]["original_key"], "observation.state");
        assert_eq!(
            m["video"]["primary"]["original_key"],
            "observation.images.primary"
        );
        assert_eq!(
            m["annotation"][TASK_ANNOTATION]["original_key"],
            "task_index"
        );
        assert_eq!(
            m["annotation"]["action_text"]["original_key"],
            "annotation.action_text"
        );
        assert!(m.get("mask.action").is_none() && m["state"].get("mask").is_none());
    }

    #[test]
    fn unnamed_or_repeated_state_names_give_one_state_key() {
        for names in [
            json!(null),
            json!(["a", "a"]),
            json!({"motors": ["a", "b"]}),
        ] {
            let f = features_of(json!({
                "observation.state": {"dtype": "float32", "shape": [2], "names": names},
            }));
            let m = modality(&f, None);
            assert_eq!(m["state"].as_object().map(Map::len), Some(1), "{names}");
            assert_eq!(m["state"]["state"]["end"], 2);
        }
    }

    #[test]
    fn statistics_are_the_numeric_columns_with_the_cache_stamp() {
        let f = features_of(json!({
            "action": {"dtype": "float32", "shape": [2]},
            "observation.images.primary": {"dtype": "video", "shape": [8, 8, 3]},
            "annotation.action_text": {"dtype": "string", "shape": [1]},
            "index": {"dtype": "int64", "shape": [1]},
        }));
        let one = |v: f64| json!([v, v]);
        let s = features_of(json!({
            "action": {"mean": one(0.5), "std": one(0.1), "min": one(0.0), "max": one(1.0),
                       "q01": one(0.01), "q99": one(0.99), "q50": one(0.5), "count": [4]},
            "observation.images.primary": {"mean": [[[0.5]]], "std": [[[0.1]]], "min": [[[0.0]]],
                       "max": [[[1.0]]], "q01": [[[0.0]]], "q99": [[[1.0]]]},
            "index": {"mean": [1.5], "std": [1.1], "min": [0], "max": [3], "q01": [0.03],
                      "q99": [2.97]},
        }));
        let g = stats(&f, &s);
        assert_eq!(g["__format_version"], 2);
        assert_eq!(
            g["__cache_config"],
            json!({"schema_version": 2, "mode": "abs"})
        );
        let keys: Vec<&String> = g["statistics"]
            .as_object()
            .map(|o| o.keys().collect())
            .unwrap_or_default();
        assert_eq!(keys, ["action", "index"]);
        assert_eq!(g["statistics"]["action"]["q99"], one(0.99));
        assert!(g["statistics"]["action"].get("q50").is_none());
    }
}
