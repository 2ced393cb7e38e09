//! One remote store, opened: listing, metadata and whole-object downloads, through the Arrow
//! project's `object_store` (S3, GCS and HTTP). Two listings `object_store` cannot give are
//! asked for directly: GCS's JSON listing, which publishes each object's MD5 and CRC32C, and the
//! Hub's tree API, which publishes each file's git blob id and, for LFS files, its SHA-256.

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use base64::Engine;
use futures_util::StreamExt;
use object_store::aws::AmazonS3Builder;
use object_store::gcp::GoogleCloudStorageBuilder;
use object_store::http::HttpBuilder;
use object_store::path::Path as StorePath;
use object_store::{ClientOptions, ObjectStore, ObjectStoreExt, RetryConfig};

use crate::location::{Location, Store};
use crate::Error;

mod hub;
mod upload;

pub(crate) use hub::HubFile;
pub(crate) use upload::{backoff, each_in_parallel};

/// What a store publishes about an object's content, checked after every download.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Checksum {
    /// GCS's `md5Hash`, or an S3 ETag that is a plain MD5 (single-part uploads).
    Md5([u8; 16]),
    /// GCS's `crc32c` (used where an object has no MD5: composite objects).
    Crc32c(u32),
    /// The Hub's LFS object id.
    Sha256([u8; 32]),
    /// The Hub's git blob id of a file kept in git (not LFS): SHA-1 of `blob LEN\0` + content.
    GitSha1([u8; 20]),
}

impl Checksum {
    /// How a download was verified, as the cache records it.
    pub fn name(&self) -> &'static str {
        match self {
            Checksum::Md5(_) => "md5",
            Checksum::Crc32c(_) => "crc32c",
            Checksum::Sha256(_) => "sha256",
            Checksum::GitSha1(_) => "git-sha1",
        }
    }

    fn hex(&self) -> String {
        let b: Vec<u8> = match self {
            Checksum::Md5(b) => b.to_vec(),
            Checksum::Crc32c(c) => c.to_be_bytes().to_vec(),
            Checksum::Sha256(b) => b.to_vec(),
            Checksum::GitSha1(b) => b.to_vec(),
        };
        hex(&b)
    }
}

pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex<const N: usize>(s: &str) -> Option<[u8; N]> {
    if s.len() != 2 * N || !s.is_ascii() {
        return None;
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// One object of a store: its key, its size and what the store says about its content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Object {
    pub key: String,
    pub size: u64,
    /// The store's version tag (ETag, generation, git oid): part of the object's identity.
    pub tag: Option<String>,
    pub checksum: Option<Checksum>,
}

impl Object {
    /// What identifies this version of the object: a changed object gets a new cache entry.
    pub fn identity(&self) -> String {
        format!(
            "{}\n{}\n{}",
            self.size,
            self.tag.as_deref().unwrap_or(""),
            self.checksum.as_ref().map(|c| c.hex()).unwrap_or_default()
        )
    }
}

/// How many times a failed download is tried again (a reset connection, a truncated body, a
/// checksum mismatch), with doubling waits from [`RETRY_BASE`]; `object_store` itself retries
/// 5xx, 429 and connection errors on each request.
pub const DOWNLOAD_ATTEMPTS: usize = 4;
pub const RETRY_BASE: Duration = Duration::from_millis(200);

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("oxemix-store")
            .enable_all()
            .build()
            .expect("the store's I/O runtime starts")
    })
}

pub(crate) fn block_on<F: std::future::Future>(f: F) -> F::Output {
    runtime().block_on(f)
}

fn env(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.is_empty())
}

fn retry_config() -> RetryConfig {
    RetryConfig {
        max_retries: env("OXEMIX_STORE_RETRIES")
            .and_then(|v| v.parse().ok())
            .unwrap_or(6),
        retry_timeout: Duration::from_secs(120),
        backoff: object_store::BackoffConfig {
            init_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(10),
            base: 2.0,
        },
    }
}

