//! The seam between the build and the kinds of source it reads: each kind (RLDS, LeRobot, MCAP)
//! is one module implementing [`EpisodeSource`], opened by one line of [`open_kind`]. The build
//! (`prepare`, `assemble`, `plan`) sees only the trait: it asks a source for its episodes as
//! work, in the order the source reads them best, and for each one read and mapped into the
//! 14-D space.
//!
//! Architecture invariant: no stage of the build matches on a source's kind; what differs
//! between kinds is a method of the trait.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use lerobot::Episode;
use serde_json::Value;

use super::progress::Report;
use super::{BuildError, Shard};
use crate::manifest::filter::{success_of, EpisodeFilters};
use crate::manifest::mapping::map_episode;
use crate::manifest::mixture::{Mixture, MixtureDataset};
use crate::manifest::{SourceKind, SourceManifest};

mod lerobot_dir;
mod mcap;
mod rlds;

/// One source dataset, opened, with its share of episodes.
pub(crate) struct Source<'a> {
    pub entry: &'a MixtureDataset,
    /// The entry's manifest fitted to this dataset (its camera names, `KEY[name]` indices).
    pub manifest: SourceManifest,
    /// The dataset itself, as its kind reads it.
    pub data: Box<dyn EpisodeSource>,
    pub range: (u64, u64),
    /// The names of `observation.state`: the manifest's, else the source's own where it names
    /// them (LeRobot).
    pub state_names: Option<Vec<String>>,
    /// The episode filters of the mixture and the dataset's entry.
    pub filters: EpisodeFilters,
}

/// What the build needs of one opened source dataset, whatever its kind.
pub(crate) trait EpisodeSource: Send + Sync {
    /// The format provenance and the plan name it by: `rlds`, `lerobot`, `mcap`.
    fn format(&self) -> &'static str;

    /// How many episodes it has (in the split the entry reads).
    fn episodes(&self) -> u64;

    /// The episodes of `src.range` that `done` does not hold yet, as work, in the order this
    /// source reads them best: by default each on its own, in index order, read by
    /// [`EpisodeSource::read`]. A source that reads ahead (RLDS streams a shard file's records)
    /// hands each episode's bytes on with it, or says which episodes it found unreadable.
    fn work<'a>(
        &'a self,
        s: usize,
        src: &'a Source<'a>,
        done: &'a (dyn Fn(u64) -> bool + Sync),
    ) -> Box<dyn Iterator<Item = Work> + Send + 'a> {
        Box::new(
            (src.range.0..src.range.1)
                .filter(move |&e| !done(e))
                .map(move |episode| Work::Read {
                    source: s,
                    episode,
                    record: None,
                }),
        )
    }

    /// Episode `episode` of source `s` read and mapped by `src.manifest` (or why its data could
    /// not be, in [`Read::mapped`]); `record` is what [`EpisodeSource::work`] read ahead. An
    /// error of the machine's (a full disk, no memory) is `Err`: it stops the build.
    fn read(
        &self,
        src: &Source<'_>,
        s: usize,
        episode: u64,
        record: Option<Record>,
    ) -> Result<Read, BuildError>;

    /// The episodes and frames of `src.range` that a plan can give: from the metadata where it
    /// counts frames, else (with `count`) by reading the data, else `None`.
    fn count(&self, src: &Source<'_>, count: bool) -> Result<Option<Counted>, BuildError>;

    /// The `source` object of the dataset's provenance (`meta/oxemix.json`).
    fn provenance(&self, entry: &MixtureDataset, manifest: &SourceManifest) -> Value;

    /// The names of `observation.state` where the source itself gives them.
    fn state_names(&self, _manifest: &SourceManifest) -> Option<Vec<String>> {
        None
    }

    /// The source's declared encoder settings of camera feature `key`, for a camera whose
    /// packets were copied rather than re-encoded.
    fn video_info(&self, _key: &str) -> Option<&Value> {
        None
    }
}

/// Opens `entry`'s dataset as its kind reads it: the one place a kind is named. `build` tells
/// one build's sources from another's (a kind that caches handles per worker keys them by it);
/// `report` gets what the user should read of a source's metadata.
fn open_kind(
    entry: &MixtureDataset,
    build: u64,
    report: &Report,
) -> Result<(Box<dyn EpisodeSource>, SourceManifest), BuildError> {
    match entry.manifest.source {
        SourceKind::Rlds => rlds::open(entry),
        SourceKind::LeRobot => lerobot_dir::open(entry, build, report),
        SourceKind::Mcap => mcap::open(entry),
    }
}

