//! Reading: an MP4's stream facts and its frames decoded to RGB ([`Mp4Reader`]).

use std::path::{Path, PathBuf};

use ffmpeg::format::Pixel;
use ffmpeg::software::scaling;
use ffmpeg_next as ffmpeg;

use crate::{frame_index, init, FrameRate, VideoError};

/// One decoded frame: its presentation time in seconds and its RGB24 pixels.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    pub time_s: f64,
    pub rgb: Vec<u8>,
}

/// Facts about an MP4's video stream, read from the container without decoding.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamInfo {
    pub codec: String,
    pub width: u32,
    pub height: u32,
    pub pix_fmt: String,
    /// Average frame rate as frames per second.
    pub fps: f64,
}

/// Reads frames from an MP4 file's first video stream.
pub struct Mp4Reader {
    path: PathBuf,
    ictx: ffmpeg::format::context::Input,
    stream_index: usize,
    time_base: f64,
    decoder: ffmpeg::decoder::Video,
    scaler: Option<scaling::Context>,
    /// Frames come out at this size (area-averaged) instead of the stream's.
    out_size: Option<(u32, u32)>,
    info: StreamInfo,
}

// SAFETY: the only member that is not `Send` is swscale's context, a plain heap object with no
// tie to the thread that made it (FFmpeg keeps no thread-local state for it). The reader owns it
// alone and `&mut self` serialises its use, so moving the reader to another thread is sound.
unsafe impl Send for Mp4Reader {}

impl Mp4Reader {
    pub fn open(path: &Path) -> Result<Mp4Reader, VideoError> {
        Mp4Reader::open_threads(path, 0)
    }

    /// [`Mp4Reader::open`] with a decoder of `threads` threads (0: FFmpeg's choice, one a core).
    /// One thread is what random access wants: a frame-threaded decoder holds back a frame per
    /// thread before the first comes out, so a seek decodes that many more, and several readers
    /// each with a thread a core oversubscribe the machine.
    pub fn open_threads(path: &Path, threads: usize) -> Result<Mp4Reader, VideoError> {
        init();
        if !path.is_file() {
            return Err(VideoError::invalid(path, "video file does not exist"));
        }
        let ictx = ffmpeg::format::input(path).map_err(VideoError::ff(path, "open input"))?;
        let stream = ictx
            .streams()
            .best(ffmpeg::media::Type::Video)
            .ok_or_else(|| VideoError::invalid(path, "no video stream"))?;
        let stream_index = stream.index();
        let tb = stream.time_base();
        let rate = stream.avg_frame_rate();
        let mut ctx = ffmpeg::codec::context::Context::from_parameters(stream.parameters())
            .map_err(VideoError::ff(path, "read codec parameters"))?;
        if threads > 0 {
            ctx.set_threading(ffmpeg::codec::threading::Config::count(threads));
        }
        let codec = ctx.id();
        let decoder = ctx
            .decoder()
            .video()
            .map_err(VideoError::ff(path, "open decoder"))?;
        let info = StreamInfo {
            codec: codec.name().to_string(),
            width: decoder.width(),
            height: decoder.height(),
            pix_fmt: format!("{:?}", decoder.format()).to_lowercase(),
            fps: if rate.denominator() != 0 {
                rate.numerator() as f64 / rate.denominator() as f64
            } else {
                0.0
            },
        };
        Ok(Mp4Reader {
            path: path.to_path_buf(),
            ictx,
            stream_index,
            time_base: tb.numerator() as f64 / tb.denominator() as f64,
            decoder,
            scaler: None,
            out_size: None,
            info,
        })
    }

    pub fn info(&self) -> &StreamInfo {
        &self.info
    }

    /// Decoded frames come out `width` x `height` (swscale's area filter: each output pixel
    /// averages the pixels it covers, aspect ratio not kept) instead of the stream's size.
    pub fn set_output_size(&mut self, width: u32, height: u32) {
        self.out_size = Some((width, height));
        self.scaler = None;
    }

