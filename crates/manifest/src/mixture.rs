//! Mixture manifests: which source datasets a corpus is built from, where their data lies, which
//! source manifest maps each one, its group, embodiment tag and sampling weight, and the named
//! mixtures (subsets with their own weights) a file offers. The format is documented in
//! `docs/MANIFESTS.md`; every error names the file and the line.
//!
//! ```toml
//! [mixture]
//! name = "sample"
//! alpha = 1.0                                  # p_i ~ (w_i * n_i)^alpha
//! groups = ["OXE", "RoboCOIN"]                 # the default mixture (or datasets = [ids])
//!
//! [[dataset]]
//! manifest = "bridge_orig.toml"                # relative to this file
//! data = "{data_root}/bridge_orig/1.0.0"       # relative to this file, or under --data-root
//! group = "OXE"
//!
//! [[dataset]]                                  # one dataset per matching directory
//! id = "robocoin_cobot_magic"
//! manifest = "robocoin_cobot_magic.toml"
//! data = "{data_root}/RoboCOIN_SUB/Agilex_Cobot_Magic*"
//! exclude = ["*storage_towel*"]
//! group = "RoboCOIN"
//!
//! [[dataset]]                                  # one dataset per (directory, robot)
//! id = "oxe_auge"
//! manifest = "oxe_auge_{robot}.toml"
//! data = "{data_root}/OXE_AugE/*_augmented"
//! robots = ["widowx", "ur5e"]
//! group = "OXE-AugE"
//!
//! [mixtures.bridge_only]                       # a named mixture, chosen with --mixture
//! datasets = ["bridge_orig"]
//! weights = { bridge_orig = 2.0 }
//! ```
//!
//! Parsing ([`MixtureFile::parse`]) reads the mixture file only; choosing a mixture
//! ([`MixtureFile::select`]) loads the source manifests of the entries it selects; resolving
//! ([`Selection::resolve`]) lists the directories of those entries' patterns, and no others, so a
//! mixture works for someone who has only its data.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use toml::Spanned;