/// Builds started in this process, so workers' cached handles of an earlier build are never
/// reused for a later one.
static BUILDS: AtomicU64 = AtomicU64::new(0);

/// Every dataset of `mixture`, opened, its manifest fitted, with `shard`'s range of it; what a
/// source's metadata says that the user should read goes to `report`.
pub(crate) fn open_sources<'a>(
    mixture: &'a Mixture,
    shard: Shard,
    report: &Report,
) -> Result<Vec<Source<'a>>, BuildError> {
    let build = BUILDS.fetch_add(1, Ordering::Relaxed);
    let mut sources = Vec::new();
    for entry in &mixture.datasets {
        let (data, manifest) = open_kind(entry, build, report)?;
        let state_names = manifest
            .state_names
            .clone()
            .or_else(|| data.state_names(&manifest));
        sources.push(Source {
            entry,
            range: shard.range(data.episodes()),
            manifest,
            data,
            state_names,
            filters: entry.filters.clone(),
        });
    }
    Ok(sources)
}

/// An episode to prepare, as a source's [`EpisodeSource::work`] hands it on.
pub(crate) enum Work {
    /// Episode `episode` of source `source`, to be read by the source (with what it read ahead).
    Read {
        source: usize,
        episode: u64,
        record: Option<Record>,
    },
    /// Episode `episode` (with `through`, episodes `episode..through`: the rest of a file that
    /// cannot be read, one quarantine entry for them all) cannot be read.
    Unreadable {
        source: usize,
        episode: u64,
        through: Option<u64>,
        origin: String,
        reason: String,
    },
    /// The machine failed reading the source (an I/O error, not a bad byte): the build stops.
    MachineFailed {
        source: usize,
        episode: u64,
        error: BuildError,
    },
}

impl Work {
    /// Which source and episode it is.
    pub fn place(&self) -> (usize, u64) {
        match self {
            Work::Read {
                source, episode, ..
            }
            | Work::Unreadable {
                source, episode, ..
            }
            | Work::MachineFailed {
                source, episode, ..
            } => (*source, *episode),
        }
    }
}

/// One framed record a source read ahead of its episode's work: where it is and its bytes.
pub(crate) struct Record {
    pub file: PathBuf,
    pub offset: u64,
    pub index_in_file: usize,
    pub bytes: Vec<u8>,
}

/// One episode as a source read it.
pub(crate) struct Read {
    /// The episode as messages and the quarantine name it.
    pub origin: String,
    /// The episode mapped into the 14-D space, or why its data could not be.
    pub mapped: Result<Mapped, String>,
    /// Where each output camera's frames already are, encoded, for a source whose packets can
    /// be copied (LeRobot); `None`: every camera is encoded from the decoded frames.
    pub videos: Option<SourceVideos>,
}

/// Per output camera key, where its frames already are, encoded (LeRobot sources).
pub(crate) type SourceVideos = BTreeMap<String, lerobot::writer::SourceVideo>;

/// An episode mapped, with its success as its dataset records it (if it does).
pub(crate) type Mapped = (Episode, Option<bool>);

/// What a plan counts of a source's range: the episodes its filters keep, their frames, and
/// the episodes left out per reason.
#[derive(Default)]
pub(crate) struct Counted {
    pub episodes: u64,
    pub frames: u64,
    pub filtered: BTreeMap<String, u64>,
}

/// Maps `input` by the source's manifest and reads its success where the manifest says where
/// the dataset records it.
fn map_with_success(
    src: &Source<'_>,
    input: &ingest::rlds::RldsEpisode,
    decoded: &BTreeMap<String, lerobot::ImageStream>,
) -> Result<Mapped, String> {
    let success = match &src.manifest.success {
        Some(rule) => Some(success_of(rule, input)?),
        None => None,
    };
    let ep = map_episode(&src.manifest, input, decoded).map_err(|err| err.reason)?;
    Ok((ep, success))
}

/// A manifest that does not fit a dataset's features: the error names the dataset as well.
fn in_dataset(e: crate::manifest::ManifestError, entry: &MixtureDataset) -> BuildError {
    BuildError::Manifest(crate::manifest::ManifestError {
        reason: format!(
            "{} (dataset '{}', {})",
            e.reason,
            entry.name,
            entry.data.display()
        ),
        ..e
    })
}
