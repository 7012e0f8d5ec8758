//! Sequential, chunk-at-a-time reading of an MCAP file (docs/mcap.md), finished or not.
//!
//! Records are read by their own framing (opcode, u64 length, body), so the scanner
//! always knows the byte offset it has reached and stops cleanly at the first record
//! that is cut or corrupt: a chunk is only handed out whole and with a valid CRC.
//! Memory is one chunk, whatever the file's size.

use super::{LogError, Result};
use mcap::records::{op, Record};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Opcode, length and the footer's body: the fixed tail before the end magic.
const FOOTER_RECORD_LEN: u64 = 1 + 8 + 20;
const MAGIC_LEN: u64 = 8;

/// What [`Scanner::next_unit`] found.
pub(crate) enum Step {
    /// A record outside chunks, or every record of one complete chunk, in order.
    Records,
    /// The data section ended: at the summary of a finished file, or at a record
    /// boundary at the end of an unfinished one.
    End,
    /// The file is cut or corrupt here; nothing after `offset` is used.
    Stop { offset: u64, what: String },
    /// A chunk at `offset` is framed correctly but does not decompress or fails its CRC;
    /// the scanner has moved past it.
    BadChunk { offset: u64, what: String },
}

pub(crate) struct Scanner {
    pub path: PathBuf,
    file: BufReader<File>,
    /// Offset of the next record.
    pub offset: u64,
    pub len: u64,
    body: Vec<u8>,
    /// The file ends with a valid footer and magic (it has its summary).
    pub complete: bool,
    /// Records of the last [`Step::Records`].
    pub records: Vec<Record<'static>>,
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
            body: Vec::new(),
            complete,
            records: Vec::new(),
            chunks: 0,
            good_until: MAGIC_LEN,
        };
        match s.next_unit()? {
            Step::Records if matches!(s.records.first(), Some(Record::Header(_))) => Ok(s),
            Step::Records => Err(LogError::NotMcap {
                path: path.to_path_buf(),
                reason: "its first record is not an MCAP header".into(),
            }),
            Step::End | Step::Stop { .. } | Step::BadChunk { .. } => Err(LogError::Truncated {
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
            body: Vec::new(),
            complete: false,
            records: Vec::new(),
            chunks: 0,
            good_until: offset.min(len),
        })
    }

    /// Read the next record (a chunk whole), leaving its records in `self.records`.
    pub fn next_unit(&mut self) -> Result<Step> {
        self.records.clear();
        let remaining = self.len - self.offset;
        if remaining == 0 {
            return Ok(Step::End);
        }
        if remaining < 9 {
            return Ok(Step::Stop {
                offset: self.offset,
                what: format!("a record's opcode and length are cut after {remaining} bytes"),
            });
        }
        let mut head = [0u8; 9];
        self.file
            .read_exact(&mut head)
            .map_err(|e| LogError::io(&self.path, e))?;
        let opcode = head[0];
        let rec_len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes"));
        if rec_len > remaining - 9 {
            return Ok(Step::Stop {
                offset: self.offset,
                what: format!(
                    "a {} record of {rec_len} bytes is cut after {} bytes",
                    op_name(opcode),
                    remaining - 9
                ),
            });
        }
        let start = self.offset;
        if opcode == 0 {
            return Ok(Step::Stop {
                offset: start,
                what: "zero bytes where a record should start (opcode 0x00)".into(),
            });
        }
        if opcode == op::DATA_END {
            // The summary and footer follow; a finished file ends here for us.
            self.offset = self.len;
            if self.complete {
                self.good_until = self.len;
                return Ok(Step::End);
            }
            return Ok(Step::Stop {
                offset: start,
                what: "the summary after the data section is cut".into(),
            });
        }
        self.body.resize(rec_len as usize, 0);
        self.file
            .read_exact(&mut self.body)
            .map_err(|e| LogError::io(&self.path, e))?;
        self.offset += 9 + rec_len;
        let rec = match mcap::parse_record(opcode, &self.body) {
            Ok(r) => r,
            Err(e) => {
                return Ok(Step::Stop {
                    offset: start,
                    what: format!("its {} record does not parse: {e}", op_name(opcode)),
                })
            }
        };
        match rec {
            Record::Chunk { header, data } => {
                let reader = match mcap::read::ChunkReader::new(header, &data) {
                    Ok(r) => r,
                    Err(e) => {
                        return Ok(Step::BadChunk {
                            offset: start,
                            what: format!("a chunk cannot be read: {e}"),
                        })
                    }
                };
                let mut out = std::mem::take(&mut self.records);
                for r in reader {
                    match r {
                        Ok(r) => out.push(r.into_owned()),
                        Err(e) => {
                            out.clear();
                            self.records = out;
                            return Ok(Step::BadChunk {
                                offset: start,
                                what: format!("a chunk is corrupt: {e}"),
                            });
                        }
                    }
                }
                self.records = out;
                self.chunks += 1;
            }
            Record::Footer(_) => {
                self.offset = self.len;
                self.good_until = self.len;
                return Ok(Step::End);
            }
            other => self.records.push(other.into_owned()),
        }
        self.good_until = self.offset;
        Ok(Step::Records)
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
