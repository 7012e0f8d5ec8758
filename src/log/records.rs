//! Sequential, chunk-at-a-time reading of an MCAP file (docs/mcap.md), finished or not.
//!
//! Records are read by their own framing (opcode, u64 length, body), so the scanner
//! always knows the byte offset it has reached and stops cleanly at the first record
//! that is cut or corrupt: a chunk is only handed out whole, with a valid CRC and every
//! inner record framed within it.
//!
//! A log from elsewhere is untrusted input: every length is bounded by what contains it
//! (an inner record by its chunk's data, a chunk's uncompressed size by
//! [`MAX_CHUNK_BYTES`], a record by the file and by [`MAX_RECORD_BYTES`]), nothing is
//! allocated before its length has been checked, and records msmd does not use
//! (attachments, indexes, statistics, unknown opcodes) are skipped without being read.
//! Memory is one chunk (compressed and uncompressed) whatever the file's size; the
//! parallel decoder ([`Pipeline`]) holds at most [`PIPELINE_BUDGET`] bytes of chunks.

use super::{LogError, Result};
use mcap::records::op;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::{Arc, Condvar, Mutex};

/// Opcode, length and the footer's body: the fixed tail before the end magic.
const FOOTER_RECORD_LEN: u64 = 1 + 8 + 20;
const MAGIC_LEN: u64 = 8;

/// The largest chunk this reader accepts, compressed or uncompressed, bytes. msmd's
/// writer closes chunks at about 0.8 MB; other MCAP writers default to a few MB.
pub(crate) const MAX_CHUNK_BYTES: u64 = 64 << 20;
/// The largest record outside a chunk that is read into memory (header, schema,
/// channel, metadata, message), bytes.
pub(crate) const MAX_RECORD_BYTES: u64 = 64 << 20;
/// The most bytes of chunks (compressed plus uncompressed) the parallel decoder keeps
/// in flight; with the one chunk the scanner is reading, memory stays under 512 MiB
/// even for a file of maximal chunks.
pub(crate) const PIPELINE_BUDGET: u64 = 256 << 20;
/// The longest compression name of a chunk header ("zstd", "lz4", "").
const MAX_COMPRESSION_NAME: u32 = 64;
/// Fixed part of a message record's body: channel id, sequence, log and publish time.
pub(crate) const MESSAGE_HEAD: usize = 2 + 4 + 8 + 8;

/// A chunk's compression, as far as this build can decompress it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Compression {
    None,
    Zstd,
}

/// A chunk read from the file, not yet decompressed.
#[derive(Debug)]
pub(crate) struct RawChunk {
    /// File offset of the chunk record.
    pub offset: u64,
    /// File offset of its compressed data.
    data_offset: u64,
    uncompressed_size: u64,
    uncompressed_crc: u32,
    compression: Compression,
    data: Vec<u8>,
}

/// What [`Scanner::next_raw`] found.
#[derive(Debug)]
pub(crate) enum Raw {
    /// A record outside chunks that msmd reads (its body).
    Record {
        offset: u64,
        opcode: u8,
        body: Vec<u8>,
    },
    /// A chunk, framed correctly, to decompress.
    Chunk(RawChunk),
    /// A chunk at `offset` is framed correctly but unusable (its lengths, its
    /// compression); the scanner has moved past it.
    BadChunk { offset: u64, what: String },
    /// The data section ended: at the summary of a finished file, or at a record
    /// boundary at the end of an unfinished one.
    End,
    /// The file is cut or corrupt here; nothing after `offset` is used.
    Stop { offset: u64, what: String },
}

/// A unit of the file ready to use: one record, or every record of one chunk.
#[derive(Debug)]
pub(crate) enum Unit {
    Record {
        offset: u64,
        opcode: u8,
        body: Vec<u8>,
    },
    /// The records of a complete chunk, decompressed, CRC-checked and framed.
    Chunk {
        offset: u64,
        data: Vec<u8>,
    },
    BadChunk {
        offset: u64,
        what: String,
    },
    End,
    Stop {
        offset: u64,
        what: String,
    },
}

impl Unit {
    /// The (opcode, body) of the unit's records, in file order.
    pub fn records(&self) -> Inner<'_> {
        self.records_from(0)
    }

    /// The records from position `pos` (an [`Inner::pos`] of this unit) on.
    pub fn records_from(&self, pos: usize) -> Inner<'_> {
        match self {
            Unit::Record { opcode, body, .. } => Inner {
                data: body,
                at: pos,
                single: Some(*opcode),
            },
            Unit::Chunk { data, .. } => Inner {
                data,
                at: pos,
                single: None,
            },
            _ => Inner::empty(),
        }
    }
}

