//! The other direction: a local directory (a built corpus) copied to an object store, verified,
//! and resumable. `oxemix push` is this.
//!
//! - What is already at the destination with the same size and content (the checksum the store
//!   publishes: S3's ETag, or for an S3 multipart upload the ETag of the same parts; GCS's
//!   `md5Hash`, else its `crc32c`; the Hub's LFS SHA-256 or git blob id) is not sent again, so a push that was killed or failed goes on
//!   where it stopped when run again.
//! - Files are sent `jobs` at a time; those larger than the part size in parts (S3 multipart
//!   uploads, GCS resumable uploads), each part held in memory once. To the Hub, files go in
//!   commits of at most [`HUB_COMMIT_FILES`], their LFS objects uploaded `jobs` at a time first
//!   (in the parts the Hub asks for), and a directory the Hub would refuse (a folder of more than
//!   10,000 entries, a file over 50 GB) is refused before anything is sent.
//! - Every request the store refuses with 429 or 5xx, or whose connection drops, is tried again
//!   after a wait that doubles each time, with random jitter (S3 through `object_store`'s retry,
//!   GCS and the Hub through the `remote` module's).
//! - After the upload the destination is listed again and every file checked against it; one
//!   that does not match is sent once more, and then it is an error naming the object.
//! - The files named `last` (a corpus's `oxemix.json`) are sent only after everything else is
//!   there and verified, so a destination that has them holds the whole directory.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use md5::{Digest, Md5};
use serde::Serialize;

use crate::location::{Location, Store};
use crate::remote::{hex, Checksum, Object, Remote};
use crate::Error;

/// The default part size: S3 allows 5 MiB to 5 GiB parts and 10,000 of them; 64 MiB parts keep
/// a 640 GB object within that, and memory at `jobs` x 64 MiB.
pub const DEFAULT_PART_SIZE: u64 = 64 << 20;
/// S3's smallest part (all but the last).
pub const S3_MIN_PART: u64 = 5 << 20;
/// GCS's resumable uploads take chunks in multiples of 256 KiB.
pub const GCS_CHUNK: u64 = 256 << 10;

#[derive(Debug, Clone)]
pub struct PushOptions {
    /// Files sent at once.
    pub jobs: usize,
    /// Files above this go in parts of this size.
    pub part_size: u64,
    /// List what would be sent, send nothing.
    pub dry_run: bool,
    /// Relative paths sent after everything else is there and verified.
    pub last: Vec<String>,
    /// Top-level entries of the directory not pushed (a corpus's `.oxemix` work directory).
    pub skip: Vec<String>,
}

impl Default for PushOptions {
    fn default() -> Self {
        PushOptions {
            jobs: 8,
            part_size: DEFAULT_PART_SIZE,
            dry_run: false,
            last: Vec::new(),
            skip: Vec::new(),
        }
    }
}

/// What a push did (or, in a dry run, would do).
#[derive(Debug, Clone, Default, Serialize)]
pub struct PushSummary {
    pub destination: String,
    pub dry_run: bool,
    /// Files in the directory, and their bytes.
    pub files: u64,
    pub bytes: u64,
    /// Files that were already there, verified, and not sent.
    pub already_there: u64,
    /// Files sent (to send, in a dry run), and their bytes.
    pub sent: u64,
    pub sent_bytes: u64,
    /// Of those, files that were there with other content and were replaced.
    pub replaced: u64,
    /// Files sent a second time because the first upload did not verify.
    pub resent: u64,
    /// In a dry run, the relative paths that would be sent.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub to_send: Vec<String>,
    pub seconds: f64,
}

