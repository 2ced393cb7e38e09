//! ROS 2 CDR (XCDR1, little or big endian) for the message types oxemix maps: a reader over one
//! serialised message that checks every length against what is left.

/// A cursor over a CDR payload (after its 4-byte encapsulation header); alignment is relative
/// to the payload's start, as ROS 2 writes it.
pub struct Cdr<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    /// Checks the encapsulation header (CDR_BE 0x0000 or CDR_LE 0x0001).
    pub fn new(data: &'a [u8]) -> Result<Cdr<'a>, String> {
        if data.len() < 4 {
            return Err(format!("{} bytes: too short for a CDR header", data.len()));
        }
        let little = match (data[0], data[1]) {
            (0, 1) => true,
            (0, 0) => false,
            (a, b) => return Err(format!("encapsulation {a:#04x}{b:02x} is not plain CDR")),
        };
        Ok(Cdr {
            buf: &data[4..],
            pos: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, align: usize) -> Result<&'a [u8], String> {
        let start = self.pos.div_ceil(align) * align;
        let end = start
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                format!(
                    "needs {n} bytes at offset {start}, the message has {}",
                    self.buf.len()
                )
            })?;
        self.pos = end;
        Ok(&self.buf[start..end])
    }

    pub fn u32(&mut self) -> Result<u32, String> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().expect("4 bytes");
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    pub fn i32(&mut self) -> Result<i32, String> {
        Ok(self.u32()? as i32)
    }

    pub fn f32(&mut self) -> Result<f32, String> {
        Ok(f32::from_bits(self.u32()?))
    }

    pub fn f64(&mut self) -> Result<f64, String> {
        let b: [u8; 8] = self.take(8, 8)?.try_into().expect("8 bytes");
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    /// A sequence length, refused when it cannot fit in what is left (at `elem` bytes each).
    fn len(&mut self, elem: usize) -> Result<usize, String> {
        let n = self.u32()? as usize;
        let left = self.buf.len() - self.pos;
        if n.saturating_mul(elem) > left {
            return Err(format!(
                "a sequence of {n} elements at offset {}, only {left} bytes left",
                self.pos
            ));
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Result<String, String> {
        let n = self.len(1)?;
        let b = self.take(n, 1)?;
        let b = b.strip_suffix(&[0]).unwrap_or(b);
        String::from_utf8(b.to_vec()).map_err(|_| "a string that is not UTF-8".to_string())
    }

    pub fn bytes(&mut self) -> Result<Vec<u8>, String> {
        let n = self.len(1)?;
        Ok(self.take(n, 1)?.to_vec())
    }

    pub fn f64_seq(&mut self) -> Result<Vec<f64>, String> {
        let n = self.len(8)?;
        (0..n).map(|_| self.f64()).collect()
    }

    pub fn string_seq(&mut self) -> Result<Vec<String>, String> {
        let n = self.len(4)?;
        (0..n).map(|_| self.string()).collect()
    }

    /// Bytes not consumed by the decoder (trailing padding of at most 3 is normal).
    pub fn left(&self) -> usize {
        self.buf.len() - self.pos
    }
}
