//! `oxemix.json`, the corpus manifest at a corpus's root: what was built from which mixture,
//! every dataset with its counts and sampling probability, and the corpus-wide action
//! statistics. [`CorpusManifest::read`] checks the format stamp and validates the listing (a
//! name or directory read from disk is never trusted to be a plain directory entry, and no
//! dataset is listed twice); [`CorpusManifest::write`] replaces the file atomically.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use video::FrameRate;

use crate::CorpusError;

/// The corpus manifest's file name, at the corpus root.
pub const CORPUS_MANIFEST: &str = "oxemix.json";

/// The format stamp this oxemix writes and reads.
pub const FORMAT: &str = "oxemix-corpus/1";

/// The whole of `oxemix.json`. Fields the manifests define (`rotation_difference`, `filters`,
/// the quantile method) are kept as the JSON they are written as; keys this version does not
/// know are kept as they are ([`CorpusManifest::other`]) so that a pass that rewrites the file
/// loses nothing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorpusManifest {
    /// [`FORMAT`].
    pub format: String,
    /// `oxemix VERSION`, the tool that wrote it.
    pub tool: String,
    /// The mixture built (its name in the mixture file).
    pub mixture: String,
    /// The mixture file, as given to `build`.
    pub manifest: String,
    /// `sha256:...` of the mixture and every source manifest it names.
    pub manifest_hash: String,
    /// How rotations were differenced (docs/MANIFESTS.md).
    #[serde(default)]
    pub rotation_difference: Value,
    /// `valid` where OpenVLA's padding constants were written as valid values, else `masked`.
    #[serde(default = "masked")]
    pub padding: String,
    /// The mixture's episode filters.
    #[serde(default)]
    pub filters: Value,
    pub sampling: Sampling,
    pub datasets: Vec<DatasetEntry>,
    pub totals: Totals,
    pub stats: CorpusStats,
    /// The part of a sharded build (`{"index": i, "count": n}`); absent in a whole or merged
    /// corpus.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Value>,
    /// How `oxemix verbalize` made the descriptions; absent before it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub verbalize: Option<Value>,
    /// Anything else, kept as read.
    #[serde(flatten)]
    pub other: serde_json::Map<String, Value>,
}

fn masked() -> String {
    "masked".into()
}

/// How the trainer draws datasets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sampling {
    pub alpha: f64,
    pub rule: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    pub episodes: u64,
    pub frames: u64,
    pub hours: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorpusStats {
    /// The valid action values of every dataset merged; `None` (`null`) in a corpus without
    /// any.
    pub action: Option<ActionStats>,
}

/// Per-slot statistics of the valid action values (mask 1) of the whole corpus; NaN (JSON
/// `null`) for a slot without any.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ActionStats {
    pub names: Vec<String>,
    pub over: String,
    /// `merged` (quantiles of the merged histograms) or `min-max-of-datasets` (VLAFlow's).
    pub quantile_method: Value,
    pub quantile_error_bound: String,
    pub count: Vec<u64>,
    #[serde(with = "nan_as_null")]
    pub min: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub max: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub mean: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub std: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub q01: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub q99: Vec<f64>,
    pub binary_slots: Vec<usize>,
    pub normalization: String,
}

impl PartialEq for ActionStats {
    fn eq(&self, o: &ActionStats) -> bool {
        let same = |a: &[f64], b: &[f64]| {
            a.len() == b.len()
                && a.iter()
                    .zip(b)
                    .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
        };
        self.names == o.names
            && self.over == o.over
            && self.quantile_method == o.quantile_method
            && self.quantile_error_bound == o.quantile_error_bound
            && self.count == o.count
            && [
                (&self.min, &o.min),
                (&self.max, &o.max),
                (&self.mean, &o.mean),
                (&self.std, &o.std),
                (&self.q01, &o.q01),
                (&self.q99, &o.q99),
            ]
            .iter()
            .all(|(a, b)| same(a, b))
            && self.binary_slots == o.binary_slots
            && self.normalization == o.normalization
    }
}