/// Iterator over the records of a [`Unit`]; its framing was checked when it was built.
pub(crate) struct Inner<'a> {
    data: &'a [u8],
    at: usize,
    /// A unit of one record outside chunks: its opcode (and `data` is its body).
    single: Option<u8>,
}

impl<'a> Inner<'a> {
    pub fn empty() -> Inner<'static> {
        Inner {
            data: &[],
            at: 0,
            single: None,
        }
    }

    /// Where the next record starts, for [`Unit::records_from`].
    pub fn pos(&self) -> usize {
        self.at
    }
}

impl<'a> Iterator for Inner<'a> {
    type Item = (u8, &'a [u8]);

    #[inline]
    fn next(&mut self) -> Option<(u8, &'a [u8])> {
        if let Some(opcode) = self.single {
            if self.at > 0 {
                return None;
            }
            self.at = 1;
            return Some((opcode, self.data));
        }
        let rest = &self.data[self.at..];
        if rest.len() < 9 {
            return None;
        }
        let opcode = rest[0];
        let len = u64::from_le_bytes(rest[1..9].try_into().expect("8 bytes")) as usize;
        let body = &rest[9..9 + len];
        self.at += 9 + len;
        Some((opcode, body))
    }
}

/// A message record's channel id, log time and payload (`body` at least [`MESSAGE_HEAD`]
/// bytes, as every message of a [`Unit`] is).
#[inline]
pub(crate) fn message(body: &[u8]) -> (u16, u64, &[u8]) {
    let channel = u16::from_le_bytes([body[0], body[1]]);
    let log_time = u64::from_le_bytes(body[6..14].try_into().expect("8 bytes"));
    (channel, log_time, &body[MESSAGE_HEAD..])
}

/// Why a record body read as a whole is unusable.
#[derive(Debug, thiserror::Error)]
pub(crate) enum RecordError {
    #[error("a message record of {len} bytes is shorter than its {MESSAGE_HEAD}-byte header")]
    ShortMessage { len: usize },
    /// A header, schema, channel or metadata record (`kind`, its [`op_name`]) that the
    /// mcap crate cannot parse.
    #[error("its {kind} record does not parse: {cause}")]
    Parse {
        kind: &'static str,
        cause: mcap::McapError,
    },
}

/// Check a record body that is read as a whole (outside or inside a chunk).
fn check_record(opcode: u8, body: &[u8]) -> std::result::Result<(), RecordError> {
    match opcode {
        op::MESSAGE if body.len() < MESSAGE_HEAD => {
            Err(RecordError::ShortMessage { len: body.len() })
        }
        op::MESSAGE => Ok(()),
        op::HEADER | op::SCHEMA | op::CHANNEL | op::METADATA => mcap::parse_record(opcode, body)
            .map(|_| ())
            .map_err(|cause| RecordError::Parse {
                kind: op_name(opcode),
                cause,
            }),
        _ => Ok(()),
    }
}

/// Why a chunk is unusable; inner records are named by their uncompressed offset in the
/// chunk (and the file offset of the chunk's data).
#[derive(Debug, thiserror::Error)]
pub(crate) enum ChunkError {
    #[error("an uncompressed chunk holds {holds} bytes of records but declares {declared}")]
    UncompressedSize { holds: usize, declared: usize },
    #[error("zstd cannot start: {0}")]
    ZstdStart(std::io::Error),
    #[error("its zstd data does not decompress to its declared {declared} bytes: {cause}")]
    Decompress {
        declared: usize,
        cause: std::io::Error,
    },
    #[error("its zstd data decompresses to {got} bytes, not its declared {declared}")]
    DecompressedSize { got: usize, declared: usize },
    #[error("a chunk is corrupt: its CRC is {crc:#010x}, not the {declared:#010x} it declares")]
    Crc { crc: u32, declared: u32 },
    /// Fewer than the 9 bytes of an opcode and a length are left at uncompressed offset
    /// `at`.
    #[error(
        "a record's opcode and length are cut after {left} bytes at the end of the chunk's \
         records (uncompressed offset {at})"
    )]
    RecordHeaderCut { left: usize, at: usize },
    #[error(
        "a {kind} record inside the chunk (uncompressed offset {at}, the chunk's data starts \
         at byte {data_offset}) declares {len} bytes, more than the {left} bytes left in the \
         chunk"
    )]
    RecordTooLong {
        kind: &'static str,
        at: usize,
        data_offset: u64,
        len: u64,
        left: usize,
    },
    /// A chunk, header, footer, data end or zero opcode among the chunk's records.
    #[error(
        "a {kind} record (opcode {opcode:#04x}) inside the chunk at uncompressed offset {at}, \
         where only schemas, channels and messages belong"
    )]
    Misplaced {
        kind: &'static str,
        opcode: u8,
        at: usize,
    },
    /// An inner record at uncompressed offset `at` is unusable; `byte` is the chunk's
    /// data offset plus `at`.
    #[error(
        "{record} (inside the chunk, uncompressed offset {at}; compressed data from byte \
         {byte})"
    )]
    Record {
        record: RecordError,
        at: usize,
        byte: u64,
    },
}

