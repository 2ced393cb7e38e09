//! How a corpus's actions are normalised: per dataset, per embodiment or corpus-wide
//! ([`NormMode`]), from the valid-action statistics `oxemix build` keeps in each dataset's
//! `meta/oxemix_stats.json` and `oxemix.json`'s `stats.action`. What the trainer learns from,
//! what `oxemix verbalize`'s integer form is scaled with and what `oxemix report` draws.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::manifest::{nan_as_null, CorpusManifest, DatasetEntry, CORPUS_MANIFEST};
use crate::space::{ACTION_DIM, GRIPPER_SLOTS, VALID_ACTION};

fn err(path: &Path, reason: impl std::fmt::Display) -> String {
    format!("{}: {reason}", path.display())
}

/// `v`'s first [`ACTION_DIM`] values, NaN where it has fewer.
fn padded(v: &[f64]) -> Vec<f64> {
    (0..ACTION_DIM)
        .map(|i| v.get(i).copied().unwrap_or(f64::NAN))
        .collect()
}

/// A corpus's manifest, its path, and its datasets with episodes: (name, root, manifest entry).
pub type Listed = (
    CorpusManifest,
    PathBuf,
    Vec<(String, PathBuf, DatasetEntry)>,
);

/// The manifest of `corpus` and its datasets that have episodes (an error if none has).
pub fn datasets_with_episodes(corpus: &Path) -> Result<Listed, String> {
    let manifest_path = corpus.join(CORPUS_MANIFEST);
    let manifest = CorpusManifest::read(corpus).map_err(|e| e.to_string())?;
    let listed: Vec<(String, PathBuf, DatasetEntry)> = manifest
        .listed(corpus)
        .map_err(|e| e.to_string())?
        .into_iter()
        .filter_map(|d| Some((d.name, d.root?, d.entry)))
        .collect();
    if listed.is_empty() {
        return Err(err(&manifest_path, "the corpus has no datasets"));
    }
    Ok((manifest, manifest_path, listed))
}

/// Which statistics normalise a dataset's actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum NormMode {
    /// Each dataset's own valid-slot q01/q99, clipped (oxemix's default, the finest grouping).
    #[default]
    Dataset,
    /// VLAFlow's: the datasets of one embodiment tag share merged statistics, the minimum of
    /// their lows and the maximum of their highs; q01/q99 clipped for OXE and DROID, min/max
    /// unclipped for OXE-AugE and RoboCOIN.
    Embodiment,
    /// The corpus-wide q01/q99 of `oxemix.json` for every dataset (what the text form clips with).
    Corpus,
}

impl NormMode {
    /// The names [`NormMode::parse`] takes.
    pub const NAMES: &'static [&'static str] = &["dataset", "embodiment", "corpus"];

    pub fn parse(s: &str) -> Result<NormMode, String> {
        match s {
            "dataset" => Ok(NormMode::Dataset),
            "embodiment" => Ok(NormMode::Embodiment),
            "corpus" => Ok(NormMode::Corpus),
            _ => Err(format!(
                "unknown normalisation '{s}': use dataset, embodiment or corpus"
            )),
        }
    }
}

/// The statistics one dataset's actions are normalised with: per slot a low and a high (NaN
/// where no value is valid), and whether values are clipped to them. Equal when every field is,
/// NaN equal to NaN (a slot without statistics in both).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SlotStats {
    /// The group the statistics were merged over (the dataset itself, its embodiment tag, or
    /// the corpus).
    pub group: String,
    /// `q01/q99` or `min/max`.
    pub kind: String,
    /// NaN (JSON `null`) for a slot without valid values.
    #[serde(with = "nan_as_null")]
    pub low: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub high: Vec<f64>,
    pub clip: bool,
}

impl PartialEq for SlotStats {
    fn eq(&self, o: &SlotStats) -> bool {
        let same = |a: &[f64], b: &[f64]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
        };
        self.group == o.group
            && self.kind == o.kind
            && self.clip == o.clip
            && same(&self.low, &o.low)
            && same(&self.high, &o.high)
    }
}

impl SlotStats {
    /// 2 (a - low) / (high - low + 1e-6) - 1, clipped to [-1, 1] where the statistics clip;
    /// gripper slots thresholded at 0.5 to 0 or 1.
    pub fn normalize(&self, slot: usize, a: f64) -> f64 {
        if GRIPPER_SLOTS.contains(&slot) {
            return if a >= 0.5 { 1.0 } else { 0.0 };
        }
        let v = 2.0 * (a - self.low[slot]) / (self.high[slot] - self.low[slot] + 1e-6) - 1.0;
        if self.clip {
            v.clamp(-1.0, 1.0)
        } else {
            v
        }
    }

    /// The inverse of [`SlotStats::normalize`] (gripper slots as the model gives them).
    pub fn denormalize(&self, slot: usize, a_n: f64) -> f64 {
        if GRIPPER_SLOTS.contains(&slot) {
            return a_n;
        }
        0.5 * (a_n + 1.0) * (self.high[slot] - self.low[slot] + 1e-6) + self.low[slot]
    }

    /// Whether `slot` has statistics (some value of it was valid).
    pub fn has(&self, slot: usize) -> bool {
        GRIPPER_SLOTS.contains(&slot) || (self.low[slot].is_finite() && self.high[slot].is_finite())
    }
}