/// JSON has no NaN: a slot without statistics is written `null` and read back as NaN.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        let o: Vec<Option<f64>> = v.iter().map(|x| x.is_finite().then_some(*x)).collect();
        o.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        let o: Vec<Option<f64>> = Vec::deserialize(d)?;
        Ok(o.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    }
}

/// `null` read as the type's default (0): how `oxemix report` has always read a missing count or
/// probability.
fn null_as_default<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Default + Deserialize<'de>,
{
    Ok(Option::<T>::deserialize(d)?.unwrap_or_default())
}

/// How many of a dataset's episodes kept their source's video (copied) and how many were
/// encoded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct VideoCounts {
    pub copied: u64,
    pub encoded: u64,
}

impl std::ops::AddAssign for VideoCounts {
    fn add_assign(&mut self, o: VideoCounts) {
        // Counts read back from an oxemix.json are claims: saturating, never a panic.
        self.copied = self.copied.saturating_add(o.copied);
        self.encoded = self.encoded.saturating_add(o.encoded);
    }
}

/// One dataset of the corpus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetEntry {
    pub name: String,
    /// The source group (OXE, OXE-AugE, RoboCOIN, ...), as the mixture names it.
    #[serde(default)]
    pub group: String,
    /// Its directory under the corpus root; `None` (`null`) for a dataset with no episodes.
    pub path: Option<String>,
    /// The source it was built from (a directory or URL).
    pub source: String,
    /// Its source manifest.
    pub manifest: String,
    /// `physical` or `not physical`.
    pub units: String,
    pub robot_type: Option<String>,
    /// The embodiment tag (the mixture entry's, else the manifest's robot type).
    #[serde(default)]
    pub embodiment: Option<String>,
    pub weight: f64,
    /// The episode filters applied to it.
    #[serde(default)]
    pub filters: Value,
    pub episodes: u64,
    pub frames: u64,
    #[serde(default, deserialize_with = "null_as_default")]
    pub quarantined: u64,
    /// Episodes left out by each filter, by its name.
    #[serde(default)]
    pub filtered: BTreeMap<String, u64>,
    #[serde(default)]
    pub video: VideoCounts,
    pub fps: FrameRate,
    pub hours: f64,
    /// Its sampling probability (the datasets' sum to 1).
    #[serde(default, deserialize_with = "null_as_default")]
    pub probability: f64,
    /// Which statistics the per-embodiment normalisation takes for it; absent in a corpus
    /// built before it was recorded (then its group decides, [`StatsKind::of`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats_kind: Option<StatsKind>,
    /// What each of its 14 action slots holds, from its manifest (unit, step or target, frame,
    /// rotation form, gripper convention); absent in a corpus built before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action: Option<Vec<crate::slots::SlotSemantics>>,
}

/// Which statistics the per-embodiment normalisation (VLAFlow's, [`crate::norm::NormMode::Embodiment`])
/// scales a dataset's actions with: its valid values' q01/q99, clipped, or their min/max,
/// unclipped. Chosen per dataset in the mixture (`stats = "min/max"`) and recorded in
/// `oxemix.json` (`datasets[].stats_kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum StatsKind {
    #[serde(rename = "q01/q99")]
    Quantiles,
    #[serde(rename = "min/max")]
    MinMax,
}