/// Decompress and check a chunk into `out` (cleared first; its capacity is reused).
/// On error `out` is left empty and the error says what is wrong, with the file
/// offset of an inner record where there is one.
pub(crate) fn decode_chunk(
    raw: &mut RawChunk,
    out: &mut Vec<u8>,
    zstd: &mut Option<zstd::bulk::Decompressor<'static>>,
) -> std::result::Result<(), ChunkError> {
    out.clear();
    let size = raw.uncompressed_size as usize;
    match raw.compression {
        Compression::None => {
            if raw.data.len() != size {
                return Err(ChunkError::UncompressedSize {
                    holds: raw.data.len(),
                    declared: size,
                });
            }
            std::mem::swap(out, &mut raw.data);
        }
        Compression::Zstd => {
            if out.capacity() < size {
                out.reserve_exact(size);
            }
            let d = match zstd {
                Some(d) => d,
                None => {
                    zstd.insert(zstd::bulk::Decompressor::new().map_err(ChunkError::ZstdStart)?)
                }
            };
            let n = d
                .decompress_to_buffer(&raw.data[..], &mut BoundedBuf { v: out, cap: size })
                .map_err(|cause| ChunkError::Decompress {
                    declared: size,
                    cause,
                })?;
            if n != size {
                out.clear();
                return Err(ChunkError::DecompressedSize {
                    got: n,
                    declared: size,
                });
            }
        }
    }
    if raw.uncompressed_crc != 0 {
        let crc = crc32fast::hash(out);
        if crc != raw.uncompressed_crc {
            out.clear();
            return Err(ChunkError::Crc {
                crc,
                declared: raw.uncompressed_crc,
            });
        }
    }
    // Every inner record must lie within the chunk: Inner relies on it.
    let mut at = 0usize;
    while at < out.len() {
        let where_ = raw.data_offset + at as u64;
        let left = out.len() - at;
        if left < 9 {
            out.clear();
            return Err(ChunkError::RecordHeaderCut { left, at });
        }
        let opcode = out[at];
        let len = u64::from_le_bytes(out[at + 1..at + 9].try_into().expect("8 bytes"));
        if len > (left - 9) as u64 {
            out.clear();
            return Err(ChunkError::RecordTooLong {
                kind: op_name(opcode),
                at,
                data_offset: raw.data_offset,
                len,
                left: left - 9,
            });
        }
        match opcode {
            op::CHUNK | op::HEADER | op::FOOTER | op::DATA_END | 0 => {
                out.clear();
                return Err(ChunkError::Misplaced {
                    kind: op_name(opcode),
                    opcode,
                    at,
                });
            }
            _ => {}
        }
        let body = &out[at + 9..at + 9 + len as usize];
        if let Err(record) = check_record(opcode, body) {
            out.clear();
            return Err(ChunkError::Record {
                record,
                at,
                byte: where_,
            });
        }
        at += 9 + len as usize;
    }
    Ok(())
}

/// A `Vec` that zstd may fill up to `cap` bytes and no further.
struct BoundedBuf<'a> {
    v: &'a mut Vec<u8>,
    cap: usize,
}

// SAFETY: as zstd's own impl for Vec<u8>: the spare capacity is exposed (up to `cap`,
// which `decode_chunk` reserved) and the length is set to what zstd reports written.
unsafe impl zstd::zstd_safe::WriteBuf for BoundedBuf<'_> {
    fn as_slice(&self) -> &[u8] {
        self.v.as_slice()
    }
    fn capacity(&self) -> usize {
        self.cap.min(self.v.capacity())
    }
    fn as_mut_ptr(&mut self) -> *mut u8 {
        self.v.as_mut_ptr()
    }
    unsafe fn filled_until(&mut self, n: usize) {
        self.v.set_len(n);
    }
}

