//! Writing one file to a store: S3 through `object_store` (a single PUT, or a multipart upload
//! in parts of the part size), GCS through its JSON API (a media upload, or a resumable upload in
//! chunks of the part size), every request retried on 429, 5xx and dropped connections.

use std::io::Read;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use object_store::path::Path as StorePath;
use object_store::{ObjectStoreExt, PutPayload, WriteMultipart};

use super::{block_on, encode, store_err, Remote};
use crate::location::Store;
use crate::Error;

/// Tries of one GCS or Hub request (the first and five more); S3's are `object_store`'s retry.
const ATTEMPTS: u32 = 6;

pub(super) fn read_err(path: &Path, e: std::io::Error) -> Error {
    Error::Cache {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Calls `f` on every item, `jobs` at a time, each worker taking the next item until none is
/// left or one call has failed; the first failure is returned (a panicking worker is an error
/// about `url`).
pub(crate) fn each_in_parallel<T: Sync>(
    url: &str,
    items: &[T],
    jobs: usize,
    f: impl Fn(&T) -> Result<(), Error> + Sync,
) -> Result<(), Error> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let failed: std::sync::Mutex<Option<Error>> = std::sync::Mutex::new(None);
    let stopped = || failed.lock().map_or(true, |f| f.is_some());
    std::thread::scope(|s| {
        for _ in 0..jobs.clamp(1, items.len().max(1)) {
            s.spawn(|| {
                while !stopped() {
                    let Some(item) = items.get(next.fetch_add(1, Ordering::Relaxed)) else {
                        return;
                    };
                    if let Err(e) = f(item) {
                        if let Ok(mut slot) = failed.lock() {
                            slot.get_or_insert(e);
                        }
                        return;
                    }
                }
            });
        }
    });
    match failed.into_inner() {
        Ok(None) => Ok(()),
        Ok(Some(e)) => Err(e),
        Err(_) => Err(Error::Url {
            url: url.to_string(),
            reason: "an upload worker panicked".into(),
        }),
    }
}

/// `n` bytes of `f` from where it is, or fewer at its end.
pub(super) fn read_part(f: &mut std::fs::File, path: &Path, n: u64) -> Result<Vec<u8>, Error> {
    let mut buf = Vec::with_capacity(n as usize);
    f.by_ref()
        .take(n)
        .read_to_end(&mut buf)
        .map_err(|e| read_err(path, e))?;
    Ok(buf)
}

/// What a GCS request came back with: the response, or why it failed and whether to try again.
enum Answer {
    Done(reqwest::Response),
    Failed { reason: String, again: bool },
}

/// `accept`: further statuses taken as an answer (not a failure) for the caller to read.
async fn answer(req: reqwest::RequestBuilder, accept: &[u16]) -> Answer {
    match req.send().await {
        Ok(r)
            if r.status().is_success()
                || r.status().as_u16() == 308
                || accept.contains(&r.status().as_u16()) =>
        {
            Answer::Done(r)
        }
        Ok(r) => {
            let code = r.status().as_u16();
            let body = r.text().await.unwrap_or_default();
            Answer::Failed {
                reason: format!(
                    "HTTP {code}: {}",
                    body.chars().take(200).collect::<String>()
                ),
                again: code == 429 || code >= 500,
            }
        }
        Err(e) => Answer::Failed {
            reason: format!("the connection failed: {e}"),
            again: true,
        },
    }
}

impl Remote {
    /// Writes the file at `path` (`size` bytes) to `key`: in parts of `part_size` when it is
    /// larger. Idempotent: writing it again leaves the same object.
    pub(crate) fn put_file(
        &self,
        key: &str,
        path: &Path,
        size: u64,
        part_size: u64,
    ) -> Result<(), Error> {
        match &self.root.store {
            Store::S3 { .. } => self.put_s3(key, path, size, part_size),
            Store::Gcs { bucket } => block_on(self.put_gcs(bucket, key, path, size, part_size)),
            // The Hub takes files in commits: `Remote::hub_commit`.
            _ => Err(Error::Url {
                url: self.url_of(key),
                reason: "this store is not written to".into(),
            }),
        }
    }

    /// Removes `key` from an S3 or GCS store (absent is fine).
    pub(crate) fn delete_key(&self, key: &str) -> Result<(), Error> {
        let url = self.url_of(key);
        match &self.root.store {
            Store::S3 { .. } => match block_on(self.store.delete(&StorePath::from(key))) {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(store_err(&url, e)),
            },
            Store::Gcs { bucket } => block_on(async {
                let api = format!(
                    "{}/storage/v1/b/{}/o/{}",
                    self.gcs_base,
                    encode(bucket),
                    encode(key)
                );
                let token = self.gcs_token(&url).await?;
                let mut req = self.http.delete(&api);
                if let Some(t) = &token {
                    req = req.bearer_auth(t);
                }
                match req.send().await {
                    Ok(r) if r.status().is_success() || r.status().as_u16() == 404 => Ok(()),
                    Ok(r) => Err(Error::Remote {
                        url,
                        reason: format!("delete failed: HTTP {}", r.status()),
                        retryable: false,
                    }),
                    Err(e) => Err(Error::Remote {
                        url,
                        reason: format!("delete failed: {e}"),
                        retryable: false,
                    }),
                }
            }),
            _ => Err(Error::Url {
                url,
                reason: "this store is not written to".into(),
            }),
        }
    }

    fn put_s3(&self, key: &str, path: &Path, size: u64, part_size: u64) -> Result<(), Error> {
        let url = self.url_of(key);
        let mut f = std::fs::File::open(path).map_err(|e| read_err(path, e))?;
        let location = StorePath::from(key);
        if size <= part_size {
            let bytes = read_part(&mut f, path, size.saturating_add(1))?;
            if bytes.len() as u64 != size {
                return Err(read_err(
                    path,
                    std::io::Error::other(format!(
                        "changed while it was pushed ({} bytes, {size} before)",
                        bytes.len()
                    )),
                ));
            }
            block_on(self.store.put(&location, PutPayload::from(bytes)))
                .map_err(|e| store_err(&url, e))?;
            return Ok(());
        }
        block_on(async {
            let upload = self
                .store
                .put_multipart(&location)
                .await
                .map_err(|e| store_err(&url, e))?;
            let mut w = WriteMultipart::new_with_chunk_size(upload, part_size as usize);
            let mut sent = 0u64;
            let failed = loop {
                if sent >= size {
                    break None;
                }
                // At most two parts in flight: memory stays at a few parts per file.
                if let Err(e) = w.wait_for_capacity(2).await {
                    break Some(store_err(&url, e));
                }
                match read_part(&mut f, path, part_size.min(size - sent)) {
                    Ok(part) if part.is_empty() => {
                        break Some(read_err(
                            path,
                            std::io::Error::other(format!(
                                "ended after {sent} of {size} bytes while it was pushed"
                            )),
                        ))
                    }
                    Ok(part) => {
                        sent += part.len() as u64;
                        w.write(&part);
                    }
                    Err(e) => break Some(e),
                }
            };
            if let Some(e) = failed {
                // An unfinished multipart upload would stay in the bucket (and be billed).
                let _ = w.abort().await;
                return Err(e);
            }
            w.finish().await.map_err(|e| store_err(&url, e))?;
            Ok(())
        })
    }

    /// A request, tried again after [`backoff`] while it fails in a way that
    /// another try can mend (429, 5xx, a dropped connection); 308 counts as an answer (a GCS
    /// resumable upload's "go on").
    pub(crate) async fn send_retrying(
        &self,
        url: &str,
        make: impl Fn() -> reqwest::RequestBuilder,
    ) -> Result<reqwest::Response, Error> {
        self.send_retrying_accepting(url, &[], make).await
    }

    /// [`Remote::send_retrying`], with the statuses in `accept` returned as answers too.
    pub(crate) async fn send_retrying_accepting(
        &self,
        url: &str,
        accept: &[u16],
        make: impl Fn() -> reqwest::RequestBuilder,
    ) -> Result<reqwest::Response, Error> {
        let mut attempt = 0;
        loop {
            attempt += 1;
            match answer(make(), accept).await {
                Answer::Done(r) => return Ok(r),
                Answer::Failed { reason, again } if !again || attempt >= ATTEMPTS => {
                    return Err(Error::Remote {
                        url: url.to_string(),
                        reason: format!("failed after {attempt} tries: {reason}"),
                        retryable: false,
                    })
                }
                Answer::Failed { .. } => {
                    tokio::time::sleep(backoff(attempt)).await;
                }
            }
        }
    }

    /// A GCS request with this store's token, [`Remote::send_retrying`].
    async fn gcs_request(
        &self,
        url: &str,
        make: impl Fn(Option<&str>) -> reqwest::RequestBuilder,
    ) -> Result<reqwest::Response, Error> {
        let token = self.gcs_token(url).await?;
        self.send_retrying(url, || make(token.as_deref())).await
    }

    async fn put_gcs(
        &self,
        bucket: &str,
        key: &str,
        path: &Path,
        size: u64,
        part_size: u64,
    ) -> Result<(), Error> {
        let url = self.url_of(key);
        let api = format!(
            "{}/upload/storage/v1/b/{}/o?name={}",
            self.gcs_base,
            encode(bucket),
            encode(key)
        );
        let auth = |req: reqwest::RequestBuilder, token: Option<&str>| match token {
            Some(t) => req.bearer_auth(t),
            None => req,
        };
        let mut f = std::fs::File::open(path).map_err(|e| read_err(path, e))?;
        if size <= part_size {
            let bytes = bytes::Bytes::from(read_part(&mut f, path, size)?);
            let media = format!("{api}&uploadType=media");
            self.gcs_request(&url, |t| {
                auth(self.http.post(&media), t)
                    .header("Content-Type", "application/octet-stream")
                    .body(bytes.clone())
            })
            .await?;
            return Ok(());
        }
        // A resumable upload: a session, then the file in chunks, each answered 308 until the
        // last.
        let start = format!("{api}&uploadType=resumable");
        let session = self
            .gcs_request(&url, |t| {
                auth(self.http.post(&start), t)
                    .header("Content-Type", "application/json")
                    .header("X-Upload-Content-Type", "application/octet-stream")
                    .header("X-Upload-Content-Length", size.to_string())
                    .body(format!("{{\"name\": {}}}", serde_json::json!(key)))
            })
            .await?;
        let session = session
            .headers()
            .get("Location")
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
            .ok_or_else(|| Error::Remote {
                url: url.clone(),
                reason: "the store started no resumable upload (no Location)".into(),
                retryable: false,
            })?;
        // The session URI carries its own authority: the token goes only to the API's origin.
        let token_for_session = super::same_origin(&session, &self.gcs_base);
        let mut sent = 0u64;
        let mut stalls = 0;
        while sent < size {
            use std::io::{Seek, SeekFrom};
            f.seek(SeekFrom::Start(sent))
                .map_err(|e| read_err(path, e))?;
            let chunk = bytes::Bytes::from(read_part(&mut f, path, part_size.min(size - sent))?);
            if chunk.is_empty() {
                return Err(read_err(
                    path,
                    std::io::Error::other(format!(
                        "ended after {sent} of {size} bytes while it was pushed"
                    )),
                ));
            }
            let end = sent + chunk.len() as u64;
            let range = format!("bytes {sent}-{}/{size}", end - 1);
            let resp = self
                .gcs_request(&url, |t| {
                    auth(self.http.put(&session), t.filter(|_| token_for_session))
                        .header("Content-Range", range.clone())
                        .body(chunk.clone())
                })
                .await?;
            if resp.status().as_u16() != 308 {
                // 200 or 201: the object is complete.
                if end != size {
                    return Err(Error::Remote {
                        url: url.clone(),
                        reason: format!(
                            "the store finished the upload after {end} of {size} bytes"
                        ),
                        retryable: false,
                    });
                }
                return Ok(());
            }
            // 308: go on from what the store says it holds (`Range: bytes=0-N`; none: nothing).
            let held = resp
                .headers()
                .get("Range")
                .and_then(|v| v.to_str().ok())
                .and_then(|r| r.strip_prefix("bytes=0-"))
                .and_then(|n| n.parse::<u64>().ok())
                .map_or(0, |n| n + 1);
            if held > end || (end == size && held == size) {
                return Err(Error::Remote {
                    url: url.clone(),
                    reason: format!("the store holds {held} bytes after {end} were sent and did not finish the upload"),
                    retryable: false,
                });
            }
            if held <= sent {
                stalls += 1;
                if stalls > 3 {
                    return Err(Error::Remote {
                        url: url.clone(),
                        reason: format!("the store keeps no more than {held} bytes of the upload"),
                        retryable: false,
                    });
                }
            }
            sent = held;
        }
        Err(Error::Remote {
            url,
            reason: "the upload was never finished by the store".into(),
            retryable: false,
        })
    }
}

/// Waits before try `attempt` (1, 2, ...) of a request: 200 ms doubling to at most 10 s, times a
/// random factor in [0.5, 1.5) so that many uploads refused at once do not come back at once.
pub(crate) fn backoff(attempt: u32) -> Duration {
    static SEED: AtomicU64 = AtomicU64::new(0);
    let mut x = SEED.fetch_add(0x9E37_79B9_7F4A_7C15, Ordering::Relaxed)
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
    // xorshift64*
    x ^= x >> 12;
    x ^= x << 25;
    x ^= x >> 27;
    let unit = (x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
    let base = (0.2 * 2f64.powi(attempt.saturating_sub(1).min(6) as i32)).min(10.0);
    Duration::from_secs_f64(base * (0.5 + unit))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waits_grow_and_are_jittered() {
        for attempt in 1..10 {
            let w = backoff(attempt).as_secs_f64();
            let base = (0.2 * 2f64.powi((attempt - 1).min(6) as i32)).min(10.0);
            assert!(w >= 0.5 * base && w < 1.5 * base, "{attempt}: {w}");
        }
        let many: std::collections::BTreeSet<u128> =
            (0..16).map(|_| backoff(3).as_nanos()).collect();
        assert!(many.len() > 1, "no jitter");
    }
}
