//! ROS 2 recordings in MCAP (chunked or not; zstd, lz4 or uncompressed chunks; an uncompressed
//! chunk's CRC is checked, a corrupted compressed one fails in its decompressor): a file's
//! topics and rates, and its messages of the types oxemix maps, decoded from CDR
//! (`sensor_msgs/msg/JointState`, `geometry_msgs/msg/PoseStamped`,
//! `sensor_msgs/msg/CompressedImage`, `std_msgs/msg/Float32`) or from JSON (DROID's own layout:
//! `droid.RobotState`, `droid.Action`, `foxglove.CompressedImage`, `foxglove.PoseInFrame`; see
//! [`json`]). Messages of other types are counted and left alone.
//!
//! Every error names the file and the place (topic, message number, log time) and the reason.

pub mod cdr;
pub mod json;
pub mod rosbag2;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cdr::Cdr;
use serde::Serialize;

/// A problem with an MCAP file, naming it and where in it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {place}: {reason}", .path.display())]
pub struct McapError {
    pub path: PathBuf,
    pub place: String,
    pub reason: String,
}

/// A decoded message.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type")]
pub enum Decoded {
    JointState {
        names: Vec<String>,
        position: Vec<f64>,
        velocity: Vec<f64>,
        effort: Vec<f64>,
    },
    Pose {
        position: [f64; 3],
        /// x, y, z, w.
        orientation: [f64; 4],
    },
    Image {
        format: String,
        data: Vec<u8>,
    },
    Float32(f32),
    /// A JSON message's numeric fields by path (`joint_positions`, `data`, `a/b`).
    Fields(BTreeMap<String, Vec<f64>>),
}

/// One message of a supported type.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Message {
    pub topic: String,
    pub log_time_ns: u64,
    /// The header stamp, where the type has a header.
    pub stamp_ns: Option<u64>,
    pub value: Decoded,
}

/// What `oxemix inspect` shows of a topic.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopicSummary {
    pub topic: String,
    pub schema: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: u64,
    pub first_ns: u64,
    pub last_ns: u64,
    /// Messages per second over the topic's span.
    pub rate_hz: f64,
    /// Whether oxemix decodes this type.
    pub supported: bool,
}

/// The supported schema names.
pub const SUPPORTED: [&str; 4] = [
    "sensor_msgs/msg/JointState",
    "geometry_msgs/msg/PoseStamped",
    "sensor_msgs/msg/CompressedImage",
    "std_msgs/msg/Float32",
];

fn header(c: &mut Cdr) -> Result<u64, String> {
    let sec = c.i32()?;
    let nanosec = c.u32()?;
    let _frame_id = c.string()?;
    let sec = u64::try_from(sec).map_err(|_| format!("a negative stamp ({sec} s)"))?;
    sec.checked_mul(1_000_000_000)
        .and_then(|ns| ns.checked_add(u64::from(nanosec)))
        .ok_or_else(|| format!("the stamp {sec} s {nanosec} ns is past what u64 nanoseconds hold"))
}

/// A decoded message and its header stamp (for types with a header).
pub type Stamped = (Option<u64>, Decoded);

/// Decodes one CDR message of a supported type; `None` for other types.
pub fn decode(schema: &str, data: &[u8]) -> Option<Result<Stamped, String>> {
    let run = |f: &dyn Fn(&mut Cdr) -> Result<Stamped, String>| {
        let mut c = Cdr::new(data)?;
        let out = f(&mut c)?;
        if c.left() > 3 {
            return Err(format!(
                "{} bytes left over: the message does not match its schema",
                c.left()
            ));
        }
        Ok(out)
    };
    Some(match schema {
        "sensor_msgs/msg/JointState" => run(&|c| {
            let stamp = header(c)?;
            let names = c.string_seq()?;
            let position = c.f64_seq()?;
            let velocity = c.f64_seq()?;
            let effort = c.f64_seq()?;
            Ok((
                Some(stamp),
                Decoded::JointState {
                    names,
                    position,
                    velocity,
                    effort,
                },
            ))
        }),
        "geometry_msgs/msg/PoseStamped" => run(&|c| {
            let stamp = header(c)?;
            let position = [c.f64()?, c.f64()?, c.f64()?];
            let orientation = [c.f64()?, c.f64()?, c.f64()?, c.f64()?];
            Ok((
                Some(stamp),
                Decoded::Pose {
                    position,
                    orientation,
                },
            ))
        }),
        "sensor_msgs/msg/CompressedImage" => run(&|c| {
            let stamp = header(c)?;
            let format = c.string()?;
            let data = c.bytes()?;
            Ok((Some(stamp), Decoded::Image { format, data }))
        }),
        "std_msgs/msg/Float32" => run(&|c| Ok((None, Decoded::Float32(c.f32()?)))),
        _ => return None,
    })
}

