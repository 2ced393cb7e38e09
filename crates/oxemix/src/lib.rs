//! oxemix: builds VLA pre-training corpora as LeRobot v3.0 datasets, laid out by stage.
//!
//! [`manifest`] says what each source dataset is and maps its episodes into the unified 14-D
//! action space; [`corpus`] builds a corpus from a mixture (prepare, assemble), merges shard
//! corpora, converts LeRobot datasets and reports on a corpus; [`annotate`] adds the action
//! descriptions and the V-JEPA 2 latents to a built corpus. The `oxemix` binary (`src/cli/`)
//! turns each subcommand's arguments into one call of these; [`mod@bench`] times them.
//!
//! ```no_run
//! use oxemix::corpus::build::{build, BuildOptions};
//! use oxemix::corpus::{GlobalQuantiles, Shard};
//! let summary = build(&BuildOptions {
//!     mixture: "manifests/sample.toml".into(),
//!     select: None,
//!     data_root: None,
//!     out: "corpus".into(),
//!     shard: Shard::WHOLE,
//!     resume: false,
//!     strict: false,
//!     writer: lerobot::writer::WriterOptions::default(),
//!     alpha: None,
//!     global_quantiles: GlobalQuantiles::Merged,
//!     rotation: None,
//!     openvla_padding: false,
//!     reencode: false,
//!     report: Default::default(),
//! })?;
//! println!("{} episodes, {} quarantined", summary.episodes, summary.quarantined);
//! # Ok::<(), oxemix::corpus::BuildError>(())
//! ```

pub mod annotate;
pub mod bench;
pub mod corpus;
/// The source manifests, mixtures, filters and the mapper: the `manifest` crate.
pub use manifest;
