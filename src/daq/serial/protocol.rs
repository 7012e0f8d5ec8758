//! Messages of serial protocol 1 (docs/daq.md, Serial protocol): the payloads inside the frames of
//! [`super::framing`]. All integers little-endian. Encoding writes into a caller's
//! buffer and parsing borrows from it: no allocation.

use super::framing::MAX_PAYLOAD;

/// The protocol version this host and the emulator speak.
pub const PROTOCOL_VERSION: u8 = 1;

pub const HELLO: u8 = 0x01;
pub const START: u8 = 0x02;
pub const STOP: u8 = 0x03;
pub const COMMAND: u8 = 0x04;
pub const HELLO_ACK: u8 = 0x81;
pub const STOP_ACK: u8 = 0x83;
pub const SAMPLE: u8 = 0x84;

/// SAMPLE status bits (docs/daq.md, Serial protocol).
pub mod status {
    /// No valid COMMAND for the device's watchdog time; DAC forced to 0.
    pub const WATCHDOG: u8 = 1 << 0;
    /// The command for the previous sample came late.
    pub const LATE: u8 = 1 << 1;
    /// A corrupt frame was received since the last SAMPLE.
    pub const CORRUPT_RX: u8 = 1 << 2;
    /// ADC over range.
    pub const OVER_RANGE: u8 = 1 << 3;
}

/// Host → device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostMsg {
    Hello,
    Start,
    Stop,
    /// The answer to SAMPLE `seq`.
    Command {
        seq: u32,
        dac: u16,
    },
}

/// Device → host. `name` borrows from the payload it was parsed from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceMsg<'a> {
    HelloAck {
        protocol: u8,
        rate_hz: u32,
        adc_bits: u8,
        dac_bits: u8,
        name: &'a str,
    },
    StopAck,
    Sample {
        seq: u32,
        adc: i32,
        dac_applied: u16,
        status: u8,
    },
}

/// A payload that is not a message of protocol 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParseError {
    Empty,
    /// An unknown message type byte.
    UnknownType(u8),
    /// A known type with the wrong body length.
    Length {
        kind: u8,
        len: usize,
    },
    /// A HELLO_ACK device name that is not UTF-8.
    Name,
}

impl std::fmt::Display for ParseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParseError::Empty => f.write_str("empty payload"),
            ParseError::UnknownType(t) => write!(f, "unknown message type 0x{t:02x}"),
            ParseError::Length { kind, len } => {
                write!(f, "message 0x{kind:02x} with a {len}-byte payload")
            }
            ParseError::Name => f.write_str("device name is not UTF-8"),
        }
    }
}

impl std::error::Error for ParseError {}

fn u32_at(p: &[u8], i: usize) -> u32 {
    u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]])
}

fn u16_at(p: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([p[i], p[i + 1]])
}

fn exact(p: &[u8], len: usize) -> Result<(), ParseError> {
    if p.len() == len {
        Ok(())
    } else {
        Err(ParseError::Length {
            kind: p[0],
            len: p.len(),
        })
    }
}

impl HostMsg {
    /// Write the payload into `out`; returns its length.
    pub fn encode(&self, out: &mut [u8; MAX_PAYLOAD]) -> usize {
        match *self {
            HostMsg::Hello => {
                out[0] = HELLO;
                1
            }
            HostMsg::Start => {
                out[0] = START;
                1
            }
            HostMsg::Stop => {
                out[0] = STOP;
                1
            }
            HostMsg::Command { seq, dac } => {
                out[0] = COMMAND;
                out[1..5].copy_from_slice(&seq.to_le_bytes());
                out[5..7].copy_from_slice(&dac.to_le_bytes());
                7
            }
        }
    }

    pub fn parse(p: &[u8]) -> Result<Self, ParseError> {
        let kind = *p.first().ok_or(ParseError::Empty)?;
        match kind {
            HELLO => exact(p, 1).map(|_| HostMsg::Hello),
            START => exact(p, 1).map(|_| HostMsg::Start),
            STOP => exact(p, 1).map(|_| HostMsg::Stop),
            COMMAND => {
                exact(p, 7)?;
                Ok(HostMsg::Command {
                    seq: u32_at(p, 1),
                    dac: u16_at(p, 5),
                })
            }
            t => Err(ParseError::UnknownType(t)),
        }
    }
}