pub(crate) struct Scanner {
    pub path: PathBuf,
    file: BufReader<File>,
    /// Offset of the next record.
    pub offset: u64,
    pub len: u64,
    /// The file ends with a valid footer and magic (it has its summary).
    pub complete: bool,
    /// Chunks handed out so far.
    pub chunks: u64,
    /// End offset of the last complete record handed out.
    pub good_until: u64,
}

pub(crate) fn op_name(opcode: u8) -> &'static str {
    match opcode {
        op::HEADER => "header",
        op::FOOTER => "footer",
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::MESSAGE => "message",
        op::CHUNK => "chunk",
        op::MESSAGE_INDEX => "message index",
        op::CHUNK_INDEX => "chunk index",
        op::ATTACHMENT => "attachment",
        op::ATTACHMENT_INDEX => "attachment index",
        op::STATISTICS => "statistics",
        op::METADATA => "metadata",
        op::METADATA_INDEX => "metadata index",
        op::SUMMARY_OFFSET => "summary offset",
        op::DATA_END => "data end",
        _ => "unknown",
    }
}

fn mib(bytes: u64) -> u64 {
    bytes >> 20
}

impl Scanner {
    /// Open `path`, check the magic and read the header record.
    pub fn open(path: &Path) -> Result<Scanner> {
        let f = File::open(path).map_err(|e| LogError::io(path, e))?;
        let len = f.metadata().map_err(|e| LogError::io(path, e))?.len();
        if len == 0 {
            return Err(LogError::Empty {
                path: path.to_path_buf(),
            });
        }
        let mut file = BufReader::with_capacity(1 << 16, f);
        let mut magic = [0u8; 8];
        let n = read_up_to(&mut file, &mut magic).map_err(|e| LogError::io(path, e))?;
        if magic[..n] != mcap::MAGIC[..n] {
            return Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: "it does not start with the MCAP magic bytes".into(),
            });
        }
        if n < 8 {
            return Err(LogError::Truncated {
                path: path.to_path_buf(),
                offset: len,
                what: "inside the MCAP magic, before the header".into(),
                recoverable: false,
            });
        }
        let complete = has_footer(file.get_mut(), len).map_err(|e| LogError::io(path, e))?;
        file.seek(SeekFrom::Start(MAGIC_LEN))
            .map_err(|e| LogError::io(path, e))?;
        let mut s = Scanner {
            path: path.to_path_buf(),
            file,
            offset: MAGIC_LEN,
            len,
            complete,
            chunks: 0,
            good_until: MAGIC_LEN,
        };
        match s.next_raw()? {
            Raw::Record {
                opcode: op::HEADER, ..
            } => Ok(s),
            Raw::Record { .. } | Raw::Chunk(_) | Raw::BadChunk { .. } => Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: "its first record is not an MCAP header".into(),
            }),
            Raw::Stop { offset, what } if offset == MAGIC_LEN && what.contains("declares") => {
                Err(LogError::Corrupt {
                    path: path.to_path_buf(),
                    offset,
                    reason: what,
                })
            }
            Raw::End | Raw::Stop { .. } => Err(LogError::Truncated {
                path: path.to_path_buf(),
                offset: len,
                what: "inside the MCAP header record".into(),
                recoverable: false,
            }),
        }
    }

    /// Continue reading a file at `offset`, a record boundary found earlier (no checks of
    /// the magic or header).
    pub fn resume_at(path: &Path, offset: u64) -> Result<Scanner> {
        let f = File::open(path).map_err(|e| LogError::io(path, e))?;
        let len = f.metadata().map_err(|e| LogError::io(path, e))?.len();
        let mut file = BufReader::with_capacity(1 << 16, f);
        file.seek(SeekFrom::Start(offset.min(len)))
            .map_err(|e| LogError::io(path, e))?;
        Ok(Scanner {
            path: path.to_path_buf(),
            file,
            offset: offset.min(len),
            len,
            complete: false,
            chunks: 0,
            good_until: offset.min(len),
        })
    }

    /// Messages on `channel` in the complete chunks (and outside chunks) from here to
    /// the end of what is readable; corrupt chunks count none.
    pub fn count_messages(mut self, channel: u16) -> u64 {
        let mut zstd = None;
        let mut n = 0;
        loop {
            match self.next_raw().map(|r| finish_raw(r, &mut zstd)) {
                Ok(u @ (Unit::Record { .. } | Unit::Chunk { .. })) => {
                    n += u
                        .records()
                        .filter(|&(opcode, body)| {
                            opcode == op::MESSAGE && message(body).0 == channel
                        })
                        .count() as u64;
                }
                Ok(Unit::BadChunk { .. }) => {}
                Ok(Unit::End | Unit::Stop { .. }) | Err(_) => return n,
            }
        }
    }

    fn io(&self, e: std::io::Error) -> LogError {
        LogError::io(&self.path, e)
    }

    fn skip(&mut self, n: u64) -> Result<()> {
        self.file
            .seek_relative(n as i64)
            .map_err(|e| LogError::io(&self.path, e))
    }

    /// Read the next record: a record msmd uses whole, a chunk still compressed; records
    /// msmd does not use are skipped.
    pub fn next_raw(&mut self) -> Result<Raw> {
        loop {
            let remaining = self.len - self.offset;
            if remaining == 0 {
                return Ok(Raw::End);
            }
            if remaining < 9 {
                return Ok(Raw::Stop {
                    offset: self.offset,
                    what: format!("a record's opcode and length are cut after {remaining} bytes"),
                });
            }
            let mut head = [0u8; 9];
            self.file.read_exact(&mut head).map_err(|e| self.io(e))?;
            let opcode = head[0];
            let rec_len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
            let start = self.offset;
            if opcode == 0 {
                return Ok(Raw::Stop {
                    offset: start,
                    what: "zero bytes where a record should start (opcode 0x00)".into(),
                });
            }
            if rec_len > remaining - 9 {
                return Ok(Raw::Stop {
                    offset: start,
                    what: format!(
                        "a {} record of {rec_len} bytes is cut after {} bytes",
                        op_name(opcode),
                        remaining - 9
                    ),
                });
            }
            match opcode {
                op::DATA_END => {
                    // The summary and footer follow; a finished file ends here for us.
                    self.offset = self.len;
                    if self.complete {
                        self.good_until = self.len;
                        return Ok(Raw::End);
                    }
                    return Ok(Raw::Stop {
                        offset: start,
                        what: "the summary after the data section is cut".into(),
                    });
                }
                op::FOOTER => {
                    self.offset = self.len;
                    self.good_until = self.len;
                    return Ok(Raw::End);
                }
                op::CHUNK => return self.chunk(start, rec_len),
                op::HEADER | op::SCHEMA | op::CHANNEL | op::METADATA | op::MESSAGE => {
                    if rec_len > MAX_RECORD_BYTES {
                        return Ok(Raw::Stop {
                            offset: start,
                            what: format!(
                                "a {} record declares {rec_len} bytes, more than the {} MiB \
                                 this reader accepts for one record",
                                op_name(opcode),
                                mib(MAX_RECORD_BYTES)
                            ),
                        });
                    }
                    let mut body = vec![0u8; rec_len as usize];
                    self.file.read_exact(&mut body).map_err(|e| self.io(e))?;
                    self.offset += 9 + rec_len;
                    if let Err(e) = check_record(opcode, &body) {
                        return Ok(Raw::Stop {
                            offset: start,
                            what: e.to_string(),
                        });
                    }
                    self.good_until = self.offset;
                    return Ok(Raw::Record {
                        offset: start,
                        opcode,
                        body,
                    });
                }
                _ => {
                    // Indexes, attachments, statistics, unknown records: not needed.
                    self.skip(rec_len)?;
                    self.offset += 9 + rec_len;
                    self.good_until = self.offset;
                }
            }
        }
    }

    /// A chunk record of `rec_len` bytes at `start`, its opcode and length read.
    fn chunk(&mut self, start: u64, rec_len: u64) -> Result<Raw> {
        // message_start_time, message_end_time, uncompressed_size, uncompressed_crc,
        // compression name length.
        const FIXED: u64 = 8 + 8 + 8 + 4 + 4;
        let end = start + 9 + rec_len;
        let stop = |what: String| {
            Ok(Raw::Stop {
                offset: start,
                what,
            })
        };
        if rec_len < FIXED + 8 {
            return stop(format!(
                "a chunk record of {rec_len} bytes is shorter than a chunk header"
            ));
        }
        let mut fixed = [0u8; FIXED as usize];
        self.file.read_exact(&mut fixed).map_err(|e| self.io(e))?;
        let uncompressed_size = u64::from_le_bytes(fixed[16..24].try_into().expect("8 bytes"));
        let uncompressed_crc = u32::from_le_bytes(fixed[24..28].try_into().expect("4 bytes"));
        let name_len = u32::from_le_bytes(fixed[28..32].try_into().expect("4 bytes"));
        if name_len > MAX_COMPRESSION_NAME || u64::from(name_len) > rec_len - FIXED - 8 {
            return stop(format!(
                "a chunk header's compression name declares {name_len} bytes (at byte {})",
                start + 9 + 28
            ));
        }
        let mut name = vec![0u8; name_len as usize];
        self.file.read_exact(&mut name).map_err(|e| self.io(e))?;
        let mut records_len = [0u8; 8];
        self.file
            .read_exact(&mut records_len)
            .map_err(|e| self.io(e))?;
        let records_len = u64::from_le_bytes(records_len);
        let header_len = FIXED + u64::from(name_len) + 8;
        let data_offset = start + 9 + header_len;
        if records_len > rec_len - header_len {
            return stop(format!(
                "a chunk's records declare {records_len} bytes (at byte {}), more than the {} \
                 bytes of its record",
                data_offset - 8,
                rec_len - header_len
            ));
        }
        // From here the chunk's framing is sound: a bad one is skipped, not a stop.
        let skip_rest = |s: &mut Scanner, what: String| -> Result<Raw> {
            let at = data_offset;
            s.skip(end - at)?;
            s.offset = end;
            s.good_until = end;
            Ok(Raw::BadChunk {
                offset: start,
                what: format!("{what} (chunk record at byte {start})"),
            })
        };
        let compression = match &name[..] {
            b"" => Compression::None,
            b"zstd" => Compression::Zstd,
            other => {
                let what = format!(
                    "a chunk is compressed with {:?}, which this build cannot read (zstd or none)",
                    String::from_utf8_lossy(other)
                );
                return skip_rest(self, what);
            }
        };
        if uncompressed_size > MAX_CHUNK_BYTES {
            let what = format!(
                "a chunk declares {uncompressed_size} bytes uncompressed (at byte {}), more \
                 than the {} MiB this reader accepts",
                start + 9 + 16,
                mib(MAX_CHUNK_BYTES)
            );
            return skip_rest(self, what);
        }
        if records_len > MAX_CHUNK_BYTES {
            let what = format!(
                "a chunk's compressed records declare {records_len} bytes (at byte {}), more \
                 than the {} MiB this reader accepts",
                data_offset - 8,
                mib(MAX_CHUNK_BYTES)
            );
            return skip_rest(self, what);
        }
        let mut data = vec![0u8; records_len as usize];
        self.file.read_exact(&mut data).map_err(|e| self.io(e))?;
        self.skip(end - data_offset - records_len)?;
        self.offset = end;
        self.good_until = end;
        Ok(Raw::Chunk(RawChunk {
            offset: start,
            data_offset,
            uncompressed_size,
            uncompressed_crc,
            compression,
            data,
        }))
    }
}

