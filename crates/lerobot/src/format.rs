//! The on-disk vocabulary of LeRobot datasets (v2.1 and v3.0): `meta/info.json`, its feature
//! entries, the default per-frame columns and the path templates.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// The version oxemix writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// LeRobot's `DEFAULT_CHUNK_SIZE` (files per chunk directory in v3.0).
pub const DEFAULT_CHUNK_SIZE: u64 = 1000;
pub const DEFAULT_DATA_FILE_SIZE_IN_MB: f64 = 100.0;
pub const DEFAULT_VIDEO_FILE_SIZE_IN_MB: f64 = 200.0;
pub const DATA_PATH_V30: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH_V30: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
pub const EPISODES_PATH_V30: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// The five columns LeRobot adds to every dataset (`DEFAULT_FEATURES`), with their dtypes.
pub const DEFAULT_FEATURES: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

pub fn is_default_feature(key: &str) -> bool {
    DEFAULT_FEATURES.iter().any(|(k, _)| *k == key)
}

/// `meta/info.json`. Unknown keys are kept, as LeRobot tolerates them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub total_tasks: u64,
    #[serde(default = "default_chunks_size")]
    pub chunks_size: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_files_size_in_mb: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video_files_size_in_mb: Option<f64>,
    /// Written as an integer when it is one (`10`, as LeRobot writes it), else as a decimal.
    #[serde(serialize_with = "whole_as_integer")]
    pub fps: f64,
    #[serde(default)]
    pub splits: Map<String, Value>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: Map<String, Value>,
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

fn whole_as_integer<S: serde::Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    if v.fract() == 0.0 && *v >= 0.0 && *v < u32::MAX as f64 {
        s.serialize_u64(*v as u64)
    } else {
        s.serialize_f64(*v)
    }
}

fn default_chunks_size() -> u64 {
    DEFAULT_CHUNK_SIZE
}

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub key: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    pub names: Value,
    pub info: Option<Value>,
}

impl Feature {
    /// The names of the feature's values, one string each: `names` as a list (lerobot's
    /// writer), or as an object holding one such list (`{"motors": [...]}`, as lerobot v2.0 and
    /// several converters write them); `None` where there are none or they are not strings.
    pub fn value_names(&self) -> Option<Vec<String>> {
        let list = match &self.names {
            Value::Array(a) => a,
            Value::Object(m) if m.len() == 1 => m.values().next()?.as_array()?,
            _ => return None,
        };
        list.iter().map(|n| n.as_str().map(String::from)).collect()
    }

    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }
    pub fn is_image(&self) -> bool {
        self.dtype == "image"
    }
    pub fn is_visual(&self) -> bool {
        self.is_video() || self.is_image()
    }
    pub fn is_string(&self) -> bool {
        self.dtype == "string" || self.dtype == "language"
    }

    /// The JSON entry as LeRobot writes it.
    pub fn to_json(&self) -> Value {
        let mut m = Map::new();
        m.insert("dtype".into(), Value::String(self.dtype.clone()));
        m.insert("shape".into(), serde_json::json!(self.shape));
        m.insert("names".into(), self.names.clone());
        if let Some(info) = &self.info {
            m.insert("info".into(), info.clone());
        }
        Value::Object(m)
    }
}

impl Info {
    /// The features in declaration order; an entry without a dtype or shape is an error naming it.
    pub fn feature_list(&self) -> Result<Vec<Feature>, String> {
        self.features
            .iter()
            .map(|(key, v)| {
                let dtype = v
                    .get("dtype")
                    .and_then(Value::as_str)
                    .ok_or_else(|| format!("feature '{key}' has no dtype"))?
                    .to_string();
                let shape = v
                    .get("shape")
                    .and_then(Value::as_array)
                    .ok_or_else(|| format!("feature '{key}' has no shape"))?
                    .iter()
                    .map(|d| d.as_u64().map(|d| d as usize))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| format!("feature '{key}' has a non-integer shape"))?;
                // Every later size (a row's width, a frame's bytes) is a product of these.
                shape
                    .iter()
                    .try_fold(1usize, |a, &d| a.checked_mul(d))
                    .filter(|&n| n <= MAX_VALUES_PER_FRAME)
                    .ok_or_else(|| {
                        format!(
                            "feature '{key}' has shape {shape:?}: over {MAX_VALUES_PER_FRAME} values a frame"
                        )
                    })?;
                Ok(Feature {
                    key: key.clone(),
                    dtype,
                    shape,
                    names: v.get("names").cloned().unwrap_or(Value::Null),
                    info: v.get("info").cloned(),
                })
            })
            .collect()
    }

    /// The frame rate as an exact fraction: a whole number for nearly every dataset, 3.75 for
    /// OXE's dobbe; `None` for one that is not a positive rate.
    pub fn frame_rate(&self) -> Option<video::FrameRate> {
        video::FrameRate::from_f64(self.fps)
    }
}

/// Fills a v2.x path template for one episode: `episode_chunk` (`episode / chunks`),
/// `episode_index` and `video_key` (`""` for the data file).
pub fn fill_episode_template(
    template: &str,
    episode: u64,
    chunks: u64,
    video_key: &str,
) -> Result<String, String> {
    fill_template(
        template,
        &[
            ("episode_chunk", TemplateValue::Int(episode / chunks)),
            ("episode_index", TemplateValue::Int(episode)),
            ("video_key", TemplateValue::Str(video_key)),
        ],
    )
}

