//! Writing to a dataset repository on the Hugging Face Hub, as `huggingface_hub`'s
//! `create_commit` does: the `preupload` route says which files go to LFS, LFS objects go through
//! the repository's LFS batch API (one PUT, or the parts the Hub asks for, then its verify
//! call), and a commit of NDJSON lines adds every file (regular files inline, base64; LFS files
//! by their SHA-256). Every request is tried again on 429, 5xx and dropped connections.

use std::path::Path;

use base64::Engine;
use serde_json::{json, Value};

use super::upload::{read_err, read_part};
use super::{block_on, each_in_parallel, encode, hex, Remote};
use crate::Error;

/// Files the Hub's routes take per request (`huggingface_hub` sends preupload and LFS batch
/// requests in chunks of 256).
const PER_REQUEST: usize = 256;

/// One file of a commit: its path in the repository and the file.
pub(crate) struct HubFile<'a> {
    pub key: String,
    pub path: &'a Path,
    pub size: u64,
    pub sha256: [u8; 32],
}

fn hub_err(url: &str, reason: impl Into<String>) -> Error {
    Error::Remote {
        url: url.to_string(),
        reason: reason.into(),
        retryable: false,
    }
}

/// Exactly `n` bytes of the file at `path` from byte `from`.
fn read(path: &Path, from: u64, n: u64) -> Result<Vec<u8>, Error> {
    use std::io::{Seek, SeekFrom};
    let mut f = std::fs::File::open(path).map_err(|e| read_err(path, e))?;
    f.seek(SeekFrom::Start(from))
        .map_err(|e| read_err(path, e))?;
    let buf = read_part(&mut f, path, n)?;
    if buf.len() as u64 != n {
        return Err(read_err(
            path,
            std::io::Error::other(format!(
                "changed while it was pushed (read {} of {n} bytes)",
                buf.len()
            )),
        ));
    }
    Ok(buf)
}

/// `req` with `body` as its JSON body.
fn with_json(req: reqwest::RequestBuilder, body: &Value) -> reqwest::RequestBuilder {
    req.header("Content-Type", "application/json")
        .body(body.to_string())
}

impl Remote {
    /// `req` to `url` with the token, when `url` is the Hub's own (never to another origin: an
    /// upload URL the Hub hands out may be a presigned one elsewhere).
    fn hub_auth(&self, url: &str, req: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match self
            .hf_token
            .as_ref()
            .filter(|_| super::same_origin(url, &self.hf_endpoint))
        {
            Some(t) => req.bearer_auth(t),
            None => req,
        }
    }

    /// A JSON request, tried again while it fails in a way another try can mend.
    async fn hub_json(
        &self,
        url: &str,
        make: impl Fn() -> reqwest::RequestBuilder,
    ) -> Result<Value, Error> {
        let resp = self
            .send_retrying(url, || self.hub_auth(url, make()))
            .await?;
        let text = resp.text().await.map_err(|e| hub_err(url, e.to_string()))?;
        if text.trim().is_empty() {
            return Ok(Value::Null);
        }
        serde_json::from_str(&text)
            .map_err(|e| hub_err(url, format!("the answer is not JSON: {e}")))
    }

    /// Creates the dataset repository `repo` (`ORG/NAME`) if it is not there (with the
    /// visibility the account or organisation gives new repositories).
    pub(crate) fn hub_create_repo(&self, repo: &str) -> Result<(), Error> {
        let url = format!("{}/api/repos/create", self.hf_endpoint);
        let (org, name) = repo.split_once('/').unwrap_or(("", repo));
        let body = json!({"type": "dataset", "name": name, "organization": org});
        block_on(async {
            // 409: the repository is there already.
            let resp = self
                .send_retrying_accepting(&url, &[401, 403, 409], || {
                    with_json(self.hub_auth(&url, self.http.post(&url)), &body)
                })
                .await?;
            match resp.status().as_u16() {
                401 | 403 => Err(hub_err(
                    &url,
                    format!(
                        "HTTP {}: set HF_TOKEN to a token that may write to {repo}",
                        resp.status()
                    ),
                )),
                _ => Ok(()),
            }
        })
    }

