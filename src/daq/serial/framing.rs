//! Framing of serial protocol 1 (docs/daq.md, Serial protocol): `COBS(payload || crc16) || 0x00`, crc16 =
//! CRC-16/CCITT-FALSE over the payload, appended little-endian; payload at most 64 bytes.
//!
//! Everything here works in caller-provided or fixed-size buffers: no allocation.

use crc::{Crc, CRC_16_IBM_3740};

/// Largest payload of a frame, bytes (docs/daq.md, Serial protocol).
pub const MAX_PAYLOAD: usize = 64;
/// Payload plus its CRC.
pub const MAX_BODY: usize = MAX_PAYLOAD + 2;
/// COBS of [`MAX_BODY`] bytes (one code byte per 254 data bytes, plus one).
pub const MAX_ENCODED: usize = MAX_BODY + MAX_BODY / 254 + 1;
/// A whole frame on the wire: the COBS bytes and the `0x00` delimiter.
pub const MAX_FRAME: usize = MAX_ENCODED + 1;

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0), which the
/// CRC catalogue calls CRC-16/IBM-3740.
pub const CRC16: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_3740);

/// CRC-16/CCITT-FALSE of `data` (docs/daq.md, Serial protocol; check value of "123456789" is 0x29B1).
pub fn crc16(data: &[u8]) -> u16 {
    CRC16.checksum(data)
}

/// Why a frame could not be built or was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// A payload longer than [`MAX_PAYLOAD`] (encoding) or a frame longer than a
    /// payload can make (decoding).
    TooLong,
    /// The COBS code bytes do not describe the frame.
    Cobs,
    /// Fewer than the two CRC bytes.
    TooShort,
    /// The CRC does not match the payload.
    Crc,
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            FrameError::TooLong => "frame too long",
            FrameError::Cobs => "invalid COBS encoding",
            FrameError::TooShort => "frame shorter than its CRC",
            FrameError::Crc => "CRC mismatch",
        })
    }
}

impl std::error::Error for FrameError {}

/// COBS-encode `data` into `out` (no delimiter); returns the encoded length.
/// `out` must hold `data.len() + data.len() / 254 + 1` bytes.
pub fn cobs_encode(data: &[u8], out: &mut [u8]) -> usize {
    let mut code_at = 0;
    let mut code = 1u8;
    let mut o = 1;
    for &b in data {
        if b == 0 {
            out[code_at] = code;
            code_at = o;
            o += 1;
            code = 1;
        } else {
            out[o] = b;
            o += 1;
            code += 1;
            if code == 0xFF {
                out[code_at] = code;
                code_at = o;
                o += 1;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    o
}

/// Decode COBS `data` (no delimiter) into `out`; returns the decoded length.
pub fn cobs_decode(data: &[u8], out: &mut [u8]) -> Result<usize, FrameError> {
    let mut i = 0;
    let mut o = 0;
    while i < data.len() {
        let code = data[i] as usize;
        if code == 0 {
            return Err(FrameError::Cobs);
        }
        i += 1;
        let end = i + code - 1;
        if end > data.len() {
            return Err(FrameError::Cobs);
        }
        if o + (code - 1) > out.len() {
            return Err(FrameError::TooLong);
        }
        for &b in &data[i..end] {
            if b == 0 {
                return Err(FrameError::Cobs);
            }
            out[o] = b;
            o += 1;
        }
        i = end;
        if code < 0xFF && i < data.len() {
            if o >= out.len() {
                return Err(FrameError::TooLong);
            }
            out[o] = 0;
            o += 1;
        }
    }
    Ok(o)
}

/// Build the whole frame for `payload` into `out`: COBS(payload || crc16 LE) || 0x00.
/// Returns the number of bytes to send.
pub fn encode_frame(payload: &[u8], out: &mut [u8; MAX_FRAME]) -> Result<usize, FrameError> {
    if payload.len() > MAX_PAYLOAD {
        return Err(FrameError::TooLong);
    }
    let mut body = [0u8; MAX_BODY];
    body[..payload.len()].copy_from_slice(payload);
    let crc = crc16(payload).to_le_bytes();
    body[payload.len()..payload.len() + 2].copy_from_slice(&crc);
    let n = cobs_encode(&body[..payload.len() + 2], &mut out[..MAX_ENCODED]);
    out[n] = 0;
    Ok(n + 1)
}

/// Decode one frame's COBS bytes (without the delimiter), check its CRC and return
/// the payload length written to `out`.
pub fn decode_frame(encoded: &[u8], out: &mut [u8; MAX_BODY]) -> Result<usize, FrameError> {
    if encoded.len() > MAX_ENCODED {
        return Err(FrameError::TooLong);
    }
    let n = cobs_decode(encoded, out)?;
    if n < 2 {
        return Err(FrameError::TooShort);
    }
    let len = n - 2;
    let got = u16::from_le_bytes([out[len], out[len + 1]]);
    if crc16(&out[..len]) != got {
        return Err(FrameError::Crc);
    }
    Ok(len)
}

/// What one byte fed to the [`Decoder`] completed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// Nothing yet (inside a frame, or an empty frame between delimiters).
    Pending,
    /// A valid frame: its payload is [`Decoder::payload`] until the next byte.
    Frame,
    /// A bad frame, dropped; the decoder resynchronises at the next delimiter.
    Error(FrameError),
}

/// Streaming frame decoder: feed bytes as they arrive, one at a time. Fixed buffers,
/// never panics on any input; after a bad or over-long frame it discards bytes up to
/// the next `0x00` and starts afresh.
#[derive(Debug, Clone)]
pub struct Decoder {
    raw: [u8; MAX_ENCODED],
    len: usize,
    overflow: bool,
    payload: [u8; MAX_BODY],
    payload_len: usize,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    pub const fn new() -> Self {
        Self {
            raw: [0; MAX_ENCODED],
            len: 0,
            overflow: false,
            payload: [0; MAX_BODY],
            payload_len: 0,
        }
    }

    /// Forget a partial frame (after a reconnect).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflow = false;
        self.payload_len = 0;
    }

    /// Feed one byte.
    #[inline]
    pub fn push(&mut self, b: u8) -> Event {
        if b != 0 {
            if self.len < MAX_ENCODED {
                self.raw[self.len] = b;
                self.len += 1;
            } else {
                self.overflow = true;
            }
            return Event::Pending;
        }
        let (len, overflow) = (self.len, self.overflow);
        self.len = 0;
        self.overflow = false;
        if overflow {
            return Event::Error(FrameError::TooLong);
        }
        if len == 0 {
            return Event::Pending;
        }
        match decode_frame(&self.raw[..len], &mut self.payload) {
            Ok(n) => {
                self.payload_len = n;
                Event::Frame
            }
            Err(e) => Event::Error(e),
        }
    }

    /// The payload of the last [`Event::Frame`].
    pub fn payload(&self) -> &[u8] {
        &self.payload[..self.payload_len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn cobs_known_vectors() {
        // The examples of Cheshire & Baker (1999) / the COBS Wikipedia page.
        let cases: [(&[u8], &[u8]); 4] = [
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (plain, enc) in cases {
            let mut out = [0u8; 16];
            let n = cobs_encode(plain, &mut out);
            assert_eq!(&out[..n], enc, "{plain:02x?}");
            let mut back = [0u8; 16];
            let m = cobs_decode(enc, &mut back).unwrap();
            assert_eq!(&back[..m], plain);
        }
    }
}
