//! Where a remote source lives: the URL forms oxemix accepts wherever it takes a path.

use crate::Error;

/// The kind of store a URL names.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Store {
    /// `s3://BUCKET/...`: Amazon S3 or an S3-compatible store (`AWS_ENDPOINT_URL`).
    S3 { bucket: String },
    /// `gs://BUCKET/...`: Google Cloud Storage (`STORAGE_EMULATOR_HOST` for an emulator).
    Gcs { bucket: String },
    /// `hf://datasets/OWNER/NAME[@REVISION]/...`: a dataset repository on the Hugging Face Hub
    /// (`HF_ENDPOINT`), at a branch, tag or commit (`main` unless given).
    Hf { repo: String, revision: String },
    /// `https://HOST/...` (or `http://`): files served over HTTP, read by name (no listing).
    Http { base: String },
}

/// A parsed remote URL: the store and the key (path inside it, without leading or trailing
/// slashes) it points at.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Location {
    pub store: Store,
    pub key: String,
}

/// The URL schemes oxemix reads remotely.
pub const SCHEMES: [&str; 5] = ["gs://", "s3://", "hf://", "https://", "http://"];

/// Whether `s` is a remote URL rather than a local path.
pub fn is_remote(s: &str) -> bool {
    SCHEMES.iter().any(|p| s.starts_with(p))
}

fn clean_key(s: &str) -> Result<String, String> {
    let parts: Vec<&str> = s.split('/').filter(|p| !p.is_empty()).collect();
    if let Some(bad) = parts.iter().find(|p| **p == "." || **p == "..") {
        return Err(format!("the path component '{bad}' is not allowed"));
    }
    Ok(parts.join("/"))
}

impl Location {
    /// Parses `gs://`, `s3://`, `hf://datasets/...`, `https://` and `http://` URLs.
    pub fn parse(url: &str) -> Result<Location, Error> {
        let fail = |reason: String| Error::Url {
            url: url.to_string(),
            reason,
        };
        let (scheme, rest) = url
            .split_once("://")
            .ok_or_else(|| fail("not a URL".into()))?;
        let (head, tail) = rest.split_once('/').unwrap_or((rest, ""));
        if head.is_empty() {
            return Err(fail("no bucket or host".into()));
        }
        let store = match scheme {
            "s3" => Store::S3 {
                bucket: head.to_string(),
            },
            "gs" => Store::Gcs {
                bucket: head.to_string(),
            },
            "http" | "https" => Store::Http {
                base: format!("{scheme}://{head}"),
            },
            "hf" => {
                if head != "datasets" {
                    return Err(fail(
                        "hf:// URLs name a dataset repository: hf://datasets/OWNER/NAME[@REVISION]/PATH".into(),
                    ));
                }
                let mut parts = tail.splitn(3, '/');
                let owner = parts.next().unwrap_or_default();
                let name_rev = parts.next().unwrap_or_default();
                if owner.is_empty() || name_rev.is_empty() {
                    return Err(fail(
                        "expected hf://datasets/OWNER/NAME[@REVISION]/PATH".into(),
                    ));
                }
                let (name, revision) = match name_rev.split_once('@') {
                    Some((n, r)) if !r.is_empty() => (n, r.to_string()),
                    Some(_) => return Err(fail("an empty @REVISION".into())),
                    None => (name_rev, "main".to_string()),
                };
                let key = clean_key(parts.next().unwrap_or_default()).map_err(fail)?;
                return Ok(Location {
                    store: Store::Hf {
                        repo: format!("{owner}/{name}"),
                        revision,
                    },
                    key,
                });
            }
            other => return Err(fail(format!("unknown scheme '{other}://'"))),
        };
        Ok(Location {
            store,
            key: clean_key(tail).map_err(fail)?,
        })
    }

    /// The URL again, normalised.
    pub fn url(&self) -> String {
        let key = &self.key;
        let sep = if key.is_empty() { "" } else { "/" };
        match &self.store {
            Store::S3 { bucket } => format!("s3://{bucket}{sep}{key}"),
            Store::Gcs { bucket } => format!("gs://{bucket}{sep}{key}"),
            Store::Http { base } => format!("{base}{sep}{key}"),
            Store::Hf { repo, revision } => {
                format!("hf://datasets/{repo}@{revision}{sep}{key}")
            }
        }
    }

    /// The location of `rel` (a `/`-separated path) below this one.
    pub fn join(&self, rel: &str) -> Result<Location, Error> {
        let rel = clean_key(rel).map_err(|reason| Error::Url {
            url: format!("{}/{rel}", self.url()),
            reason,
        })?;
        let key = match (self.key.is_empty(), rel.is_empty()) {
            (true, _) => rel,
            (false, true) => self.key.clone(),
            (false, false) => format!("{}/{rel}", self.key),
        };
        Ok(Location {
            store: self.store.clone(),
            key,
        })
    }

    /// The last path component (the dataset directory's name), or the bucket's.
    pub fn name(&self) -> &str {
        match self.key.rsplit('/').next() {
            Some(n) if !n.is_empty() => n,
            _ => match &self.store {
                Store::S3 { bucket } | Store::Gcs { bucket } => bucket,
                Store::Hf { repo, .. } => repo.rsplit('/').next().unwrap_or(repo),
                Store::Http { base } => base,
            },
        }
    }

    /// Whether the store can list keys (plain HTTP cannot).
    pub fn can_list(&self) -> bool {
        !matches!(self.store, Store::Http { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_scheme() {
        let s3 = Location::parse("s3://bucket/a/b/").unwrap();
        assert_eq!(s3.key, "a/b");
        assert_eq!(s3.url(), "s3://bucket/a/b");
        let gs = Location::parse("gs://gresearch/robotics/bridge/0.1.0").unwrap();
        assert_eq!(gs.name(), "0.1.0");
        let hf = Location::parse("hf://datasets/lerobot/aloha@v3.0/meta").unwrap();
        assert_eq!(
            hf.store,
            Store::Hf {
                repo: "lerobot/aloha".into(),
                revision: "v3.0".into()
            }
        );
        assert_eq!(hf.key, "meta");
        let main = Location::parse("hf://datasets/o/n").unwrap();
        assert_eq!(main.url(), "hf://datasets/o/n@main");
        let http = Location::parse("http://127.0.0.1:8080/x/y").unwrap();
        assert_eq!(
            http.join("z/w.json").unwrap().url(),
            "http://127.0.0.1:8080/x/y/z/w.json"
        );
        assert!(!http.can_list());
    }

    #[test]
    fn refuses_what_is_not_a_source() {
        for bad in [
            "s3://",
            "ftp://x/y",
            "hf://models/o/n",
            "hf://datasets/o",
            "hf://datasets/o/n@",
            "s3://b/a/../../etc",
        ] {
            assert!(Location::parse(bad).is_err(), "{bad}");
        }
        let base = Location::parse("s3://b/a").unwrap();
        assert!(base.join("../x").is_err());
        assert!(is_remote("gs://b") && !is_remote("/data/gs://b"));
    }
}
