//! TFRecord framing: `u64 length (LE) | u32 masked_crc32c(length) | data | u32 masked_crc32c(data)`,
//! with both checksums verified on every record.

use std::io::{ErrorKind, Read};

/// TensorFlow's CRC mask: rotate right by 15 and add a constant, so CRCs of CRCs stay useful.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// Records longer than this are treated as a corrupt length field.
pub const MAX_RECORD_BYTES: u64 = 4 << 30;

/// The framing bytes every record carries: 8 of length, 4 of length CRC and 4 of data CRC.
pub const RECORD_FRAMING_BYTES: u64 = 16;

/// The most records a TFRecord file of `bytes` bytes can hold (an empty record is all framing),
/// so a count declared for a shard above this is a lie about the file.
pub fn max_records_in(bytes: u64) -> u64 {
    bytes / RECORD_FRAMING_BYTES
}

/// Why a record could not be read. `offset` is the byte offset of the record's header in the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FramingError {
    #[error("byte {offset}: the file ends inside a record ({reason})")]
    Truncated { offset: u64, reason: &'static str },
    #[error("byte {offset}: the length field fails its CRC (the framing is lost)")]
    LengthCrc { offset: u64 },
    #[error("byte {offset}: record of {length} bytes fails its data CRC")]
    DataCrc { offset: u64, length: u64 },
    #[error("byte {offset}: record length {length} is implausible")]
    TooLong { offset: u64, length: u64 },
    /// The OS failed the read; `errno` says why (a full disk or a failing device is the
    /// machine's fault, EISDIR the file's).
    #[error("byte {offset}: {reason}")]
    Io {
        offset: u64,
        reason: String,
        errno: Option<i32>,
    },
}

impl FramingError {
    /// Whether reading can go on with the next record: only a bad data CRC leaves the framing intact.
    pub fn recoverable(&self) -> bool {
        matches!(self, FramingError::DataCrc { .. })
    }
}

/// One record: where it starts in the file and its payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub offset: u64,
    pub data: Vec<u8>,
}

/// Streams the records of one TFRecord file, one at a time.
pub struct TfRecordReader<R: Read> {
    inner: R,
    offset: u64,
    done: bool,
}

impl<R: Read> TfRecordReader<R> {
    pub fn new(inner: R) -> Self {
        TfRecordReader {
            inner,
            offset: 0,
            done: false,
        }
    }

    /// Reads exactly `buf.len()` bytes; `Ok(false)` on a clean end of file before the first byte.
    fn fill(
        &mut self,
        buf: &mut [u8],
        start: u64,
        what: &'static str,
    ) -> Result<bool, FramingError> {
        let mut got = 0;
        while got < buf.len() {
            match self.inner.read(&mut buf[got..]) {
                Ok(0) if got == 0 && what == "header" => return Ok(false),
                Ok(0) => {
                    return Err(FramingError::Truncated {
                        offset: start,
                        reason: what,
                    })
                }
                Ok(n) => got += n,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(FramingError::Io {
                        offset: start,
                        reason: e.to_string(),
                        errno: e.raw_os_error(),
                    })
                }
            }
        }
        Ok(true)
    }

    fn read_record(&mut self) -> Result<Option<Record>, FramingError> {
        let start = self.offset;
        let mut header = [0u8; 12];
        if !self.fill(&mut header, start, "header")? {
            return Ok(None);
        }
        let length = u64::from_le_bytes(header[..8].try_into().expect("8 bytes"));
        let length_crc = u32::from_le_bytes(header[8..].try_into().expect("4 bytes"));
        if masked_crc32c(&header[..8]) != length_crc {
            return Err(FramingError::LengthCrc { offset: start });
        }
        if length > MAX_RECORD_BYTES {
            return Err(FramingError::TooLong {
                offset: start,
                length,
            });
        }
        // Grow with what arrives rather than trusting the length up front, so a truncated file
        // that declares a huge record does not allocate it.
        let mut data = Vec::with_capacity(length.min(64 << 20) as usize);
        let got = (&mut self.inner)
            .take(length)
            .read_to_end(&mut data)
            .map_err(|e| FramingError::Io {
                offset: start,
                reason: e.to_string(),
                errno: e.raw_os_error(),
            })?;
        if (got as u64) < length {
            return Err(FramingError::Truncated {
                offset: start,
                reason: "data",
            });
        }
        let mut footer = [0u8; 4];
        self.fill(&mut footer, start, "data checksum")?;
        self.offset = start + 12 + length + 4;
        if masked_crc32c(&data) != u32::from_le_bytes(footer) {
            return Err(FramingError::DataCrc {
                offset: start,
                length,
            });
        }
        Ok(Some(Record {
            offset: start,
            data,
        }))
    }
}

