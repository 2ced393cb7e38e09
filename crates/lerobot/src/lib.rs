#![doc = include_str!("../README.md")]

pub mod arrow_values;
pub mod episode;
pub mod episode_stats;
pub mod files;
pub mod format;
mod reader;
pub mod stats;
pub mod v21;
pub mod validate;
pub mod writer;

pub use episode::{Column, Dtype, Episode, EpisodeError, Frame, ImageStream, Values};
pub use reader::{
    nested_parquet_files, pandas_index_columns, pandas_metadata, read_info, read_parquet,
    EpisodeRecord, LeRobotDataset, ReadError, Version, VideoSpan,
};