impl DeviceMsg<'_> {
    /// Write the payload into `out`; returns its length. A device name too long for
    /// the payload is cut at a character boundary.
    pub fn encode(&self, out: &mut [u8; MAX_PAYLOAD]) -> usize {
        match *self {
            DeviceMsg::HelloAck {
                protocol,
                rate_hz,
                adc_bits,
                dac_bits,
                name,
            } => {
                out[0] = HELLO_ACK;
                out[1] = protocol;
                out[2..6].copy_from_slice(&rate_hz.to_le_bytes());
                out[6] = adc_bits;
                out[7] = dac_bits;
                let mut n = name.len().min(MAX_PAYLOAD - 8);
                while !name.is_char_boundary(n) {
                    n -= 1;
                }
                out[8..8 + n].copy_from_slice(&name.as_bytes()[..n]);
                8 + n
            }
            DeviceMsg::StopAck => {
                out[0] = STOP_ACK;
                1
            }
            DeviceMsg::Sample {
                seq,
                adc,
                dac_applied,
                status,
            } => {
                out[0] = SAMPLE;
                out[1..5].copy_from_slice(&seq.to_le_bytes());
                out[5..9].copy_from_slice(&adc.to_le_bytes());
                out[9..11].copy_from_slice(&dac_applied.to_le_bytes());
                out[11] = status;
                12
            }
        }
    }
}

impl<'a> DeviceMsg<'a> {
    pub fn parse(p: &'a [u8]) -> Result<Self, ParseError> {
        let kind = *p.first().ok_or(ParseError::Empty)?;
        match kind {
            HELLO_ACK => {
                if p.len() < 8 {
                    return Err(ParseError::Length { kind, len: p.len() });
                }
                Ok(DeviceMsg::HelloAck {
                    protocol: p[1],
                    rate_hz: u32_at(p, 2),
                    adc_bits: p[6],
                    dac_bits: p[7],
                    name: std::str::from_utf8(&p[8..]).map_err(|_| ParseError::Name)?,
                })
            }
            STOP_ACK => exact(p, 1).map(|_| DeviceMsg::StopAck),
            SAMPLE => {
                exact(p, 12)?;
                Ok(DeviceMsg::Sample {
                    seq: u32_at(p, 1),
                    adc: u32_at(p, 5) as i32,
                    dac_applied: u16_at(p, 9),
                    status: p[11],
                })
            }
            t => Err(ParseError::UnknownType(t)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip() {
        let mut buf = [0u8; MAX_PAYLOAD];
        for m in [
            HostMsg::Hello,
            HostMsg::Start,
            HostMsg::Stop,
            HostMsg::Command {
                seq: 0xDEAD_BEEF,
                dac: 0xBEEF,
            },
        ] {
            let n = m.encode(&mut buf);
            assert_eq!(HostMsg::parse(&buf[..n]), Ok(m));
        }
        for m in [
            DeviceMsg::HelloAck {
                protocol: 1,
                rate_hz: 2000,
                adc_bits: 24,
                dac_bits: 16,
                name: "msm-daq émulateur",
            },
            DeviceMsg::StopAck,
            DeviceMsg::Sample {
                seq: 7,
                adc: -123_456,
                dac_applied: 65535,
                status: status::LATE | status::OVER_RANGE,
            },
        ] {
            let n = m.encode(&mut buf);
            assert_eq!(DeviceMsg::parse(&buf[..n]), Ok(m));
        }
    }

    #[test]
    fn wrong_lengths_and_types_are_refused() {
        assert_eq!(
            HostMsg::parse(&[COMMAND, 1, 2]),
            Err(ParseError::Length {
                kind: COMMAND,
                len: 3
            })
        );
        assert_eq!(
            DeviceMsg::parse(&[0x99]),
            Err(ParseError::UnknownType(0x99))
        );
        assert_eq!(HostMsg::parse(&[]), Err(ParseError::Empty));
    }
}