fn client_options(url: &str) -> ClientOptions {
    ClientOptions::new()
        .with_allow_http(url.starts_with("http://"))
        .with_connect_timeout(Duration::from_secs(20))
        .with_timeout(Duration::from_secs(300))
}

/// A remote store opened at a root location.
pub struct Remote {
    pub root: Location,
    store: Arc<dyn ObjectStore>,
    http: reqwest::Client,
    /// GCS's API base (`https://storage.googleapis.com`, or the emulator's).
    gcs_base: String,
    /// The GCS client whose credentials sign the JSON listing (none when anonymous).
    gcs_auth: Option<Arc<object_store::gcp::GoogleCloudStorage>>,
    /// The Hub's endpoint and token.
    hf_endpoint: String,
    hf_token: Option<String>,
}

/// What a store said of an object it does not have.
const NOT_FOUND: &str = "not found (404)";

fn store_err(url: &str, e: object_store::Error) -> Error {
    let (retryable, reason) = match &e {
        object_store::Error::NotFound { .. } => (false, NOT_FOUND.to_string()),
        object_store::Error::PermissionDenied { .. } => {
            (false, "permission denied (403)".to_string())
        }
        object_store::Error::Unauthenticated { .. } => (
            false,
            "not authenticated (401): check the credentials".to_string(),
        ),
        // object_store has already retried the request (5xx, 429, a refused or reset
        // connection) with backoff: trying the whole download again would multiply that.
        other => (false, other.to_string()),
    };
    Error::Remote {
        url: url.to_string(),
        reason,
        retryable,
    }
}