/// Turn a [`Raw`] into a [`Unit`], decompressing a chunk.
pub(crate) fn finish_raw(raw: Raw, zstd: &mut Option<zstd::bulk::Decompressor<'static>>) -> Unit {
    match raw {
        Raw::Record {
            offset,
            opcode,
            body,
        } => Unit::Record {
            offset,
            opcode,
            body,
        },
        Raw::Chunk(mut c) => {
            let mut data = Vec::new();
            match decode_chunk(&mut c, &mut data, zstd) {
                Ok(()) => Unit::Chunk {
                    offset: c.offset,
                    data,
                },
                Err(e) => Unit::BadChunk {
                    offset: c.offset,
                    what: e.to_string(),
                },
            }
        }
        Raw::BadChunk { offset, what } => Unit::BadChunk { offset, what },
        Raw::End => Unit::End,
        Raw::Stop { offset, what } => Unit::Stop { offset, what },
    }
}

/// Bytes of chunks in flight in a [`Pipeline`].
struct Budget {
    used: Mutex<u64>,
    freed: Condvar,
}

impl Budget {
    fn acquire(&self, n: u64) {
        let n = n.min(PIPELINE_BUDGET);
        let mut used = self.used.lock().unwrap_or_else(|e| e.into_inner());
        while *used + n > PIPELINE_BUDGET && *used > 0 {
            used = self.freed.wait(used).unwrap_or_else(|e| e.into_inner());
        }
        *used += n;
    }