impl<R: Read> Iterator for TfRecordReader<R> {
    type Item = Result<Record, FramingError>;

    /// The next record; after an unrecoverable error the iterator ends.
    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.read_record() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = !e.recoverable();
                Some(Err(e))
            }
        }
    }
}

/// Frames `data` as one TFRecord record (for tests and tools).
pub fn encode_record(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + 16);
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_matches_tensorflow_for_known_input() {
        // crc32c("123456789") = 0xE3069283 (the standard check value); TF masks it.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(
            masked_crc32c(b"123456789"),
            0xE306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    fn file(records: &[&[u8]]) -> Vec<u8> {
        records.iter().flat_map(|r| encode_record(r)).collect()
    }

    #[test]
    fn records_come_back_with_their_offsets() {
        let bytes = file(&[b"first", b"", b"third record"]);
        let got: Vec<Record> = TfRecordReader::new(&bytes[..])
            .map(Result::unwrap)
            .collect();
        assert_eq!(got.len(), 3);
        assert_eq!(
            got[0],
            Record {
                offset: 0,
                data: b"first".to_vec()
            }
        );
        assert_eq!(got[1].offset, 21);
        assert_eq!(got[2].offset, 37);
        assert_eq!(got[2].data, b"third record");
    }

    #[test]
    fn a_flipped_data_byte_fails_that_record_and_reading_goes_on() {
        let mut bytes = file(&[b"aaaa", b"bbbb", b"cccc"]);
        bytes[20 + 12 + 1] ^= 1; // inside the second record's data
        let got: Vec<_> = TfRecordReader::new(&bytes[..]).collect();
        assert_eq!(got.len(), 3);
        assert_eq!(
            got[1],
            Err(FramingError::DataCrc {
                offset: 20,
                length: 4
            })
        );
        assert_eq!(got[2].as_ref().unwrap().data, b"cccc");
    }

    #[test]
    fn a_flipped_length_byte_stops_reading_with_the_offset() {
        let mut bytes = file(&[b"aaaa", b"bbbb"]);
        bytes[20] ^= 0x10;
        let got: Vec<_> = TfRecordReader::new(&bytes[..]).collect();
        assert_eq!(got.len(), 2);
        assert_eq!(got[1], Err(FramingError::LengthCrc { offset: 20 }));
    }

    #[test]
    fn a_file_holds_at_most_one_record_per_16_bytes_of_framing() {
        let bytes = file(&[b"", b"", b""]);
        assert_eq!(bytes.len(), 48);
        assert_eq!(TfRecordReader::new(&bytes[..]).count(), 3);
        assert_eq!(max_records_in(48), 3);
        assert_eq!(max_records_in(47), 2);
        assert_eq!(max_records_in(0), 0);
        assert_eq!(max_records_in(u64::MAX), u64::MAX / 16);
    }

    #[test]
    fn a_truncated_file_is_reported_at_the_record_it_cuts() {
        let bytes = file(&[b"aaaa", b"bbbbbbbb"]);
        for cut in [21, 30, bytes.len() - 1] {
            let got: Vec<_> = TfRecordReader::new(&bytes[..cut]).collect();
            assert!(
                matches!(
                    got.last(),
                    Some(Err(FramingError::Truncated { offset: 20, .. }))
                ),
                "cut {cut}: {got:?}"
            );
        }
    }
}
