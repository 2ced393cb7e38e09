//! An episode's cameras, ready to append: encoded from their frames, or (a LeRobot source whose
//! video allows it) their packets copied from the source's own files.

use super::*;

/// Where an episode's camera statistics come from.
#[derive(Debug, Clone)]
pub enum CameraStats {
    /// Counted from the frames (also merged into the dataset's statistics).
    Counts(Box<ChannelCounts>),
    /// Already computed for the episode (copied from another dataset); the dataset's totals then
    /// come from [`LeRobotWriter::add_camera_totals`].
    Episode(FeatureStats),
}

/// One camera of an episode, encoded: the frames to copy into the dataset's video file.
#[derive(Debug, Clone)]
pub struct EncodedCamera {
    pub key: String,
    pub piece: Piece,
    pub codec: Codec,
    pub height: u32,
    pub width: u32,
    pub stats: CameraStats,
}

/// Encodes every camera of `ep` into `dir/<key>.mp4`, one file per camera, and counts its pixel
/// values. This is the expensive part of writing an episode and needs no writer, so workers can
/// do it in parallel; [`LeRobotWriter::append_episode`] then copies the files in.
pub fn encode_cameras(
    ep: &Episode,
    dir: &Path,
    fps: FrameRate,
    encoder: &EncoderConfig,
) -> Result<Vec<EncodedCamera>, WriteError> {
    crate::files::create_dir_durably(dir)?;
    let mut out = Vec::new();
    for (key, cam) in &ep.images {
        out.push(encode_camera(ep, key, cam, dir, fps, encoder)?);
    }
    Ok(out)
}

fn check_frames(ep: &Episode, key: &str, cam: &ImageStream) -> Result<(), WriteError> {
    if cam.frames() != ep.length {
        return Err(WriteError::Episode {
            origin: ep.origin.clone(),
            reason: format!(
                "camera '{key}' has {} frames, the episode {}",
                cam.frames(),
                ep.length
            ),
        });
    }
    Ok(())
}

fn encode_camera(
    ep: &Episode,
    key: &str,
    cam: &ImageStream,
    dir: &Path,
    fps: FrameRate,
    encoder: &EncoderConfig,
) -> Result<EncodedCamera, WriteError> {
    check_frames(ep, key, cam)?;
    let path = dir.join(format!("{key}.mp4"));
    let partial = partial_of(&path);
    // A fresh regular file at the partial path (never a symlink someone left there).
    drop(crate::files::create_partial(&partial)?);
    let mut mp4 = Mp4Writer::create(&partial, cam.width, cam.height, fps, encoder)?;
    let codec = mp4.codec();
    let (width, height) = mp4.size();
    for i in 0..ep.length {
        mp4.push_rgb(cam.frame(i))?;
    }
    let frames = mp4.finish()?;
    commit(&partial, &path)?;
    Ok(EncodedCamera {
        key: key.to_string(),
        piece: Piece {
            path,
            from_frame: 0,
            frames,
        },
        codec,
        height,
        width,
        stats: CameraStats::Counts(Box::new(ChannelCounts::of(&cam.pixels, ep.length))),
    })
}

/// Where a camera's frames of an episode already are, encoded: the first of them in a source
/// video file.
#[derive(Debug, Clone)]
pub struct SourceVideo {
    pub path: PathBuf,
    pub from_frame: u64,
    /// The codec the source dataset declares for the camera (`video.codec`), which its episodes
    /// keep whether copied or encoded; `None`: the stream's.
    pub codec: Option<Codec>,
}

/// A camera's episode as [`copy_or_encode_cameras`] made it.
#[derive(Debug, Clone)]
pub struct PreparedCamera {
    pub camera: EncodedCamera,
    /// `None`: its packets are the source's, copied; else why it was re-encoded.
    pub reencoded: Option<String>,
}

/// [`encode_cameras`] for an episode whose cameras are already encoded in `sources` (by key):
/// a camera whose source frames can be copied as they are (AV1 or H.264 in yuv420p at `fps`,
/// starting on a keyframe: [`video::Mp4Reader::copy_check`]; in the codec the source declares)
/// becomes a piece of the source file, its packets copied when the dataset is assembled and never
/// re-encoded, its statistics counted from the decoded frames `ep` holds. The others are encoded
/// into `dir`, in the source's declared codec where it is AV1 or H.264 (so one dataset's episodes
/// share a codec), else as `encoder` says.
pub fn copy_or_encode_cameras(
    ep: &Episode,
    dir: &Path,
    fps: FrameRate,
    encoder: &EncoderConfig,
    sources: &BTreeMap<String, SourceVideo>,
) -> Result<Vec<PreparedCamera>, WriteError> {
    crate::files::create_dir_durably(dir)?;
    let mut out = Vec::new();
    for (key, cam) in &ep.images {
        check_frames(ep, key, cam)?;
        let Some(src) = sources.get(key) else {
            let camera = encode_camera(ep, key, cam, dir, fps, encoder)?;
            out.push(PreparedCamera {
                camera,
                reencoded: Some("no source video".into()),
            });
            continue;
        };
        store::ensure(&src.path).map_err(|e| WriteError::File {
            path: src.path.clone(),
            reason: e.to_string(),
        })?;
        let mut reader = Mp4Reader::open(&src.path)?;
        let info = reader.info().clone();
        let frames = ep.length as u64;
        let why = match reader.copy_check(src.from_frame, frames, fps)? {
            None if (info.width, info.height) != (cam.width, cam.height) => Some(format!(
                "the source is {}x{}, the frames {}x{}",
                info.width, info.height, cam.width, cam.height
            )),
            other => other,
        };
        let stream = info.codec.parse::<video::Codec>().ok();
        let codec = src.codec.or(stream);
        let why = match (why, stream, codec) {
            (None, Some(s), Some(c)) if s != c => Some(format!(
                "the stream is {}, the dataset declares {}",
                s.stream_name(),
                c.stream_name()
            )),
            (why, ..) => why,
        };
        match (why, codec) {
            (None, Some(codec)) => out.push(PreparedCamera {
                camera: EncodedCamera {
                    key: key.clone(),
                    piece: Piece {
                        path: src.path.clone(),
                        from_frame: src.from_frame,
                        frames,
                    },
                    codec,
                    height: cam.height,
                    width: cam.width,
                    stats: CameraStats::Counts(Box::new(ChannelCounts::of(&cam.pixels, ep.length))),
                },
                reencoded: None,
            }),
            (why, codec) => {
                let config = match codec {
                    Some(codec) => EncoderConfig {
                        codec,
                        ..encoder.clone()
                    },
                    None => encoder.clone(),
                };
                let camera = encode_camera(ep, key, cam, dir, fps, &config)?;
                out.push(PreparedCamera {
                    camera,
                    reencoded: Some(why.unwrap_or_else(|| format!("the source is {}", info.codec))),
                });
            }
        }
    }
    Ok(out)
}
