//! The stamp of a dataset's `latents/` store (`oxemix latents`): its `meta.json` says how the
//! latents were made; docs/LATENTS.md describes the files.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::CorpusError;

/// The latents store's directory inside a dataset.
pub const LATENTS_DIR: &str = "latents";

/// The format stamp of `latents/meta.json` this oxemix writes and reads.
pub const LATENTS_FORMAT: &str = "oxemix-latents/1";

/// The columns of `latents/index.parquet`, in order.
pub const INDEX_COLUMNS: [&str; 7] = [
    "episode_index",
    "frame_index",
    "shard",
    "row",
    "future_frame_index",
    "future_shard",
    "future_row",
];

/// How a store's tokens were pooled before they were stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pool {
    None,
    Avg4,
    Avg16,
}

impl Pool {
    /// The names [`Pool::parse`] takes (and `meta.json` writes).
    pub const NAMES: &'static [&'static str] = &["none", "avg4", "avg16"];

    pub fn parse(s: &str) -> Result<Pool, String> {
        match s {
            "none" => Ok(Pool::None),
            "avg4" => Ok(Pool::Avg4),
            "avg16" => Ok(Pool::Avg16),
            _ => Err(format!("'{s}': use none, avg4 or avg16")),
        }
    }

    /// How many of the encoder's tokens make one stored token.
    pub fn k(self) -> usize {
        match self {
            Pool::None => 1,
            Pool::Avg4 => 4,
            Pool::Avg16 => 16,
        }
    }
}

/// A dataset's `latents/meta.json`: how its latents were made. A store whose meta equals the
/// settings of a new run is kept as it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatentsMeta {
    /// [`LATENTS_FORMAT`].
    pub format: String,
    /// `V-JEPA 2 encoder`.
    pub model: String,
    /// The encoder's configuration, as the `latents` crate writes it (opaque here).
    pub config: Value,
    /// The weights file's name (not the user's directory layout) and its hash.
    pub weights: String,
    pub weights_hash: String,
    /// The camera feature encoded (`observation.images.primary`).
    pub view: String,
    /// A frame's future latent is the one `offset` frames ahead.
    pub offset: u64,
    /// Every `stride`-th frame was encoded (and its future).
    pub stride: u64,
    pub pool: Pool,
    /// `bf16`, `f16` or `f32`.
    pub dtype: String,
    /// The preprocessing pipeline: `robot`, `eval` or `hf`.
    pub preprocess: String,
    /// The encoder's input size, pixels a side.
    pub crop: u64,
    /// Stored tokens per frame (after pooling) and their width.
    pub tokens_per_frame: u64,
    pub hidden: u64,
    /// [`INDEX_COLUMNS`].
    pub index: Vec<String>,
}

impl LatentsMeta {
    /// Reads `path` (a `latents/meta.json`), checking its stamp: an error naming the file for
    /// an older or newer store, one that is not JSON, or one missing a field.
    pub fn read(path: &Path) -> Result<LatentsMeta, CorpusError> {
        let v = read_meta(path)?;
        let meta: LatentsMeta = serde_json::from_value(v).map_err(|e| CorpusError::new(path, e))?;
        if meta.tokens_per_frame == 0 || meta.hidden == 0 {
            return Err(CorpusError::new(
                path,
                "tokens_per_frame and hidden must be > 0",
            ));
        }
        Ok(meta)
    }

    /// Its `meta.json` text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// Reads `path` (a `latents/meta.json`) as JSON, checking its stamp: an error naming the file
/// for an older or newer store, or one that is not JSON.
pub fn read_meta(path: &Path) -> Result<Value, CorpusError> {
    let text = std::fs::read_to_string(path).map_err(|e| CorpusError::new(path, e))?;
    let v: Value = serde_json::from_str(&text).map_err(|e| CorpusError::new(path, e))?;
    crate::check_stamp(
        path,
        v.get("format").and_then(Value::as_str),
        LATENTS_FORMAT,
    )?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_latents_meta_reads_back_as_written_and_a_missing_field_names_the_file() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("meta.json");
        let meta = LatentsMeta {
            format: LATENTS_FORMAT.into(),
            model: "V-JEPA 2 encoder".into(),
            config: serde_json::json!({"hidden_size": 48}),
            weights: "model.safetensors".into(),
            weights_hash: "sha256:00".into(),
            view: "observation.images.primary".into(),
            offset: 2,
            stride: 1,
            pool: Pool::Avg4,
            dtype: "bf16".into(),
            preprocess: "robot".into(),
            crop: 32,
            tokens_per_frame: 1,
            hidden: 48,
            index: INDEX_COLUMNS.iter().map(|c| c.to_string()).collect(),
        };
        std::fs::write(&path, meta.to_json()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(LatentsMeta::read(&path).ok(), Some(meta.clone()));
        let mut v: Value = serde_json::from_str(&meta.to_json()).unwrap_or_default();
        v.as_object_mut().map(|o| o.remove("hidden"));
        std::fs::write(&path, v.to_string()).unwrap_or_else(|e| panic!("{e}"));
        let e = LatentsMeta::read(&path)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("meta.json") && e.contains("hidden"), "{e}");
        assert_eq!(Pool::parse("avg16").map(Pool::k), Ok(16));
    }
}
