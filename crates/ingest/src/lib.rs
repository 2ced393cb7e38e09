//! Source readers for oxemix, and the [`Episode`] model every stage shares.
//!
//! A reader turns a source dataset into a stream of [`Episode`]s, one at a time, so memory stays
//! bounded by an episode whatever the dataset's size. This crate knows nothing of how episodes
//! are written or mapped.
//!
//! ```no_run
//! let ds = ingest::lerobot::LeRobotDataset::open("tests/fixtures/lerobot_v30".as_ref())?;
//! for i in 0..ds.num_episodes() {
//!     let ep = ds.read_episode(i)?;
//!     println!("{}: {} frames, task {:?}", ep.origin, ep.length, ep.tasks);
//! }
//! # Ok::<(), ingest::lerobot::ReadError>(())
//! ```

pub mod episode;
pub mod files;
pub mod lerobot;
pub mod mcap;
pub mod rlds;

pub use episode::{Column, Dtype, Episode, EpisodeError, Frame, ImageStream, Values};