/// One local file: its path, size and the digests a store's checksum is compared with.
#[derive(Debug, Clone)]
pub(crate) struct LocalFile {
    pub rel: String,
    pub path: PathBuf,
    pub size: u64,
    pub md5: [u8; 16],
    /// The MD5 of each `part_size` part, for S3's multipart ETag.
    pub part_md5s: Vec<[u8; 16]>,
    pub crc32c: u32,
    /// For the Hub: the SHA-256 (an LFS object's id) and the git blob id (a regular file's).
    pub sha256: [u8; 32],
    pub git_sha1: [u8; 20],
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Cache {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn hash_file(rel: String, path: &Path, part_size: u64, hub: bool) -> Result<LocalFile, Error> {
    use sha1::Sha1;
    use sha2::Sha256;
    let mut f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let len = f.metadata().map_err(|e| io_err(path, e))?.len();
    let (mut whole, mut part) = (Md5::new(), Md5::new());
    let (mut sha256, mut git) = (Sha256::new(), Sha1::new());
    if hub {
        git.update(format!("blob {len}\0").as_bytes());
    }
    let (mut size, mut in_part, mut crc) = (0u64, 0u64, 0u32);
    let mut part_md5s = Vec::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| io_err(path, e))?;
        if n == 0 {
            break;
        }
        let mut chunk = &buf[..n];
        whole.update(chunk);
        crc = crc32c::crc32c_append(crc, chunk);
        if hub {
            sha256.update(chunk);
            git.update(chunk);
        }
        size += n as u64;
        while !chunk.is_empty() {
            let take = chunk.len().min((part_size - in_part) as usize);
            part.update(&chunk[..take]);
            in_part += take as u64;
            chunk = &chunk[take..];
            if in_part == part_size {
                part_md5s.push(part.finalize_reset().into());
                in_part = 0;
            }
        }
    }
    if in_part > 0 {
        part_md5s.push(part.finalize().into());
    }
    if size != len {
        return Err(io_err(path, "changed while it was read"));
    }
    Ok(LocalFile {
        rel,
        path: path.to_path_buf(),
        size,
        md5: whole.finalize().into(),
        part_md5s,
        crc32c: crc,
        sha256: sha256.finalize().into(),
        git_sha1: git.finalize().into(),
    })
}