    fn release(&self, n: u64) {
        let n = n.min(PIPELINE_BUDGET);
        let mut used = self.used.lock().unwrap_or_else(|e| e.into_inner());
        *used = used.saturating_sub(n);
        self.freed.notify_all();
    }
}

/// A unit and the budget it holds until it is dropped.
pub(crate) struct Held {
    pub unit: Unit,
    /// (chunks read so far, end of the last complete record) after this unit.
    pub chunks: u64,
    pub good_until: u64,
    bytes: u64,
    budget: Option<Arc<Budget>>,
}

impl Held {
    /// A unit outside any [`Pipeline`] budget.
    pub fn plain(unit: Unit, chunks: u64, good_until: u64) -> Held {
        Held {
            unit,
            chunks,
            good_until,
            bytes: 0,
            budget: None,
        }
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        if let Some(b) = &self.budget {
            b.release(self.bytes);
        }
    }
}

enum Slot {
    Ready(Held),
    Pending(Receiver<Held>),
    Failed(LogError),
}

/// Decodes the units of a scanner on `workers` threads (chunks decompressed in parallel)
/// and hands them out in file order. The scanner runs on a thread of its own.
pub(crate) struct Pipeline {
    order: Receiver<Slot>,
    ended: bool,
}

/// Decoder threads for a file: the machine's cores, at most 4 (decoding is memory-bound
/// past that).
pub(crate) fn default_workers() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, 4)
}