    /// Which of `files` the Hub keeps in LFS (the `preupload` route's `uploadMode`).
    fn hub_lfs_modes(
        &self,
        repo: &str,
        revision: &str,
        files: &[HubFile],
    ) -> Result<Vec<bool>, Error> {
        let url = format!(
            "{}/api/datasets/{repo}/preupload/{}",
            self.hf_endpoint,
            encode(revision)
        );
        let b64 = base64::engine::general_purpose::STANDARD;
        let mut lfs = Vec::with_capacity(files.len());
        for chunk in files.chunks(PER_REQUEST) {
            let entries = chunk
                .iter()
                .map(|f| {
                    let sample = read(f.path, 0, f.size.min(512))?;
                    Ok(json!({"path": f.key, "size": f.size, "sample": b64.encode(sample)}))
                })
                .collect::<Result<Vec<_>, Error>>()?;
            let body = json!({ "files": entries });
            let v = block_on(self.hub_json(&url, || with_json(self.http.post(&url), &body)))?;
            let listed = v["files"]
                .as_array()
                .ok_or_else(|| hub_err(&url, "the answer lists no files"))?;
            let modes: std::collections::HashMap<&str, &str> = listed
                .iter()
                .filter_map(|f| Some((f["path"].as_str()?, f["uploadMode"].as_str()?)))
                .collect();
            if let Some(ignored) = listed
                .iter()
                .find(|f| f["shouldIgnore"].as_bool() == Some(true))
            {
                return Err(hub_err(
                    &url,
                    format!(
                        "the repository ignores {} (its .gitignore): it would never arrive",
                        ignored["path"].as_str().unwrap_or("a file")
                    ),
                ));
            }
            for f in chunk {
                // As huggingface_hub does: an empty file goes to git whatever the Hub says.
                if f.size == 0 {
                    lfs.push(false);
                    continue;
                }
                match modes.get(f.key.as_str()) {
                    Some(&"lfs") => lfs.push(true),
                    Some(&"regular") => lfs.push(false),
                    other => {
                        return Err(hub_err(
                            &url,
                            format!("no upload mode for {} ({other:?})", f.key),
                        ))
                    }
                }
            }
        }
        Ok(lfs)
    }

    /// Uploads one LFS object as the batch API's `actions` say: one PUT, or the parts of its
    /// `chunk_size` to the URLs it names and a completion call; then its verify call.
    async fn hub_lfs_upload(&self, file: &HubFile<'_>, actions: &Value) -> Result<(), Error> {
        let upload = &actions["upload"];
        let href = upload["href"]
            .as_str()
            .ok_or_else(|| hub_err(&file.key, "the LFS batch answer gives no upload URL"))?;
        let header = upload["header"].as_object().cloned().unwrap_or_default();
        let oid = hex(&file.sha256);
        match header.get("chunk_size").and_then(|c| {
            c.as_str()
                .and_then(|s| s.parse::<u64>().ok())
                .or(c.as_u64())
        }) {
            Some(chunk) if chunk > 0 => {
                let n = file.size.div_ceil(chunk);
                let mut parts = Vec::new();
                for i in 1..=n {
                    let part_url = header
                        .get(&i.to_string())
                        .and_then(Value::as_str)
                        .ok_or_else(|| hub_err(href, format!("no URL for part {i} of {n}")))?;
                    let from = (i - 1) * chunk;
                    let bytes =
                        bytes::Bytes::from(read(file.path, from, chunk.min(file.size - from))?);
                    let resp = self
                        .send_retrying(part_url, || {
                            self.hub_auth(part_url, self.http.put(part_url))
                                .body(bytes.clone())
                        })
                        .await?;
                    let etag = resp
                        .headers()
                        .get("ETag")
                        .and_then(|v| v.to_str().ok())
                        .ok_or_else(|| hub_err(part_url, "a part was stored without an ETag"))?
                        .to_string();
                    parts.push(json!({"partNumber": i, "etag": etag}));
                }
                let body = json!({"oid": oid, "parts": parts});
                self.hub_json(href, || with_json(self.http.post(href), &body))
                    .await?;
            }
            _ => {
                let bytes = bytes::Bytes::from(read(file.path, 0, file.size)?);
                let mut h = reqwest::header::HeaderMap::new();
                for (k, v) in &header {
                    if let (Ok(k), Some(Ok(v))) = (
                        reqwest::header::HeaderName::from_bytes(k.as_bytes()),
                        v.as_str().map(reqwest::header::HeaderValue::from_str),
                    ) {
                        h.insert(k, v);
                    }
                }
                self.send_retrying(href, || {
                    self.hub_auth(href, self.http.put(href))
                        .headers(h.clone())
                        .body(bytes.clone())
                })
                .await?;
            }
        }
        if let Some(verify) = actions["verify"]["href"].as_str() {
            let body = json!({"oid": oid, "size": file.size});
            self.hub_json(verify, || with_json(self.http.post(verify), &body))
                .await?;
        }
        Ok(())
    }

