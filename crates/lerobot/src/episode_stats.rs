//! The per-episode statistics a v3.0 dataset keeps in `meta/episodes/*.parquet`, as the
//! `stats/<feature>/<statistic>` columns lerobot writes there, read back into [`FeatureStats`].

use std::collections::BTreeMap;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;

use crate::stats::{FeatureStats, QUANTILES};
use crate::{nested_parquet_files, read_parquet, LeRobotDataset, ReadError, Version};

/// One episode's statistics, by feature key.
pub type EpisodeStats = BTreeMap<String, FeatureStats>;

fn err(path: &Path, reason: impl Into<String>) -> ReadError {
    ReadError {
        path: path.to_path_buf(),
        reason: reason.into(),
        errno: None,
    }
}

/// Every value of row `r` of a (nested) list column of floats or integers, flattened.
fn flat_row(col: &ArrayRef, r: usize) -> Option<Vec<f64>> {
    fn flatten(a: &dyn Array, out: &mut Vec<f64>) -> Option<()> {
        match a.data_type() {
            DataType::List(_) => {
                let l = a.as_list::<i32>();
                for i in 0..l.len() {
                    flatten(l.value(i).as_ref(), out)?;
                }
            }
            DataType::Float64 => out.extend(a.as_primitive::<Float64Type>().values().iter()),
            DataType::Float32 => out.extend(
                a.as_primitive::<Float32Type>()
                    .values()
                    .iter()
                    .map(|&v| f64::from(v)),
            ),
            DataType::Int64 => out.extend(
                a.as_primitive::<Int64Type>()
                    .values()
                    .iter()
                    .map(|&v| v as f64),
            ),
            _ => return None,
        }
        Some(())
    }
    let l = col.as_list_opt::<i32>()?;
    if l.is_null(r) {
        return None;
    }
    let mut out = Vec::new();
    flatten(l.value(r).as_ref(), &mut out)?;
    Some(out)
}

/// The features whose statistics a batch of `meta/episodes` holds (a `stats/<key>/mean` column).
fn stat_keys(batch: &RecordBatch) -> Vec<String> {
    batch
        .schema()
        .fields()
        .iter()
        .filter_map(|f| {
            f.name()
                .strip_prefix("stats/")
                .and_then(|k| k.strip_suffix("/mean"))
                .map(str::to_string)
        })
        .collect()
}

/// The statistics of every episode of `ds` (a v3.0 dataset), in the order of `ds.episodes`: each
/// feature that has a `stats/<key>/mean` column, with min, max, mean, std, count and whichever of
/// lerobot's quantiles the file holds (a dataset written before lerobot kept quantiles has none).
/// Camera statistics (shape (3, 1, 1) in the file) come back one value per channel.
pub fn read_episode_stats(ds: &LeRobotDataset) -> Result<Vec<EpisodeStats>, ReadError> {
    let dir = ds.root.join("meta/episodes");
    if ds.version != Version::V30 {
        return Err(err(
            &dir,
            "per-episode statistics are read from a v3.0 dataset's meta/episodes",
        ));
    }
    let visual: Vec<&str> = ds
        .features
        .iter()
        .filter(|f| f.is_visual())
        .map(|f| f.key.as_str())
        .collect();
    let mut by_index: BTreeMap<u64, EpisodeStats> = BTreeMap::new();
    for path in nested_parquet_files(&dir)? {
        for batch in read_parquet(&path)? {
            let keys = stat_keys(&batch);
            for r in 0..batch.num_rows() {
                let mut stats = EpisodeStats::new();
                for key in &keys {
                    let get = |stat: &str| -> Result<Option<Vec<f64>>, ReadError> {
                        let Some(col) = batch.column_by_name(&format!("stats/{key}/{stat}")) else {
                            return Ok(None);
                        };
                        flat_row(col, r).map(Some).ok_or_else(|| {
                            err(
                                &path,
                                format!("row {r}: stats/{key}/{stat} is not a list of numbers"),
                            )
                        })
                    };
                    let need = |stat: &str| -> Result<Vec<f64>, ReadError> {
                        get(stat)?.ok_or_else(|| {
                            err(
                                &path,
                                format!("stats/{key}/mean without stats/{key}/{stat}"),
                            )
                        })
                    };
                    let quantiles: Vec<Vec<f64>> = QUANTILES
                        .iter()
                        .map(|(_, q)| get(q))
                        .collect::<Result<Vec<_>, _>>()?
                        .into_iter()
                        .flatten()
                        .collect();
                    let count = need("count")?;
                    stats.insert(
                        key.clone(),
                        FeatureStats {
                            min: need("min")?,
                            max: need("max")?,
                            mean: need("mean")?,
                            std: need("std")?,
                            count: count.first().copied().unwrap_or(0.0) as u64,
                            quantiles: if quantiles.len() == QUANTILES.len() {
                                quantiles
                            } else {
                                Vec::new()
                            },
                            per_channel: visual.contains(&key.as_str()),
                        },
                    );
                }
                // Keyed by the row's position, as the reader numbers episodes (lerobot's
                // loader takes episode k's metadata from row k).
                by_index.insert(by_index.len() as u64, stats);
            }
        }
    }
    ds.episodes
        .iter()
        .map(|rec| {
            by_index.remove(&rec.episode_index).ok_or_else(|| {
                err(
                    &dir,
                    format!("no statistics for episode {}", rec.episode_index),
                )
            })
        })
        .collect()
}
