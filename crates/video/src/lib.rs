//! MP4 video for oxemix: RGB frame sequences in, MP4 files out, and back.
//!
//! This crate wraps FFmpeg (through `ffmpeg-next`) with exactly the settings LeRobot uses for its
//! camera streams: AV1 through `libsvtav1`, `yuv420p`, GOP 2, CRF 30, preset 12, with H.264
//! (`libx264`) as an option. Frame `i` of a file has the presentation time `i / fps` exactly, which
//! is what LeRobot's loader checks (within 1e-4 s).
//!
//! ```no_run
//! use video::{EncoderConfig, FrameRate, Mp4Writer, Mp4Reader};
//! let fps = FrameRate::whole(15).unwrap();
//! let mut w = Mp4Writer::create("cam.mp4".as_ref(), 320, 180, fps, &EncoderConfig::default())?;
//! w.push_rgb(&vec![0u8; 320 * 180 * 3])?;
//! let frames = w.finish()?;
//! let mut r = Mp4Reader::open("cam.mp4".as_ref())?;
//! let decoded = r.decode_range(0.0, frames as f64 / 15.0)?;
//! # Ok::<(), video::VideoError>(())
//! ```
//!
//! Here: the error, codec and encoder settings, and FFmpeg's one-time set-up; `writer`
//! ([`Mp4Writer`]), `reader` ([`Mp4Reader`]) and `concat` ([`Mp4Concat`], [`packets_of`]) each
//! use only these, never each other.

use std::path::{Path, PathBuf};
use std::sync::Once;

use ffmpeg_next as ffmpeg;

mod concat;
mod rate;
mod reader;
mod writer;

pub use concat::{packets_of, Mp4Concat, Piece};
pub use rate::{FrameRate, NOT_A_RATE};
pub use reader::{DecodedFrame, Mp4Reader, StreamInfo};
pub use writer::{encoded_size, Mp4Writer};

/// The smallest frame height (and width) SVT-AV1 1.4 accepts; smaller frames fall back to H.264.
pub const SVT_AV1_MIN_SIDE: u32 = 64;

/// The widest and tallest frame a reader of a stream whose size nothing else declares decodes
/// (192 MiB of RGB a frame), as `ingest::rlds::MAX_IMAGE_SIDE` bounds an encoded image.
pub const MAX_FRAME_SIDE: u32 = 8192;

/// Errors from encoding or decoding, each naming the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{}: {what}: {source}", .path.display())]
    Ffmpeg {
        path: PathBuf,
        what: &'static str,
        source: ffmpeg::Error,
    },
    #[error("{}: {reason}", .path.display())]
    Invalid { path: PathBuf, reason: String },
}

impl VideoError {
    /// The OS error number behind an FFmpeg failure (`AVERROR(ENOSPC)` gives `ENOSPC`), so a
    /// caller can tell a full disk or no memory from a stream the codec refuses.
    pub fn errno(&self) -> Option<i32> {
        match self {
            VideoError::Ffmpeg {
                source: ffmpeg::Error::Other { errno },
                ..
            } => Some(*errno),
            _ => None,
        }
    }
    fn ff<'a>(path: &'a Path, what: &'static str) -> impl FnOnce(ffmpeg::Error) -> VideoError + 'a {
        move |source| VideoError::Ffmpeg {
            path: path.to_path_buf(),
            what,
            source,
        }
    }
    fn invalid(path: &Path, reason: impl Into<String>) -> VideoError {
        VideoError::Invalid {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

/// The video codecs oxemix writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Codec {
    /// AV1 through libsvtav1 (LeRobot's default).
    Av1,
    /// H.264 through libx264.
    H264,
}

impl Codec {
    /// The FFmpeg encoder name.
    pub fn encoder_name(self) -> &'static str {
        match self {
            Codec::Av1 => "libsvtav1",
            Codec::H264 => "libx264",
        }
    }
    /// The codec name as FFmpeg reports it for a stream (what LeRobot stores in `video.codec`).
    pub fn stream_name(self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 => "h264",
        }
    }
}

impl std::str::FromStr for Codec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "av1" | "libsvtav1" => Ok(Codec::Av1),
            "h264" | "libx264" => Ok(Codec::H264),
            other => Err(format!("unknown codec '{other}' (expected av1 or h264)")),
        }
    }
}

/// Encoder settings. `Default` is LeRobot's: libsvtav1, yuv420p, g=2, crf=30, preset 12.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderConfig {
    pub codec: Codec,
    pub gop: u32,
    pub crf: u32,
    /// SVT-AV1 preset (0..13). Ignored for H.264, which uses `x264_preset`.
    pub preset: u32,
    /// libx264 preset name; `None` leaves x264's default, as LeRobot does.
    pub x264_preset: Option<String>,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            codec: Codec::Av1,
            gop: 2,
            crf: 30,
            preset: 12,
            x264_preset: None,
        }
    }
}

