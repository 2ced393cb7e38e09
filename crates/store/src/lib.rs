//! Where a source's bytes come from when they are not on this machine: `gs://`, `s3://`,
//! `hf://datasets/...` and `https://` URLs, read through the Arrow project's `object_store` into
//! a local, content-addressed cache that checks every object against what its store publishes
//! ([`cache`]), and presented to the readers as local directories ([`view`]) so that only the
//! files a build opens are fetched; and the other way, a local directory pushed to a store,
//! verified and resumable ([`push`]).

pub mod cache;
pub mod location;
pub mod push;
pub mod remote;
pub mod view;

pub use cache::{bytes_fetched, Cache};
pub use location::{is_remote, Location};
pub use view::{
    configure, copy_to, describe, ensure, exists, list_dirs, listing, open_dir, open_dir_whole,
    open_file, open_partial, size,
};

/// A remote read that failed, naming the URL (or the cache file) and why.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{url}: {reason}")]
    Url { url: String, reason: String },
    /// `retryable`: whether trying again can help (a reset, a 5xx, a truncated body).
    #[error("{url}: {reason}")]
    Remote {
        url: String,
        reason: String,
        retryable: bool,
    },
    #[error("cache {}: {reason}", path.display())]
    Cache {
        path: std::path::PathBuf,
        reason: String,
    },
}
