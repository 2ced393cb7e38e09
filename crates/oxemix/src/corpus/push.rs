//! `oxemix push`: a built corpus (or one dataset) copied to an object store with
//! [`store::push`]: the corpus's work directory left out, `oxemix.json` sent last (a remote
//! corpus that has it is whole), and the corpus locked against writers while it is read.

use std::path::Path;
use std::sync::OnceLock;

use corpus::{CorpusManifest, CORPUS_MANIFEST};
use store::push::{PushOptions, PushSummary};
use store::Location;

use super::progress::{Report, Stage, Start};
use super::{io_err, lock_corpus, BuildError, WORK_DIR};

/// Pushes the corpus (`oxemix.json`) or LeRobot dataset (`meta/info.json`) at `local` to
/// `dest`. `opts.last` and `opts.skip` are set here.
pub fn push(
    local: &Path,
    dest: &str,
    mut opts: PushOptions,
    report: &Report,
) -> Result<PushSummary, BuildError> {
    let location = Location::parse(dest).map_err(|e| BuildError::Plan(e.to_string()))?;
    let corpus = local.join(CORPUS_MANIFEST).is_file();
    if corpus {
        // A corpus that is still being built, or that another command is writing, is not
        // pushed half-made.
        CorpusManifest::read(local)?;
        opts.last = vec![CORPUS_MANIFEST.to_string()];
    } else if local.join("meta/info.json").is_file() {
        opts.last = vec!["meta/info.json".to_string()];
    } else {
        return Err(io_err(
            local,
            "is neither a corpus (no oxemix.json) nor a LeRobot dataset (no meta/info.json)",
        ));
    }
    opts.skip = vec![WORK_DIR.to_string()];
    let lock = if corpus {
        Some(lock_corpus(local, "this corpus (a push)")?)
    } else {
        None
    };
    let stage: OnceLock<Stage> = OnceLock::new();
    let summary = store::push::push(
        local,
        &location,
        &opts,
        &|total| {
            let _ = stage.set(report.stage(Start {
                command: "push",
                stage: "push",
                unit: "bytes",
                total,
                done: 0,
                parts: Vec::new(),
            }));
        },
        &|n| {
            if let Some(s) = stage.get() {
                s.inc(n)
            }
        },
    )
    // The store's errors name the URL or the local file.
    .map_err(|e| BuildError::Plan(e.to_string()));
    drop(stage);
    if let Some(lock) = lock {
        lock.release()?;
    }
    summary
}