    /// Why frames `from_frame..from_frame + frames` of this file (frame `i` at time `i / fps`)
    /// cannot be copied as they are into a stream at `fps` with [`Mp4Concat::append`](crate::Mp4Concat::append), or `None`
    /// when they can: the stream is AV1 or H.264 in yuv420p (what LeRobot declares), the first of
    /// them is a keyframe, and each of them is one packet. Reads packets only, from the keyframe
    /// before the first.
    pub fn copy_check(
        &mut self,
        from_frame: u64,
        frames: u64,
        fps: FrameRate,
    ) -> Result<Option<String>, VideoError> {
        if !matches!(self.info.codec.as_str(), "av1" | "h264") {
            return Ok(Some(format!(
                "the stream is {}, not AV1 or H.264",
                self.info.codec
            )));
        }
        if self.info.pix_fmt != "yuv420p" {
            return Ok(Some(format!(
                "the stream is {}, not yuv420p",
                self.info.pix_fmt
            )));
        }
        let (from, end) = (
            i64::try_from(from_frame).unwrap_or(i64::MAX),
            i64::try_from(from_frame.saturating_add(frames)).unwrap_or(i64::MAX),
        );
        let start_s = fps.time_of(from_frame);
        let target = ((start_s - 1e-4).max(0.0) * 1_000_000.0) as i64;
        // (A start far past any video saturates the cast; the bound must not overflow.)
        if self.ictx.seek(target, ..target.saturating_add(1)).is_err() {
            self.rewind()?;
        }
        let (stream_index, tb, rate) = (self.stream_index, self.time_base, fps.as_f64());
        let mut first_is_key = None;
        let mut inside = 0u64;
        let mut past = 0;
        for (stream, packet) in self.ictx.packets() {
            if stream.index() != stream_index {
                continue;
            }
            let Some(pts) = packet.pts().or(packet.dts()) else {
                return Err(VideoError::invalid(
                    &self.path,
                    "a packet without a timestamp",
                ));
            };
            let frame = frame_index(pts, tb, rate);
            if frame == from {
                first_is_key = Some(packet.is_key());
            }
            if (from..end).contains(&frame) {
                inside += 1;
            } else if frame >= end {
                // Decode order may hold a few later frames before the last ones.
                past += 1;
                if past > 64 {
                    break;
                }
            }
        }
        Ok(match first_is_key {
            None => Some(format!("no frame at {start_s:.4} s")),
            Some(false) => Some(format!("frame {from} ({start_s:.4} s) is not a keyframe")),
            Some(true) if inside != frames => Some(format!(
                "{inside} packets for the {frames} frames from {start_s:.4} s (another frame rate?)"
            )),
            Some(true) => None,
        })
    }

    /// Presentation times (seconds) of every frame in the stream, sorted, read from the packets
    /// alone (no decoding).
    pub fn frame_times(&mut self) -> Result<Vec<f64>, VideoError> {
        self.rewind()?;
        let mut times = Vec::new();
        for (stream, packet) in self.ictx.packets() {
            if stream.index() != self.stream_index {
                continue;
            }
            let pts = packet.pts().or(packet.dts()).ok_or_else(|| {
                VideoError::invalid(
                    &self.path,
                    format!("packet {} has no timestamp", times.len()),
                )
            })?;
            times.push(pts as f64 * self.time_base);
        }
        times.sort_by(f64::total_cmp);
        Ok(times)
    }

    fn rewind(&mut self) -> Result<(), VideoError> {
        self.ictx
            .seek(i64::MIN, ..)
            .or_else(|_| self.ictx.seek(0, ..))
            .map_err(VideoError::ff(&self.path, "seek to start"))?;
        self.decoder.flush();
        Ok(())
    }

    /// Decodes every frame whose time lies in `[from_s, to_s)` (with a 1e-4 s margin at both ends,
    /// LeRobot's tolerance), in presentation order.
    pub fn decode_range(
        &mut self,
        from_s: f64,
        to_s: f64,
    ) -> Result<Vec<DecodedFrame>, VideoError> {
        self.decode_range_at_most(from_s, to_s, usize::MAX)
    }

    /// The frame shown at `t` seconds (the first whose time lies in `[t, t + 0.5 / fps)`, with
    /// LeRobot's 1e-4 s margin), decoded from the keyframe before it and no further: unlike
    /// [`Mp4Reader::decode_range`], which reads on to the next frame to know the range is over,
    /// it stops at the frame it returns. `None` where no frame lies there.
    pub fn frame_at(&mut self, t: f64, fps: f64) -> Result<Option<DecodedFrame>, VideoError> {
        const EPS: f64 = 1e-4;
        if !(t.is_finite() && fps.is_finite() && fps > 0.0) {
            return Err(VideoError::invalid(
                &self.path,
                format!("no frame at {t} s of a stream at {fps} frames a second"),
            ));
        }
        let (from_s, to_s) = (t - EPS, t + 0.5 / fps);
        // The keyframe at or before a quarter frame past `t`: the frame's own where it is one
        // (seeking to just before `t` would land on the keyframe before it and decode a GOP
        // more), its timestamp a little late or early as a container rounds it.
        let target = ((t + 0.25 / fps).max(0.0) * 1_000_000.0) as i64;
        if self.ictx.seek(target, ..target.saturating_add(1)).is_err() {
            self.rewind()?;
        }
        self.decoder.flush();
        let mut decoded = ffmpeg::frame::Video::empty();
        let stream_index = self.stream_index;
        let mut iter = self.ictx.packets();
        loop {
            let next = iter.next();
            match &next {
                Some((stream, packet)) => {
                    if stream.index() != stream_index {
                        continue;
                    }
                    self.decoder
                        .send_packet(packet)
                        .map_err(VideoError::ff(&self.path, "decode packet"))?;
                }
                None => {
                    let _ = self.decoder.send_eof();
                }
            }
            while self.decoder.receive_frame(&mut decoded).is_ok() {
                let pts = decoded.timestamp().or(decoded.pts()).unwrap_or(0);
                let time = pts as f64 * self.time_base;
                if time >= to_s {
                    return Ok(None);
                }
                if time >= from_s {
                    let rgb = to_rgb(&self.path, &mut self.scaler, &decoded, self.out_size)?;
                    return Ok(Some(DecodedFrame { time_s: time, rgb }));
                }
            }
            if next.is_none() {
                return Ok(None);
            }
        }
    }

