//! Writing: RGB frames encoded into an MP4 ([`Mp4Writer`]).

use std::path::{Path, PathBuf};

use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use ffmpeg_next as ffmpeg;

use crate::{init, Codec, EncoderConfig, FrameRate, VideoError};

/// Serialises opening and closing encoders. SVT-AV1 1.4 (Debian 12) sets up process-wide state
/// in `svt_av1_enc_init_handle` and tears it down again, and two encoders doing so at once
/// corrupt the heap (seen: SIGSEGV in its init under `oxemix build --jobs 4`, one run in eight).
/// Encoding itself runs unlocked.
static ENCODER_LIFECYCLE: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn lifecycle_lock() -> std::sync::MutexGuard<'static, ()> {
    // A panic while holding it leaves nothing half-done that the next holder could trip on.
    ENCODER_LIFECYCLE
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Writes RGB24 frames into one MP4 file with one video stream; frame `i` gets pts `i / fps`.
pub struct Mp4Writer {
    path: PathBuf,
    octx: ffmpeg::format::context::Output,
    /// Dropped by hand, under the lifecycle lock (see [`ENCODER_LIFECYCLE`]).
    encoder: std::mem::ManuallyDrop<ffmpeg::encoder::Video>,
    scaler: scaling::Context,
    rgb: ffmpeg::frame::Video,
    yuv: ffmpeg::frame::Video,
    enc_time_base: ffmpeg::Rational,
    stream_time_base: ffmpeg::Rational,
    /// The frames' size as given to [`Mp4Writer::push_rgb`].
    width: u32,
    height: u32,
    /// The stream's: the frames' rounded up to even sides ([`encoded_size`]).
    enc_width: u32,
    enc_height: u32,
    frames: u64,
    codec: Codec,
    flushed: bool,
    encoded_bytes: u64,
}

/// The size frames of `width` x `height` are encoded at: yuv420p needs even sides (SVT-AV1 and
/// x264 refuse odd ones, and OXE has odd cameras: bc_z's 171x213), so an odd side gets one more
/// pixel, a copy of its last row or column.
pub fn encoded_size(width: u32, height: u32) -> (u32, u32) {
    (width + width % 2, height + height % 2)
}

/// Ends an encoder whose output is abandoned: one (blank) frame if it has had none, end of
/// stream, and its packets drained, so closing it cannot block (see [`Mp4Writer`]'s `Drop`).
fn discard_encoder(
    encoder: &mut ffmpeg::encoder::Video,
    blank: &mut ffmpeg::frame::Video,
    empty: bool,
) {
    if empty {
        blank.set_pts(Some(0));
        let _ = encoder.send_frame(blank);
    }
    let _ = encoder.send_eof();
    let mut packet = ffmpeg::Packet::empty();
    while encoder.receive_packet(&mut packet).is_ok() {}
}

impl Drop for Mp4Writer {
    /// SVT-AV1 blocks forever when an encoder is torn down without end-of-stream, or flushed
    /// before its first frame, so a writer dropped on an error path feeds one frame if it has none
    /// and flushes (discarding the packets; the file is abandoned).
    fn drop(&mut self) {
        if !self.flushed {
            discard_encoder(&mut self.encoder, &mut self.yuv, self.frames == 0);
        }
        let _lock = lifecycle_lock();
        // SAFETY: dropped exactly once, here, and never used again.
        unsafe { std::mem::ManuallyDrop::drop(&mut self.encoder) };
    }
}

