//! Copying: runs of frames of existing MP4s joined into one without re-encoding
//! ([`Mp4Concat`]), and the packets of a run ([`packets_of`]) to check a copy by.

use std::path::{Path, PathBuf};

use ffmpeg_next as ffmpeg;

use crate::{frame_index, init, FrameRate, VideoError};

/// A run of frames in an existing MP4: `frames` frames from frame `from_frame` on.
#[derive(Debug, Clone, PartialEq)]
pub struct Piece {
    pub path: PathBuf,
    pub from_frame: u64,
    pub frames: u64,
}

/// Joins runs of frames from MP4 files into one MP4 without re-encoding: packets are copied and
/// re-stamped so frame `i` of the output has the time `i / fps`, as [`Mp4Writer`](crate::Mp4Writer) writes them.
///
/// Every piece must start on a keyframe and carry the same codec parameters (codec, size, pixel
/// format, extradata) as the first; anything else would decode wrongly, so it is an error.
pub struct Mp4Concat {
    path: PathBuf,
    fps: FrameRate,
    out: Option<ConcatOutput>,
    frames: u64,
    bytes: u64,
}

struct ConcatOutput {
    octx: ffmpeg::format::context::Output,
    stream_time_base: ffmpeg::Rational,
    signature: StreamSignature,
}

/// What must agree between pieces for their packets to share one stream.
#[derive(Debug, Clone, PartialEq)]
struct StreamSignature {
    codec: ffmpeg::codec::Id,
    width: i32,
    height: i32,
    format: i32,
    extradata: Vec<u8>,
}

fn signature(params: &ffmpeg::codec::Parameters) -> StreamSignature {
    // SAFETY: `params` wraps a valid AVCodecParameters for as long as the borrow lasts; the
    // extradata pointer and size are read together and copied out.
    unsafe {
        let p = &*params.as_ptr();
        let extradata = if p.extradata.is_null() || p.extradata_size <= 0 {
            Vec::new()
        } else {
            std::slice::from_raw_parts(p.extradata, p.extradata_size as usize).to_vec()
        };
        StreamSignature {
            codec: params.id(),
            width: p.width,
            height: p.height,
            format: p.format,
            extradata,
        }
    }
}