/// An error at `place` in the file at `path`.
fn err_at(path: &Path) -> impl Fn(String, String) -> McapError + '_ {
    move |place, reason| McapError {
        path: path.to_path_buf(),
        place,
        reason,
    }
}

/// The largest chunk oxemix decompresses. The `mcap` crate allocates a chunk's declared
/// uncompressed size before decompressing, and panics (capacity overflow) or aborts (out of
/// memory) on a corrupt one; writers use chunks of a few MiB (the mcap CLI's default is 4 MiB).
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// How many times its own size a file's compressed chunks may inflate to in all (beyond one
/// chunk of [`MAX_CHUNK_BYTES`], always allowed): robot data compresses a few times, a
/// decompression bomb thousands.
pub const MAX_COMPRESSION_RATIO: u64 = 100;

/// The most bytes a file of `file_bytes` bytes may inflate its compressed chunks to, in all:
/// what bounds the messages a read keeps.
pub fn max_inflated_bytes(file_bytes: u64) -> u64 {
    MAX_CHUNK_BYTES.max(file_bytes.saturating_mul(MAX_COMPRESSION_RATIO))
}

/// Walks the top-level records and refuses a chunk whose declared uncompressed size is corrupt
/// (over [`MAX_CHUNK_BYTES`], or, uncompressed, different from its data), or that takes the
/// file's compressed chunks past [`max_inflated_bytes`], before the `mcap` crate sees it.
/// Framing problems are left to the reader, which reports them with their place.
fn check_chunk_sizes(path: &Path, buf: &[u8]) -> Result<(), McapError> {
    let file_bytes = u64::try_from(buf.len()).unwrap_or(u64::MAX);
    let inflate_limit = max_inflated_bytes(file_bytes);
    let mut inflated: u64 = 0;
    const MAGIC: usize = 8;
    let u64_at = |at: usize| -> Option<u64> {
        Some(u64::from_le_bytes(buf.get(at..at + 8)?.try_into().ok()?))
    };
    let u32_at = |at: usize| -> Option<u32> {
        Some(u32::from_le_bytes(buf.get(at..at + 4)?.try_into().ok()?))
    };
    let mut at = MAGIC;
    let mut index = 0;
    while let (Some(&op), Some(len)) = (buf.get(at), u64_at(at + 1)) {
        let body = at + 9;
        if op == 0x06 {
            // Chunk: start time, end time, uncompressed size, CRC, compression, records length.
            let (Some(size), Some(name_len)) = (u64_at(body + 16), u32_at(body + 28)) else {
                return Ok(());
            };
            let records_len = u64_at(body + 32 + name_len as usize);
            let compressed = name_len != 0;
            if compressed {
                inflated = inflated.saturating_add(size);
            }
            let bad = if size > MAX_CHUNK_BYTES {
                Some(format!("declares {size} uncompressed bytes, over the {MAX_CHUNK_BYTES} oxemix accepts: the chunk header is corrupt"))
            } else if inflated > inflate_limit {
                Some(format!("takes the file's compressed chunks to {inflated} uncompressed bytes, over the {inflate_limit} oxemix inflates from a file of {file_bytes} bytes ({MAX_COMPRESSION_RATIO} times its size, or {MAX_CHUNK_BYTES}): a decompression bomb or corrupt chunk headers"))
            } else if !compressed && records_len.is_some_and(|r| r != size) {
                Some(format!("is uncompressed with {} bytes of records but declares {size}: the chunk header is corrupt", records_len.unwrap_or(0)))
            } else {
                None
            };
            let bad = bad.or_else(|| {
                // An uncompressed chunk's records must tile its records exactly (the `mcap`
                // crate subtracts each record's length from what is left without checking).
                let start = body + 32 + name_len as usize + 8;
                let end = start.checked_add(usize::try_from(records_len?).ok()?)?;
                if compressed || end > buf.len() {
                    return None;
                }
                let mut r = start;
                while r < end {
                    let inner = u64_at(r + 1).and_then(|l| usize::try_from(l).ok());
                    match inner.and_then(|l| (r + 9).checked_add(l)) {
                        Some(next) if next <= end => r = next,
                        _ => {
                            return Some(format!(
                                "holds a record at byte {r} that runs past the chunk's end: the chunk is corrupt"
                            ))
                        }
                    }
                }
                None
            });
            if let Some(reason) = bad {
                return Err(err_at(path)(
                    format!("record {index} (a chunk at byte {at})"),
                    reason,
                ));
            }
        }
        if op == 0x0F || op == 0x02 {
            return Ok(()); // data end, footer
        }
        let Some(next) = usize::try_from(len).ok().and_then(|l| body.checked_add(l)) else {
            return Ok(());
        };
        at = next;
        index += 1;
    }
    Ok(())
}