impl StatsKind {
    /// The names [`StatsKind::parse`] takes.
    pub const NAMES: &'static [&'static str] = &["q01/q99", "min/max"];

    pub fn parse(s: &str) -> Result<StatsKind, String> {
        match s {
            "q01/q99" => Ok(StatsKind::Quantiles),
            "min/max" => Ok(StatsKind::MinMax),
            _ => Err(format!("unknown statistics '{s}': use q01/q99 or min/max")),
        }
    }

    /// VLAFlow's choice for a source group, where the mixture names none: min/max for
    /// OXE-AugE and RoboCOIN (a group name holding `aug` or `robocoin`, any case), q01/q99
    /// otherwise. Also how a corpus built before `stats_kind` was recorded is read.
    pub fn for_group(group: &str) -> StatsKind {
        let g = group.to_ascii_lowercase();
        if g.contains("aug") || g.contains("robocoin") {
            StatsKind::MinMax
        } else {
            StatsKind::Quantiles
        }
    }

    /// The kind a manifest entry records, else its group's.
    pub fn of(entry: &DatasetEntry) -> StatsKind {
        entry
            .stats_kind
            .unwrap_or_else(|| StatsKind::for_group(&entry.group))
    }
}

/// A dataset of the manifest with its directory checked: `CORPUS/<path>`, or `None` for a
/// dataset with no episodes.
#[derive(Debug, Clone)]
pub struct ListedDataset {
    pub name: String,
    pub root: Option<PathBuf>,
    pub entry: DatasetEntry,
}

