//! Source formats for oxemix, read without TensorFlow or ROS: RLDS ([`rlds`]: TFRecord framing,
//! `tf.train.Example`, TFDS metadata, every feature by its flattened key, typed and shaped) and
//! MCAP ([`mcap`]: ROS 2 CDR and JSON messages by topic). Each reader yields a source's raw
//! episodes one at a time, every size bounded by what the metadata declares; mapping them into
//! LeRobot episodes is the `oxemix` crate's job, and the LeRobot format is the `lerobot` crate's.
//!
//! ```no_run
//! let ds = ingest::rlds::RldsDataset::open("tests/fixtures/rlds/bridge_like".as_ref())?;
//! for leaf in &ds.leaves {
//!     println!("{}: {}", leaf.key, leaf.describe());
//! }
//! # Ok::<(), ingest::rlds::RldsError>(())
//! ```

pub mod mcap;
pub mod rlds;
