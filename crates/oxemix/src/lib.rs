//! oxemix: builds VLA pre-training corpora as LeRobot v3.0 datasets.
//!
//! This crate holds what happens after a source is read: the LeRobot v3.0 writer
//! ([`lerobot_writer`]), the statistics it stores ([`stats`]) and the checker for what lerobot's
//! loader relies on ([`validate`]). The `oxemix` binary is thin glue over these.
//!
//! ```no_run
//! use ingest::lerobot::LeRobotDataset;
//! use oxemix::lerobot_writer::{DatasetSpec, LeRobotWriter, WriterOptions};
//! let src = LeRobotDataset::open("in".as_ref())?;
//! let first = src.read_episode(0)?;
//! let spec = DatasetSpec::from_episode(&first, src.fps(), None);
//! let mut w = LeRobotWriter::create("out".as_ref(), spec, WriterOptions::default())?;
//! for i in 0..src.num_episodes() {
//!     w.write_episode(&src.read_episode(i)?)?;
//! }
//! w.finish()?;
//! let report = oxemix::validate::validate("out".as_ref());
//! assert!(report.problems.is_empty());
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod bench;
pub mod build;
pub mod convert;
pub mod inspect;
pub mod latents_corpus;
pub mod lerobot_source;
pub mod lerobot_writer;
pub mod manifest;
pub mod mapping;
pub mod mcap_source;
pub mod merge;
pub mod mixture;
pub mod report;
pub mod stats;
pub mod synthetic;
pub mod validate;
pub mod verbalize;
pub mod verbalize_corpus;
