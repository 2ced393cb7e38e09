//! What a dataset to write will hold, and how it is written.

use super::*;

/// The features of a dataset to write, without the five LeRobot defaults (the writer adds them).
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    pub fps: FrameRate,
    pub robot_type: Option<String>,
    pub features: Vec<Feature>,
}

impl DatasetSpec {
    /// The spec an episode implies: every numeric, string and camera feature it holds, cameras as
    /// `video` features named `["height", "width", "channels"]`.
    pub fn from_episode(ep: &Episode, fps: FrameRate, robot_type: Option<String>) -> DatasetSpec {
        let mut features = Vec::new();
        for (key, col) in &ep.numeric {
            features.push(Feature {
                key: key.clone(),
                dtype: col.values.dtype().name().to_string(),
                shape: if col.shape.is_empty() {
                    vec![1]
                } else {
                    col.shape.clone()
                },
                names: Value::Null,
                info: None,
            });
        }
        for key in ep.strings.keys() {
            features.push(Feature {
                key: key.clone(),
                dtype: "string".into(),
                shape: vec![1],
                names: Value::Null,
                info: None,
            });
        }
        for (key, cam) in &ep.images {
            features.push(video_feature(key, cam.height, cam.width));
        }
        DatasetSpec {
            fps,
            robot_type,
            features,
        }
    }

    /// Sets the `names` of a feature (e.g. the joint names of `observation.state`).
    pub fn set_names(&mut self, key: &str, names: Value) {
        if let Some(f) = self.features.iter_mut().find(|f| f.key == key) {
            f.names = names;
        }
    }
}

/// A camera feature as LeRobot declares it.
pub fn video_feature(key: &str, height: u32, width: u32) -> Feature {
    Feature {
        key: key.to_string(),
        dtype: "video".into(),
        shape: vec![height as usize, width as usize, 3],
        names: json!(["height", "width", "channels"]),
        info: None,
    }
}

/// Writer settings; `Default` is LeRobot's.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    pub encoder: EncoderConfig,
    pub data_files_size_in_mb: f64,
    pub video_files_size_in_mb: f64,
    pub chunks_size: u64,
    /// Roll the data file and every camera's video file over together, at the same episode,
    /// whenever any of them reaches its limit, so that each episode's data and videos share
    /// one chunk and file index. LeRobot rolls each over on its own (`false`, the default);
    /// GR00T-style loaders (VLAFlow's `LeRobotSingleDataset`) open an episode's video by its
    /// data file's indices, so a corpus written for them needs `true`.
    pub aligned_files: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            encoder: EncoderConfig::default(),
            data_files_size_in_mb: DEFAULT_DATA_FILE_SIZE_IN_MB,
            video_files_size_in_mb: DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            chunks_size: DEFAULT_CHUNK_SIZE,
            aligned_files: false,
        }
    }
}

/// What writing one episode produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeWritten {
    pub episode_index: u64,
    pub frames: u64,
}