use crate::filter::{EpisodeFilters, FILTER_NAMES};
use crate::{line_of, ManifestError, RotationDifference, SourceManifest};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MixtureSection {
    name: String,
    #[serde(default)]
    alpha: Option<Spanned<f64>>,
    #[serde(default)]
    description: Option<String>,
    /// The default mixture's entries (ids), with `groups`; a file with named mixtures must
    /// declare its default here or as `[mixtures.default]`.
    #[serde(default)]
    datasets: Option<Spanned<Vec<String>>>,
    #[serde(default)]
    groups: Option<Spanned<Vec<String>>>,
    /// Episode filters of the default mixture: `success`, `instruction` (none by default).
    #[serde(default)]
    filters: Option<Spanned<Vec<String>>>,
    /// Leave out episodes shorter than this many frames.
    #[serde(default)]
    min_length: Option<Spanned<i64>>,
    /// How rotations derived from consecutive poses are expressed in every mixture of the file
    /// that does not say otherwise: `relative` (each manifest's own, the default) or
    /// `euler_difference`. `oxemix build --rotation` overrides it.
    #[serde(default)]
    rotation: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DatasetEntry {
    /// What mixtures call the entry: the `name`, else the manifest's file stem; required for an
    /// entry that expands into several datasets.
    #[serde(default)]
    id: Option<Spanned<String>>,
    manifest: Spanned<String>,
    data: Spanned<String>,
    /// Directory-name patterns (`*`, `?`) a `data` pattern's matches must not match.
    #[serde(default)]
    exclude: Vec<String>,
    /// Expands the entry over robots: `{robot}` in `manifest` (and `embodiment`) takes each in
    /// turn, and each match of `data` becomes one dataset per robot, `<directory>__<robot>`.
    #[serde(default)]
    robots: Option<Spanned<Vec<String>>>,
    #[serde(default)]
    weight: Option<Spanned<f64>>,
    /// The output dataset's directory name; the source manifest's dataset name by default
    /// (the matched directory's name for a pattern).
    #[serde(default)]
    name: Option<Spanned<String>>,
    #[serde(default)]
    split: Option<String>,
    /// The group `oxemix report` counts it under and mixtures select by: DROID, OXE, OXE-AugE,
    /// RoboCOIN or any name; by default the source manifest's own (`[dataset] group`, so DROID's
    /// manifests say DROID), else OXE.
    #[serde(default)]
    group: Option<String>,
    /// The embodiment tag, which datasets share normalisation statistics by (VLAFlow's
    /// per-embodiment merge); the manifest's `robot_type` by default.
    #[serde(default)]
    embodiment: Option<String>,
    /// Which statistics the per-embodiment normalisation takes for it: `q01/q99` (clipped) or
    /// `min/max` (unclipped); by default min/max for a group named like OXE-AugE or RoboCOIN
    /// and q01/q99 otherwise, as VLAFlow normalises them.
    #[serde(default)]
    stats: Option<Spanned<String>>,
    /// The frame rate, for a manifest shared by datasets recorded at different rates; the
    /// manifest's by default, and for a LeRobot pattern each match's own `info.json`.
    #[serde(default)]
    fps: Option<Spanned<f64>>,
    /// Episode filters of this entry alone, applied in every mixture that selects it, on top of
    /// the mixture's own (kuka: VLAFlow's port keeps only its successful episodes).
    #[serde(default)]
    filters: Option<Spanned<Vec<String>>>,
    #[serde(default)]
    min_length: Option<Spanned<i64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NamedMixture {
    #[serde(default)]
    datasets: Option<Spanned<Vec<String>>>,
    #[serde(default)]
    groups: Option<Spanned<Vec<String>>>,
    /// Weights by entry id for this mixture, in place of the entries' own.
    #[serde(default)]
    weights: Option<Spanned<BTreeMap<String, f64>>>,
    #[serde(default)]
    alpha: Option<Spanned<f64>>,
    #[serde(default)]
    description: Option<String>,
    /// This mixture's episode filters (not inherited from `[mixture]`).
    #[serde(default)]
    filters: Option<Spanned<Vec<String>>>,
    #[serde(default)]
    min_length: Option<Spanned<i64>>,
    /// This mixture's rotation convention, in place of `[mixture]`'s.
    #[serde(default)]
    rotation: Option<Spanned<String>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileToml {
    mixture: MixtureSection,
    #[serde(default)]
    dataset: Vec<DatasetEntry>,
    #[serde(default)]
    mixtures: BTreeMap<String, NamedMixture>,
}

/// One `[[dataset]]` entry of a mixture file, as written.
#[derive(Debug, Clone)]
pub struct Entry {
    pub id: String,
    /// The line of its `manifest` key (where errors about the entry point).
    pub line: usize,
    /// The manifest path as written, `{robot}` unexpanded.
    pub manifest: String,
    /// The data path as written, `{data_root}` unexpanded.
    pub data: String,
    pub data_line: usize,
    pub exclude: Vec<String>,
    /// Empty unless the entry expands over robots.
    pub robots: Vec<String>,
    pub weight: f64,
    pub name: Option<String>,
    pub split: String,
    pub group: Option<String>,
    pub embodiment: Option<String>,
    /// The statistics kind the entry asks for (see the raw entry's `stats`).
    pub stats: Option<corpus::norm::StatsKind>,
    pub fps: Option<(f64, usize)>,
    /// The entry's own episode filters (added to the mixture's).
    pub filters: EpisodeFilters,
}

impl Entry {
    /// Whether `data`'s last component is a pattern (one dataset per matching directory).
    pub fn is_pattern(&self) -> bool {
        is_pattern(&self.data)
    }
}

fn is_pattern(s: &str) -> bool {
    s.contains(['*', '?'])
}

/// A mixture file, parsed: its entries and the mixtures it names, nothing read but the file.
#[derive(Debug, Clone)]
pub struct MixtureFile {
    pub path: PathBuf,
    text: String,
    pub name: String,
    pub description: Option<String>,
    pub alpha: f64,
    pub entries: Vec<Entry>,
    /// The `[mixture]` section's episode filters.
    filters: EpisodeFilters,
    /// The `[mixture]` section's rotation convention.
    rotation: Option<RotationDifference>,
    default: Option<Choice>,
    named: BTreeMap<String, Choice>,
}

#[derive(Debug, Clone)]
struct Choice {
    line: usize,
    datasets: Vec<String>,
    groups: Vec<String>,
    weights: BTreeMap<String, f64>,
    alpha: Option<f64>,
    description: Option<String>,
    filters: EpisodeFilters,
    rotation: Option<RotationDifference>,
}

/// The entries a mixture selects, with their manifests loaded and the mixture's weights.
#[derive(Debug, Clone)]
pub struct Selection {
    pub path: PathBuf,
    pub name: String,
    pub description: Option<String>,
    pub alpha: f64,
    /// The episode filters the mixture applies.
    pub filters: EpisodeFilters,
    /// The rotation convention the mixture asks for, if any.
    pub rotation: Option<RotationDifference>,
    /// The selected entries, in file order.
    pub entries: Vec<SelectedEntry>,
    hasher: Sha256,
}

/// An entry a mixture selects.
#[derive(Debug, Clone)]
pub struct SelectedEntry {
    pub entry: Entry,
    /// Its weight in this mixture.
    pub weight: f64,
    /// Its manifest, or one per robot.
    pub manifests: Vec<EntryManifest>,
}

/// A source manifest an entry uses, loaded.
#[derive(Debug, Clone)]
pub struct EntryManifest {
    /// The robot it is for, in an entry with `robots`.
    pub robot: Option<String>,
    pub path: PathBuf,
    pub manifest: SourceManifest,
}

/// One source dataset of a mixture, resolved.
#[derive(Debug, Clone)]
pub struct MixtureDataset {
    /// The output dataset's directory name inside the corpus.
    pub name: String,
    /// The id of the `[[dataset]]` entry it comes from.
    pub entry: String,
    pub weight: f64,
    /// Where the reader finds it: the directory (or file), or for a remote source the local
    /// directory standing for it (see [`store::view`]).
    pub data: PathBuf,
    /// The data as provenance records it: relative to the data root for a `{data_root}` entry
    /// (so where the data lives changes no byte of the output), else as resolved (a path or a
    /// URL).
    pub source: String,
    pub split: String,
    pub group: String,
    /// The embodiment tag (see [`Entry::embodiment`]).
    pub embodiment: String,
    /// The statistics the per-embodiment normalisation takes for it: the entry's, else its
    /// group's ([`corpus::norm::StatsKind::for_group`]).
    pub stats_kind: corpus::norm::StatsKind,
    /// The episode filters applied to it: the mixture's and its entry's own.
    pub filters: EpisodeFilters,
    pub manifest_path: PathBuf,
    pub manifest: SourceManifest,
}

/// A mixture manifest, resolved: the datasets to build, in order.
#[derive(Debug, Clone)]
pub struct Mixture {
    pub path: PathBuf,
    /// The mixture's name, or the named mixture's when one was chosen.
    pub name: String,
    pub description: Option<String>,
    pub alpha: f64,
    /// The episode filters the build applies to every dataset (each dataset's own, with its
    /// entry's, are [`MixtureDataset::filters`]).
    pub filters: EpisodeFilters,
    /// The rotation convention the mixture asks for (`None`: each manifest's own).
    pub rotation: Option<RotationDifference>,
    pub datasets: Vec<MixtureDataset>,
    /// SHA-256 over the mixture file, the chosen mixture, every source manifest it uses and the
    /// name of every dataset it resolved to, in order (not their paths, which differ between
    /// machines that mount the data elsewhere).
    pub hash: String,
}

/// `a/b/../c` as `a/c`, without touching the file system (so the paths recorded in a corpus say
/// where the data is, whatever the working directory's links).
fn lexical(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            c => out.push(c),
        }
    }
    out
}

/// Whether `name` matches `pattern`, where `*` is any run of characters and `?` any one.
pub fn wildcard_match(pattern: &str, name: &str) -> bool {
    let p: Vec<char> = pattern.chars().collect();
    let n: Vec<char> = name.chars().collect();
    // Greedy with one backtrack point: the last `*` seen.
    let (mut i, mut j) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while j < n.len() {
        if i < p.len() && (p[i] == '?' || p[i] == n[j]) {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some((i, j));
            i += 1;
        } else if let Some((si, sj)) = star {
            i = si + 1;
            j = sj + 1;
            star = Some((si, sj + 1));
        } else {
            return false;
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

fn number(v: &Option<Spanned<f64>>, what: &str) -> Result<Option<(f64, usize)>, (usize, String)> {
    match v {
        Some(x) if !(x.get_ref().is_finite() && *x.get_ref() >= 0.0) => {
            Err((x.span().start, format!("{what} must be a number >= 0")))
        }
        Some(x) => Ok(Some((*x.get_ref(), x.span().start))),
        None => Ok(None),
    }
}

impl MixtureFile {
    pub fn load(path: &Path) -> Result<MixtureFile, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|e| ManifestError {
            path: path.to_path_buf(),
            line: 0,
            reason: e.to_string(),
        })?;
        Self::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<MixtureFile, ManifestError> {
        let fail = |offset: usize, reason: String| ManifestError {
            path: path.to_path_buf(),
            line: line_of(text, offset),
            reason,
        };
        let file: FileToml = toml::from_str(text).map_err(|e| {
            // A source manifest (one dataset's mapping: `[dataset]` with a `source`, `[arm.*]`)
            // given where a mixture belongs: say what each is, not only the first odd key.
            let source_manifest = toml::from_str::<toml::Table>(text).is_ok_and(|t| {
                t.get("dataset")
                    .and_then(|d| d.as_table())
                    .is_some_and(|d| d.contains_key("source"))
                    && (t.contains_key("arm") || t.contains_key("cameras"))
            });
            let mut reason = e.message().to_string();
            if source_manifest {
                reason.push_str(
                    "; this is a source manifest (one dataset's mapping into the 14-D space), and --manifest takes a mixture manifest, which names source manifests and their data in [[dataset]] entries (manifests/sample.toml is one; `oxemix convert SRC --manifest` takes a source manifest)",
                );
            }
            fail(e.span().map(|s| s.start).unwrap_or(0), reason)
        })?;
        let alpha = number(&file.mixture.alpha, "alpha")
            .map_err(|(at, r)| fail(at, r))?
            .map_or(1.0, |a| a.0);
        let filters = |names: &Option<Spanned<Vec<String>>>,
                       min_length: &Option<Spanned<i64>>|
         -> Result<EpisodeFilters, ManifestError> {
            let mut f = EpisodeFilters::default();
            if let Some(n) = names {
                for name in n.get_ref() {
                    match name.as_str() {
                        "success" => f.success = true,
                        "instruction" => f.instruction = true,
                        other => {
                            return Err(fail(
                                n.span().start,
                                format!("unknown filter '{other}' (expected one of {FILTER_NAMES:?}, and `min_length = N`)"),
                            ))
                        }
                    }
                }
            }
            if let Some(m) = min_length {
                if *m.get_ref() < 1 {
                    return Err(fail(
                        m.span().start,
                        "min_length is a number of frames >= 1".into(),
                    ));
                }
                f.min_length = Some(*m.get_ref() as u64);
            }
            Ok(f)
        };
        let rotation =
            |r: &Option<Spanned<String>>| -> Result<Option<RotationDifference>, ManifestError> {
                match r {
                None => Ok(None),
                Some(r) => match r.get_ref().as_str() {
                    "relative" => Ok(Some(RotationDifference::Relative)),
                    "euler_difference" | "euler-difference" => {
                        Ok(Some(RotationDifference::EulerDifference))
                    }
                    other => Err(fail(
                        r.span().start,
                        format!("unknown rotation '{other}' (expected relative or euler_difference)"),
                    )),
                },
            }
            };
        let mut entries: Vec<Entry> = Vec::new();
        for e in &file.dataset {
            let at = e.manifest.span().start;
            let robots = e.robots.as_ref().map(|r| r.get_ref().clone());
            let expands = is_pattern(e.data.get_ref()) || robots.is_some();
            let stem = Path::new(e.manifest.get_ref())
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let id = match (&e.id, &e.name) {
                (Some(id), _) => id.get_ref().clone(),
                (None, _) if expands => {
                    return Err(fail(
                        at,
                        "an entry with a `data` pattern or `robots` needs an `id` (what mixtures call it)".into(),
                    ))
                }
                (None, Some(n)) => n.get_ref().clone(),
                (None, None) => stem,
            };
            if expands && e.name.is_some() {
                return Err(fail(
                    e.name.as_ref().map_or(at, |n| n.span().start),
                    "an entry that expands into several datasets names each after its directory; drop `name`".into(),
                ));
            }
            if let Some(r) = &e.robots {
                if r.get_ref().is_empty() {
                    return Err(fail(r.span().start, "`robots` is empty".into()));
                }
                for robot in r.get_ref() {
                    if let Err(why) = lerobot::files::EntryName::new(robot) {
                        return Err(fail(r.span().start, format!("robot '{robot}': {why}")));
                    }
                }
                if !e.manifest.get_ref().contains("{robot}") {
                    return Err(fail(
                        at,
                        "an entry with `robots` takes one manifest per robot: put `{robot}` in its path".into(),
                    ));
                }
            } else if e.manifest.get_ref().contains("{robot}") {
                return Err(fail(
                    at,
                    "`{robot}` in a manifest path needs `robots`".into(),
                ));
            }
            let data = e.data.get_ref();
            if let Some(parent) = Path::new(data).parent() {
                if is_pattern(&parent.to_string_lossy()) {
                    return Err(fail(
                        e.data.span().start,
                        format!("'{data}': only the last component may be a pattern"),
                    ));
                }
            }
            if !e.exclude.is_empty() && !is_pattern(data) {
                return Err(fail(
                    e.data.span().start,
                    "`exclude` needs a `data` pattern to exclude from".into(),
                ));
            }
            if entries.iter().any(|x| x.id == id) {
                return Err(fail(
                    at,
                    format!("entry '{id}' appears twice; give one an `id` (or `name`) of its own"),
                ));
            }
            let group = e.group.clone().or_else(|| {
                let base = path.parent().unwrap_or(Path::new("."));
                manifest_group(base, e.manifest.get_ref(), robots.as_deref().unwrap_or(&[]))
            });
            entries.push(Entry {
                id,
                line: line_of(text, at),
                manifest: e.manifest.get_ref().clone(),
                data: data.clone(),
                data_line: line_of(text, e.data.span().start),
                exclude: e.exclude.clone(),
                robots: robots.unwrap_or_default(),
                weight: number(&e.weight, "weight")
                    .map_err(|(at, r)| fail(at, r))?
                    .map_or(1.0, |w| w.0),
                name: e.name.as_ref().map(|n| n.get_ref().clone()),
                split: e.split.clone().unwrap_or_else(|| "train".into()),
                group,
                embodiment: e.embodiment.clone(),
                stats: match &e.stats {
                    None => None,
                    Some(s) => Some(
                        corpus::norm::StatsKind::parse(s.get_ref())
                            .map_err(|r| fail(s.span().start, r))?,
                    ),
                },
                fps: number(&e.fps, "fps")
                    .map_err(|(at, r)| fail(at, r))?
                    .map(|(f, at)| (f, line_of(text, at))),
                filters: filters(&e.filters, &e.min_length)?,
            });
        }
        let choice = |line: usize,
                      datasets: &Option<Spanned<Vec<String>>>,
                      groups: &Option<Spanned<Vec<String>>>,
                      weights: Option<&Spanned<BTreeMap<String, f64>>>,
                      alpha: &Option<Spanned<f64>>,
                      description: &Option<String>,
                      filters: EpisodeFilters,
                      rotation: Option<RotationDifference>|
         -> Result<Choice, ManifestError> {
            let ids = datasets
                .as_ref()
                .map(|d| d.get_ref().clone())
                .unwrap_or_default();
            for id in &ids {
                if !entries.iter().any(|e| &e.id == id) {
                    let at = datasets.as_ref().map_or(0, |d| d.span().start);
                    return Err(fail(at, format!("'{id}' is no [[dataset]] entry's id")));
                }
            }
            let gs = groups
                .as_ref()
                .map(|g| g.get_ref().clone())
                .unwrap_or_default();
            for g in &gs {
                if !entries.iter().any(|e| entry_group(e) == *g) {
                    let at = groups.as_ref().map_or(0, |d| d.span().start);
                    return Err(fail(at, format!("no [[dataset]] entry is in group '{g}'")));
                }
            }
            let mut w = BTreeMap::new();
            if let Some(ws) = weights {
                for (id, &v) in ws.get_ref() {
                    if !(v.is_finite() && v >= 0.0) {
                        return Err(fail(
                            ws.span().start,
                            format!("weight of '{id}' must be a number >= 0"),
                        ));
                    }
                    w.insert(id.clone(), v);
                }
            }
            Ok(Choice {
                line,
                datasets: ids,
                groups: gs,
                weights: w,
                alpha: number(alpha, "alpha")
                    .map_err(|(at, r)| fail(at, r))?
                    .map(|a| a.0),
                description: description.clone(),
                filters,
                rotation,
            })
        };
        let m = &file.mixture;
        let declared = m.datasets.is_some() || m.groups.is_some();
        let mut default = if declared {
            let at = m
                .datasets
                .as_ref()
                .or(m.groups.as_ref())
                .map_or(0, |d| d.span().start);
            Some(choice(
                line_of(text, at),
                &m.datasets,
                &m.groups,
                None,
                &None,
                &m.description,
                filters(&m.filters, &m.min_length)?,
                rotation(&m.rotation)?,
            )?)
        } else {
            None
        };
        let mut named = BTreeMap::new();
        for (name, n) in &file.mixtures {
            let at = n
                .datasets
                .as_ref()
                .or(n.groups.as_ref())
                .map(|d| d.span().start)
                .ok_or_else(|| {
                    fail(
                        0,
                        format!("mixture '{name}' selects nothing: give it `datasets` or `groups`"),
                    )
                })?;
            let c = choice(
                line_of(text, at),
                &n.datasets,
                &n.groups,
                n.weights.as_ref(),
                &n.alpha,
                &n.description,
                filters(&n.filters, &n.min_length)?,
                rotation(&n.rotation)?.or(rotation(&m.rotation)?),
            )?;
            if name == "default" {
                if declared {
                    return Err(fail(
                        at,
                        "the default mixture is declared twice ([mixture] and [mixtures.default])"
                            .into(),
                    ));
                }
                default = Some(c.clone());
            }
            named.insert(name.clone(), c);
        }
        if default.is_none() && !named.is_empty() {
            return Err(fail(
                0,
                "a file with named mixtures declares its default: `datasets` or `groups` under [mixture], or [mixtures.default]".into(),
            ));
        }
        if entries.is_empty() {
            return Err(fail(0, "the mixture has no datasets".into()));
        }
        Ok(MixtureFile {
            path: path.to_path_buf(),
            text: text.to_string(),
            name: m.name.clone(),
            description: m.description.clone(),
            alpha,
            entries,
            filters: filters(&m.filters, &m.min_length)?,
            rotation: rotation(&m.rotation)?,
            default,
            named,
        })
    }

    /// The named mixtures, in name order.
    pub fn mixture_names(&self) -> Vec<&str> {
        self.named.keys().map(String::as_str).collect()
    }

    /// The entries mixture `select` (the default one with `None`) uses, with its weights, and
    /// their source manifests loaded. Nothing under the data root is read.
    pub fn select(&self, select: Option<&str>) -> Result<Selection, ManifestError> {
        let fail = |line: usize, reason: String| ManifestError {
            path: self.path.clone(),
            line,
            reason,
        };
        let (name, choice) = match select {
            Some(s) => match self.named.get(s) {
                Some(c) => (s.to_string(), Some(c)),
                None if s == self.name => (s.to_string(), self.default.as_ref()),
                None => {
                    let names = self.mixture_names();
                    let hint = super::closest(s, names.iter().copied())
                        .map(|n| format!("; did you mean '{n}'?"))
                        .unwrap_or_default();
                    return Err(fail(
                        0,
                        format!(
                            "no mixture '{s}' (this file names: {}){hint}",
                            names.join(", ")
                        ),
                    ));
                }
            },
            None => (self.name.clone(), self.default.as_ref()),
        };
        let picked: Vec<&Entry> = match choice {
            None => self.entries.iter().collect(),
            Some(c) => self
                .entries
                .iter()
                .filter(|e| c.datasets.contains(&e.id) || c.groups.contains(&entry_group(e)))
                .collect(),
        };
        if let Some(c) = choice {
            for id in c.weights.keys() {
                if !picked.iter().any(|e| &e.id == id) {
                    return Err(fail(
                        c.line,
                        format!("mixture '{name}' weights '{id}', which it does not select"),
                    ));
                }
            }
        }
        let mut hasher = Sha256::new();
        hasher.update(self.text.as_bytes());
        hasher.update(name.as_bytes());
        let base = self.path.parent().unwrap_or(Path::new("."));
        let mut entries = Vec::new();
        for e in picked {
            let robots: Vec<Option<String>> = if e.robots.is_empty() {
                vec![None]
            } else {
                e.robots.iter().cloned().map(Some).collect()
            };
            let mut manifests = Vec::new();
            for robot in robots {
                let rel = match &robot {
                    Some(r) => e.manifest.replace("{robot}", r),
                    None => e.manifest.clone(),
                };
                let mpath = lexical(&base.join(&rel));
                let manifest = SourceManifest::load(&mpath).map_err(|err| {
                    if err.line == 0 {
                        fail(e.line, err.to_string())
                    } else {
                        err
                    }
                })?;
                hasher.update(std::fs::read(&mpath).map_err(|err| fail(e.line, err.to_string()))?);
                manifests.push(EntryManifest {
                    robot,
                    path: mpath,
                    manifest,
                });
            }
            let weight = choice
                .and_then(|c| c.weights.get(&e.id).copied())
                .unwrap_or(e.weight);
            entries.push(SelectedEntry {
                entry: e.clone(),
                weight,
                manifests,
            });
        }
        Ok(Selection {
            path: self.path.clone(),
            description: choice.and_then(|c| c.description.clone()).or_else(|| {
                if select.is_none() {
                    self.description.clone()
                } else {
                    None
                }
            }),
            alpha: choice.and_then(|c| c.alpha).unwrap_or(self.alpha),
            filters: choice.map_or_else(|| self.filters.clone(), |c| c.filters.clone()),
            rotation: choice.map_or(self.rotation, |c| c.rotation),
            name,
            entries,
            hasher,
        })
    }
}

/// The group of entries that name none and whose manifest names none.
const DEFAULT_GROUP: &str = "OXE";

fn entry_group(e: &Entry) -> String {
    e.group.clone().unwrap_or_else(|| DEFAULT_GROUP.into())
}

/// The group the source manifest of `manifest` (relative to `base`; with `{robot}`, its first
/// robot's) declares, if it can be read and does. A manifest that cannot be read says so when
/// the entry's manifests are loaded, with its own error.
fn manifest_group(base: &Path, manifest: &str, robots: &[String]) -> Option<String> {
    #[derive(serde::Deserialize)]
    struct File {
        dataset: Dataset,
    }
    #[derive(serde::Deserialize)]
    struct Dataset {
        group: Option<String>,
    }
    let rel = match robots.first() {
        Some(r) => manifest.replace("{robot}", r),
        None => manifest.to_string(),
    };
    let text = std::fs::read_to_string(lexical(&base.join(rel))).ok()?;
    toml::from_str::<File>(&text).ok()?.dataset.group
}

impl Selection {
    /// The datasets of the selected entries: `{data_root}` replaced and each pattern listed.
    /// A pattern that matches nothing, or matches a directory that is not a dataset, is an error
    /// naming the entry's line.
    pub fn resolve(mut self, data_root: Option<&Path>) -> Result<Mixture, ManifestError> {
        let fail = |line: usize, reason: String| ManifestError {
            path: self.path.clone(),
            line,
            reason,
        };
        let base = self.path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let mut datasets: Vec<MixtureDataset> = Vec::new();
        for SelectedEntry {
            entry: e,
            weight,
            manifests,
        } in &self.entries
        {
            // The data below the root, as provenance names it.
            let mut below_root = None;
            let data = if e.data.contains("{data_root}") {
                let Some(root) = data_root else {
                    return Err(fail(
                        e.data_line,
                        format!("'{}' needs --data-root (or OXEMIX_DATA_ROOT)", e.data),
                    ));
                };
                below_root = Some(
                    e.data
                        .replace("{data_root}", "")
                        .trim_start_matches('/')
                        .to_string(),
                );
                let root = root.to_string_lossy();
                PathBuf::from(e.data.replace("{data_root}", root.trim_end_matches('/')))
            } else if store::is_remote(&e.data) {
                PathBuf::from(&e.data)
            } else {
                lexical(&base.join(&e.data))
            };
            let kind = manifests[0].manifest.source;
            let data_str = data.to_string_lossy().into_owned();
            let remote = store::is_remote(&data_str);
            let open_remote = |url: &str| -> Result<PathBuf, ManifestError> {
                let opened = if kind.is_one_file(url) {
                    store::open_file(url)
                } else {
                    store::open_dir(url)
                };
                opened.map_err(|err| fail(e.data_line, format!("entry '{}': {err}", e.id)))
            };
            // (directory, its name) per dataset directory the entry stands for.
            let dirs: Vec<(PathBuf, Option<String>)> = if remote && e.is_pattern() {
                let (parent, pattern) = data_str.rsplit_once('/').unwrap_or((&data_str, ""));
                let listing = store::list_dirs(parent).map_err(|err| {
                    fail(
                        e.data_line,
                        format!("entry '{}': cannot list {parent}: {err}", e.id),
                    )
                })?;
                let names: Vec<String> = listing
                    .into_iter()
                    .filter(|n| {
                        wildcard_match(pattern, n)
                            && !e.exclude.iter().any(|x| wildcard_match(x, n))
                    })
                    .collect();
                if names.is_empty() {
                    return Err(fail(
                        e.data_line,
                        format!(
                            "entry '{}': '{pattern}' matches no directory in {parent}",
                            e.id
                        ),
                    ));
                }
                let mut dirs = Vec::new();
                for n in names {
                    let url = format!("{parent}/{n}");
                    let dir = open_remote(&url)?;
                    if let Some(why) = kind.not_a_dataset(&dir) {
                        return Err(fail(
                            e.data_line,
                            format!(
                                "entry '{}': {url} matches '{pattern}' but is not a dataset ({why})",
                                e.id
                            ),
                        ));
                    }
                    dirs.push((dir, Some(n)));
                }
                dirs
            } else if remote {
                vec![(open_remote(&data_str)?, None)]
            } else if e.is_pattern() {
                let parent = data.parent().unwrap_or(Path::new(".")).to_path_buf();
                let pattern = data
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                let listing = std::fs::read_dir(&parent).map_err(|err| {
                    fail(
                        e.data_line,
                        format!("entry '{}': cannot list {}: {err}", e.id, parent.display()),
                    )
                })?;
                let mut names = Vec::new();
                for d in listing {
                    let d = d.map_err(|err| {
                        fail(
                            e.data_line,
                            format!("entry '{}': listing {}: {err}", e.id, parent.display()),
                        )
                    })?;
                    let Ok(n) = d.file_name().into_string() else {
                        continue;
                    };
                    if wildcard_match(&pattern, &n)
                        && !e.exclude.iter().any(|x| wildcard_match(x, &n))
                        && d.path().is_dir()
                    {
                        names.push(n);
                    }
                }
                names.sort();
                if names.is_empty() {
                    return Err(fail(
                        e.data_line,
                        format!(
                            "entry '{}': '{}' matches no directory in {}",
                            e.id,
                            pattern,
                            parent.display()
                        ),
                    ));
                }
                let mut dirs = Vec::new();
                for n in names {
                    let dir = parent.join(&n);
                    if let Some(why) = kind.not_a_dataset(&dir) {
                        return Err(fail(
                            e.data_line,
                            format!(
                                "entry '{}': {} matches '{pattern}' but is not a dataset ({why})",
                                e.id,
                                dir.display()
                            ),
                        ));
                    }
                    dirs.push((dir, Some(n)));
                }
                dirs
            } else {
                vec![(data, None)]
            };
            for (dir, dir_name) in dirs {
                // A pattern's matches run at the rate their own metadata says, where it does.
                let declared = match (&dir_name, e.fps) {
                    (Some(_), None) => kind.declared_fps(&dir),
                    _ => None,
                };
                let own_fps = match declared {
                    Some(fps) => {
                        let (fps, file) = fps
                            .map_err(|err| fail(e.data_line, format!("entry '{}': {err}", e.id)))?;
                        Some((fps, e.data_line, file.display().to_string()))
                    }
                    _ => e.fps.map(|(f, line)| (f, line, "the entry".to_string())),
                };
                for EntryManifest {
                    robot,
                    path: mpath,
                    manifest,
                } in manifests
                {
                    let mut manifest = manifest.clone();
                    if let Some((f, line, from)) = &own_fps {
                        manifest.fps = video::FrameRate::from_f64(*f).ok_or_else(|| {
                            fail(
                                *line,
                                format!("fps {f} (from {from}) is not {}", video::NOT_A_RATE),
                            )
                        })?;
                    }
                    let name = match (&dir_name, robot, &e.name) {
                        (Some(d), Some(r), _) => format!("{d}__{r}"),
                        (Some(d), None, _) => d.clone(),
                        (None, Some(r), _) => format!("{}__{r}", e.id),
                        (None, None, Some(n)) => n.clone(),
                        (None, None, None) => manifest.name.clone(),
                    };
                    if let Err(why) = lerobot::files::EntryName::new(&name) {
                        return Err(fail(
                            e.line,
                            format!("'{name}' cannot name a dataset directory: {why}"),
                        ));
                    }
                    if datasets.iter().any(|d| d.name == name) {
                        return Err(fail(
                            e.line,
                            format!("dataset '{name}' appears twice; give one a different `name`"),
                        ));
                    }
                    let embodiment = match (&e.embodiment, robot) {
                        (Some(t), Some(r)) => t.replace("{robot}", r),
                        (Some(t), None) => t.clone(),
                        (None, _) => manifest
                            .robot_type
                            .clone()
                            .unwrap_or_else(|| manifest.name.clone()),
                    };
                    // The names, not the paths: machines that mount the data root elsewhere
                    // build shards of one corpus.
                    self.hasher.update(name.as_bytes());
                    self.hasher.update([0]);
                    let source = match (&below_root, &dir_name) {
                        (Some(rel), Some(n)) => match rel.rsplit_once('/') {
                            Some((parent, _)) => format!("{parent}/{n}"),
                            None => n.clone(),
                        },
                        (Some(rel), None) => rel.clone(),
                        (None, Some(n)) if remote => {
                            format!("{}/{n}", data_str.rsplit_once('/').map_or("", |p| p.0))
                        }
                        (None, None) if remote => data_str.clone(),
                        (None, _) => dir.display().to_string(),
                    };
                    datasets.push(MixtureDataset {
                        name,
                        entry: e.id.clone(),
                        weight: *weight,
                        data: dir.clone(),
                        source,
                        split: e.split.clone(),
                        group: entry_group(e),
                        embodiment,
                        stats_kind: e
                            .stats
                            .unwrap_or_else(|| corpus::norm::StatsKind::for_group(&entry_group(e))),
                        filters: self.filters.union(&e.filters),
                        manifest_path: mpath.clone(),
                        manifest,
                    });
                }
            }
        }
        if datasets.is_empty() {
            return Err(fail(0, format!("mixture '{}' has no datasets", self.name)));
        }
        Ok(Mixture {
            path: self.path,
            name: self.name,
            description: self.description,
            alpha: self.alpha,
            filters: self.filters,
            rotation: self.rotation,
            datasets,
            hash: format!("sha256:{:x}", self.hasher.finalize()),
        })
    }
}

impl Mixture {
    /// Loads `path`, chooses mixture `select` (the file's default with `None`) and resolves it
    /// against `data_root`, which replaces `{data_root}` in data paths.
    pub fn load(
        path: &Path,
        select: Option<&str>,
        data_root: Option<&Path>,
    ) -> Result<Mixture, ManifestError> {
        MixtureFile::load(path)?.select(select)?.resolve(data_root)
    }

    pub fn parse(
        path: &Path,
        text: &str,
        select: Option<&str>,
        data_root: Option<&Path>,
    ) -> Result<Mixture, ManifestError> {
        MixtureFile::parse(path, text)?
            .select(select)?
            .resolve(data_root)
    }
}

/// Sampling probabilities p_i proportional to (w_i * n_i)^alpha (SPEC section 7). With alpha 0
/// every dataset with frames and a positive weight is equally likely.
pub fn sampling_probabilities(weights: &[f64], frames: &[u64], alpha: f64) -> Vec<f64> {
    let raw: Vec<f64> = weights
        .iter()
        .zip(frames)
        .map(|(&w, &n)| {
            let x = w * n as f64;
            if x > 0.0 {
                x.powf(alpha)
            } else {
                0.0
            }
        })
        .collect();
    let total: f64 = raw.iter().sum();
    if total > 0.0 {
        raw.iter().map(|r| r / total).collect()
    } else {
        vec![0.0; raw.len()]
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn probabilities_follow_weight_times_frames_to_the_alpha() {
        let p = sampling_probabilities(&[1.0, 1.0, 2.0], &[100, 300, 100], 1.0);
        assert_eq!(p, vec![100.0 / 600.0, 300.0 / 600.0, 200.0 / 600.0]);
        let p = sampling_probabilities(&[1.0, 1.0], &[100, 400], 0.5);
        assert!((p[0] - 1.0 / 3.0).abs() < 1e-12 && (p[1] - 2.0 / 3.0).abs() < 1e-12);
        let p = sampling_probabilities(&[1.0, 0.0, 1.0], &[10, 10, 0], 0.0);
        assert_eq!(p, vec![1.0, 0.0, 0.0]);
    }

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// An entry's filters add to every mixture's that selects it; `rotation` is `[mixture]`'s
    /// in every named mixture that gives none; a wrong name in either is an error at its line.
    #[test]
    fn entry_filters_and_the_rotation_convention() {
        let dir = tempfile::tempdir().unwrap();
        let m = Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../manifests/bridge_orig.toml");
        let text = |entry: &str, rotation: &str| {
            format!(
                "[mixture]\nname = \"t\"\ndatasets = [\"bridge_orig\"]\n{rotation}\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"/b\"\n{entry}\n\n[mixtures.f]\ndatasets = [\"bridge_orig\"]\nfilters = [\"instruction\"]\nmin_length = 3\n\n[mixtures.r]\ndatasets = [\"bridge_orig\"]\nrotation = \"relative\"\n",
                m.display()
            )
        };
        let p = write(
            dir.path(),
            "m.toml",
            &text(
                "filters = [\"success\"]\nmin_length = 5",
                "rotation = \"euler_difference\"",
            ),
        );
        let plain = Mixture::load(&p, None, None).unwrap();
        assert!(plain.datasets[0].filters.success && !plain.filters.success);
        assert_eq!(plain.datasets[0].filters.min_length, Some(5));
        assert_eq!(plain.rotation, Some(RotationDifference::EulerDifference));
        let f = Mixture::load(&p, Some("f"), None).unwrap();
        let got = &f.datasets[0].filters;
        assert!(
            got.success && got.instruction && got.min_length == Some(5),
            "{got:?}"
        );
        assert_eq!(f.rotation, Some(RotationDifference::EulerDifference));
        let r = Mixture::load(&p, Some("r"), None).unwrap();
        assert_eq!(r.rotation, Some(RotationDifference::Relative));

        let p = write(dir.path(), "e.toml", &text("filters = [\"sucess\"]", ""));
        let err = Mixture::load(&p, None, None).unwrap_err().to_string();
        assert!(
            err.contains("e.toml:9:") && err.contains("unknown filter 'sucess'"),
            "{err}"
        );
        let p = write(dir.path(), "r.toml", &text("", "rotation = \"euler\""));
        let err = Mixture::load(&p, None, None).unwrap_err().to_string();
        assert!(
            err.contains("r.toml:4:") && err.contains("unknown rotation 'euler'"),
            "{err}"
        );
    }

    /// The statistics kind is data: an entry's `stats`, else its group's VLAFlow choice; a
    /// wrong name is an error at its line.
    #[test]
    fn an_entrys_statistics_kind_is_its_own_else_its_groups() {
        use corpus::norm::StatsKind;
        let dir = tempfile::tempdir().unwrap();
        let m = Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../manifests/bridge_orig.toml");
        let text = |entry: &str| {
            format!(
                "[mixture]\nname = \"t\"\ndatasets = [\"bridge_orig\"]\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"/b\"\n{entry}\n",
                m.display()
            )
        };
        for (entry, want) in [
            ("", StatsKind::Quantiles),
            ("group = \"OXE-AugE\"", StatsKind::MinMax),
            (
                "group = \"RoboCOIN\"\nstats = \"q01/q99\"",
                StatsKind::Quantiles,
            ),
            ("stats = \"min/max\"", StatsKind::MinMax),
        ] {
            let p = write(dir.path(), "s.toml", &text(entry));
            let got = Mixture::load(&p, None, None).unwrap().datasets[0].stats_kind;
            assert_eq!(got, want, "{entry}");
        }
        let p = write(dir.path(), "bad.toml", &text("stats = \"median\""));
        let err = Mixture::load(&p, None, None).unwrap_err().to_string();
        assert!(
            err.contains("bad.toml:8:") && err.contains("unknown statistics 'median'"),
            "{err}"
        );
    }

    /// The group is data: an entry's `group`, else its source manifest's (`[dataset] group`,
    /// as DROID's manifests say DROID), else OXE; the manifest file's name says nothing.
    #[test]
    fn an_entrys_group_is_its_own_else_its_manifests() {
        let dir = tempfile::tempdir().unwrap();
        let manifests = Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../manifests");
        // A renamed copy of DROID's manifest is still DROID.
        let renamed = dir.path().join("franka_lab.toml");
        std::fs::copy(manifests.join("droid.toml"), &renamed).unwrap();
        let text = |manifest: &Path, entry: &str| {
            format!(
                "[mixture]\nname = \"t\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"/d\"\n{entry}\n",
                manifest.display()
            )
        };
        for (manifest, entry, want) in [
            (manifests.join("droid.toml"), "", "DROID"),
            (renamed.clone(), "", "DROID"),
            (manifests.join("bridge_orig.toml"), "", "OXE"),
            (manifests.join("droid.toml"), "group = \"mine\"", "mine"),
        ] {
            let p = write(dir.path(), "g.toml", &text(&manifest, entry));
            let got = Mixture::load(&p, None, None).unwrap().datasets[0]
                .group
                .clone();
            assert_eq!(got, want, "{} {entry}", manifest.display());
        }
    }

    #[test]
    fn errors_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let manifests = Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../manifests");
        let m = manifests.join("bridge_orig.toml");
        let good = format!(
            "[mixture]\nname = \"t\"\n\n[[dataset]]\nmanifest = \"{}\"\ndata = \"{{data_root}}/b\"\nweight = 2.0\n",
            m.display()
        );
        let p = write(dir.path(), "good.toml", &good);
        let mix = Mixture::load(&p, None, Some(Path::new("/data"))).unwrap();
        assert_eq!(mix.datasets[0].name, "bridge_orig");
        assert_eq!(mix.datasets[0].data, PathBuf::from("/data/b"));
        assert_eq!(mix.datasets[0].weight, 2.0);
        assert!(mix.hash.starts_with("sha256:"));

        let err = Mixture::load(&p, None, None).unwrap_err().to_string();
        assert!(
            err.contains("good.toml:6:") && err.contains("--data-root"),
            "{err}"
        );

        let bad = good.replace("weight = 2.0", "weight = -1.0");
        let p = write(dir.path(), "bad.toml", &bad);
        let err = Mixture::load(&p, None, Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.toml:7:") && err.contains("weight"),
            "{err}"
        );

        let bad = good.replace("weight = 2.0", "wieght = 2.0");
        let p = write(dir.path(), "typo.toml", &bad);
        let err = Mixture::load(&p, None, Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("typo.toml:7:") && err.contains("wieght"),
            "{err}"
        );

        let bad = good.replace("bridge_orig.toml", "nope.toml");
        let p = write(dir.path(), "missing.toml", &bad);
        let err = Mixture::load(&p, None, Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nope.toml"), "{err}");

        let declared = good.replace(
            "name = \"t\"\n",
            "name = \"t\"\ndatasets = [\"bridge_orig\"]\n",
        );
        let sub = format!("{declared}\n[mixtures.x]\ndatasets = [\"bridge_orig\", \"fractal\"]\n");
        let p = write(dir.path(), "sub.toml", &sub);
        let err = Mixture::load(&p, Some("x"), Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("sub.toml:11:") && err.contains("'fractal'"),
            "{err}"
        );
        let sub = format!("{declared}\n[mixtures.x]\ndatasets = [\"bridge_orig\"]\n");
        let p = write(dir.path(), "sub.toml", &sub);
        let err = Mixture::load(&p, Some("y"), Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("no mixture 'y'"), "{err}");
        assert!(!err.contains(":0:"), "no line 0: {err}");

        // Named mixtures need a declared default.
        let p = write(
            dir.path(),
            "undeclared.toml",
            &format!("{good}\n[mixtures.x]\ndatasets = [\"bridge_orig\"]\n"),
        );
        let err = Mixture::load(&p, None, Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("declares its default"), "{err}");
    }

    #[test]
    fn wildcards_match_whole_names() {
        for (p, n, want) in [
            ("*_augmented", "toto_augmented", true),
            ("*_augmented", "toto_augmented_x", false),
            ("Agilex_Cobot_Magic*", "Agilex_Cobot_Magic", true),
            ("Agilex_Cobot_Magic*", "Agilex_Split_Aloha_a", false),
            (
                "*storage_towel*",
                "Agilex_Cobot_Magic_storage_towel_2",
                true,
            ),
            ("a?c", "abc", true),
            ("a?c", "ac", false),
            ("*a*b*", "xxaxxbxx", true),
            ("*a*b", "xxaxxbxxc", false),
            ("", "", true),
            ("*", "", true),
        ] {
            assert_eq!(wildcard_match(p, n), want, "{p} {n}");
        }
    }

    #[test]
    fn entries_that_expand_are_checked_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let m = Path::new(
            &std::env::var("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../../manifests");
        let head = "[mixture]\nname = \"t\"\n\n[[dataset]]\n";
        for (body, want) in [
            (format!("manifest = \"{}/oxe_auge_{{robot}}.toml\"\ndata = \"/d/*_augmented\"\nrobots = [\"ur5e\"]\n", m.display()), "needs an `id`"),
            (format!("id = \"a\"\nmanifest = \"{}/oxe_auge_ur5e.toml\"\ndata = \"/d/*_augmented\"\nrobots = [\"ur5e\"]\n", m.display()), "put `{robot}`"),
            (format!("manifest = \"{}/bridge_orig.toml\"\ndata = \"/d/*/1.0.0\"\nid = \"b\"\n", m.display()), "only the last component"),
            (format!("manifest = \"{}/bridge_orig.toml\"\ndata = \"/d/b\"\nexclude = [\"x*\"]\n", m.display()), "`exclude` needs"),
            (format!("id = \"a\"\nmanifest = \"{}/oxe_auge_{{robot}}.toml\"\ndata = \"/d/*\"\nrobots = [\"../x\"]\n", m.display()), "robot '../x'"),
        ] {
            let p = write(dir.path(), "e.toml", &format!("{head}{body}"));
            let err = Mixture::load(&p, None, Some(Path::new("/d"))).unwrap_err().to_string();
            assert!(err.contains("e.toml:") && err.contains(want), "{want}: {err}");
        }
    }
}