/// Runs a pass of the `mcap` crate over a file, turning a panic inside it into an error naming
/// the file (bad input must never take the process down).
fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T, McapError>) -> Result<T, McapError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let why = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic".into());
        Err(err_at(path)(
            "file".into(),
            format!("the MCAP reader failed on this file ({why})"),
        ))
    })
}

/// The messages of a file's bytes, in file order, read with every record (inside chunks too)
/// limited to [`MAX_CHUNK_BYTES`]: `mcap::MessageStream` sets no limit on the records inside a
/// chunk, and a corrupt length there made it allocate without bound (found by cargo-fuzz).
struct Messages<'a> {
    buf: &'a [u8],
    reader: mcap::sans_io::MessageReader,
}

impl Iterator for Messages<'_> {
    type Item = mcap::McapResult<mcap::Message<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.reader.next_event()? {
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(need)) => {
                    let n = need.min(self.buf.len());
                    self.reader.insert(n).copy_from_slice(&self.buf[..n]);
                    self.reader.notify_read(n);
                    self.buf = &self.buf[n..];
                }
                Ok(mcap::sans_io::MessageReadEvent::Message(m)) => return Some(Ok(m)),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

fn messages<'a>(path: &Path, buf: &'a [u8]) -> Result<Messages<'a>, McapError> {
    check_chunk_sizes(path, buf)?;
    let options = mcap::sans_io::LinearReaderOptions::default()
        .with_record_length_limit(MAX_CHUNK_BYTES as usize);
    Ok(Messages {
        buf,
        reader: mcap::sans_io::MessageReader::new_with_options(options),
    })
}

