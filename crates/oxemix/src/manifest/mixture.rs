//! Mixture manifests: which source datasets a corpus is built from, where their data lies, which
//! source manifest maps each one, and each one's sampling weight. The format is documented in
//! `docs/MANIFESTS.md`; every error names the file and the line.
//!
//! ```toml
//! [mixture]
//! name = "sample"
//! alpha = 1.0                                  # p_i ~ (w_i * n_i)^alpha
//!
//! [[dataset]]
//! manifest = "bridge_orig.toml"                # relative to this file
//! data = "{data_root}/bridge_orig/1.0.0"       # relative to this file, or under --data-root
//! weight = 1.0
//!
//! [mixtures.bridge_only]                       # a named subset, chosen with --mixture
//! datasets = ["bridge_orig"]
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use toml::Spanned;

use crate::manifest::{line_of, ManifestError, SourceManifest};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MixtureSection {
    name: String,
    #[serde(default)]
    alpha: Option<Spanned<f64>>,
    #[serde(default)]
    description: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DatasetEntry {
    manifest: Spanned<String>,
    data: Spanned<String>,
    #[serde(default)]
    weight: Option<Spanned<f64>>,
    /// The output dataset's directory name; the source manifest's dataset name by default.
    #[serde(default)]
    name: Option<Spanned<String>>,
    #[serde(default)]
    split: Option<String>,
    /// The group `oxemix report` counts it under: DROID, OXE, OXE-AugE, RoboCOIN or any name;
    /// by default DROID for a manifest named droid and OXE otherwise.
    #[serde(default)]
    group: Option<String>,
    /// The frame rate, for a manifest shared by datasets recorded at different rates (one
    /// OXE-AugE manifest per robot for every augmented dataset); the manifest's by default.
    #[serde(default)]
    fps: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NamedMixture {
    datasets: Spanned<Vec<String>>,
    #[serde(default)]
    description: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct MixtureFile {
    mixture: MixtureSection,
    #[serde(default)]
    dataset: Vec<DatasetEntry>,
    #[serde(default)]
    mixtures: BTreeMap<String, NamedMixture>,
}

/// One source dataset of a mixture, resolved.
#[derive(Debug, Clone)]
pub struct MixtureDataset {
    /// The output dataset's directory name inside the corpus.
    pub name: String,
    pub weight: f64,
    pub data: PathBuf,
    pub split: String,
    pub group: String,
    pub manifest_path: PathBuf,
    pub manifest: SourceManifest,
}

/// A mixture manifest, resolved: the datasets to build, in order.
#[derive(Debug, Clone)]
pub struct Mixture {
    pub path: PathBuf,
    /// The mixture's name, or the named sub-mixture's when one was chosen.
    pub name: String,
    pub description: Option<String>,
    pub alpha: f64,
    pub datasets: Vec<MixtureDataset>,
    /// SHA-256 over the mixture file and every source manifest it uses, in order.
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

impl Mixture {
    /// Loads `path`; `select` picks a named sub-mixture from its `[mixtures.*]` tables;
    /// `data_root` replaces `{data_root}` in data paths.
    pub fn load(
        path: &Path,
        select: Option<&str>,
        data_root: Option<&Path>,
    ) -> Result<Mixture, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|e| ManifestError {
            path: path.to_path_buf(),
            line: 0,
            reason: e.to_string(),
        })?;
        Self::parse(path, &text, select, data_root)
    }

    pub fn parse(
        path: &Path,
        text: &str,
        select: Option<&str>,
        data_root: Option<&Path>,
    ) -> Result<Mixture, ManifestError> {
        let fail = |offset: usize, reason: String| ManifestError {
            path: path.to_path_buf(),
            line: line_of(text, offset),
            reason,
        };
        let file: MixtureFile = toml::from_str(text).map_err(|e| {
            fail(
                e.span().map(|s| s.start).unwrap_or(0),
                e.message().to_string(),
            )
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        let alpha = match &file.mixture.alpha {
            Some(a) if !(a.get_ref().is_finite() && *a.get_ref() >= 0.0) => {
                return Err(fail(a.span().start, "alpha must be a number >= 0".into()))
            }
            Some(a) => *a.get_ref(),
            None => 1.0,
        };
        let mut datasets = Vec::new();
        let mut hasher = Sha256::new();
        hasher.update(text.as_bytes());
        for entry in &file.dataset {
            let mpath = lexical(&base.join(entry.manifest.get_ref()));
            let mut manifest = SourceManifest::load(&mpath).map_err(|e| {
                if e.line == 0 {
                    fail(entry.manifest.span().start, e.to_string())
                } else {
                    e
                }
            })?;
            hasher.update(
                std::fs::read(&mpath)
                    .map_err(|e| fail(entry.manifest.span().start, e.to_string()))?,
            );
            let raw = entry.data.get_ref();
            let data = if raw.contains("{data_root}") {
                let Some(root) = data_root else {
                    return Err(fail(
                        entry.data.span().start,
                        format!("'{raw}' needs --data-root (or OXEMIX_DATA_ROOT)"),
                    ));
                };
                PathBuf::from(raw.replace("{data_root}", &root.to_string_lossy()))
            } else {
                lexical(&base.join(raw))
            };
            if let Some(f) = &entry.fps {
                manifest.fps = video::FrameRate::from_f64(*f.get_ref()).ok_or_else(|| {
                    fail(
                        f.span().start,
                        format!("fps {} is not {}", f.get_ref(), video::NOT_A_RATE),
                    )
                })?;
            }
            let weight = match &entry.weight {
                Some(w) if !(w.get_ref().is_finite() && *w.get_ref() >= 0.0) => {
                    return Err(fail(w.span().start, "weight must be a number >= 0".into()))
                }
                Some(w) => *w.get_ref(),
                None => 1.0,
            };
            let name = match &entry.name {
                Some(n) => n.get_ref().clone(),
                None => manifest.name.clone(),
            };
            if let Err(why) = lerobot::files::EntryName::new(&name) {
                let at = entry.name.as_ref().map(|n| n.span().start);
                return Err(fail(
                    at.unwrap_or(entry.manifest.span().start),
                    format!("'{name}' cannot name a dataset directory: {why}"),
                ));
            }
            if datasets.iter().any(|d: &MixtureDataset| d.name == name) {
                return Err(fail(
                    entry.manifest.span().start,
                    format!("dataset '{name}' appears twice; give one a different `name`"),
                ));
            }
            datasets.push(MixtureDataset {
                name,
                weight,
                data,
                split: entry.split.clone().unwrap_or_else(|| "train".into()),
                group: entry.group.clone().unwrap_or_else(|| {
                    if manifest.name == "droid" {
                        "DROID"
                    } else {
                        "OXE"
                    }
                    .to_string()
                }),
                manifest_path: mpath,
                manifest,
            });
        }
        let mut name = file.mixture.name.clone();
        let mut description = file.mixture.description.clone();
        if let Some(sel) = select {
            let Some(sub) = file.mixtures.get(sel) else {
                let known: Vec<&str> = file.mixtures.keys().map(String::as_str).collect();
                return Err(fail(
                    0,
                    format!("no mixture '{sel}' (this file names: {})", known.join(", ")),
                ));
            };
            let mut chosen = Vec::new();
            for d in sub.datasets.get_ref() {
                let found = datasets.iter().find(|x| &x.name == d).ok_or_else(|| {
                    fail(
                        sub.datasets.span().start,
                        format!("mixture '{sel}' names '{d}', which no [[dataset]] defines"),
                    )
                })?;
                chosen.push(found.clone());
            }
            datasets = chosen;
            name = sel.to_string();
            description = sub.description.clone();
            hasher.update(sel.as_bytes());
        }
        if datasets.is_empty() {
            return Err(fail(0, "the mixture has no datasets".into()));
        }
        let hash = format!("sha256:{:x}", hasher.finalize());
        Ok(Mixture {
            path: path.to_path_buf(),
            name,
            description,
            alpha,
            datasets,
            hash,
        })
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

    #[test]
    fn errors_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let manifests = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../manifests");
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

        let sub = format!("{good}\n[mixtures.x]\ndatasets = [\"bridge_orig\", \"fractal\"]\n");
        let p = write(dir.path(), "sub.toml", &sub);
        let err = Mixture::load(&p, Some("x"), Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("sub.toml:10:") && err.contains("'fractal'"),
            "{err}"
        );
        let err = Mixture::load(&p, Some("y"), Some(Path::new("/d")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("no mixture 'y'"), "{err}");
    }
}