/// Fills a LeRobot path template (`"data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"`):
/// `{name}` and `{name:0Nd}` are supported, which is all LeRobot's templates use.
pub fn fill_template(
    template: &str,
    values: &[(&str, TemplateValue<'_>)],
) -> Result<String, String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in path template '{template}'"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("path template '{template}' uses unknown field '{name}'"))?;
        match value {
            TemplateValue::Str(s) => out.push_str(s),
            TemplateValue::Int(i) => {
                let width: usize = spec
                    .strip_prefix('0')
                    .and_then(|s| s.strip_suffix('d'))
                    .map(|w| w.parse().unwrap_or(usize::MAX))
                    .unwrap_or(0);
                if width > MAX_TEMPLATE_WIDTH {
                    return Err(format!(
                        "path template '{template}': the width of '{{{field}}}' is over {MAX_TEMPLATE_WIDTH} digits"
                    ));
                }
                out.push_str(&format!("{i:0width$}"));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    crate::files::relative_within(&out)
        .map_err(|e| format!("path template '{template}' gives {e}, which leaves the dataset"))?;
    Ok(out)
}

/// The first field of `template` that is not one of `known` (`{nope}` in
/// `"x/{nope}/file-{file_index:03d}.bin"`), if any.
pub fn unknown_template_field<'a>(template: &'a str, known: &[&str]) -> Option<&'a str> {
    template
        .split('{')
        .skip(1)
        .filter_map(|f| f.split_once('}').map(|(field, _)| field))
        .map(|field| field.split_once(':').map_or(field, |(name, _)| name))
        .find(|name| !known.contains(name))
}

/// The most values one feature may hold per frame (a 16384 x 16384 RGB image is 805,306,368).
pub const MAX_VALUES_PER_FRAME: usize = 1 << 30;

/// The widest zero-padded number a path template may ask for (a u64 has 20 digits).
pub const MAX_TEMPLATE_WIDTH: usize = 20;

/// A value for [`fill_template`].
#[derive(Debug, Clone, Copy)]
pub enum TemplateValue<'a> {
    Str(&'a str),
    Int(u64),
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_templates_unknown_field_is_named() {
        let known = ["chunk_index", "file_index"];
        assert_eq!(
            super::unknown_template_field("x/{nope}/file-{file_index:03d}.bin", &known),
            Some("nope")
        );
        assert_eq!(
            super::unknown_template_field(super::DATA_PATH_V30, &known),
            None
        );
        assert_eq!(
            super::unknown_template_field("../{chunk_index}/a", &known),
            None
        );
    }

    #[test]
    fn value_names_come_as_a_list_or_one_named_list() {
        let f = |names: Value| Feature {
            key: "action".into(),
            dtype: "float32".into(),
            shape: vec![2],
            names,
            info: None,
        };
        let want = Some(vec!["x".to_string(), "y".to_string()]);
        assert_eq!(f(serde_json::json!(["x", "y"])).value_names(), want);
        assert_eq!(
            f(serde_json::json!({"motors": ["x", "y"]})).value_names(),
            want
        );
        assert_eq!(f(Value::Null).value_names(), None);
        assert_eq!(
            f(serde_json::json!({"a": ["x"], "b": ["y"]})).value_names(),
            None
        );
        assert_eq!(f(serde_json::json!([1, 2])).value_names(), None);
    }

    use super::*;

    #[test]
    fn templates_fill_like_python_format() {
        let p = fill_template(
            VIDEO_PATH_V30,
            &[
                ("video_key", TemplateValue::Str("observation.images.wrist")),
                ("chunk_index", TemplateValue::Int(1)),
                ("file_index", TemplateValue::Int(23)),
            ],
        )
        .unwrap();
        assert_eq!(p, "videos/observation.images.wrist/chunk-001/file-023.mp4");
        let e = fill_template("data/{nope}.parquet", &[]).unwrap_err();
        assert!(e.contains("unknown field 'nope'"), "{e}");
    }

    #[test]
    fn feature_shapes_whose_product_overflows_are_refused() {
        let info = |shape: &str| -> Info {
            serde_json::from_str(&format!(
                r#"{{"codebase_version": "v3.0", "total_episodes": 0, "total_frames": 0,
                "total_tasks": 0, "fps": 10, "data_path": "d", "features":
                {{"x": {{"dtype": "float32", "shape": {shape}}}}}}}"#
            ))
            .unwrap()
        };
        assert!(info("[7]").feature_list().is_ok());
        let e = info("[4294967296, 4294967296]").feature_list().unwrap_err();
        assert!(e.contains("feature 'x'"), "{e}");
        assert!(info("[1073741825]").feature_list().is_err());
    }

    #[test]
    fn templates_that_leave_the_dataset_or_pad_absurdly_are_refused() {
        let idx = [("episode_chunk", TemplateValue::Int(0))];
        for t in [
            "/etc/passwd",
            "../other/data/chunk-{episode_chunk:03d}.parquet",
            "data/../../{episode_chunk:03d}.parquet",
            "data/{episode_chunk:070000d}.parquet",
        ] {
            assert!(fill_template(t, &idx).is_err(), "{t} was accepted");
        }
        let key = [("video_key", TemplateValue::Str("../../x"))];
        assert!(fill_template("videos/{video_key}/a.mp4", &key).is_err());
        assert_eq!(
            fill_template("d/{episode_chunk:020d}", &idx).unwrap(),
            format!("d/{}", "0".repeat(20))
        );
    }
}
