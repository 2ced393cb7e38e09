//! MCAP sources (a directory of ROS 2 recordings, one episode each, or episodes between markers
//! of one): each episode is read on its own, its topics resampled onto the manifest's frame rate
//! (`crate::manifest::mcap_source`).

use std::collections::BTreeMap;

use serde_json::{json, Value};

use super::{in_dataset, map_with_success, Counted, EpisodeSource, Read, Record, Source};
use crate::corpus::BuildError;
use crate::manifest::mcap_source::{self, McapEpisode};
use crate::manifest::mixture::MixtureDataset;
use crate::manifest::SourceManifest;

/// An MCAP source's episodes.
struct Mcap {
    /// The episodes in file-name order: a recording, and with episode markers the log-time
    /// span `[from, to)` of one of its episodes.
    files: Vec<McapEpisode>,
}

pub(super) fn open(
    entry: &MixtureDataset,
) -> Result<(Box<dyn EpisodeSource>, SourceManifest), BuildError> {
    let recordings = mcap_source::episode_files(&entry.data).map_err(BuildError::Plan)?;
    let (_, leaves) =
        mcap_source::reference_recording(&recordings, &entry.manifest).map_err(BuildError::Plan)?;
    let manifest = entry
        .manifest
        .fit(&leaves, &BTreeMap::new())
        .map_err(|e| in_dataset(e, entry))?;
    let files = mcap_source::episodes_for(recordings, &manifest).map_err(BuildError::Plan)?;
    Ok((Box::new(Mcap { files }), manifest))
}

impl EpisodeSource for Mcap {
    fn format(&self) -> &'static str {
        "mcap"
    }

    fn episodes(&self) -> u64 {
        self.files.len() as u64
    }

    fn read(
        &self,
        src: &Source<'_>,
        _s: usize,
        e: u64,
        _record: Option<Record>,
    ) -> Result<Read, BuildError> {
        let episode = &self.files[e as usize];
        let mapped = mcap_source::mapper_input(
            episode,
            e as usize,
            src.manifest.fps,
            src.manifest.clock.as_deref(),
        )
        .and_then(|(input, decoded)| map_with_success(src, &input, &decoded));
        // The MCAP reader passes OS errors on as text: one of the machine's stops here.
        if let Err(reason) = &mapped {
            if lerobot::files::errno_in_message(reason)
                .is_some_and(lerobot::files::is_resource_errno)
            {
                return Err(BuildError::Resource {
                    context: format!("{episode}: "),
                    error: Box::new(BuildError::Plan(reason.clone())),
                });
            }
        }
        Ok(Read {
            origin: episode.to_string(),
            mapped,
            videos: None,
        })
    }

    fn count(&self, _src: &Source<'_>, _count: bool) -> Result<Option<Counted>, BuildError> {
        Ok(None)
    }

    fn provenance(&self, entry: &MixtureDataset, m: &SourceManifest) -> Value {
        json!({"format": "mcap",
            "path": entry.source, "episodes": self.files.len(),
            "marker": m.marker, "clock": m.clock,
            "resampling": format!("zero-order hold onto {} fps; a topic more than {} frames behind refuses the episode",
                m.fps, mcap_source::GAP_FRAMES)})
    }
}