impl Remote {
    /// Opens the store `root` lives in, with credentials from the standard environment.
    pub fn open(root: &Location) -> Result<Remote, Error> {
        let url = root.url();
        let build_err = |e: object_store::Error| Error::Remote {
            url: url.clone(),
            reason: format!("cannot open the store: {e}"),
            retryable: false,
        };
        let mut gcs_base = "https://storage.googleapis.com".to_string();
        let mut gcs_auth = None;
        let hf_endpoint = env("HF_ENDPOINT")
            .unwrap_or_else(|| "https://huggingface.co".to_string())
            .trim_end_matches('/')
            .to_string();
        let store: Arc<dyn ObjectStore> = match &root.store {
            Store::S3 { bucket } => {
                let mut b = AmazonS3Builder::from_env()
                    .with_bucket_name(bucket)
                    .with_retry(retry_config());
                let endpoint = env("AWS_ENDPOINT_URL_S3").or_else(|| env("AWS_ENDPOINT_URL"));
                if let Some(e) = &endpoint {
                    b = b.with_endpoint(e);
                }
                if env("AWS_REGION").is_none() && env("AWS_DEFAULT_REGION").is_none() {
                    b = b.with_region("us-east-1");
                }
                // No credentials in the environment: anonymous (public buckets), rather than a
                // slow wait on an instance-metadata service that is not there.
                let has_creds = env("AWS_ACCESS_KEY_ID").is_some()
                    || env("AWS_WEB_IDENTITY_TOKEN_FILE").is_some()
                    || env("AWS_CONTAINER_CREDENTIALS_RELATIVE_URI").is_some()
                    || env("AWS_CONTAINER_CREDENTIALS_FULL_URI").is_some();
                b = b
                    .with_skip_signature(!has_creds)
                    .with_client_options(client_options(endpoint.as_deref().unwrap_or("")));
                Arc::new(b.build().map_err(build_err)?)
            }
            Store::Gcs { bucket } => {
                let mut b = GoogleCloudStorageBuilder::from_env()
                    .with_bucket_name(bucket)
                    .with_retry(retry_config());
                let emulator = env("STORAGE_EMULATOR_HOST").map(|h| {
                    if h.contains("://") {
                        h
                    } else {
                        format!("http://{h}")
                    }
                });
                let has_creds = env("GOOGLE_APPLICATION_CREDENTIALS").is_some()
                    || env("GOOGLE_SERVICE_ACCOUNT").is_some()
                    || env("GOOGLE_SERVICE_ACCOUNT_PATH").is_some()
                    || env("GOOGLE_SERVICE_ACCOUNT_KEY").is_some();
                if let Some(e) = &emulator {
                    gcs_base = e.trim_end_matches('/').to_string();
                    b = b.with_base_url(&gcs_base);
                }
                let anonymous = emulator.is_some() || !has_creds;
                b = b
                    .with_skip_signature(anonymous)
                    .with_client_options(client_options(&gcs_base));
                let g = Arc::new(b.build().map_err(build_err)?);
                if !anonymous {
                    gcs_auth = Some(g.clone());
                }
                g
            }
            Store::Hf { repo, revision } => {
                let base = format!("{hf_endpoint}/datasets/{repo}/resolve/{revision}");
                let mut opts = client_options(&base);
                if let Some(t) = env("HF_TOKEN") {
                    let mut headers = reqwest::header::HeaderMap::new();
                    let value = reqwest::header::HeaderValue::from_str(&format!("Bearer {t}"))
                        .map_err(|_| Error::Remote {
                            url: url.clone(),
                            reason: "HF_TOKEN is not a valid header value".into(),
                            retryable: false,
                        })?;
                    headers.insert(reqwest::header::AUTHORIZATION, value);
                    opts = opts.with_default_headers(headers);
                }
                Arc::new(
                    HttpBuilder::new()
                        .with_url(base)
                        .with_client_options(opts)
                        .with_retry(retry_config())
                        .build()
                        .map_err(build_err)?,
                )
            }
            Store::Http { base } => Arc::new(
                HttpBuilder::new()
                    .with_url(base)
                    .with_client_options(client_options(base))
                    .with_retry(retry_config())
                    .build()
                    .map_err(build_err)?,
            ),
        };
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(20))
            .timeout(Duration::from_secs(120))
            .build()
            .map_err(|e| Error::Remote {
                url: url.clone(),
                reason: format!("cannot start an HTTP client: {e}"),
                retryable: false,
            })?;
        Ok(Remote {
            root: root.clone(),
            store,
            http,
            gcs_base,
            gcs_auth,
            hf_endpoint,
            hf_token: env("HF_TOKEN"),
        })
    }

    /// The URL of key `key` of this store.
    pub fn url_of(&self, key: &str) -> String {
        Location {
            store: self.root.store.clone(),
            key: key.to_string(),
        }
        .url()
    }

    /// Every object below `prefix` (a key; `""` for the whole store), recursively, in key order.
    pub fn list(&self, prefix: &str) -> Result<Vec<Object>, Error> {
        let mut out = match &self.root.store {
            Store::Gcs { bucket } => self.list_gcs(bucket, prefix)?,
            Store::Hf { repo, revision } => self.list_hf(repo, revision, prefix)?,
            Store::S3 { .. } => self.list_s3(prefix)?,
            Store::Http { .. } => {
                return Err(Error::Remote {
                    url: self.url_of(prefix),
                    reason: "plain HTTP cannot list a directory; name the files, or serve the dataset from a store that lists (s3://, gs://, hf://)".into(),
                    retryable: false,
                })
            }
        };
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// The names of the "directories" directly below `prefix` (a key ending in `/`, or `""`),
    /// sorted: one delimited listing (`/`), not every object below them, so a pattern over a
    /// bucket of many datasets reads one page, not the datasets' millions of files.
    pub fn list_dirs(&self, prefix: &str) -> Result<Vec<String>, Error> {
        let url = self.url_of(prefix);
        let mut full: Vec<String> = match &self.root.store {
            Store::S3 { .. } => block_on(
                self.store
                    .list_with_delimiter(Some(&StorePath::from(prefix))),
            )
            .map_err(|e| store_err(&url, e))?
            .common_prefixes
            .into_iter()
            .map(|p| p.to_string())
            .collect(),
            Store::Gcs { bucket } => block_on(async {
                let token = self.gcs_token(&url).await?;
                let mut out = Vec::new();
                let mut page: Option<String> = None;
                let mut pages = Pages::default();
                loop {
                    let mut list = format!(
                        "{}/storage/v1/b/{}/o?prefix={}&delimiter=%2F&fields=prefixes,nextPageToken",
                        self.gcs_base,
                        encode(bucket),
                        encode(prefix)
                    );
                    if let Some(p) = &page {
                        list.push_str(&format!("&pageToken={}", encode(p)));
                    }
                    let v = self.get_json(&list, token.as_deref()).await?;
                    out.extend(
                        v["prefixes"]
                            .as_array()
                            .into_iter()
                            .flatten()
                            .filter_map(|p| p.as_str().map(str::to_string)),
                    );
                    match v["nextPageToken"].as_str() {
                        Some(p) if !p.is_empty() => {
                            pages.next(p, &list)?;
                            page = Some(p.to_string())
                        }
                        _ => break Ok::<_, Error>(out),
                    }
                }
            })?,
            Store::Hf { repo, revision } => {
                let list = format!(
                    "{}/api/datasets/{repo}/tree/{}/{}?expand=false",
                    self.hf_endpoint,
                    encode(revision),
                    prefix.trim_end_matches('/')
                );
                self.hf_tree(&list)?
                    .into_iter()
                    .filter(|item| item["type"] == "directory")
                    .filter_map(|item| item["path"].as_str().map(str::to_string))
                    .collect()
            }
            Store::Http { .. } => {
                return Err(Error::Remote {
                    url,
                    reason: "plain HTTP cannot list a directory; name the datasets, or serve them from a store that lists (s3://, gs://, hf://)".into(),
                    retryable: false,
                })
            }
        };
        for name in full.iter_mut() {
            let rel = name.strip_prefix(prefix).unwrap_or(name);
            *name = rel.trim_end_matches('/').to_string();
        }
        full.retain(|n| !n.is_empty() && !n.contains('/'));
        full.sort();
        full.dedup();
        Ok(full)
    }

    fn list_s3(&self, prefix: &str) -> Result<Vec<Object>, Error> {
        let url = self.url_of(prefix);
        let path = StorePath::from(prefix);
        block_on(async {
            let mut stream = self.store.list(Some(&path));
            let mut out = Vec::new();
            while let Some(meta) = stream.next().await {
                let meta = meta.map_err(|e| store_err(&url, e))?;
                let tag = meta.e_tag.clone();
                // A plain ETag is the MD5 of the content; a multipart one ("...-N") is not.
                let checksum = tag
                    .as_deref()
                    .map(|t| t.trim_matches('"'))
                    .and_then(unhex::<16>)
                    .map(Checksum::Md5);
                out.push(Object {
                    key: meta.location.to_string(),
                    size: meta.size,
                    tag,
                    checksum,
                });
            }
            Ok(out)
        })
    }

    async fn get_json(&self, url: &str, bearer: Option<&str>) -> Result<serde_json::Value, Error> {
        let fail = |reason: String, retryable: bool| Error::Remote {
            url: url.to_string(),
            reason,
            retryable,
        };
        let mut wait = RETRY_BASE;
        let mut attempt = 0;
        loop {
            attempt += 1;
            let mut req = self.http.get(url);
            if let Some(t) = bearer {
                req = req.bearer_auth(t);
            }
            let result = match req.send().await {
                Ok(resp) => {
                    let status = resp.status();
                    if status.is_success() {
                        match body_capped(resp, MAX_LISTING_PAGE_BYTES, url).await {
                            Ok(body) => serde_json::from_slice(&body)
                                .map_err(|e| fail(format!("the listing is not JSON: {e}"), false)),
                            Err(e) => Err(e),
                        }
                    } else {
                        let retryable = status.is_server_error() || status.as_u16() == 429;
                        Err(fail(format!("HTTP {status}"), retryable))
                    }
                }
                Err(e) => Err(fail(e.to_string(), true)),
            };
            match result {
                Err(Error::Remote {
                    retryable: true, ..
                }) if attempt < DOWNLOAD_ATTEMPTS + 2 => {
                    tokio::time::sleep(wait).await;
                    wait *= 2;
                }
                other => return other,
            }
        }
    }

    fn list_gcs(&self, bucket: &str, prefix: &str) -> Result<Vec<Object>, Error> {
        let b64 = base64::engine::general_purpose::STANDARD;
        block_on(async {
            let token = self.gcs_token(&self.url_of(prefix)).await?;
            let mut out = Vec::new();
            let mut page: Option<String> = None;
            let mut pages = Pages::default();
            loop {
                let mut url = format!(
                    "{}/storage/v1/b/{}/o?prefix={}",
                    self.gcs_base,
                    encode(bucket),
                    encode(prefix)
                );
                if let Some(p) = &page {
                    url.push_str(&format!("&pageToken={}", encode(p)));
                }
                let v = self.get_json(&url, token.as_deref()).await?;
                for item in v["items"].as_array().into_iter().flatten() {
                    let key = item["name"].as_str().unwrap_or_default().to_string();
                    let size = match &item["size"] {
                        serde_json::Value::String(s) => s.parse().ok(),
                        n => n.as_u64(),
                    };
                    let Some(size) = size else {
                        return Err(Error::Remote {
                            url: self.url_of(&key),
                            reason: "the listing gives no size".into(),
                            retryable: false,
                        });
                    };
                    let md5 = item["md5Hash"]
                        .as_str()
                        .and_then(|s| b64.decode(s).ok())
                        .and_then(|b| <[u8; 16]>::try_from(b).ok());
                    let crc = item["crc32c"]
                        .as_str()
                        .and_then(|s| b64.decode(s).ok())
                        .and_then(|b| <[u8; 4]>::try_from(b).ok())
                        .map(u32::from_be_bytes);
                    let checksum = md5.map(Checksum::Md5).or(crc.map(Checksum::Crc32c));
                    let tag = item["generation"]
                        .as_str()
                        .map(str::to_string)
                        .or_else(|| item["etag"].as_str().map(str::to_string));
                    out.push(Object {
                        key,
                        size,
                        tag,
                        checksum,
                    });
                }
                match v["nextPageToken"].as_str() {
                    Some(p) if !p.is_empty() => {
                        pages.next(p, &url)?;
                        page = Some(p.to_string())
                    }
                    _ => break,
                }
            }
            Ok(out)
        })
    }

    /// Every entry of a Hub tree listing that starts at `url`, following its pages (the Hub
    /// pages long listings with a `Link: <...>; rel="next"` header).
    fn hf_tree(&self, url: &str) -> Result<Vec<serde_json::Value>, Error> {
        block_on(async {
            let mut url = url.to_string();
            let mut out = Vec::new();
            let mut pages = Pages::default();
            loop {
                let mut req = self.http.get(&url);
                // The token goes to the Hub's own origin only, not to whatever host a page's
                // `Link` header names.
                if let Some(t) = self
                    .hf_token
                    .as_ref()
                    .filter(|_| same_origin(&url, &self.hf_endpoint))
                {
                    req = req.bearer_auth(t);
                }
                let resp = req.send().await.map_err(|e| Error::Remote {
                    url: url.clone(),
                    reason: e.to_string(),
                    retryable: true,
                })?;
                let status = resp.status();
                let next = resp
                    .headers()
                    .get("link")
                    .and_then(|l| l.to_str().ok())
                    .and_then(next_link);
                if !status.is_success() {
                    return Err(Error::Remote {
                        url,
                        reason: match status.as_u16() {
                            404 => "not found (404): no such repository, revision or path".into(),
                            401 | 403 => format!(
                                "HTTP {status}: set HF_TOKEN for a gated or private dataset"
                            ),
                            _ => format!("HTTP {status}"),
                        },
                        retryable: status.is_server_error() || status.as_u16() == 429,
                    });
                }
                let body = body_capped(resp, MAX_LISTING_PAGE_BYTES, &url).await?;
                let v: serde_json::Value =
                    serde_json::from_slice(&body).map_err(|e| Error::Remote {
                        url: url.clone(),
                        reason: format!("the tree listing is not JSON: {e}"),
                        retryable: false,
                    })?;
                match v {
                    serde_json::Value::Array(items) => out.extend(items),
                    _ => {
                        return Err(Error::Remote {
                            url,
                            reason: "the tree listing is not a JSON array".into(),
                            retryable: false,
                        })
                    }
                }
                match next {
                    Some(n) => {
                        pages.next(&n, &url)?;
                        url = n
                    }
                    None => break Ok(out),
                }
            }
        })
    }

    fn list_hf(&self, repo: &str, revision: &str, prefix: &str) -> Result<Vec<Object>, Error> {
        let url = format!(
            "{}/api/datasets/{repo}/tree/{}/{}?recursive=true&expand=false",
            self.hf_endpoint,
            encode(revision),
            prefix.trim_end_matches('/')
        );
        Ok(self
            .hf_tree(&url)?
            .into_iter()
            .filter(|item| item["type"] == "file")
            .map(|item| {
                let key = item["path"].as_str().unwrap_or_default().to_string();
                let size = item["size"].as_u64().unwrap_or(0);
                let oid = item["oid"].as_str().map(str::to_string);
                let checksum = match item["lfs"]["oid"].as_str() {
                    Some(sha) => unhex::<32>(sha).map(Checksum::Sha256),
                    None => oid.as_deref().and_then(unhex::<20>).map(Checksum::GitSha1),
                };
                Object {
                    key,
                    size,
                    tag: oid,
                    checksum,
                }
            })
            .collect())
    }

    /// An object's size and tag, asked of the store (the way to learn them over plain HTTP).
    pub fn head(&self, key: &str) -> Result<Object, Error> {
        self.head_if_there(key)?.ok_or_else(|| Error::Remote {
            url: self.url_of(key),
            reason: NOT_FOUND.into(),
            retryable: false,
        })
    }

    /// [`Remote::head`], with an object the store says is not there (404) as `None`.
    pub fn head_if_there(&self, key: &str) -> Result<Option<Object>, Error> {
        let url = self.url_of(key);
        match block_on(self.store.head(&StorePath::from(key))) {
            Ok(meta) => Ok(Some(Object {
                key: key.to_string(),
                size: meta.size,
                tag: meta.e_tag,
                checksum: None,
            })),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(store_err(&url, e)),
        }
    }

    /// Streams the whole of `obj` into `sink`, refusing a body longer or shorter than its size.
    /// One attempt: the cache retries.
    pub fn download(
        &self,
        obj: &Object,
        sink: &mut dyn FnMut(&[u8]) -> std::io::Result<()>,
    ) -> Result<(), Error> {
        self.download_from(obj, 0, sink)
    }

    /// Streams `obj` from byte `start` to its end into `sink` (a range request when `start` is
    /// not 0), refusing a body longer or shorter than that. One attempt.
    pub fn download_from(
        &self,
        obj: &Object,
        start: u64,
        sink: &mut dyn FnMut(&[u8]) -> std::io::Result<()>,
    ) -> Result<(), Error> {
        let url = self.url_of(&obj.key);
        if let Store::Gcs { bucket } = &self.root.store {
            return block_on(self.download_gcs(bucket, obj, start, &url, sink));
        }
        block_on(async {
            let path = StorePath::from(obj.key.as_str());
            let got = if start == 0 {
                self.store.get(&path).await
            } else {
                // The rest of the same version: S3 answers 412 if the object changed since it
                // was listed. (The Hub's tag is a git id, not its HTTP ETag: not pinned.)
                let pin = match &self.root.store {
                    Store::S3 { .. } => obj.tag.clone(),
                    _ => None,
                };
                let opts = object_store::GetOptions::default()
                    .with_range(Some(object_store::GetRange::Offset(start)))
                    .with_if_match(pin);
                self.store.get_opts(&path, opts).await
            }
            .map_err(|e| store_err(&url, e))?;
            let mut stream = got.into_stream();
            let mut n: u64 = start;
            while let Some(chunk) = stream.next().await {
                let chunk = chunk.map_err(|e| Error::Remote {
                    url: url.clone(),
                    reason: format!("the transfer broke after {n} of {} bytes: {e}", obj.size),
                    retryable: true,
                })?;
                n += chunk.len() as u64;
                if n > obj.size {
                    return Err(Error::Remote {
                        url: url.clone(),
                        reason: format!("the body is longer than the {} bytes listed", obj.size),
                        retryable: true,
                    });
                }
                sink(&chunk).map_err(|e| Error::Cache {
                    path: std::path::PathBuf::from(&url),
                    reason: e.to_string(),
                })?;
            }
            if n != obj.size {
                return Err(Error::Remote {
                    url: url.clone(),
                    reason: format!("the body ended after {n} of {} bytes", obj.size),
                    retryable: true,
                });
            }
            Ok(())
        })
    }
}