impl CorpusManifest {
    /// Reads `corpus/oxemix.json`: an error naming the file if it is missing ("not a finished
    /// corpus"), of another format version (older or newer, said so), or malformed.
    pub fn read(corpus: &Path) -> Result<CorpusManifest, CorpusError> {
        let path = corpus.join(CORPUS_MANIFEST);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| CorpusError::new(&path, format!("not a finished corpus: {e}")))?;
        Self::parse(&path, &text)
    }

    /// [`CorpusManifest::read`] of text already read from `path`.
    pub fn parse(path: &Path, text: &str) -> Result<CorpusManifest, CorpusError> {
        let v: Value = serde_json::from_str(text).map_err(|e| CorpusError::new(path, e))?;
        crate::check_stamp(path, v.get("format").and_then(Value::as_str), FORMAT)?;
        serde_json::from_value(v)
            .map_err(|e| CorpusError::new(path, format!("not an oxemix corpus manifest: {e}")))
    }

    /// Writes the manifest to `corpus/oxemix.json` (temporary file, fsync, rename); a failure
    /// is the writer's error, so a full disk stays one.
    pub fn write(&self, corpus: &Path) -> Result<(), lerobot::writer::WriteError> {
        let path = corpus.join(CORPUS_MANIFEST);
        lerobot::writer::write_atomic(&path, self.to_json().as_bytes())
    }

    /// The manifest as `oxemix.json` holds it (pretty-printed).
    pub fn to_json(&self) -> String {
        // Every field is a string, a number, a list or a map of them: serialising cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// The datasets in order, each name and directory a plain directory entry
    /// ([`lerobot::files::EntryName`]) and none listed twice (by name or by directory: two
    /// passes rewriting one directory at once would destroy it).
    pub fn listed(&self, corpus: &Path) -> Result<Vec<ListedDataset>, CorpusError> {
        let path = corpus.join(CORPUS_MANIFEST);
        let mut listed: Vec<ListedDataset> = Vec::with_capacity(self.datasets.len());
        let mut names: BTreeMap<&str, usize> = BTreeMap::new();
        let mut dirs: BTreeMap<PathBuf, usize> = BTreeMap::new();
        for (i, d) in self.datasets.iter().enumerate() {
            let bad = |reason: String| CorpusError::new(&path, format!("datasets[{i}]: {reason}"));
            lerobot::files::EntryName::new(&d.name).map_err(|e| bad(format!("'name': {e}")))?;
            if let Some(first) = names.insert(&d.name, i) {
                return Err(bad(format!(
                    "the name '{}' is datasets[{first}]'s too: each dataset is listed once",
                    d.name
                )));
            }
            let root = match &d.path {
                None => None,
                Some(p) => {
                    let p = lerobot::files::EntryName::new(p)
                        .map_err(|e| bad(format!("'path': {e}")))?;
                    Some(corpus.join(p.as_str()))
                }
            };
            if let Some(root) = &root {
                if let Some(first) = dirs.insert(root.clone(), i) {
                    return Err(bad(format!(
                        "('{}') is datasets[{first}]'s directory {} again: each dataset is listed once",
                        d.name,
                        root.display()
                    )));
                }
            }
            listed.push(ListedDataset {
                name: d.name.clone(),
                root,
                entry: d.clone(),
            });
        }
        Ok(listed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn minimal(datasets: &str) -> String {
        format!(
            r#"{{"format": "oxemix-corpus/1", "tool": "oxemix 0.1.0", "mixture": "m",
                "manifest": "m.toml", "manifest_hash": "sha256:0",
                "sampling": {{"alpha": 1.0, "rule": "r"}}, "datasets": [{datasets}],
                "totals": {{"episodes": 1, "frames": 2, "hours": 0.5}},
                "stats": {{"action": null}}, "someday": {{"kept": true}}}}"#
        )
    }

    const ONE: &str = r#"{"name": "a", "path": "a", "source": "s", "manifest": "a.toml",
        "units": "physical", "robot_type": null, "weight": 1.0, "episodes": 1, "frames": 2,
        "fps": 15, "hours": 0.5, "probability": 1.0}"#;

    #[test]
    fn a_manifest_reads_back_as_written_with_unknown_keys_kept() {
        let p = Path::new("c/oxemix.json");
        let m = CorpusManifest::parse(p, &minimal(ONE)).unwrap();
        assert_eq!(m.datasets[0].fps.as_f64(), 15.0);
        assert_eq!(
            m.padding, "masked",
            "older manifests without it read as masked"
        );
        assert_eq!(m.other["someday"]["kept"], true);
        let nulls = ONE.replace(
            r#""probability": 1.0"#,
            r#""probability": null, "quarantined": null"#,
        );
        let n = CorpusManifest::parse(p, &minimal(&nulls)).unwrap();
        assert_eq!(
            (n.datasets[0].probability, n.datasets[0].quarantined),
            (0.0, 0)
        );
        let again = CorpusManifest::parse(p, &m.to_json()).unwrap();
        assert_eq!(again, m);
    }

    #[test]
    fn a_listing_with_a_path_outside_or_a_name_twice_is_refused() {
        let p = Path::new("c/oxemix.json");
        let outside = ONE.replace(r#""path": "a""#, r#""path": "../a""#);
        let m = CorpusManifest::parse(p, &minimal(&outside)).unwrap();
        let e = m.listed(Path::new("c")).unwrap_err().to_string();
        assert!(e.contains("datasets[0]") && e.contains("'path'"), "{e}");
        let twice = format!("{ONE}, {}", ONE.replace(r#""path": "a""#, r#""path": "b""#));
        let m = CorpusManifest::parse(p, &minimal(&twice)).unwrap();
        let e = m.listed(Path::new("c")).unwrap_err().to_string();
        assert!(
            e.contains("datasets[1]") && e.contains("listed once"),
            "{e}"
        );
    }

    #[test]
    fn another_version_is_refused_saying_which_is_newer() {
        let p = Path::new("c/oxemix.json");
        let newer = CorpusManifest::parse(p, r#"{"format": "oxemix-corpus/2"}"#)
            .unwrap_err()
            .to_string();
        assert!(
            newer.contains("newer oxemix") && newer.contains("c/oxemix.json"),
            "{newer}"
        );
        let older = CorpusManifest::parse(p, r#"{"format": "oxemix-corpus/0"}"#)
            .unwrap_err()
            .to_string();
        assert!(older.contains("older oxemix"), "{older}");
        let none = CorpusManifest::parse(p, r#"{"datasets": []}"#)
            .unwrap_err()
            .to_string();
        assert!(none.contains("no 'format'"), "{none}");
        let other = CorpusManifest::parse(p, r#"{"format": "something/1"}"#)
            .unwrap_err()
            .to_string();
        assert!(other.contains("is not oxemix-corpus/1"), "{other}");
    }
}