/// Checks the CRC of every uncompressed chunk (corruption in a compressed one makes its
/// decompressor fail; the `mcap` crate's own CRC option did not catch a flipped byte).
fn check_chunk_crcs(path: &Path, buf: &[u8]) -> Result<(), McapError> {
    let fail = err_at(path);
    let reader =
        mcap::read::LinearReader::new(buf).map_err(|e| fail("header".into(), e.to_string()))?;
    for (i, rec) in reader.enumerate() {
        let rec = match rec {
            Ok(r) => r,
            // Truncation and other framing errors are reported by the message pass, with its place.
            Err(_) => return Ok(()),
        };
        if let mcap::records::Record::Chunk { header, data } = rec {
            if header.compression.is_empty() && header.uncompressed_crc != 0 {
                let crc = crc32fast::hash(&data);
                if crc != header.uncompressed_crc {
                    return Err(fail(
                        format!(
                            "record {i} (a chunk of messages logged {}..{} ns)",
                            header.message_start_time, header.message_end_time
                        ),
                        format!(
                            "chunk CRC mismatch: stored {:#010x}, computed {crc:#010x}",
                            header.uncompressed_crc
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

fn read_file(path: &Path) -> Result<Vec<u8>, McapError> {
    store::ensure(path)
        .and_then(|()| std::fs::read(path))
        .map_err(|e| McapError {
            path: path.to_path_buf(),
            place: "file".into(),
            reason: e.to_string(),
        })
}

/// Every message of a supported type, in file order; header stamps must not go backwards on a
/// topic. Other types are skipped. What it keeps is bounded by [`max_inflated_bytes`] of the
/// file's size.
pub fn read_messages(path: &Path) -> Result<Vec<Message>, McapError> {
    read_messages_of(path, &|_| true)
}

/// [`read_messages`] of the topics `keep` accepts: the others' messages are skipped before they
/// are decoded, and neither kept nor checked.
pub fn read_messages_of(
    path: &Path,
    keep: &dyn Fn(&str) -> bool,
) -> Result<Vec<Message>, McapError> {
    if rosbag2::is_rosbag2(path) {
        // One recording in several files: their messages one after another, each file checked
        // as a file is (the recording's time rules see them merged by log time).
        let mut out = Vec::new();
        for part in rosbag2::files(path)? {
            out.extend(read_messages_of(&part, keep)?);
        }
        return Ok(out);
    }
    let buf = read_file(path)?;
    guarded(path, || read_messages_unguarded(path, &buf, keep))
}

/// [`read_messages`] on a file's bytes already in memory (`path` names it in errors).
pub fn read_messages_from(path: &Path, buf: &[u8]) -> Result<Vec<Message>, McapError> {
    guarded(path, || read_messages_unguarded(path, buf, &|_| true))
}

fn read_messages_unguarded(
    path: &Path,
    buf: &[u8],
    keep: &dyn Fn(&str) -> bool,
) -> Result<Vec<Message>, McapError> {
    let stream = messages(path, buf)?; // checks the chunk sizes; reads nothing yet
    check_chunk_crcs(path, buf)?;
    let fail = err_at(path);
    let mut out = Vec::new();
    let mut last_stamp: BTreeMap<String, u64> = BTreeMap::new();
    for (i, m) in stream.enumerate() {
        let m = m.map_err(|e| fail(format!("record after message {i}"), e.to_string()))?;
        if !keep(&m.channel.topic) {
            continue;
        }
        let topic = m.channel.topic.clone();
        let place = || format!("message {i} on {topic} (log time {} ns)", m.log_time);
        let Some(schema) = m.channel.schema.as_ref() else {
            continue;
        };
        let decoded = match m.channel.message_encoding.as_str() {
            "cdr" => decode(&schema.name, &m.data),
            "json" => json::decode_json(&schema.name, &m.data),
            _ => None,
        };
        let Some(decoded) = decoded else {
            continue;
        };
        let (stamp, value) = decoded.map_err(|e| fail(place(), format!("{}: {e}", schema.name)))?;
        if let Some(s) = stamp {
            if let Some(&prev) = last_stamp.get(&topic) {
                if s < prev {
                    return Err(fail(place(), format!("header stamp {s} ns is before the previous one on this topic ({prev} ns)")));
                }
            }
            last_stamp.insert(topic.clone(), s);
        }
        out.push(Message {
            topic,
            log_time_ns: m.log_time,
            stamp_ns: stamp,
            value,
        });
    }
    Ok(out)
}

/// The log times of every message on `topic`, whatever its type (episode markers), in file
/// order.
pub fn topic_log_times(path: &Path, topic: &str) -> Result<Vec<u64>, McapError> {
    if rosbag2::is_rosbag2(path) {
        let mut out = Vec::new();
        for part in rosbag2::files(path)? {
            out.extend(topic_log_times(&part, topic)?);
        }
        return Ok(out);
    }
    let buf = read_file(path)?;
    guarded(path, || topic_log_times_in(path, &buf, topic))
}

fn topic_log_times_in(path: &Path, buf: &[u8], topic: &str) -> Result<Vec<u64>, McapError> {
    let fail = err_at(path);
    let mut out = Vec::new();
    for (i, m) in messages(path, buf)?.enumerate() {
        let m = m.map_err(|e| fail(format!("record after message {i}"), e.to_string()))?;
        if m.channel.topic == topic {
            out.push(m.log_time);
        }
    }
    Ok(out)
}

/// A file's topics with their schemas, counts and rates (from reading every message record).
pub fn summarize(path: &Path) -> Result<Vec<TopicSummary>, McapError> {
    if rosbag2::is_rosbag2(path) {
        let mut topics: BTreeMap<String, TopicSummary> = BTreeMap::new();
        for part in rosbag2::files(path)? {
            for t in summarize(&part)? {
                match topics.get_mut(&t.topic) {
                    Some(all) => {
                        all.messages += t.messages;
                        all.first_ns = all.first_ns.min(t.first_ns);
                        all.last_ns = all.last_ns.max(t.last_ns);
                    }
                    None => {
                        topics.insert(t.topic.clone(), t);
                    }
                }
            }
        }
        return Ok(topics.into_values().map(with_rate).collect());
    }
    let buf = read_file(path)?;
    guarded(path, || summarize_in(path, &buf))
}

/// `t` with its rate over its span.
fn with_rate(mut t: TopicSummary) -> TopicSummary {
    let span = (t.last_ns - t.first_ns) as f64 / 1e9;
    t.rate_hz = if span > 0.0 {
        (t.messages - 1) as f64 / span
    } else {
        0.0
    };
    t
}

fn summarize_in(path: &Path, buf: &[u8]) -> Result<Vec<TopicSummary>, McapError> {
    let fail = err_at(path);
    let stream = messages(path, buf)?;
    let mut topics: BTreeMap<String, TopicSummary> = BTreeMap::new();
    for (i, m) in stream.enumerate() {
        let m = m.map_err(|e| fail(format!("record after message {i}"), e.to_string()))?;
        let (schema, enc) = m
            .channel
            .schema
            .as_ref()
            .map(|s| (s.name.clone(), s.encoding.clone()))
            .unwrap_or_default();
        let t = topics
            .entry(m.channel.topic.clone())
            .or_insert_with(|| TopicSummary {
                topic: m.channel.topic.clone(),
                supported: match m.channel.message_encoding.as_str() {
                    "cdr" => SUPPORTED.contains(&schema.as_str()),
                    "json" => json::SUPPORTED_JSON.contains(&schema.as_str()),
                    _ => false,
                },
                schema,
                schema_encoding: enc,
                message_encoding: m.channel.message_encoding.clone(),
                messages: 0,
                first_ns: m.log_time,
                last_ns: m.log_time,
                rate_hz: 0.0,
            });
        t.messages += 1;
        t.first_ns = t.first_ns.min(m.log_time);
        t.last_ns = t.last_ns.max(m.log_time);
    }
    Ok(topics.into_values().map(with_rate).collect())
}
