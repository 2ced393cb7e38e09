//! RLDS sources (a TFDS version directory of TFRecord shards): episodes are streamed shard file
//! by shard file, each file read once in order (TFRecords have no index), its records handed on
//! as work; a break in a file's framing makes every episode it should still have held one
//! quarantine entry.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use ingest::rlds::tfrecord::TfRecordReader;
use ingest::rlds::RldsDataset;
use serde_json::{json, Value};

use super::{in_dataset, map_with_success, Counted, EpisodeSource, Read, Record, Source, Work};
use crate::corpus::{files_io, io_err, BuildError};
use crate::manifest::filter::{success_of, verdict, EpisodeFilters};
use crate::manifest::mapping::map_episode;
use crate::manifest::mixture::MixtureDataset;
use crate::manifest::SourceManifest;

/// An RLDS dataset's split, opened.
struct Rlds {
    rlds: RldsDataset,
    /// (file, first episode index, episodes) per shard file.
    files: Vec<(PathBuf, u64, u64)>,
    /// The features the manifest reads: the only ones decoded.
    keys: BTreeSet<String>,
    episodes: u64,
}

impl EpisodeSource for Rlds {
    fn format(&self) -> &'static str {
        "rlds"
    }

    fn episodes(&self) -> u64 {
        self.episodes
    }

    fn work<'a>(
        &'a self,
        s: usize,
        src: &'a Source<'a>,
        done: &'a (dyn Fn(u64) -> bool + Sync),
    ) -> Box<dyn Iterator<Item = Work> + Send + 'a> {
        Box::new(
            self.files
                .iter()
                .flat_map(move |f| FileWork::new(s, f, src.range, done, &src.entry.source)),
        )
    }

    fn read(
        &self,
        src: &Source<'_>,
        _s: usize,
        _episode: u64,
        record: Option<Record>,
    ) -> Result<Read, BuildError> {
        let Some(Record {
            file,
            offset,
            index_in_file,
            bytes,
        }) = record
        else {
            return Err(BuildError::Plan(
                "an RLDS episode is read from its record, which its work carries".into(),
            ));
        };
        let origin = format!(
            "{}: byte {offset} (episode {index_in_file} of the file)",
            file_label(&src.entry.source, &file)
        );
        let keys = &self.keys;
        let mapped = self
            .rlds
            .decode_record_only(&file, offset, index_in_file, &bytes, &|k| keys.contains(k))
            .map_err(|err| err.to_string())
            .and_then(|rec| map_with_success(src, &rec, &BTreeMap::new()));
        Ok(Read {
            origin,
            mapped,
            videos: None,
        })
    }

    fn count(&self, src: &Source<'_>, count: bool) -> Result<Option<Counted>, BuildError> {
        if !count {
            return Ok(None);
        }
        let e = src.entry;
        let (from, to) = src.range;
        // Any per-step feature the manifest reads gives the step count.
        let key = self
            .rlds
            .leaves
            .iter()
            .find(|l| l.per_step && self.keys.contains(&l.key))
            .map(|l| l.key.clone())
            .ok_or_else(|| {
                BuildError::Plan(format!(
                    "{}: the manifest reads no per-step feature to count steps by",
                    e.data.display()
                ))
            })?;
        let mut all = Counted::default();
        for (file, first, len) in &self.files {
            let (lo, hi) = (from.max(*first), to.min(first + len));
            if lo >= hi {
                continue;
            }
            let range = (lo - first, hi - first);
            let c = count_records(&self.rlds, file, &key, range, &e.manifest, &src.filters)?;
            all.frames += c.frames;
            all.episodes += c.episodes;
            for (reason, k) in c.filtered {
                *all.filtered.entry(reason).or_default() += k;
            }
        }
        Ok(Some(all))
    }

    fn provenance(&self, entry: &MixtureDataset, _manifest: &SourceManifest) -> Value {
        json!({"format": "rlds", "path": entry.source,
            "name": self.rlds.info.name, "version": self.rlds.info.version, "split": entry.split})
    }
}

