//! LeRobot datasets (RoboCOIN, OXE-AugE, a team's own) as sources of a build: their features as
//! the leaves a source manifest is checked against, and their episodes in the mapper's form, so
//! the one generic mapper applies to them as to RLDS. Keys are feature names
//! (`observation.state`, `eef_sim_pose_action[6:9]`, ...) plus `task`, the frame's task string.

use std::collections::BTreeMap;

use ingest::rlds::tfds::{Leaf, TensorEncoding, TfDtype, TfdsFeature};
use ingest::rlds::{RldsEpisode, TfData, TfTensor};
use lerobot::format::Feature;
use lerobot::LeRobotDataset;
use lerobot::{Episode, ImageStream, Values};

/// The key of the per-frame task string.
pub const TASK_KEY: &str = "task";

fn tf_dtype(dtype: &str) -> Option<TfDtype> {
    Some(match dtype {
        "float32" => TfDtype::Float32,
        "float64" => TfDtype::Float64,
        "int64" => TfDtype::Int64,
        "int32" => TfDtype::Int32,
        "bool" => TfDtype::Bool,
        _ => return None,
    })
}

/// A LeRobot dataset's features as manifest-checkable leaves (every one per frame).
pub fn leaves(ds: &LeRobotDataset) -> Vec<Leaf> {
    leaves_of(&ds.features)
}

/// The leaves of LeRobot features as `info.json` declares them (a dataset's, or a recorded one).
pub fn leaves_of(features: &[Feature]) -> Vec<Leaf> {
    let mut out = vec![Leaf {
        key: TASK_KEY.to_string(),
        per_step: true,
        feature: TfdsFeature::Text,
    }];
    for f in features {
        let feature = if f.is_visual() {
            TfdsFeature::Image {
                shape: f.shape.iter().map(|&d| Some(d)).collect(),
                dtype: TfDtype::Uint8,
                format: None,
            }
        } else if f.is_string() {
            TfdsFeature::Text
        } else if let Some(dtype) = tf_dtype(&f.dtype) {
            TfdsFeature::Tensor {
                shape: if f.shape == [1] {
                    Vec::new()
                } else {
                    f.shape.iter().map(|&d| Some(d)).collect()
                },
                dtype,
                encoding: TensorEncoding::None,
            }
        } else {
            continue;
        };
        out.push(Leaf {
            key: f.key.clone(),
            per_step: true,
            feature,
        });
    }
    out
}

/// Each feature's column names, where info.json lists one string per value (`names` as a list;
/// the `KEY[name]` references of a manifest are looked up here).
pub fn column_names(features: &[Feature]) -> BTreeMap<String, Vec<String>> {
    features
        .iter()
        .filter_map(|f| Some((f.key.clone(), names_of(f)?)))
        .collect()
}

/// A feature's `names`, when info.json gives them as a list of strings (or as one such list
/// under a key, `{"motors": [...]}`).
fn names_of(f: &Feature) -> Option<Vec<String>> {
    f.value_names()
}

/// The names of a manifest's state as the source declares them, when the state is one whole
/// feature whose `names` list has its width (RoboCOIN's `observation.state` is 16 to 118 wide
/// depending on the robot, and not always the same for one robot's datasets, so its manifests
/// list none).
pub fn state_names(features: &[Feature], manifest: &crate::SourceManifest) -> Option<Vec<String>> {
    let [k] = manifest.state.as_slice() else {
        return None;
    };
    let f = features.iter().find(|f| f.key == k.key)?;
    let width: usize = f.shape.iter().product();
    if k.start != 0 || k.end.is_some_and(|e| e != width) {
        return None;
    }
    let names = names_of(f)?;
    (names.len() == width).then_some(names)
}

/// An episode read from a LeRobot dataset, in the mapper's form: numeric features as per-step
/// tensors, string features and the task as per-step text, and the cameras (already decoded).
pub fn mapper_input(
    ep: Episode,
    shard: &std::path::Path,
    index: usize,
) -> (RldsEpisode, BTreeMap<String, ImageStream>) {
    let n = ep.length;
    let mut values = BTreeMap::new();
    for (key, col) in ep.numeric {
        let mut shape = vec![n];
        if !(col.shape.is_empty() || col.shape == [1]) {
            shape.extend(&col.shape);
        }
        let (dtype, data) = match col.values {
            Values::F32(v) => (TfDtype::Float32, TfData::F32(v)),
            Values::F64(v) => (TfDtype::Float64, TfData::F64(v)),
            Values::I64(v) => (TfDtype::Int64, TfData::I64(v)),
            Values::I32(v) => (
                TfDtype::Int32,
                TfData::I64(v.into_iter().map(i64::from).collect()),
            ),
            Values::Bool(v) => (
                TfDtype::Bool,
                TfData::I64(v.into_iter().map(i64::from).collect()),
            ),
        };
        values.insert(key, TfTensor { dtype, shape, data });
    }
    let text = |v: Vec<String>| TfTensor {
        dtype: TfDtype::String,
        shape: vec![n],
        data: TfData::Bytes(v.into_iter().map(String::into_bytes).collect()),
    };
    for (key, v) in ep.strings {
        values.insert(key, text(v));
    }
    let tasks: Vec<String> = ep
        .frame_tasks
        .iter()
        .map(|&t| ep.tasks[t as usize].clone())
        .collect();
    values.insert(TASK_KEY.to_string(), text(tasks));
    (
        RldsEpisode {
            shard: shard.to_path_buf(),
            offset: 0,
            index_in_shard: index,
            steps: n,
            values,
        },
        ep.images,
    )
}