impl Remote {
    async fn gcs_token(&self, url: &str) -> Result<Option<String>, Error> {
        match &self.gcs_auth {
            Some(g) => {
                let c = g
                    .credentials()
                    .get_credential()
                    .await
                    .map_err(|e| store_err(url, e))?;
                Ok(Some(c.bearer.clone()))
            }
            None => Ok(None),
        }
    }

    /// A GCS object through the JSON API's media download, the API whose listing publishes
    /// the checksums (gcp-storage-emulator serves its XML API without the ETag and
    /// Last-Modified headers `object_store`'s GCS client requires).
    async fn download_gcs(
        &self,
        bucket: &str,
        obj: &Object,
        start: u64,
        url: &str,
        sink: &mut dyn FnMut(&[u8]) -> std::io::Result<()>,
    ) -> Result<(), Error> {
        let fail = |reason: String, retryable: bool| Error::Remote {
            url: url.to_string(),
            reason,
            retryable,
        };
        let api = format!(
            "{}/storage/v1/b/{}/o/{}?alt=media",
            self.gcs_base,
            encode(bucket),
            encode(&obj.key)
        );
        // A resumed read asks for the rest of the same version (its generation, as listed).
        let generation = obj
            .tag
            .as_deref()
            .filter(|g| !g.is_empty() && g.bytes().all(|b| b.is_ascii_digit()));
        let api = match generation {
            Some(g) if start > 0 => format!("{api}&ifGenerationMatch={g}"),
            _ => api,
        };
        let mut req = self.http.get(&api);
        if let Some(t) = self.gcs_token(url).await? {
            req = req.bearer_auth(t);
        }
        if start > 0 {
            req = req.header(reqwest::header::RANGE, format!("bytes={start}-"));
        }
        let mut resp = req.send().await.map_err(|e| fail(e.to_string(), true))?;
        let status = resp.status();
        if start > 0 && status.is_success() && status.as_u16() != 206 {
            return Err(fail(
                format!("asked for bytes {start}- and got HTTP {status}, not the range"),
                false,
            ));
        }
        if !status.is_success() {
            return Err(match status.as_u16() {
                404 => fail(NOT_FOUND.into(), false),
                401 | 403 => fail(
                    format!("HTTP {status}: permission denied; set GOOGLE_APPLICATION_CREDENTIALS for a private bucket"),
                    false,
                ),
                _ => fail(
                    format!("HTTP {status}"),
                    status.is_server_error() || status.as_u16() == 429,
                ),
            });
        }
        let mut n: u64 = start;
        loop {
            let chunk = resp.chunk().await.map_err(|e| {
                fail(
                    format!("the transfer broke after {n} of {} bytes: {e}", obj.size),
                    true,
                )
            })?;
            let Some(chunk) = chunk else { break };
            n += chunk.len() as u64;
            if n > obj.size {
                return Err(fail(
                    format!("the body is longer than the {} bytes listed", obj.size),
                    true,
                ));
            }
            sink(&chunk).map_err(|e| Error::Cache {
                path: std::path::PathBuf::from(url),
                reason: e.to_string(),
            })?;
        }
        if n != obj.size {
            return Err(fail(
                format!("the body ended after {n} of {} bytes", obj.size),
                true,
            ));
        }
        Ok(())
    }
}