impl EncoderConfig {
    /// LeRobot-style H.264 settings: libx264, g=2, crf=30.
    pub fn h264() -> Self {
        EncoderConfig {
            codec: Codec::H264,
            ..EncoderConfig::default()
        }
    }

    /// The codec actually used for frames of this size: SVT-AV1 refuses frames smaller than
    /// 64 px on a side, so such cameras fall back to H.264 instead of failing.
    pub fn effective_codec(&self, width: u32, height: u32) -> Codec {
        if self.codec == Codec::Av1 && (width < SVT_AV1_MIN_SIDE || height < SVT_AV1_MIN_SIDE) {
            Codec::H264
        } else {
            self.codec
        }
    }
}

/// The process-wide settings the codecs read from the environment, set once at start-up: call it
/// from `main` before any thread starts (the environment is not safe to change while another
/// thread may read it, and FFmpeg and SVT-AV1 read it from the encoding threads). Today it
/// quietens SVT-AV1, which otherwise prints its configuration at every encoder start
/// (`SVT_LOG=1`, errors only, unless the user set it).
pub fn init_process() {
    if std::env::var_os("SVT_LOG").is_none() {
        // SAFETY (and why it is safe only here): called before the process starts any thread.
        std::env::set_var("SVT_LOG", "1");
    }
    init();
}

fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // Registration cannot fail in FFmpeg >= 4; quieten its logging, errors reach us as values.
        let _ = ffmpeg::init();
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Fatal);
    });
}