    /// Removes `keys` from `revision` of `repo` in one commit.
    pub(crate) fn hub_delete(
        &self,
        repo: &str,
        revision: &str,
        keys: &[String],
    ) -> Result<(), Error> {
        let mut ndjson = json!({"key": "header", "value": {"summary": "oxemix push: the old manifest out while the corpus is replaced", "description": ""}}).to_string();
        ndjson.push('\n');
        for k in keys {
            ndjson.push_str(&json!({"key": "deletedFile", "value": {"path": k}}).to_string());
            ndjson.push('\n');
        }
        let url = format!(
            "{}/api/datasets/{repo}/commit/{}",
            self.hf_endpoint,
            encode(revision)
        );
        block_on(self.hub_json(&url, || {
            self.http
                .post(&url)
                .header("Content-Type", "application/x-ndjson")
                .body(ndjson.clone())
        }))?;
        Ok(())
    }

    /// Commits `files` to `revision` of the dataset repository `repo` in one commit, their
    /// LFS objects uploaded first, `jobs` at a time. `on_bytes` hears of each file's bytes.
    pub(crate) fn hub_commit(
        &self,
        repo: &str,
        revision: &str,
        files: &[HubFile],
        message: &str,
        jobs: usize,
        on_bytes: &(dyn Fn(u64) + Sync),
    ) -> Result<(), Error> {
        if files.is_empty() {
            return Ok(());
        }
        let lfs = self.hub_lfs_modes(repo, revision, files)?;
        let lfs_files: Vec<&HubFile> = files
            .iter()
            .zip(&lfs)
            .filter(|(_, l)| **l)
            .map(|(f, _)| f)
            .collect();
        let batch_url = format!(
            "{}/datasets/{repo}.git/info/lfs/objects/batch",
            self.hf_endpoint
        );
        for chunk in lfs_files.chunks(PER_REQUEST) {
            let body = json!({
                "operation": "upload",
                "transfers": ["basic", "multipart"],
                "objects": chunk.iter().map(|f| json!({"oid": hex(&f.sha256), "size": f.size})).collect::<Vec<_>>(),
                "hash_algo": "sha256",
                "ref": {"name": revision},
            });
            let v = block_on(self.hub_json(&batch_url, || {
                self.http
                    .post(&batch_url)
                    .header("Accept", "application/vnd.git-lfs+json")
                    .header("Content-Type", "application/vnd.git-lfs+json")
                    .body(body.to_string())
            }))?;
            let objects = v["objects"]
                .as_array()
                .ok_or_else(|| hub_err(&batch_url, "the LFS batch answer lists no objects"))?;
            let mut todo: Vec<(&HubFile, Value)> = Vec::new();
            for f in chunk {
                let oid = hex(&f.sha256);
                let o = objects
                    .iter()
                    .find(|o| o["oid"].as_str() == Some(oid.as_str()))
                    .ok_or_else(|| hub_err(&batch_url, format!("no answer for {}", f.key)))?;
                if let Some(e) = o.get("error") {
                    return Err(hub_err(&batch_url, format!("{}: {e}", f.key)));
                }
                match o.get("actions") {
                    // Already in the repository's LFS storage.
                    None | Some(Value::Null) => on_bytes(f.size),
                    Some(a) => todo.push((f, a.clone())),
                }
            }
            each_in_parallel(&batch_url, &todo, jobs, |(f, actions)| {
                block_on(self.hub_lfs_upload(f, actions))?;
                on_bytes(f.size);
                Ok(())
            })?;
        }
        // The commit: a header line, then one line per file.
        let b64 = base64::engine::general_purpose::STANDARD;
        let mut ndjson = String::new();
        ndjson.push_str(
            &json!({"key": "header", "value": {"summary": message, "description": ""}}).to_string(),
        );
        ndjson.push('\n');
        for (f, is_lfs) in files.iter().zip(&lfs) {
            let line = if *is_lfs {
                json!({"key": "lfsFile", "value": {"path": f.key, "algo": "sha256", "oid": hex(&f.sha256), "size": f.size}})
            } else {
                let bytes = read(f.path, 0, f.size)?;
                on_bytes(f.size);
                json!({"key": "file", "value": {"content": b64.encode(bytes), "path": f.key, "encoding": "base64"}})
            };
            ndjson.push_str(&line.to_string());
            ndjson.push('\n');
        }
        let url = format!(
            "{}/api/datasets/{repo}/commit/{}",
            self.hf_endpoint,
            encode(revision)
        );
        let v = block_on(self.hub_json(&url, || {
            self.http
                .post(&url)
                .header("Content-Type", "application/x-ndjson")
                .body(ndjson.clone())
        }))?;
        if v["commitOid"].as_str().is_none() {
            return Err(hub_err(&url, format!("the commit was not made: {v}")));
        }
        Ok(())
    }
}