impl Pipeline {
    pub fn new(mut sc: Scanner, workers: usize) -> Pipeline {
        let workers = workers.max(1);
        let budget = Arc::new(Budget {
            used: Mutex::new(0),
            freed: Condvar::new(),
        });
        let (order_tx, order) = sync_channel::<Slot>(2 * workers + 2);
        type Job = (RawChunk, u64, u64, SyncSender<Held>);
        let (job_tx, job_rx) = sync_channel::<Job>(workers);
        let job_rx = Arc::new(Mutex::new(job_rx));
        for _ in 0..workers {
            let rx = Arc::clone(&job_rx);
            let budget = Arc::clone(&budget);
            std::thread::spawn(move || {
                let mut zstd = None;
                loop {
                    let job = rx.lock().unwrap_or_else(|e| e.into_inner()).recv();
                    let Ok((raw, chunks, good_until, done)) = job else {
                        return;
                    };
                    let bytes = raw.data.len() as u64 + raw.uncompressed_size;
                    let unit = finish_raw(Raw::Chunk(raw), &mut zstd);
                    let held = Held {
                        unit,
                        chunks,
                        good_until,
                        bytes,
                        budget: Some(Arc::clone(&budget)),
                    };
                    if done.send(held).is_err() {
                        // The reader went away; the Held's drop gave its bytes back.
                    }
                }
            });
        }
        std::thread::spawn(move || loop {
            let raw = match sc.next_raw() {
                Ok(r) => r,
                Err(e) => {
                    let _ = order_tx.send(Slot::Failed(e));
                    return;
                }
            };
            let last = matches!(raw, Raw::End | Raw::Stop { .. });
            let slot = match raw {
                Raw::Chunk(c) => {
                    sc.chunks += 1;
                    let bytes = c.data.len() as u64 + c.uncompressed_size;
                    budget.acquire(bytes);
                    let (tx, rx) = sync_channel(1);
                    if job_tx.send((c, sc.chunks, sc.good_until, tx)).is_err() {
                        budget.release(bytes);
                        return;
                    }
                    Slot::Pending(rx)
                }
                other => {
                    let bytes = match &other {
                        Raw::Record { body, .. } => body.len() as u64,
                        _ => 0,
                    };
                    budget.acquire(bytes);
                    Slot::Ready(Held {
                        unit: finish_raw(other, &mut None),
                        chunks: sc.chunks,
                        good_until: sc.good_until,
                        bytes,
                        budget: Some(Arc::clone(&budget)),
                    })
                }
            };
            if order_tx.send(slot).is_err() || last {
                return;
            }
        });
        Pipeline {
            order,
            ended: false,
        }
    }

