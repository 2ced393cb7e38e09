//! The kinds of source a manifest can read, and what the manifests know of each before opening
//! one: its name in `source = "..."`, what a directory of it holds, whether one file can be a
//! dataset, whether its frame rate is in its own metadata, whether it marks episodes within a
//! recording. How a kind is read is the `oxemix` crate's `corpus::sources` (one module per kind behind its
//! `EpisodeSource` trait).
//!
//! Architecture invariant: these facts are stated here once, in exhaustive matches, so a new
//! kind cannot be half-added.

use std::path::{Path, PathBuf};

/// What a source manifest reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceKind {
    /// A TFDS/RLDS version directory (features.json, dataset_info.json, TFRecord shards).
    Rlds,
    /// A LeRobot v2.1 or v3.0 dataset; keys are its feature names, plus `task`.
    LeRobot,
    /// A directory of ROS 2 MCAP recordings, one episode each; keys are topic fields.
    Mcap,
}

impl SourceKind {
    /// Every kind, in the order messages list them.
    pub const ALL: [SourceKind; 3] = [SourceKind::Rlds, SourceKind::LeRobot, SourceKind::Mcap];

    /// Its name in a manifest's `source = "..."`.
    pub fn name(self) -> &'static str {
        match self {
            SourceKind::Rlds => "rlds",
            SourceKind::LeRobot => "lerobot",
            SourceKind::Mcap => "mcap",
        }
    }

    /// How messages name it.
    pub fn label(self) -> &'static str {
        match self {
            SourceKind::Rlds => "RLDS",
            SourceKind::LeRobot => "LeRobot",
            SourceKind::Mcap => "MCAP",
        }
    }

    /// The kind named `name` in a manifest.
    pub fn from_name(name: &str) -> Option<SourceKind> {
        SourceKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// What a directory must hold to be a dataset of this kind, if `dir` does not.
    pub fn not_a_dataset(self, dir: &Path) -> Option<&'static str> {
        match self {
            SourceKind::LeRobot => (!dir.join("meta/info.json").is_file())
                .then_some("a LeRobot dataset has meta/info.json"),
            SourceKind::Rlds => (!dir.join("dataset_info.json").is_file())
                .then_some("a TFDS dataset has dataset_info.json"),
            SourceKind::Mcap => None,
        }
    }

    /// Whether `url` names one file that is a whole dataset (a single `.mcap` recording).
    pub fn is_one_file(self, url: &str) -> bool {
        match self {
            SourceKind::Mcap => url.ends_with(".mcap"),
            SourceKind::Rlds | SourceKind::LeRobot => false,
        }
    }

    /// The frame rate a dataset of this kind declares in its own metadata, where it does
    /// (LeRobot's `meta/info.json`), with the file that declares it, so that a mixture
    /// pattern's matches each keep their own.
    pub fn declared_fps(self, dir: &Path) -> Option<Result<(f64, PathBuf), String>> {
        match self {
            SourceKind::LeRobot => Some(
                lerobot::read_info(dir)
                    .map(|info| (info.fps, dir.join("meta/info.json")))
                    .map_err(|e| e.to_string()),
            ),
            SourceKind::Rlds | SourceKind::Mcap => None,
        }
    }

    /// Whether a manifest can cut this kind's recordings into episodes by markers and clocks
    /// (`[episode] marker`, `clock`).
    pub fn has_episode_markers(self) -> bool {
        match self {
            SourceKind::Mcap => true,
            SourceKind::Rlds | SourceKind::LeRobot => false,
        }
    }
}