/// Percent-encodes a query value or path segment.
fn encode(s: &str) -> String {
    let mut out = String::new();
    for b in s.bytes() {
        match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                out.push(b as char)
            }
            _ => out.push_str(&format!("%{b:02X}")),
        }
    }
    out
}

/// The most bytes one listing page may have (a Hub or GCS page of 1,000 entries is well under
/// 1 MiB), and the most pages one listing may take (a million pages: a billion objects).
pub const MAX_LISTING_PAGE_BYTES: u64 = 64 << 20;
pub const MAX_LISTING_PAGES: usize = 1_000_000;

/// A response body read with a cap: a declared `Content-Length` above it is refused before
/// reading, and a body that runs past it (declared or not) is refused as it arrives.
async fn body_capped(mut resp: reqwest::Response, cap: u64, url: &str) -> Result<Vec<u8>, Error> {
    let fail = |reason: String, retryable: bool| Error::Remote {
        url: url.to_string(),
        reason,
        retryable,
    };
    let too_big = |n: u64| {
        fail(format!("the listing page is over {cap} bytes ({n} or more); no store sends pages that large"), false)
    };
    if let Some(n) = resp.content_length().filter(|&n| n > cap) {
        return Err(too_big(n));
    }
    let mut body = Vec::new();
    while let Some(chunk) = resp
        .chunk()
        .await
        .map_err(|e| fail(format!("reading the listing: {e}"), true))?
    {
        body.extend_from_slice(&chunk);
        if body.len() as u64 > cap {
            return Err(too_big(body.len() as u64));
        }
    }
    Ok(body)
}

