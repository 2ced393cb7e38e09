//! A dataset's two lists of the episodes it does not hold: `meta/oxemix_quarantine.jsonl` (the
//! episodes whose data could not be read or mapped, each with why) and
//! `meta/oxemix_filtered.jsonl` (those the mixture's filters left out, each with the filter's
//! reason). One JSON object a line; a file is absent when its list is empty. A line of the
//! quarantine can stand for a run of unreadable episodes (`episode..through`, the rest of a
//! shard file whose framing broke).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::space::{FILTERED_PATH, QUARANTINE_PATH};
use crate::CorpusError;

/// One episode (or run of episodes) left out, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ListedEpisode {
    /// The episode's index in its source (the first of a run).
    pub episode: u64,
    /// Where it is in the source: a file and a place, or a dataset and an episode.
    pub origin: String,
    pub reason: String,
    /// With a run: the episode after its last.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub through: Option<u64>,
}

impl ListedEpisode {
    /// How many episodes it stands for.
    pub fn episodes(&self) -> u64 {
        match self.through {
            Some(t) if t > self.episode => t - self.episode,
            _ => 1,
        }
    }

    /// The episode after the last it stands for.
    fn end(&self) -> u64 {
        self.through.unwrap_or(self.episode.saturating_add(1))
    }
}

/// Reads one of `root`'s lists (`path` inside it); an absent file is an empty list, a line
/// that is not a listed episode an error naming the file and the line.
fn read(root: &Path, path: &str) -> Result<Vec<ListedEpisode>, CorpusError> {
    let file = root.join(path);
    let text = match std::fs::read_to_string(&file) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(CorpusError::new(&file, e)),
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| CorpusError::new(&file, format!("line {}: {e}", i + 1)))
        })
        .collect()
}

/// A line of a list as a report shows it: read, or (a line this version cannot read, say one
/// edited by hand) its text as it is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum Shown {
    Listed(ListedEpisode),
    AsWritten(String),
}

/// The first `n` lines of the quarantine list of the dataset at `root`, each read where it can
/// be; only a file that cannot be read is an error.
pub fn show_quarantine(root: &Path, n: usize) -> Result<Vec<Shown>, CorpusError> {
    let file = root.join(QUARANTINE_PATH);
    let text = match std::fs::read_to_string(&file) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(CorpusError::new(&file, e)),
    };
    Ok(text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .take(n)
        .map(|l| match serde_json::from_str(l) {
            Ok(listed) => Shown::Listed(listed),
            Err(_) => Shown::AsWritten(l.to_string()),
        })
        .collect())
}

/// The quarantine list of the dataset at `root`.
pub fn read_quarantine(root: &Path) -> Result<Vec<ListedEpisode>, CorpusError> {
    read(root, QUARANTINE_PATH)
}

/// The filtered list of the dataset at `root`.
pub fn read_filtered(root: &Path) -> Result<Vec<ListedEpisode>, CorpusError> {
    read(root, FILTERED_PATH)
}

/// Joins adjacent lines that stand for one run of unreadable episodes of one file (a run a
/// shard boundary cut in two), so merged shards list what one build lists.
pub fn coalesce_runs(lines: Vec<ListedEpisode>) -> Vec<ListedEpisode> {
    let mut out: Vec<ListedEpisode> = Vec::with_capacity(lines.len());
    for l in lines {
        if let Some(prev) = out.last_mut() {
            let runs = prev.through.is_some() && l.through.is_some();
            if runs && prev.origin == l.origin && prev.reason == l.reason && prev.end() == l.episode
            {
                prev.through = l.through;
                continue;
            }
        }
        out.push(l);
    }
    out
}

/// The text of a list: one JSON object a line.
pub fn to_text(lines: &[ListedEpisode]) -> String {
    let mut text = String::new();
    for l in lines {
        text.push_str(&serde_json::to_string(l).unwrap_or_default());
        text.push('\n');
    }
    text
}

/// How many episodes a quarantine list covers.
pub fn quarantined_episodes(lines: &[ListedEpisode]) -> u64 {
    lines.iter().map(ListedEpisode::episodes).sum()
}

/// How many episodes a filtered list holds, per reason.
pub fn filtered_counts(lines: &[ListedEpisode]) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for l in lines {
        *out.entry(l.reason.clone()).or_default() += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(episode: u64, through: u64) -> ListedEpisode {
        ListedEpisode {
            episode,
            origin: "bridge/train.tfrecord-00001".into(),
            reason: "record 3: bad length".into(),
            through: Some(through),
        }
    }

    #[test]
    fn runs_cut_by_a_shard_boundary_join_and_count_once_each() {
        let lines = coalesce_runs(vec![run(3, 5), run(5, 9), run(12, 13)]);
        assert_eq!(lines, vec![run(3, 9), run(12, 13)]);
        assert_eq!(quarantined_episodes(&lines), 7);
        let text = to_text(&lines);
        assert!(text.starts_with(r#"{"episode":3,"origin":"bridge/train.tfrecord-00001","reason":"record 3: bad length","through":9}"#), "{text}");
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        std::fs::create_dir_all(dir.path().join("meta")).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(
            dir.path().join(QUARANTINE_PATH),
            text + "{\"episode\": \"x\"}\n",
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let e = read_quarantine(dir.path())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("oxemix_quarantine.jsonl") && e.contains("line 3"),
            "{e}"
        );
        assert_eq!(read_filtered(dir.path()).ok(), Some(Vec::new()));
    }
}