pub(super) fn open(
    entry: &MixtureDataset,
) -> Result<(Box<dyn EpisodeSource>, SourceManifest), BuildError> {
    let rlds = RldsDataset::open(&entry.data)?;
    let manifest = entry
        .manifest
        .fit(&rlds.leaves, &BTreeMap::new())
        .map_err(|e| in_dataset(e, entry))?;
    let split = rlds
        .info
        .splits
        .iter()
        .find(|s| s.name == entry.split)
        .ok_or_else(|| {
            BuildError::Plan(format!(
                "{}: no split '{}'",
                entry.data.display(),
                entry.split
            ))
        })?
        .clone();
    if split.shard_lengths.is_empty() {
        return Err(io_err(
            &entry.data.join("dataset_info.json"),
            format!(
                "split '{}' lists no shardLengths, so its episodes cannot be counted",
                entry.split
            ),
        ));
    }
    let paths = rlds.shards(&entry.split)?;
    let info_path = entry.data.join("dataset_info.json");
    let mut files = Vec::new();
    let mut first: u64 = 0;
    for (p, &n) in paths.into_iter().zip(&split.shard_lengths) {
        // A declared count is believed only as far as the file could hold it.
        if let Some(len) = store::size(&p) {
            let most = ingest::rlds::tfrecord::max_records_in(len);
            if n > most {
                return Err(io_err(
                    &info_path,
                    format!(
                        "split '{}': shardLengths declares {n} records for {}, whose {} bytes hold at most {most}",
                        entry.split,
                        p.display(),
                        len
                    ),
                ));
            }
        }
        files.push((p, first, n));
        first = first.checked_add(n).ok_or_else(|| {
            io_err(
                &info_path,
                format!("split '{}': shardLengths overflow", entry.split),
            )
        })?;
    }
    let keys = manifest
        .key_refs()
        .into_iter()
        .map(|k| k.key.clone())
        .collect();
    let rlds = Rlds {
        rlds,
        files,
        keys,
        episodes: first,
    };
    Ok((Box::new(rlds), manifest))
}

/// A shard file's bytes: the file, or its stream from a remote store.
type ShardBytes = Box<dyn std::io::Read + Send>;

/// The records of one shard file that fall in `range` and are not prepared yet, in order; after
/// a break in the file's framing, every episode it should still have held is unreadable.
struct FileWork<'a> {
    source: usize,
    file: &'a Path,
    /// The file as errors and the quarantine name it: below the dataset's source as provenance
    /// records it, so where the data lives does not change the output.
    label: String,
    first: u64,
    count: u64,
    lo: u64,
    hi: u64,
    done: &'a (dyn Fn(u64) -> bool + Sync),
    reader: Option<std::iter::Enumerate<TfRecordReader<BufReader<ShardBytes>>>>,
    next: u64,
    /// Set once the file can yield no more records: the episodes left, all unreadable.
    rest: Option<std::vec::IntoIter<Work>>,
}

impl<'a> FileWork<'a> {
    fn new(
        source: usize,
        (file, first, count): &'a (PathBuf, u64, u64),
        range: (u64, u64),
        done: &'a (dyn Fn(u64) -> bool + Sync),
        dataset_source: &str,
    ) -> FileWork<'a> {
        let (lo, hi) = (range.0.max(*first), range.1.min(first + count));
        let mut w = FileWork {
            source,
            file,
            label: file_label(dataset_source, file),
            first: *first,
            count: *count,
            lo,
            hi,
            done,
            reader: None,
            next: *first,
            rest: None,
        };
        if lo < hi {
            // A file the range covers is fetched whole (through the cache, verified against the
            // store's checksum); one the range ends in, or starts in, is read only as far as the
            // range (streamed when remote, each record checked by its CRCs). TFRecords have no
            // index, so the episodes before the range are read too.
            let whole = lo == *first && hi == first + count;
            tracing::debug!(
                "{}: episodes {lo} to {hi} ({})",
                w.label,
                if whole {
                    "the whole file"
                } else {
                    "part of the file"
                }
            );
            let opened: std::io::Result<ShardBytes> = if whole {
                store::ensure(file)
                    .and_then(|()| File::open(file))
                    .map(|f| Box::new(f) as ShardBytes)
            } else {
                store::open_partial(file)
            };
            match opened {
                Ok(f) => {
                    w.reader =
                        Some(TfRecordReader::new(BufReader::with_capacity(1 << 20, f)).enumerate())
                }
                Err(e) if lerobot::files::is_resource_error(&e) => {
                    w.rest = Some(
                        vec![Work::MachineFailed {
                            source,
                            episode: lo,
                            error: files_io(file, e),
                        }]
                        .into_iter(),
                    )
                }
                Err(e) => w.give_up(lo, format!("cannot open: {e}")),
            }
        } else {
            w.rest = Some(Vec::new().into_iter());
        }
        w
    }

    /// Everything from `from` on cannot be read: one work item per run of episodes not yet done
    /// (one quarantine entry each, however many episodes the metadata declared).
    fn give_up(&mut self, from: u64, reason: String) {
        let mut rest: Vec<Work> = Vec::new();
        let mut e = from.max(self.lo);
        while e < self.hi {
            if (self.done)(e) {
                e += 1;
                continue;
            }
            let start = e;
            while e < self.hi && !(self.done)(e) {
                e += 1;
            }
            rest.push(Work::Unreadable {
                source: self.source,
                episode: start,
                through: Some(e),
                origin: self.label.clone(),
                reason: reason.clone(),
            });
        }
        self.rest = Some(rest.into_iter());
    }
}