/// Calls `f(i, a)` for every valid action value of `ep`: `i` its index in the frame-major
/// (length x [`ACTION_DIM`]) layout, `a` the value normalised with `norm`. A value is valid where
/// `mask.action` is 1, it is finite and its slot has statistics. What the trainer learns from,
/// and what `oxemix report` draws.
pub fn each_valid_action(
    ep: &lerobot::Episode,
    norm: &SlotStats,
    mut f: impl FnMut(usize, f64),
) -> Result<(), String> {
    let col = |key: &str| {
        ep.numeric
            .get(key)
            .filter(|c| c.width() == ACTION_DIM)
            .ok_or_else(|| format!("{}: no {ACTION_DIM}-wide '{key}'", ep.origin))
    };
    let (action, mask) = (col("action")?, col("mask.action")?);
    for i in 0..ep.length * ACTION_DIM {
        let slot = i % ACTION_DIM;
        let a = action.values.get_f64(i);
        if mask.values.get_f64(i) != 0.0 && a.is_finite() && norm.has(slot) {
            f(i, norm.normalize(slot, a));
        }
    }
    Ok(())
}

/// The normalisation of a run: how it was chosen and each dataset's statistics (what
/// `config.json` records, so predictions go back into each dataset's units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    pub mode: NormMode,
    pub datasets: BTreeMap<String, SlotStats>,
}

/// One dataset's valid-slot statistics from its `meta/oxemix_stats.json`: (q01, q99, min, max).
type ValidStats = [Vec<f64>; 4];

fn valid_stats(root: &Path) -> Result<ValidStats, String> {
    let acc = lerobot::stats::DatasetAccumulators::load(root)?;
    let a = acc.numeric.get(VALID_ACTION).ok_or_else(|| {
        err(
            &root.join("meta/oxemix_stats.json"),
            format!("no '{VALID_ACTION}' (was it made by oxemix build?)"),
        )
    })?;
    let mut out: ValidStats = std::array::from_fn(|_| vec![f64::NAN; ACTION_DIM]);
    for (d, m) in a.moments.iter().enumerate().take(ACTION_DIM) {
        if m.count > 0 {
            out[0][d] = a.histograms[d].quantile(0.01, m.min, m.max);
            out[1][d] = a.histograms[d].quantile(0.99, m.min, m.max);
            out[2][d] = m.min;
            out[3][d] = m.max;
        }
    }
    Ok(out)
}

pub use crate::manifest::StatsKind;

impl Normalization {
    /// The statistics of every listed dataset (name, root, corpus manifest entry) under `mode`.
    pub fn of(
        mode: NormMode,
        manifest: &CorpusManifest,
        manifest_path: &Path,
        listed: &[(String, PathBuf, DatasetEntry)],
    ) -> Result<Normalization, String> {
        let mut datasets = BTreeMap::new();
        match mode {
            NormMode::Corpus => {
                let Some(a) = &manifest.stats.action else {
                    return Err(err(
                        manifest_path,
                        "no stats.action.q01/q99 (was it made by oxemix build?)",
                    ));
                };
                for (name, _, _) in listed {
                    datasets.insert(
                        name.clone(),
                        SlotStats {
                            group: "corpus".into(),
                            kind: "q01/q99".into(),
                            low: padded(&a.q01),
                            high: padded(&a.q99),
                            clip: true,
                        },
                    );
                }
            }
            NormMode::Dataset => {
                for (name, root, _) in listed {
                    let [q01, q99, _, _] = valid_stats(root)?;
                    datasets.insert(
                        name.clone(),
                        SlotStats {
                            group: name.clone(),
                            kind: "q01/q99".into(),
                            low: q01,
                            high: q99,
                            clip: true,
                        },
                    );
                }
            }
            NormMode::Embodiment => {
                // Merge within each tag: the minimum of the lows, the maximum of the highs.
                let mut tags: BTreeMap<String, (bool, Vec<f64>, Vec<f64>)> = BTreeMap::new();
                let mut tag_of = Vec::new();
                for (name, root, entry) in listed {
                    let tag = entry
                        .embodiment
                        .as_deref()
                        .or(entry.robot_type.as_deref())
                        .unwrap_or(name)
                        .to_string();
                    let min_max = StatsKind::of(entry) == StatsKind::MinMax;
                    let [q01, q99, lo, hi] = valid_stats(root)?;
                    let (low, high) = if min_max { (lo, hi) } else { (q01, q99) };
                    let slot = tags.entry(tag.clone()).or_insert_with(|| {
                        (
                            min_max,
                            vec![f64::NAN; ACTION_DIM],
                            vec![f64::NAN; ACTION_DIM],
                        )
                    });
                    if slot.0 != min_max {
                        return Err(err(manifest_path, format!("embodiment '{tag}' holds datasets VLAFlow normalises with q01/q99 and others it normalises with min/max ({name}): give them distinct tags")));
                    }
                    for d in 0..ACTION_DIM {
                        slot.1[d] = slot.1[d].min(low[d]);
                        slot.2[d] = slot.2[d].max(high[d]);
                    }
                    tag_of.push((name.clone(), tag));
                }
                for (name, tag) in tag_of {
                    let (min_max, low, high) = tags[&tag].clone();
                    datasets.insert(
                        name,
                        SlotStats {
                            group: tag,
                            kind: if min_max { "min/max" } else { "q01/q99" }.into(),
                            low,
                            high,
                            clip: !min_max,
                        },
                    );
                }
            }
        }
        Ok(Normalization { mode, datasets })
    }

    /// The statistics `mode` gives every dataset of a built corpus (what a run on it would
    /// normalise with; `oxemix verbalize` writes the integer form with the same).
    pub fn open(corpus: &Path, mode: NormMode) -> Result<Normalization, String> {
        let (manifest, manifest_path, listed) = datasets_with_episodes(corpus)?;
        Normalization::of(mode, &manifest, &manifest_path, &listed)
    }

    /// The statistics of dataset `name`.
    pub fn get(&self, name: &str) -> Option<&SlotStats> {
        self.datasets.get(name)
    }
}