impl Mp4Concat {
    /// Starts `path` (written as MP4 whatever its extension); nothing is written before the first
    /// piece.
    pub fn create(path: &Path, fps: FrameRate) -> Result<Mp4Concat, VideoError> {
        init();
        Ok(Mp4Concat {
            path: path.to_path_buf(),
            fps,
            out: None,
            frames: 0,
            bytes: 0,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Bytes of packets written so far.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    fn open_output(
        &mut self,
        stream: &ffmpeg::format::stream::Stream,
    ) -> Result<&mut ConcatOutput, VideoError> {
        let path = &self.path;
        let mut octx =
            ffmpeg::format::output_as(path, "mp4").map_err(VideoError::ff(path, "open output"))?;
        let tb = ffmpeg::Rational::new(self.fps.den() as i32, self.fps.num() as i32);
        {
            let mut ost = octx
                .add_stream(ffmpeg::encoder::find(ffmpeg::codec::Id::None))
                .map_err(VideoError::ff(path, "add stream"))?;
            ost.set_parameters(stream.parameters());
            // SAFETY: the stream's parameters are owned by `octx`; clearing the codec tag lets the
            // MP4 muxer choose its own for the codec, as `ffmpeg -c copy` does.
            // The bit rate is cleared too: a source's is its own file's, and the muxer would copy
            // it into the output's header, making the output depend on where the pieces came from.
            unsafe {
                let p = ost.parameters().as_mut_ptr();
                (*p).codec_tag = 0;
                (*p).bit_rate = 0;
            }
            ost.set_time_base(tb);
            ost.set_avg_frame_rate(ffmpeg::Rational::new(
                self.fps.num() as i32,
                self.fps.den() as i32,
            ));
        }
        octx.write_header()
            .map_err(VideoError::ff(path, "write header"))?;
        let stream_time_base = octx
            .stream(0)
            .map(|s| s.time_base())
            .ok_or_else(|| VideoError::invalid(path, "muxer dropped the video stream"))?;
        Ok(self.out.insert(ConcatOutput {
            octx,
            stream_time_base,
            signature: signature(&stream.parameters()),
        }))
    }

    /// Whether `piece`'s packets can join this file's stream (the same codec parameters as the
    /// first piece's); a file with no piece yet takes any.
    pub fn accepts(&self, piece: &Piece) -> Result<bool, VideoError> {
        let Some(out) = &self.out else {
            return Ok(true);
        };
        let src = &piece.path;
        let ictx = ffmpeg::format::input(src).map_err(VideoError::ff(src, "open input"))?;
        let stream = ictx
            .streams()
            .best(ffmpeg::media::Type::Video)
            .ok_or_else(|| VideoError::invalid(src, "no video stream"))?;
        Ok(signature(&stream.parameters()) == out.signature)
    }

    /// Appends `piece.frames` frames of `piece.path`, starting at frame `piece.from_frame` (frame
    /// `i` of a source file is the one at time `i / fps`).
    pub fn append(&mut self, piece: &Piece) -> Result<(), VideoError> {
        let src = &piece.path;
        if piece.frames == 0 {
            return Err(VideoError::invalid(src, "a piece of zero frames"));
        }
        let mut ictx = ffmpeg::format::input(src).map_err(VideoError::ff(src, "open input"))?;
        let (index, in_tb) = {
            let stream = ictx
                .streams()
                .best(ffmpeg::media::Type::Video)
                .ok_or_else(|| VideoError::invalid(src, "no video stream"))?;
            if self.out.is_none() {
                self.open_output(&stream)?;
            }
            let out = self.out.as_ref().expect("opened above");
            if signature(&stream.parameters()) != out.signature {
                return Err(VideoError::invalid(
                    src,
                    format!(
                        "its codec parameters differ from those of {} (codec, size, pixel format or \
                         extradata), so its packets cannot join that stream without re-encoding",
                        self.path.display()
                    ),
                ));
            }
            (stream.index(), stream.time_base())
        };
        let fps = self.fps.as_f64();
        let tb = in_tb.numerator() as f64 / in_tb.denominator() as f64;
        let to_frame = |ts: i64| frame_index(ts, tb, fps);
        let (from, end) = (
            i64::try_from(piece.from_frame).unwrap_or(i64::MAX),
            i64::try_from(piece.from_frame.saturating_add(piece.frames)).unwrap_or(i64::MAX),
        );
        let offset = self.frames as i64;
        let out = self.out.as_mut().expect("opened above");
        let out_tb = ffmpeg::Rational::new(self.fps.den() as i32, self.fps.num() as i32);
        let mut copied = 0u64;
        for (stream, mut packet) in ictx.packets() {
            if stream.index() != index {
                continue;
            }
            let Some(pts) = packet.pts().or(packet.dts()) else {
                return Err(VideoError::invalid(src, "a packet without a timestamp"));
            };
            let frame = to_frame(pts);
            if frame < from || frame >= end {
                continue;
            }
            if copied == 0 && !packet.is_key() {
                return Err(VideoError::invalid(
                    src,
                    format!("frame {frame} starts a piece but is not a keyframe"),
                ));
            }
            let dts_shift = packet.dts().map(|d| frame - to_frame(d)).unwrap_or(0);
            let t = offset + frame - from;
            packet.set_pts(Some(t));
            packet.set_dts(Some(t - dts_shift));
            packet.set_duration(1);
            packet.set_stream(0);
            packet.set_position(-1);
            packet.rescale_ts(out_tb, out.stream_time_base);
            self.bytes += packet.size() as u64;
            packet
                .write_interleaved(&mut out.octx)
                .map_err(VideoError::ff(&self.path, "write packet"))?;
            copied += 1;
        }
        if copied != piece.frames {
            return Err(VideoError::invalid(
                src,
                format!(
                    "holds {copied} frames in [{from}, {end}), expected {}",
                    piece.frames
                ),
            ));
        }
        self.frames += copied;
        Ok(())
    }

    /// Writes the trailer; returns the number of frames.
    pub fn finish(self) -> Result<u64, VideoError> {
        let Some(mut out) = self.out else {
            return Err(VideoError::invalid(&self.path, "no frames to write"));
        };
        out.octx
            .write_trailer()
            .map_err(VideoError::ff(&self.path, "write trailer"))?;
        Ok(self.frames)
    }
}

/// The packets of frames `from_frame..from_frame + frames` of `path`'s video stream (frame `i` at
/// time `i / fps`), in file order, with each packet's frame index and whether it is a keyframe:
/// what [`Mp4Concat::append`] copies, for checking a copy against its source byte for byte.
pub fn packets_of(
    path: &Path,
    fps: FrameRate,
    from_frame: u64,
    frames: u64,
) -> Result<Vec<(u64, bool, Vec<u8>)>, VideoError> {
    init();
    let mut ictx = ffmpeg::format::input(path).map_err(VideoError::ff(path, "open input"))?;
    let (index, tb) = {
        let stream = ictx
            .streams()
            .best(ffmpeg::media::Type::Video)
            .ok_or_else(|| VideoError::invalid(path, "no video stream"))?;
        (stream.index(), stream.time_base())
    };
    let tb = tb.numerator() as f64 / tb.denominator() as f64;
    let mut out = Vec::new();
    for (stream, packet) in ictx.packets() {
        if stream.index() != index {
            continue;
        }
        let Some(pts) = packet.pts().or(packet.dts()) else {
            return Err(VideoError::invalid(path, "a packet without a timestamp"));
        };
        let frame = frame_index(pts, tb, fps.as_f64());
        if frame >= from_frame as i64 && frame < (from_frame + frames) as i64 {
            let data = packet.data().map(<[u8]>::to_vec).unwrap_or_default();
            out.push((frame as u64 - from_frame, packet.is_key(), data));
        }
    }
    Ok(out)
}