impl Mp4Writer {
    /// Creates `path` (written as MP4 whatever its extension, so a temporary name works).
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
        fps: FrameRate,
        config: &EncoderConfig,
    ) -> Result<Mp4Writer, VideoError> {
        init();
        if width == 0 || height == 0 {
            return Err(VideoError::invalid(
                path,
                format!("cannot encode {width}x{height} frames at {fps} fps"),
            ));
        }
        let (frame_width, frame_height) = (width, height);
        let (width, height) = encoded_size(width, height);
        let codec_kind = config.effective_codec(width, height);
        let codec = ffmpeg::encoder::find_by_name(codec_kind.encoder_name()).ok_or_else(|| {
            VideoError::invalid(
                path,
                format!(
                    "FFmpeg has no '{}' encoder; install FFmpeg with it (Debian: libavcodec59)",
                    codec_kind.encoder_name()
                ),
            )
        })?;
        let mut octx =
            ffmpeg::format::output_as(path, "mp4").map_err(VideoError::ff(path, "open output"))?;
        let global_header = octx
            .format()
            .flags()
            .contains(ffmpeg::format::Flags::GLOBAL_HEADER);
        // Frame i has pts i in a time base of one frame: den / num seconds.
        let enc_time_base = ffmpeg::Rational::new(fps.den() as i32, fps.num() as i32);
        let frame_rate = ffmpeg::Rational::new(fps.num() as i32, fps.den() as i32);
        let mut enc = ffmpeg::codec::context::Context::new_with_codec(codec)
            .encoder()
            .video()
            .map_err(VideoError::ff(path, "create encoder"))?;
        enc.set_width(width);
        enc.set_height(height);
        enc.set_format(Pixel::YUV420P);
        enc.set_time_base(enc_time_base);
        enc.set_frame_rate(Some(frame_rate));
        enc.set_gop(config.gop);
        if codec_kind == Codec::H264 {
            // No B-frames: with them x264 shifts dts below zero and torchcodec's approximate
            // seeking lands one frame late near the end of a file.
            enc.set_max_b_frames(0);
            // x264's frame threads make its output depend on thread timing when several
            // encoders run at once (seen: two parallel builds, different bytes); one thread per
            // encoder keeps it reproducible, and builds get their parallelism from episodes.
            enc.set_threading(ffmpeg::threading::Config {
                kind: ffmpeg::threading::Type::Frame,
                count: 1,
                ..Default::default()
            });
        }
        if global_header {
            enc.set_flags(ffmpeg::codec::Flags::GLOBAL_HEADER);
        }
        let mut opts = ffmpeg::Dictionary::new();
        opts.set("crf", &config.crf.to_string());
        match codec_kind {
            Codec::Av1 => opts.set("preset", &config.preset.to_string()),
            Codec::H264 => {
                if let Some(p) = &config.x264_preset {
                    opts.set("preset", p);
                }
                // One thread, no lookahead, no macroblock tree: with them x264's output for the
                // same frames changed with what had run in the process before (seen after
                // SVT-AV1 encodes, 4 in 60), which would break reproducible builds.
                opts.set(
                    "x264-params",
                    "threads=1:lookahead-threads=1:sync-lookahead=0:sliced-threads=0:rc-lookahead=0:mbtree=0",
                );
            }
        }
        let mut encoder = {
            let _lock = lifecycle_lock();
            enc.open_as_with(codec, opts)
                .map_err(VideoError::ff(path, "open encoder"))?
        };
        // From here on a failure (a full disk at the header, say) must tear the open encoder down
        // the way `Drop` does, or SVT-AV1 blocks forever in its close.
        let header = (|| {
            let mut ost = octx
                .add_stream(codec)
                .map_err(VideoError::ff(path, "add stream"))?;
            ost.set_parameters(&encoder);
            ost.set_time_base(enc_time_base);
            ost.set_avg_frame_rate(frame_rate);
            octx.write_header()
                .map_err(VideoError::ff(path, "write header"))?;
            octx.stream(0)
                .map(|s| s.time_base())
                .ok_or_else(|| VideoError::invalid(path, "muxer dropped the video stream"))
        })();
        let stream_time_base = match header {
            Ok(tb) => tb,
            Err(e) => {
                let mut yuv = ffmpeg::frame::Video::new(Pixel::YUV420P, width, height);
                for plane in 0..yuv.planes() {
                    yuv.data_mut(plane).fill(0);
                }
                discard_encoder(&mut encoder, &mut yuv, true);
                let _lock = lifecycle_lock();
                drop(encoder);
                return Err(e);
            }
        };
        let scaler = scaling::Context::get(
            Pixel::RGB24,
            width,
            height,
            Pixel::YUV420P,
            width,
            height,
            scaling::Flags::BILINEAR,
        )
        .map_err(VideoError::ff(path, "create RGB->YUV converter"))?;
        // Zeroed, padding included: FFmpeg leaves frame buffers uninitialised, and the converter
        // and encoder should never see bytes that differ from run to run.
        let mut rgb = ffmpeg::frame::Video::new(Pixel::RGB24, width, height);
        let mut yuv = ffmpeg::frame::Video::new(Pixel::YUV420P, width, height);
        for f in [&mut rgb, &mut yuv] {
            for plane in 0..f.planes() {
                f.data_mut(plane).fill(0);
            }
        }
        Ok(Mp4Writer {
            path: path.to_path_buf(),
            octx,
            encoder: std::mem::ManuallyDrop::new(encoder),
            scaler,
            rgb,
            yuv,
            enc_time_base,
            stream_time_base,
            width: frame_width,
            height: frame_height,
            enc_width: width,
            enc_height: height,
            frames: 0,
            codec: codec_kind,
            flushed: false,
            encoded_bytes: 0,
        })
    }

    /// The codec this file is encoded with (after any small-frame fallback).
    pub fn codec(&self) -> Codec {
        self.codec
    }

    /// The stream's (width, height): the frames' with odd sides made even ([`encoded_size`]).
    pub fn size(&self) -> (u32, u32) {
        (self.enc_width, self.enc_height)
    }

    /// Bytes of encoded video produced so far (the encoder may still hold a few frames).
    pub fn encoded_bytes(&self) -> u64 {
        self.encoded_bytes
    }

    /// Frames pushed so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Appends one frame, `height * width * 3` bytes of row-major RGB.
    pub fn push_rgb(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let row = self.width as usize * 3;
        if rgb.len() != row * self.height as usize {
            return Err(VideoError::invalid(
                &self.path,
                format!(
                    "frame {} has {} bytes, expected {}x{}x3 = {}",
                    self.frames,
                    rgb.len(),
                    self.height,
                    self.width,
                    row * self.height as usize
                ),
            ));
        }
        let stride = self.rgb.stride(0);
        let enc_row = self.enc_width as usize * 3;
        let plane = self.rgb.data_mut(0);
        for (y, src) in rgb.chunks_exact(row).enumerate() {
            let dst = &mut plane[y * stride..y * stride + enc_row];
            dst[..row].copy_from_slice(src);
            // An odd width: the last column once more.
            if enc_row > row {
                dst.copy_within(row - 3..row, row);
            }
        }
        // An odd height: the last row once more.
        if self.enc_height > self.height {
            let last = (self.height as usize - 1) * stride;
            plane.copy_within(last..last + enc_row, last + stride);
        }
        self.scaler
            .run(&self.rgb, &mut self.yuv)
            .map_err(VideoError::ff(&self.path, "convert RGB to YUV"))?;
        self.yuv.set_pts(Some(self.frames as i64));
        self.encoder
            .send_frame(&self.yuv)
            .map_err(VideoError::ff(&self.path, "encode frame"))?;
        self.frames += 1;
        self.drain()
    }

    fn drain(&mut self) -> Result<(), VideoError> {
        let mut packet = ffmpeg::Packet::empty();
        while self.encoder.receive_packet(&mut packet).is_ok() {
            self.encoded_bytes += packet.size() as u64;
            packet.set_stream(0);
            // One frame long, so the stream's duration (and the average rate readers derive from
            // it, as torchcodec does) is exactly frames / fps.
            packet.set_duration(1);
            packet.rescale_ts(self.enc_time_base, self.stream_time_base);
            packet
                .write_interleaved(&mut self.octx)
                .map_err(VideoError::ff(&self.path, "write packet"))?;
        }
        Ok(())
    }

    /// Flushes the encoder, writes the trailer and returns the number of frames written.
    pub fn finish(mut self) -> Result<u64, VideoError> {
        if self.frames == 0 {
            return Err(VideoError::invalid(&self.path, "no frames to encode"));
        }
        self.flushed = true;
        self.encoder
            .send_eof()
            .map_err(VideoError::ff(&self.path, "flush encoder"))?;
        self.drain()?;
        self.octx
            .write_trailer()
            .map_err(VideoError::ff(&self.path, "write trailer"))?;
        Ok(self.frames)
    }
}
