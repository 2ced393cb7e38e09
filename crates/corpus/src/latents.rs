//! The stamp of a dataset's `latents/` store (`oxemix latents`): its `meta.json` says how the
//! latents were made; docs/LATENTS.md describes the files.

use std::path::Path;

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

/// Reads `path` (a `latents/meta.json`), checking its stamp: an error naming the file for an
/// older or newer store, or one that is not JSON.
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