/// The pages of one listing so far: refuses a page past [`MAX_LISTING_PAGES`] and a cursor (a
/// page token or next-page URL) the listing has given before, which would loop for ever.
#[derive(Default)]
struct Pages {
    seen: std::collections::HashSet<String>,
}

impl Pages {
    fn next(&mut self, cursor: &str, url: &str) -> Result<(), Error> {
        let fail = |reason: String| Error::Remote {
            url: url.to_string(),
            reason,
            retryable: false,
        };
        if !self.seen.insert(cursor.to_string()) {
            return Err(fail(format!(
                "the listing's next page ({cursor}) is one it has given before; the store's paging loops"
            )));
        }
        if self.seen.len() >= MAX_LISTING_PAGES {
            return Err(fail(format!(
                "the listing runs past {MAX_LISTING_PAGES} pages"
            )));
        }
        Ok(())
    }
}

/// Whether two URLs have the same origin (scheme, host and port): credentials for one are sent
/// to the other only then.
fn same_origin(a: &str, b: &str) -> bool {
    match (reqwest::Url::parse(a), reqwest::Url::parse(b)) {
        (Ok(a), Ok(b)) => a.origin() == b.origin(),
        _ => false,
    }
}

fn next_link(header: &str) -> Option<String> {
    header.split(',').find_map(|part| {
        let (url, rel) = part.split_once(';')?;
        rel.contains("rel=\"next\"").then(|| {
            url.trim()
                .trim_start_matches('<')
                .trim_end_matches('>')
                .to_string()
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_what_stores_publish() {
        assert_eq!(unhex::<4>("0a0B0c0d"), Some([0x0a, 0x0b, 0x0c, 0x0d]));
        assert_eq!(unhex::<4>("0a0b0c"), None);
        assert_eq!(encode("a b/c"), "a%20b%2Fc");
        assert_eq!(
            next_link("<https://h/api?cursor=x>; rel=\"next\""),
            Some("https://h/api?cursor=x".to_string())
        );
        assert!(same_origin(
            "https://huggingface.co/api/x",
            "https://huggingface.co"
        ));
        assert!(!same_origin(
            "https://evil.example/api",
            "https://huggingface.co"
        ));
        assert!(!same_origin(
            "http://huggingface.co/api",
            "https://huggingface.co"
        ));
        assert!(!same_origin(
            "https://huggingface.co:8443/a",
            "https://huggingface.co"
        ));
    }
}