/// The frame a timestamp `ts` in a stream of time base `tb` seconds stands for at `fps` (frame `i`
/// is the one at `i / fps`).
pub(crate) fn frame_index(ts: i64, tb: f64, fps: f64) -> i64 {
    (ts as f64 * tb * fps).round() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame whose pixels differ along both axes and over time, so swapped rows, columns or
    /// frames show up.
    fn ten() -> FrameRate {
        FrameRate::whole(10).unwrap()
    }

    fn gradient(width: u32, height: u32, t: u32) -> Vec<u8> {
        let mut v = Vec::with_capacity((width * height * 3) as usize);
        for y in 0..height {
            for x in 0..width {
                v.push(((x * 255) / width) as u8);
                v.push(((y * 255) / height) as u8);
                v.push(((t * 40) % 256) as u8);
            }
        }
        v
    }

    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>()
            / a.len() as f64
    }

    fn round_trip(config: &EncoderConfig, width: u32, height: u32) -> (Codec, StreamInfo) {
        round_trip_at(config, width, height, FrameRate::whole(10).unwrap())
    }

    fn round_trip_at(
        config: &EncoderConfig,
        width: u32,
        height: u32,
        fps: FrameRate,
    ) -> (Codec, StreamInfo) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4.partial");
        let mut w = Mp4Writer::create(&path, width, height, fps, config).unwrap();
        let codec = w.codec();
        for t in 0..7 {
            w.push_rgb(&gradient(width, height, t)).unwrap();
        }
        assert_eq!(w.finish().unwrap(), 7);
        let mut r = Mp4Reader::open(&path).unwrap();
        assert!(
            (r.info().fps - fps.as_f64()).abs() < 1e-9,
            "{}",
            r.info().fps
        );
        let times = r.frame_times().unwrap();
        assert_eq!(times.len(), 7);
        for (i, t) in times.iter().enumerate() {
            assert!((t - fps.time_of(i as u64)).abs() < 1e-9, "frame {i} at {t}");
        }
        let frames = r.decode_range(fps.time_of(2), fps.time_of(5)).unwrap();
        assert_eq!(frames.len(), 3, "frames 2, 3, 4");
        for (k, f) in frames.iter().enumerate() {
            let t = k as u32 + 2;
            assert!((f.time_s - fps.time_of(t as u64)).abs() < 1e-9);
            let d = mean_abs_diff(&f.rgb, &gradient(width, height, t));
            assert!(d < 6.0, "frame {t} differs by {d} on average");
        }
        (codec, r.info().clone())
    }

    /// `frame_at` (the loader's random access: a one-thread decoder, the frame's own keyframe,
    /// no decoding past it) gives each frame exactly as `decode_range` does, in any order and
    /// in either codec, and nothing between or past the frames.
    #[test]
    fn frame_at_is_each_frame_decode_range_gives_in_any_order() {
        for config in [EncoderConfig::default(), EncoderConfig::h264()] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("v.mp4");
            let mut w = Mp4Writer::create(&path, 64, 64, ten(), &config).unwrap();
            for t in 0..9 {
                w.push_rgb(&gradient(64, 64, t)).unwrap();
            }
            w.finish().unwrap();
            let all = Mp4Reader::open(&path)
                .unwrap()
                .decode_range(0.0, 1.0)
                .unwrap();
            assert_eq!(all.len(), 9);
            let mut r = Mp4Reader::open_threads(&path, 1).unwrap();
            for i in [4usize, 0, 8, 3, 3, 7, 1, 6, 2, 5] {
                let f = r.frame_at(ten().time_of(i as u64), 10.0).unwrap().unwrap();
                assert_eq!(f.time_s, all[i].time_s, "{:?} frame {i}", config.codec);
                assert!(f.rgb == all[i].rgb, "{:?} frame {i}'s pixels", config.codec);
            }
            assert!(
                r.frame_at(0.9, 10.0).unwrap().is_none(),
                "past the last frame"
            );
            assert!(
                r.frame_at(0.33, 10.0).unwrap().is_none(),
                "between frames 3 and 4"
            );
            assert!(r.frame_at(f64::NAN, 10.0).is_err());
        }
    }

    /// yuv420p needs even sides: a 67x65 camera (odd, as bc_z's 171x213) is encoded 68x66, its
    /// last column and row repeated, in either codec.
    #[test]
    fn odd_sides_are_encoded_one_pixel_larger_with_the_edge_repeated() {
        let (w, h) = (67u32, 65u32);
        for config in [EncoderConfig::default(), EncoderConfig::h264()] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("odd.mp4");
            let mut m = Mp4Writer::create(&path, w, h, ten(), &config).unwrap();
            assert_eq!(m.size(), (68, 66));
            for t in 0..3 {
                m.push_rgb(&gradient(w, h, t)).unwrap();
            }
            assert_eq!(m.finish().unwrap(), 3);
            let mut r = Mp4Reader::open(&path).unwrap();
            assert_eq!((r.info().width, r.info().height), (68, 66));
            let frames = r.decode_range(0.0, 1.0).unwrap();
            assert_eq!(frames.len(), 3);
            let f = &frames[1].rgb;
            let px = |x: usize, y: usize| &f[(y * 68 + x) * 3..(y * 68 + x) * 3 + 3];
            let crop: Vec<u8> = (0..h as usize)
                .flat_map(|y| (0..w as usize).flat_map(move |x| px(x, y).to_vec()))
                .collect();
            let d = mean_abs_diff(&crop, &gradient(w, h, 1));
            assert!(d < 6.0, "{config:?}: the frame differs by {d} on average");
            let edge = |a: &[u8], b: &[u8]| a.iter().zip(b).all(|(x, y)| x.abs_diff(*y) < 24);
            assert!(edge(px(67, 30), px(66, 30)) && edge(px(30, 65), px(30, 64)));
        }
    }

    #[test]
    fn fractional_rates_get_exact_frame_times() {
        // OXE's dobbe runs at 3.75 Hz; NTSC cameras at 30000/1001.
        for fps in [FrameRate::new(15, 4), FrameRate::new(30000, 1001)] {
            let fps = fps.unwrap();
            for config in [EncoderConfig::default(), EncoderConfig::h264()] {
                round_trip_at(&config, 96, 64, fps);
            }
        }
    }

    #[test]
    fn av1_round_trip_keeps_frame_times_exact_and_pixels_close() {
        let (codec, info) = round_trip(&EncoderConfig::default(), 96, 64);
        assert_eq!(codec, Codec::Av1);
        assert_eq!(info.codec, "av1");
        assert_eq!((info.width, info.height), (96, 64));
        assert_eq!(info.pix_fmt, "yuv420p");
    }

    #[test]
    fn h264_round_trip_keeps_frame_times_exact_and_pixels_close() {
        let (codec, info) = round_trip(&EncoderConfig::h264(), 96, 48);
        assert_eq!(codec, Codec::H264);
        assert_eq!(info.codec, "h264");
    }

    #[test]
    fn av1_frames_under_64_px_fall_back_to_h264() {
        let (codec, info) = round_trip(&EncoderConfig::default(), 64, 48);
        assert_eq!(codec, Codec::H264);
        assert_eq!((info.width, info.height), (64, 48));
    }

    #[test]
    fn wrong_frame_size_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4");
        let mut w = Mp4Writer::create(&path, 64, 64, ten(), &EncoderConfig::default()).unwrap();
        let err = w.push_rgb(&[0u8; 10]).unwrap_err().to_string();
        assert!(
            err.contains("v.mp4") && err.contains("expected 64x64x3"),
            "{err}"
        );
    }

    fn encode(path: &Path, config: &EncoderConfig, frames: std::ops::Range<u32>) {
        let mut w = Mp4Writer::create(path, 96, 64, ten(), config).unwrap();
        for t in frames {
            w.push_rgb(&gradient(96, 64, t)).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn concatenated_pieces_keep_their_frames_and_exact_times() {
        for config in [EncoderConfig::default(), EncoderConfig::h264()] {
            let dir = tempfile::tempdir().unwrap();
            let (a, b) = (dir.path().join("a.mp4"), dir.path().join("b.mp4"));
            encode(&a, &config, 0..4);
            encode(&b, &config, 6..12);
            let out = dir.path().join("out.mp4");
            let mut c = Mp4Concat::create(&out, ten()).unwrap();
            let piece = |path: &Path, from_frame, frames| Piece {
                path: path.to_path_buf(),
                from_frame,
                frames,
            };
            c.append(&piece(&a, 0, 4)).unwrap();
            c.append(&piece(&b, 0, 4)).unwrap(); // frames 6..10 of the gradient
            assert_eq!(c.finish().unwrap(), 8);
            let mut r = Mp4Reader::open(&out).unwrap();
            let times = r.frame_times().unwrap();
            assert_eq!(times.len(), 8);
            for (i, t) in times.iter().enumerate() {
                assert!((t - i as f64 / 10.0).abs() < 1e-9, "frame {i} at {t}");
            }
            let frames = r.decode_range(0.0, 0.8).unwrap();
            let source = [0, 1, 2, 3, 6, 7, 8, 9];
            for (f, &t) in frames.iter().zip(&source) {
                let d = mean_abs_diff(&f.rgb, &gradient(96, 64, t));
                assert!(d < 6.0, "output frame at {} is not gradient {t}", f.time_s);
            }
            assert_eq!(frames.len(), 8);
        }
    }

    #[test]
    fn concat_refuses_pieces_it_cannot_copy() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a.mp4"), dir.path().join("b.mp4"));
        encode(&a, &EncoderConfig::default(), 0..4);
        encode(&b, &EncoderConfig::h264(), 0..4);
        let mut c = Mp4Concat::create(&dir.path().join("out.mp4"), ten()).unwrap();
        let piece = |path: &Path, from_frame, frames| Piece {
            path: path.to_path_buf(),
            from_frame,
            frames,
        };
        c.append(&piece(&a, 0, 4)).unwrap();
        let err = c.append(&piece(&b, 0, 4)).unwrap_err().to_string();
        assert!(
            err.contains("b.mp4") && err.contains("codec parameters"),
            "{err}"
        );
        let err = c.append(&piece(&a, 1, 2)).unwrap_err().to_string();
        assert!(err.contains("not a keyframe"), "{err}");
        let err = c.append(&piece(&a, 0, 5)).unwrap_err().to_string();
        assert!(err.contains("expected 5"), "{err}");
    }

    /// The same frames give the same H.264 bytes whatever ran in the process before (with x264's
    /// lookahead and macroblock tree on they did not after SVT-AV1 encodes: 4 in 60 differed).
    #[test]
    fn h264_output_does_not_depend_on_what_ran_before() {
        let dir = tempfile::tempdir().unwrap();
        let frames: Vec<Vec<u8>> = (0..20).map(|t| gradient(64, 36, t)).collect();
        let encode = |name: &str, config: &EncoderConfig, w: u32, h: u32, frames: &[Vec<u8>]| {
            let p = dir.path().join(name);
            let mut m = Mp4Writer::create(&p, w, h, FrameRate::whole(15).unwrap(), config).unwrap();
            for f in frames {
                m.push_rgb(f).unwrap();
            }
            m.finish().unwrap();
            std::fs::read(&p).unwrap()
        };
        let reference = encode("ref.mp4", &EncoderConfig::h264(), 64, 36, &frames);
        let av1: Vec<Vec<u8>> = (0..20).map(|t| gradient(64, 64, t * 3)).collect();
        for i in 0..12 {
            encode("av1.mp4", &EncoderConfig::default(), 64, 64, &av1);
            let again = encode(
                &format!("h{i}.mp4"),
                &EncoderConfig::h264(),
                64,
                36,
                &frames,
            );
            assert!(again == reference, "encode {i} differs");
        }
    }

    #[test]
    fn a_file_that_is_not_video_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("junk.mp4");
        std::fs::write(&path, b"this is not an mp4").unwrap();
        let err = match Mp4Reader::open(&path) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("junk opened as video"),
        };
        assert!(err.contains("junk.mp4"), "{err}");
    }
}