/// Every regular file under `root` (relative paths, `/`-separated, sorted), the top-level
/// entries in `skip` left out. A symlink is refused: what it points at is not the directory's.
fn walk(root: &Path, skip: &[String]) -> Result<Vec<(String, PathBuf)>, Error> {
    let mut out = Vec::new();
    let mut stack = vec![(root.to_path_buf(), String::new())];
    while let Some((dir, rel)) = stack.pop() {
        for entry in std::fs::read_dir(&dir).map_err(|e| io_err(&dir, e))? {
            let entry = entry.map_err(|e| io_err(&dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if rel.is_empty() && skip.contains(&name) {
                continue;
            }
            let path = entry.path();
            let child = if rel.is_empty() {
                name.clone()
            } else {
                format!("{rel}/{name}")
            };
            let kind = entry.file_type().map_err(|e| io_err(&path, e))?;
            if kind.is_symlink() {
                return Err(io_err(
                    &path,
                    "is a symlink; push copies a directory's own files only",
                ));
            } else if kind.is_dir() {
                stack.push((path, child));
            } else if kind.is_file() {
                out.push((child, path));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The ETag S3 gives a multipart upload of these parts: the MD5 of their MD5s, `-` and their
/// number.
pub(crate) fn multipart_etag(parts: &[[u8; 16]]) -> String {
    let mut h = Md5::new();
    for p in parts {
        h.update(p);
    }
    format!("{}-{}", hex(&h.finalize()), parts.len())
}

/// Whether `obj` at the destination holds `file` (the same size and checksum).
fn holds(obj: &Object, file: &LocalFile) -> bool {
    if obj.size != file.size {
        return false;
    }
    match &obj.checksum {
        Some(Checksum::Md5(m)) => *m == file.md5,
        Some(Checksum::Crc32c(c)) => *c == file.crc32c,
        Some(Checksum::Sha256(h)) => *h == file.sha256,
        Some(Checksum::GitSha1(h)) => *h == file.git_sha1,
        None => obj
            .tag
            .as_deref()
            .is_some_and(|t| t.trim_matches('"') == multipart_etag(&file.part_md5s)),
    }
}

/// Why `obj` (or its absence) does not hold `file`, for an error message.
fn mismatch(obj: Option<&Object>, file: &LocalFile) -> String {
    match obj {
        None => "it is not there after the upload".into(),
        Some(o) if o.size != file.size => {
            format!(
                "the store holds {} bytes, the file has {}",
                o.size, file.size
            )
        }
        Some(o) => format!(
            "the store's checksum ({:?}, tag {:?}) is not the file's (md5 {})",
            o.checksum,
            o.tag,
            hex(&file.md5)
        ),
    }
}

/// The key of `rel` under the destination's key.
fn key_of(dest: &Location, rel: &str) -> String {
    if dest.key.is_empty() {
        rel.to_string()
    } else {
        format!("{}/{rel}", dest.key)
    }
}

/// What the destination holds under its key, by key, and whether the Hub said the path (or the
/// repository) is not there. A listing that fails in a way another try can mend is tried again.
fn listing_of(remote: &Remote, dest: &Location) -> Result<(BTreeMap<String, Object>, bool), Error> {
    let prefix = if dest.key.is_empty() {
        String::new()
    } else {
        format!("{}/", dest.key)
    };
    let mut attempt = 0;
    let listed = loop {
        attempt += 1;
        match remote.list(&prefix) {
            // The Hub answers 404 for a path (or a repository) that is not there yet.
            Err(Error::Remote { reason, .. })
                if matches!(dest.store, Store::Hf { .. })
                    && reason.starts_with("not found (404)") =>
            {
                return Ok((BTreeMap::new(), true))
            }
            Err(Error::Remote {
                retryable: true, ..
            }) if attempt < 6 => std::thread::sleep(crate::remote::backoff(attempt)),
            other => break other?,
        }
    };
    Ok((
        listed
            .into_iter()
            .filter(|o| o.key.starts_with(&prefix))
            .map(|o| (o.key.clone(), o))
            .collect(),
        false,
    ))
}

fn listing(remote: &Remote, dest: &Location) -> Result<BTreeMap<String, Object>, Error> {
    Ok(listing_of(remote, dest)?.0)
}

/// Refuses what S3 could not store under the file's own name (`object_store` encodes `%`, `#`,
/// brackets and the like in keys) or in its 10,000 parts.
fn s3_limits(dest: &Location, files: &[LocalFile], part_size: u64) -> Result<(), Error> {
    for f in files {
        let key = key_of(dest, &f.rel);
        if object_store::path::Path::from(key.as_str()).as_ref() != key {
            return Err(io_err(
                &f.path,
                "has a character in its name that S3 keys are written with escaped (% # [ ] { } ^ | < > \\ ~ or a control character); rename it",
            ));
        }
        if f.size.div_ceil(part_size) > 10_000 {
            return Err(io_err(
                &f.path,
                format!(
                    "needs more than S3's 10,000 parts of {part_size} bytes; push with a larger --part-size"
                ),
            ));
        }
    }
    Ok(())
}

/// Sends `files` `jobs` at a time; `on_bytes` is told of each file's bytes once it is sent.
fn send_all(
    remote: &Remote,
    dest: &Location,
    files: &[&LocalFile],
    opts: &PushOptions,
    on_bytes: &(dyn Fn(u64) + Sync),
) -> Result<(), Error> {
    if let Store::Hf { repo, revision } = &dest.store {
        let commits = files.len().div_ceil(HUB_COMMIT_FILES);
        for (i, chunk) in files.chunks(HUB_COMMIT_FILES).enumerate() {
            let batch: Vec<crate::remote::HubFile> = chunk
                .iter()
                .map(|f| crate::remote::HubFile {
                    key: key_of(dest, &f.rel),
                    path: &f.path,
                    size: f.size,
                    sha256: f.sha256,
                })
                .collect();
            let message = format!(
                "oxemix push: {} files ({} of {commits})",
                batch.len(),
                i + 1
            );
            remote.hub_commit(repo, revision, &batch, &message, opts.jobs, on_bytes)?;
        }
        return Ok(());
    }
    crate::remote::each_in_parallel(&dest.url(), files, opts.jobs, |file| {
        remote.put_file(
            &key_of(dest, &file.rel),
            &file.path,
            file.size,
            opts.part_size,
        )?;
        on_bytes(file.size);
        Ok(())
    })
}

/// Sends `files`, then checks each against a new listing; those that do not match are sent once
/// more and checked again. Returns how many were sent a second time.
fn send_verified(
    remote: &Remote,
    dest: &Location,
    files: &[&LocalFile],
    opts: &PushOptions,
    on_bytes: &(dyn Fn(u64) + Sync),
) -> Result<u64, Error> {
    if files.is_empty() {
        return Ok(0);
    }
    send_all(remote, dest, files, opts, on_bytes)?;
    let there = listing(remote, dest)?;
    let bad: Vec<&LocalFile> = files
        .iter()
        .copied()
        .filter(|f| {
            !there
                .get(&key_of(dest, &f.rel))
                .is_some_and(|o| holds(o, f))
        })
        .collect();
    if bad.is_empty() {
        return Ok(0);
    }
    send_all(remote, dest, &bad, opts, on_bytes)?;
    let there = listing(remote, dest)?;
    for f in &bad {
        let key = key_of(dest, &f.rel);
        if !there.get(&key).is_some_and(|o| holds(o, f)) {
            return Err(Error::Remote {
                url: remote.url_of(&key),
                reason: format!(
                    "sent twice and still not verified: {}",
                    mismatch(there.get(&key), f)
                ),
                retryable: false,
            });
        }
    }
    Ok(bad.len() as u64)
}

/// Files per commit to the Hub: its documentation asks for fewer than 100.
pub const HUB_COMMIT_FILES: usize = 96;
/// The Hub's limits on a folder's entries and on a file's size.
pub const HUB_FOLDER_ENTRIES: usize = 10_000;
pub const HUB_MAX_FILE: u64 = 50 << 30;

/// Refuses a directory the Hub would not take: a folder of more than [`HUB_FOLDER_ENTRIES`]
/// entries, a file over [`HUB_MAX_FILE`].
fn hub_limits(dest: &Location, files: &[(String, PathBuf)]) -> Result<(), Error> {
    let mut entries: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    for (rel, path) in files {
        let full = key_of(dest, rel);
        let mut parent = String::new();
        for part in full.split('/') {
            entries
                .entry(parent.clone())
                .or_default()
                .insert(part.to_string());
            parent = if parent.is_empty() {
                part.to_string()
            } else {
                format!("{parent}/{part}")
            };
        }
        let size = std::fs::metadata(path).map_err(|e| io_err(path, e))?.len();
        if size > HUB_MAX_FILE {
            return Err(io_err(
                path,
                format!("is {size} bytes; the Hub takes files up to 50 GB"),
            ));
        }
    }
    if let Some((folder, e)) = entries.iter().find(|(_, e)| e.len() > HUB_FOLDER_ENTRIES) {
        return Err(Error::Url {
            url: dest.url(),
            reason: format!(
                "the folder '{folder}' would hold {} entries; the Hub takes at most {HUB_FOLDER_ENTRIES} per folder",
                e.len()
            ),
        });
    }
    Ok(())
}

/// Copies every file under `local` to `dest` (`s3://BUCKET/PREFIX` or `gs://BUCKET/PREFIX`), as
/// the module says. `on_plan` is told the bytes to send once the destination has been compared
/// with the directory, `on_bytes` the bytes of each file as it is sent.
pub fn push(
    local: &Path,
    dest: &Location,
    opts: &PushOptions,
    on_plan: &dyn Fn(u64),
    on_bytes: &(dyn Fn(u64) + Sync),
) -> Result<PushSummary, Error> {
    let start = Instant::now();
    match &dest.store {
        Store::S3 { .. } | Store::Gcs { .. } | Store::Hf { .. } => {}
        Store::Http { .. } => {
            return Err(Error::Url {
                url: dest.url(),
                reason: "an http(s) URL is read-only; push to s3://, gs:// or hf://datasets/"
                    .into(),
            })
        }
    }
    let mut opts = opts.clone();
    opts.part_size = match dest.store {
        Store::S3 { .. } => opts.part_size.max(S3_MIN_PART),
        _ => opts.part_size.max(GCS_CHUNK).div_ceil(GCS_CHUNK) * GCS_CHUNK,
    };
    let hub = matches!(dest.store, Store::Hf { .. });
    let listed = walk(local, &opts.skip)?;
    if hub {
        hub_limits(dest, &listed)?;
    }
    let files = listed
        .into_iter()
        .map(|(rel, path)| hash_file(rel, &path, opts.part_size, hub))
        .collect::<Result<Vec<_>, _>>()?;
    if matches!(dest.store, Store::S3 { .. }) {
        s3_limits(dest, &files, opts.part_size)?;
    }
    let remote = Remote::open(dest)?;
    let (there, missing) = listing_of(&remote, dest)?;
    let mut summary = PushSummary {
        destination: dest.url(),
        dry_run: opts.dry_run,
        files: files.len() as u64,
        bytes: files.iter().map(|f| f.size).sum(),
        ..PushSummary::default()
    };
    let mut first = Vec::new();
    let mut last = Vec::new();
    for f in &files {
        match there.get(&key_of(dest, &f.rel)) {
            Some(o) if holds(o, f) => {
                summary.already_there += 1;
                continue;
            }
            Some(_) => summary.replaced += 1,
            None => {}
        }
        summary.sent += 1;
        summary.sent_bytes += f.size;
        if opts.last.contains(&f.rel) {
            last.push(f);
        } else {
            first.push(f);
        }
    }
    // Replacing a corpus: its old manifest leaves first, so that a destination holding a
    // manifest holds the whole of what it describes at every moment; it is sent again last.
    let stale: Vec<&LocalFile> = if first.is_empty() {
        Vec::new()
    } else {
        files
            .iter()
            .filter(|f| opts.last.contains(&f.rel) && there.contains_key(&key_of(dest, &f.rel)))
            .filter(|f| !last.iter().any(|l| l.rel == f.rel))
            .collect()
    };
    for f in &stale {
        summary.already_there -= 1;
        summary.sent += 1;
        summary.sent_bytes += f.size;
        last.push(f);
    }
    on_plan(summary.sent_bytes);
    if opts.dry_run {
        summary.to_send = first.iter().chain(&last).map(|f| f.rel.clone()).collect();
        summary.seconds = start.elapsed().as_secs_f64();
        return Ok(summary);
    }
    let old_manifests: Vec<String> = if first.is_empty() {
        Vec::new()
    } else {
        last.iter()
            .map(|f| key_of(dest, &f.rel))
            .filter(|k| there.contains_key(k))
            .collect()
    };
    match &dest.store {
        Store::Hf { repo, .. } if missing => remote.hub_create_repo(repo)?,
        _ => {}
    }
    if !old_manifests.is_empty() {
        match &dest.store {
            Store::Hf { repo, revision } => remote.hub_delete(repo, revision, &old_manifests)?,
            _ => {
                for k in &old_manifests {
                    remote.delete_key(k)?;
                }
            }
        }
    }
    summary.resent += send_verified(&remote, dest, &first, &opts, on_bytes)?;
    summary.resent += send_verified(&remote, dest, &last, &opts, on_bytes)?;
    summary.seconds = start.elapsed().as_secs_f64();
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_multipart_etag_is_the_md5_of_the_parts_md5s() {
        // 11 bytes in parts of 4: three parts, the last of 3 bytes; the ETag is the MD5 of
        // the parts' MD5s, as S3 documents it.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        std::fs::write(&path, vec![7u8; 11]).unwrap();
        let f = hash_file("f".into(), &path, 4, true).unwrap();
        assert_eq!(f.part_md5s.len(), 3);
        assert_eq!(f.part_md5s[0], <[u8; 16]>::from(Md5::digest([7u8; 4])));
        assert_eq!(f.part_md5s[2], <[u8; 16]>::from(Md5::digest([7u8; 3])));
        assert_eq!(f.md5, <[u8; 16]>::from(Md5::digest([7u8; 11])));
        let mut cat = Vec::new();
        for p in &f.part_md5s {
            cat.extend_from_slice(p);
        }
        assert_eq!(
            multipart_etag(&f.part_md5s),
            format!("{}-3", hex(&Md5::digest(&cat)))
        );
        assert_eq!(f.crc32c, crc32c::crc32c(&[7u8; 11]));
        // git's blob id: SHA-1 of "blob 11\0" and the content.
        let mut blob = b"blob 11\0".to_vec();
        blob.extend_from_slice(&[7u8; 11]);
        assert_eq!(f.git_sha1, <[u8; 20]>::from(sha1::Sha1::digest(&blob)));
    }
}
