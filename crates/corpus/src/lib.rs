//! The corpus `oxemix build` writes, as a typed contract: what every crate that writes or reads
//! a corpus shares, defined once.
//!
//! - [`space`]: the 14-D action space (slot names, the gripper slots, the chunk), and the names
//!   of the features and statistics the pipeline adds to each dataset.
//! - [`manifest`]: `oxemix.json`, the corpus manifest: [`CorpusManifest`] with its reader (the
//!   format stamp checked, every dataset's name and directory validated) and its writer.
//! - [`norm`]: how actions are normalised (per dataset, per embodiment, corpus-wide).
//! - [`lists`]: each dataset's quarantine and filtered lists, typed, with the runs of
//!   unreadable episodes joined across shard boundaries.
//! - [`provenance`]: a dataset's `meta/oxemix.json`, where its data came from and how it was
//!   mapped; [`slots`]: what each of its action slots holds.
//! - [`gr00t`]: each dataset's `meta/modality.json` and `meta/stats_gr00t.json`, what
//!   GR00T-style loaders (VLAFlow's, Isaac-GR00T's) read.
//! - [`openpi`]: openpi's `norm_stats.json` for each normalisation group, from the corpus's
//!   own statistics.
//! - [`latents`]: a dataset's `latents/` store: its typed `meta.json` (stamped), the pooling
//!   it records, the index's columns.
//!
//! Each dataset of a corpus is a LeRobot v3.0 dataset (the `lerobot` crate reads and writes it);
//! this crate owns only what oxemix adds around and inside it. docs/FORMAT.md describes the
//! files for a reader without the code. [`space`] needs nothing; the files' modules sit behind
//! the default `files` feature (they read through `lerobot`, and so need FFmpeg).

#[cfg(feature = "files")]
pub mod gr00t;
#[cfg(feature = "files")]
pub mod latents;
#[cfg(feature = "files")]
pub mod lists;
#[cfg(feature = "files")]
pub mod manifest;
#[cfg(feature = "files")]
pub mod norm;
#[cfg(feature = "files")]
pub mod openpi;
#[cfg(feature = "files")]
pub mod provenance;
#[cfg(feature = "files")]
pub mod slots;
pub mod space;

#[cfg(feature = "files")]
pub use manifest::{CorpusManifest, DatasetEntry, ListedDataset, CORPUS_MANIFEST, FORMAT};

#[cfg(feature = "files")]
/// A corpus file that is missing, unreadable, of another format version or malformed, naming
/// the file and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct CorpusError {
    pub path: String,
    pub reason: String,
}

#[cfg(feature = "files")]
impl CorpusError {
    pub fn new(path: &std::path::Path, reason: impl std::fmt::Display) -> CorpusError {
        CorpusError {
            path: path.display().to_string(),
            reason: reason.to_string(),
        }
    }
}

#[cfg(feature = "files")]
/// The format stamp `found` of `path` against the one this oxemix reads (`want`, as
/// `NAME/VERSION`): a clear error for another name, an older or a newer version.
pub(crate) fn check_stamp(
    path: &std::path::Path,
    found: Option<&str>,
    want: &str,
) -> Result<(), CorpusError> {
    let Some(found) = found else {
        return Err(CorpusError::new(
            path,
            format!("no 'format' stamp (this oxemix reads {want})"),
        ));
    };
    if found == want {
        return Ok(());
    }
    let version = |s: &str| -> Option<(String, u64)> {
        let (name, v) = s.rsplit_once('/')?;
        Some((name.to_string(), v.parse().ok()?))
    };
    let reason = match (version(found), version(want)) {
        (Some((name, v)), Some((want_name, w))) if name == want_name && v > w => format!(
            "format {found} was written by a newer oxemix; this one reads {want}: upgrade oxemix to read it"
        ),
        (Some((name, v)), Some((want_name, w))) if name == want_name && v < w => format!(
            "format {found} was written by an older oxemix; this one reads {want}: rebuild the corpus (or use the oxemix that wrote it)"
        ),
        _ => format!("format '{found}' is not {want}"),
    };
    Err(CorpusError::new(path, reason))
}