impl Iterator for FileWork<'_> {
    type Item = Work;

    fn next(&mut self) -> Option<Work> {
        loop {
            if let Some(rest) = self.rest.as_mut() {
                return rest.next();
            }
            if self.next >= self.hi {
                return None;
            }
            let Some((i, rec)) = self.reader.as_mut().and_then(|r| r.next()) else {
                let reason = format!(
                    "declared {}, found {}: the file ends after {} records; dataset_info.json lists {}",
                    self.count,
                    self.next - self.first,
                    self.next - self.first,
                    self.count
                );
                self.give_up(self.next, reason);
                continue;
            };
            let e = self.next;
            self.next += 1;
            if e < self.lo || (self.done)(e) {
                continue;
            }
            return Some(match rec {
                Ok(r) => Work::Read {
                    source: self.source,
                    episode: e,
                    record: Some(Record {
                        file: self.file.to_path_buf(),
                        offset: r.offset,
                        index_in_file: i,
                        bytes: r.data,
                    }),
                },
                Err(err) if err.recoverable() => Work::Unreadable {
                    source: self.source,
                    episode: e,
                    through: None,
                    origin: format!("{} (episode {i} of the file)", self.label),
                    reason: err.to_string(),
                },
                // A read the OS failed is the machine's fault, not the file's.
                Err(
                    err @ ingest::rlds::tfrecord::FramingError::Io {
                        errno: Some(errno), ..
                    },
                ) if lerobot::files::is_resource_errno(errno) => {
                    self.rest = Some(Vec::new().into_iter());
                    Work::MachineFailed {
                        source: self.source,
                        episode: e,
                        error: io_err(self.file, err),
                    }
                }
                Err(err) => {
                    let reason = format!("record {i}: {err}; the rest of the file is unreadable");
                    self.give_up(e, reason);
                    continue;
                }
            });
        }
    }
}

/// `file` of a dataset whose provenance is `dataset_source`, as messages name it.
fn file_label(dataset_source: &str, file: &Path) -> String {
    let name = file
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!("{}/{name}", dataset_source.trim_end_matches('/'))
}

/// Counts records `skip..end` of RLDS shard `file` (the records before `skip` are read past, not
/// decoded). Without filters only feature `key` of each is decoded, for its step count; with
/// them, everything `manifest` (its cameras removed) reads, mapped as the build maps it, so an
/// episode is left out for the reason the build would give. An episode that does not map is
/// counted as kept: the build quarantines it with its reason.
fn count_records(
    rlds: &RldsDataset,
    file: &Path,
    key: &str,
    (skip, end): (u64, u64),
    manifest: &SourceManifest,
    filters: &EpisodeFilters,
) -> Result<Counted, BuildError> {
    store::ensure(file).map_err(|e| io_err(file, e))?;
    let f = std::fs::File::open(file).map_err(|e| io_err(file, e))?;
    let reader =
        ingest::rlds::tfrecord::TfRecordReader::new(std::io::BufReader::with_capacity(1 << 20, f));
    let mut blind = manifest.clone();
    blind.cameras.clear();
    let keys: Vec<String> = if filters.any() {
        blind
            .key_refs()
            .into_iter()
            .map(|k| k.key.clone())
            .collect()
    } else {
        vec![key.to_string()]
    };
    let mut counted = Counted::default();
    for (i, rec) in reader.enumerate().take(end as usize) {
        let rec = rec.map_err(|e| io_err(file, format!("record {i}: {e}")))?;
        if (i as u64) < skip {
            continue;
        }
        let ep = rlds
            .decode_record_only(file, rec.offset, i, &rec.data, &|k| {
                keys.iter().any(|x| x == k)
            })
            .map_err(|e| BuildError::Plan(e.to_string()))?;
        let steps = ep.steps as u64;
        if filters.any() {
            let success = match &blind.success {
                Some(rule) => success_of(rule, &ep).ok(),
                None => None,
            };
            if let Ok(mapped) = map_episode(&blind, &ep, &BTreeMap::new()) {
                if let Some(reason) = verdict(filters, success, &mapped) {
                    *counted.filtered.entry(reason.as_str().into()).or_default() += 1;
                    continue;
                }
            }
        }
        counted.episodes += 1;
        counted.frames += steps.saturating_sub(manifest.drop_first as u64);
    }
    Ok(counted)
}