    /// The next unit in file order; `Unit::End` or `Unit::Stop` last.
    pub fn next(&mut self) -> Result<Held> {
        if self.ended {
            return Ok(Held::plain(Unit::End, 0, 0));
        }
        let held = match self.order.recv() {
            Ok(Slot::Ready(h)) => h,
            Ok(Slot::Pending(rx)) => rx.recv().expect("a decoder thread hands back every job"),
            Ok(Slot::Failed(e)) => {
                self.ended = true;
                return Err(e);
            }
            Err(_) => panic!("the scanner thread ended without a last unit"),
        };
        if matches!(held.unit, Unit::End | Unit::Stop { .. }) {
            self.ended = true;
        }
        Ok(held)
    }
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// Whether the file ends with a footer record and the end magic.
fn has_footer(f: &mut File, len: u64) -> std::io::Result<bool> {
    if len < MAGIC_LEN * 2 + FOOTER_RECORD_LEN {
        return Ok(false);
    }
    f.seek(SeekFrom::Start(len - MAGIC_LEN - FOOTER_RECORD_LEN))?;
    let mut tail = [0u8; (MAGIC_LEN + FOOTER_RECORD_LEN) as usize];
    f.read_exact(&mut tail)?;
    Ok(tail[0] == op::FOOTER
        && tail[1..9] == 20u64.to_le_bytes()
        && tail[FOOTER_RECORD_LEN as usize..] == *mcap::MAGIC)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A record: opcode, length, body.
    fn rec(opcode: u8, body: &[u8]) -> Vec<u8> {
        let mut v = vec![opcode];
        v.extend_from_slice(&(body.len() as u64).to_le_bytes());
        v.extend_from_slice(body);
        v
    }

    fn chunk(compression: Compression, data: Vec<u8>, size: usize, crc: u32) -> RawChunk {
        RawChunk {
            offset: 100,
            data_offset: 180,
            uncompressed_size: size as u64,
            uncompressed_crc: crc,
            compression,
            data,
        }
    }

    /// Why `decode_chunk` refuses the chunk of these records (uncompressed, no CRC).
    fn refusal(records: Vec<u8>) -> String {
        let size = records.len();
        refusal_of(chunk(Compression::None, records, size, 0))
    }

    fn refusal_of(mut raw: RawChunk) -> String {
        let mut out = vec![1, 2, 3];
        let e = decode_chunk(&mut raw, &mut out, &mut None).unwrap_err();
        assert!(out.is_empty(), "{e}");
        e.to_string()
    }

    /// The refusals word for word, as `log info` and `log recover` show them.
    #[test]
    fn chunk_refusals_read_as_before() {
        let message = rec(op::MESSAGE, &[0; MESSAGE_HEAD]);
        let mut raw = chunk(Compression::None, message.clone(), message.len(), 0);
        let mut out = Vec::new();
        decode_chunk(&mut raw, &mut out, &mut None).unwrap();
        assert_eq!(out, message);

        assert_eq!(
            refusal_of(chunk(Compression::None, vec![0; 5], 6, 0)),
            "an uncompressed chunk holds 5 bytes of records but declares 6"
        );
        let crc = crc32fast::hash(&message);
        assert_eq!(
            refusal_of(chunk(
                Compression::None,
                message.clone(),
                message.len(),
                crc ^ 1
            )),
            format!(
                "a chunk is corrupt: its CRC is {crc:#010x}, not the {:#010x} it declares",
                crc ^ 1
            )
        );
        assert_eq!(
            refusal(vec![op::MESSAGE, 1, 2, 3]),
            "a record's opcode and length are cut after 4 bytes at the end of the chunk's \
             records (uncompressed offset 0)"
        );
        let mut long = rec(op::MESSAGE, &[0; 3]);
        long[1..9].copy_from_slice(&100u64.to_le_bytes());
        assert_eq!(
            refusal(long),
            "a message record inside the chunk (uncompressed offset 0, the chunk's data starts \
             at byte 180) declares 100 bytes, more than the 3 bytes left in the chunk"
        );
        assert_eq!(
            refusal([message.clone(), rec(op::FOOTER, &[])].concat()),
            "a footer record (opcode 0x02) inside the chunk at uncompressed offset 31, where \
             only schemas, channels and messages belong"
        );
        assert_eq!(
            refusal([message.clone(), rec(op::MESSAGE, &[0; 5])].concat()),
            "a message record of 5 bytes is shorter than its 22-byte header (inside the chunk, \
             uncompressed offset 31; compressed data from byte 211)"
        );
        let e = refusal(rec(op::SCHEMA, &[1]));
        assert!(e.starts_with("its schema record does not parse: "), "{e}");
        assert!(
            e.ends_with(
                " (inside the chunk, uncompressed offset 0; compressed data from byte 180)"
            ),
            "{e}"
        );
    }

    #[test]
    fn zstd_refusals_read_as_before() {
        let e = refusal_of(chunk(Compression::Zstd, vec![1, 2, 3], 10, 0));
        assert!(
            e.starts_with("its zstd data does not decompress to its declared 10 bytes: "),
            "{e}"
        );
        let five = zstd::bulk::compress(&[7u8; 5], 0).unwrap();
        assert_eq!(
            refusal_of(chunk(Compression::Zstd, five, 10, 0)),
            "its zstd data decompresses to 5 bytes, not its declared 10"
        );
    }
}