    /// [`Mp4Reader::decode_range`], refusing (before decoding further) a range that holds more
    /// than `max_frames` frames: a span read from metadata cannot make it decode a whole file.
    pub fn decode_range_at_most(
        &mut self,
        from_s: f64,
        to_s: f64,
        max_frames: usize,
    ) -> Result<Vec<DecodedFrame>, VideoError> {
        const EPS: f64 = 1e-4;
        if !(from_s.is_finite() && to_s.is_finite()) {
            return Err(VideoError::invalid(
                &self.path,
                format!("the time range {from_s} s to {to_s} s is not finite"),
            ));
        }
        // Seek to the keyframe at or before the start, then decode forward.
        let target = ((from_s - EPS).max(0.0) * 1_000_000.0) as i64;
        // (A start far past any video saturates the cast; the bound must not overflow.)
        if self.ictx.seek(target, ..target.saturating_add(1)).is_err() {
            self.rewind()?;
        }
        self.decoder.flush();
        let mut out = Vec::new();
        let mut decoded = ffmpeg::frame::Video::empty();
        let mut done = false;
        let stream_index = self.stream_index;
        let mut iter = self.ictx.packets();
        loop {
            let next = iter.next();
            match &next {
                Some((stream, packet)) => {
                    if stream.index() != stream_index {
                        continue;
                    }
                    self.decoder
                        .send_packet(packet)
                        .map_err(VideoError::ff(&self.path, "decode packet"))?;
                }
                None => {
                    // End of file: flush whatever the decoder still holds.
                    let _ = self.decoder.send_eof();
                }
            }
            while self.decoder.receive_frame(&mut decoded).is_ok() {
                let pts = decoded.timestamp().or(decoded.pts()).unwrap_or(0);
                let t = pts as f64 * self.time_base;
                if t >= to_s - EPS {
                    done = true;
                    continue;
                }
                if t < from_s - EPS {
                    continue;
                }
                if out.len() >= max_frames {
                    return Err(VideoError::invalid(
                        &self.path,
                        format!(
                            "more than {max_frames} frames between {from_s:.4} s and {to_s:.4} s"
                        ),
                    ));
                }
                out.push(DecodedFrame {
                    time_s: t,
                    rgb: to_rgb(&self.path, &mut self.scaler, &decoded, self.out_size)?,
                });
            }
            if done || next.is_none() {
                break;
            }
        }
        out.sort_by(|a, b| a.time_s.total_cmp(&b.time_s));
        Ok(out)
    }
}

fn to_rgb(
    path: &Path,
    scaler: &mut Option<scaling::Context>,
    frame: &ffmpeg::frame::Video,
    out_size: Option<(u32, u32)>,
) -> Result<Vec<u8>, VideoError> {
    let (iw, ih) = (frame.width(), frame.height());
    let (w, h) = out_size.unwrap_or((iw, ih));
    let stale = scaler.as_ref().is_none_or(|s| {
        let i = s.input();
        i.width != iw || i.height != ih || i.format != frame.format()
    });
    if stale {
        let flags = if out_size.is_some() {
            scaling::Flags::AREA
        } else {
            scaling::Flags::BILINEAR
        };
        *scaler = Some(
            scaling::Context::get(frame.format(), iw, ih, Pixel::RGB24, w, h, flags)
                .map_err(VideoError::ff(path, "create YUV->RGB converter"))?,
        );
    }
    let mut rgb = ffmpeg::frame::Video::empty();
    scaler
        .as_mut()
        .expect("scaler set above")
        .run(frame, &mut rgb)
        .map_err(VideoError::ff(path, "convert YUV to RGB"))?;
    let row = w as usize * 3;
    let stride = rgb.stride(0);
    let data = rgb.data(0);
    let mut out = Vec::with_capacity(row * h as usize);
    for y in 0..h as usize {
        out.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    Ok(out)
}
