//! `msmctl log recover` (docs/cli.md, docs/mcap.md): copy every complete chunk of an unfinished log
//! into a new, complete MCAP with summary. The input is only read.

use super::info::{SampleTotals, TOTALS_METADATA_NAME};
use super::reader::{Cut, Kind, LogReader};
use super::records;
use super::writer::{create_new, write_options, CHUNK_SIZE};
use super::{LogError, Result};
use mcap::records::{MessageHeader, Record};
use std::collections::HashMap;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

/// What [`recover`] copied.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecoverReport {
    pub input: PathBuf,
    pub output: PathBuf,
    /// The input already had its summary.
    pub input_complete: bool,
    pub input_bytes: u64,
    /// Bytes of the input up to the end of its last complete record.
    pub kept_bytes: u64,
    /// Where the input stopped being readable, if it did.
    pub cut: Option<Cut>,
    /// Chunks left out because they fail to decompress or their CRC.
    pub corrupt_chunks: Vec<Cut>,
    pub chunks: u64,
    pub samples: u64,
    pub events: u64,
    /// Messages on other topics, copied too.
    pub other_messages: u64,
    pub metadata: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
}

impl RecoverReport {
    /// Nothing copied yet from `reader` (at `input`) to `output`.
    fn empty(input: &Path, output: &Path, reader: &LogReader) -> Self {
        Self {
            input: input.to_path_buf(),
            output: output.to_path_buf(),
            input_complete: reader.is_complete(),
            input_bytes: reader.len(),
            kept_bytes: 0,
            cut: None,
            corrupt_chunks: Vec::new(),
            chunks: 0,
            samples: 0,
            events: 0,
            other_messages: 0,
            metadata: 0,
            first_seq: None,
            last_seq: None,
        }
    }
}

/// `X.recovered.mcap` beside `X` (`run.mcap` → `run.recovered.mcap`).
pub fn default_output(input: &Path) -> PathBuf {
    let stem = match input.extension() {
        Some(e) if e == "mcap" => input.file_stem(),
        _ => input.file_name(),
    }
    .map(|s| s.to_string_lossy().into_owned())
    .unwrap_or_else(|| "log".into());
    input.with_file_name(format!("{stem}.recovered.mcap"))
}

/// Copy the metadata, schemas, channels and messages of every complete chunk of `input`
/// into `output` (created new; never overwritten) and finish it with a summary.
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport> {
    let reader = LogReader::open(input)?;
    if output.exists() {
        return Err(LogError::Exists {
            path: output.to_path_buf(),
        });
    }
    let file = create_new(output)?;
    let copied = match file.try_clone() {
        Ok(again) => match copy_chunks(&reader, input, output, file) {
            Ok(Some(r)) => Ok(r),
            // A message on a channel the copy cannot define: rewrite message by message.
            Ok(None) => {
                let mut again = again;
                again
                    .set_len(0)
                    .and_then(|()| again.seek(std::io::SeekFrom::Start(0)).map(drop))
                    .map_err(|e| LogError::io(output, e))
                    .and_then(|()| copy(&reader, input, output, again))
            }
            Err(e) => Err(e),
        },
        Err(_) => copy(&reader, input, output, file),
    };
    match copied {
        Ok(r) => Ok(r),
        Err(e) => {
            // The half-written output is ours; the input is untouched.
            let _ = std::fs::remove_file(output);
            Err(e)
        }
    }
}

/// The output file and the offset reached.
struct Out<'a> {
    w: BufWriter<std::fs::File>,
    pos: u64,
    path: &'a Path,
}

impl Out<'_> {
    /// Append `bytes`; the offset they start at.
    fn emit(&mut self, bytes: &[u8]) -> Result<u64> {
        let at = self.pos;
        self.w
            .write_all(bytes)
            .map_err(|e| LogError::io(self.path, e))?;
        self.pos += bytes.len() as u64;
        Ok(at)
    }
}

/// An MCAP record: opcode, length, body.
fn put(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
}

/// A record's body in its MCAP encoding.
fn body<T>(rec: &T) -> Vec<u8>
where
    T: for<'a> binrw::BinWrite<Args<'a> = ()>,
{
    let mut c = std::io::Cursor::new(Vec::new());
    rec.write_le(&mut c).expect("writing to memory");
    c.into_inner()
}

/// The fast copy: every complete chunk copied as it is (compressed, CRC and all), with
/// new message indexes, chunk indexes, statistics and summary. `Ok(None)` when a chunk
/// holds a message on a channel that is defined nowhere before it (its definition was
/// in a chunk left out): such chunks cannot be copied whole.
fn copy_chunks(
    reader: &LogReader,
    input: &Path,
    output: &Path,
    file: std::fs::File,
) -> Result<Option<RecoverReport>> {
    use mcap::records::{
        op, Channel, ChunkIndex, DataEnd, Footer, Header, MessageIndex, MessageIndexEntry,
        Metadata, MetadataIndex, Statistics, SummaryOffset,
    };
    use std::collections::BTreeMap;
    use std::os::unix::fs::FileExt;
    let src = std::fs::File::open(input).map_err(|e| LogError::io(input, e))?;
    let mut out = Out {
        w: BufWriter::with_capacity(1 << 20, file),
        pos: 0,
        path: output,
    };
    let mut buf = Vec::new();
    buf.extend_from_slice(mcap::MAGIC);
    put(
        &mut buf,
        op::HEADER,
        &body(&Header {
            profile: String::new(),
            library: format!("msmd {}", env!("CARGO_PKG_VERSION")),
        }),
    );
    out.emit(&buf)?;
    let mut report = RecoverReport::empty(input, output, reader);
    let mut totals = SampleTotals::default();
    let mut totals_valid = true;
    let mut schemas: BTreeMap<u16, Vec<u8>> = BTreeMap::new();
    let mut channels: BTreeMap<u16, Vec<u8>> = BTreeMap::new();
    let mut stats = Statistics::default();
    let (mut t_min, mut t_max) = (u64::MAX, 0u64);
    let mut chunk_indexes = Vec::new();
    let mut metadata_indexes = Vec::new();
    let mut raw = Vec::new();
    let mut indexes: BTreeMap<u16, Vec<MessageIndexEntry>> = BTreeMap::new();
    let mut walk = reader.walk();
    walk.skip_bad_chunks = true;
    // A schema or channel record: kept for the summary; false if it cannot be used.
    let define = |opcode: u8,
                  b: &[u8],
                  schemas: &mut BTreeMap<u16, Vec<u8>>,
                  channels: &mut BTreeMap<u16, Vec<u8>>|
     -> bool {
        match opcode {
            op::SCHEMA => {
                schemas.insert(u16::from_le_bytes([b[0], b[1]]), b.to_vec());
                true
            }
            _ => match mcap::parse_record(op::CHANNEL, b) {
                Ok(Record::Channel(Channel { id, schema_id, .. }))
                    if schema_id == 0 || schemas.contains_key(&schema_id) =>
                {
                    channels.insert(id, b.to_vec());
                    true
                }
                _ => false,
            },
        }
    };
    while let Some(()) = walk.advance()? {
        let mut messages = 0u64;
        let mut chunk_t = (u64::MAX, 0u64);
        indexes.clear();
        let is_chunk = walk.unit_is_chunk();
        let mut it = walk.raw_records();
        let mut at = 0usize;
        let mut unit_ok = true;
        let mut meta_name = None;
        while let Some((opcode, b)) = it.next() {
            let rec_at = at as u64;
            at = it.pos();
            match opcode {
                // A channel whose schema is unknown: not copied (a chunk holding
                // one goes the slow way).
                op::SCHEMA | op::CHANNEL if !define(opcode, b, &mut schemas, &mut channels) => {
                    unit_ok = false
                }
                op::MESSAGE => {
                    let (ch, t, data) = records::message(b);
                    if !channels.contains_key(&ch) {
                        if is_chunk {
                            return Ok(None);
                        }
                        unit_ok = false;
                        continue;
                    }
                    messages += 1;
                    *stats.channel_message_counts.entry(ch).or_default() += 1;
                    chunk_t = (chunk_t.0.min(t), chunk_t.1.max(t));
                    indexes.entry(ch).or_default().push(MessageIndexEntry {
                        log_time: t,
                        offset: rec_at,
                    });
                    match walk.channels.kind(ch) {
                        Kind::Sample => {
                            report.samples += 1;
                            if let Ok(s) = walk.channels.decode_sample(ch, data) {
                                report.first_seq.get_or_insert(s.seq);
                                report.last_seq = Some(s.seq);
                                totals.push(s.seq, s.flags, t);
                            } else {
                                totals_valid = false;
                            }
                        }
                        Kind::Event => report.events += 1,
                        Kind::Model | Kind::Other => report.other_messages += 1,
                    }
                }
                op::METADATA if !is_chunk => match mcap::parse_record(opcode, b) {
                    // The input's totals describe the input; the output gets its own.
                    Ok(Record::Metadata(m)) if m.name == TOTALS_METADATA_NAME => unit_ok = false,
                    Ok(Record::Metadata(m)) => meta_name = Some(m.name),
                    _ => unit_ok = false,
                },
                _ => {}
            }
        }
        if is_chunk {
            if !unit_ok {
                return Ok(None);
            }
            // The chunk record exactly as it is in the input.
            let (start, end) = (walk.unit_offset, walk.good_until());
            raw.resize((end - start) as usize, 0);
            src.read_exact_at(&mut raw, start)
                .map_err(|e| LogError::io(input, e))?;
            let chunk_at = out.emit(&raw)?;
            let h = &raw[9..];
            let name_len = u32::from_le_bytes(h[28..32].try_into().expect("4 bytes")) as usize;
            let compression = String::from_utf8_lossy(&h[32..32 + name_len]).into_owned();
            let compressed_size =
                u64::from_le_bytes(h[32 + name_len..40 + name_len].try_into().expect("8 bytes"));
            let uncompressed_size = u64::from_le_bytes(h[16..24].try_into().expect("8 bytes"));
            let mut offsets = BTreeMap::new();
            let index_start = out.pos;
            for (&channel_id, entries) in &indexes {
                buf.clear();
                put(
                    &mut buf,
                    op::MESSAGE_INDEX,
                    &body(&MessageIndex {
                        channel_id,
                        records: entries.clone(),
                    }),
                );
                offsets.insert(channel_id, out.emit(&buf)?);
            }
            if messages > 0 {
                t_min = t_min.min(chunk_t.0);
                t_max = t_max.max(chunk_t.1);
            }
            stats.chunk_count += 1;
            chunk_indexes.push(ChunkIndex {
                message_start_time: if messages > 0 { chunk_t.0 } else { 0 },
                message_end_time: chunk_t.1,
                chunk_start_offset: chunk_at,
                chunk_length: end - start,
                message_index_offsets: offsets,
                message_index_length: out.pos - index_start,
                compression,
                compressed_size,
                uncompressed_size,
            });
        } else if unit_ok {
            // One record outside chunks, as it is.
            let (opcode, b) = walk.raw_records().next().expect("a record unit");
            buf.clear();
            put(&mut buf, opcode, b);
            let at = out.emit(&buf)?;
            if let Some(name) = meta_name {
                report.metadata += 1;
                metadata_indexes.push(MetadataIndex {
                    offset: at,
                    length: buf.len() as u64,
                    name,
                });
            }
            if messages > 0 {
                t_min = t_min.min(chunk_t.0);
                t_max = t_max.max(chunk_t.1);
            }
        }
    }
    report.chunks = walk.chunks();
    report.kept_bytes = walk.good_until();
    report.cut = walk.cut.clone();
    report.corrupt_chunks = walk.skipped.clone();
    if totals_valid {
        let m: Metadata = totals.to_metadata();
        buf.clear();
        put(&mut buf, op::METADATA, &body(&m));
        let at = out.emit(&buf)?;
        metadata_indexes.push(MetadataIndex {
            offset: at,
            length: buf.len() as u64,
            name: m.name,
        });
    }
    buf.clear();
    put(
        &mut buf,
        op::DATA_END,
        &body(&DataEnd {
            data_section_crc: 0,
        }),
    );
    out.emit(&buf)?;
    // The summary: schemas, channels, statistics, chunk and metadata indexes, each
    // group with its summary offset.
    stats.message_count = stats.channel_message_counts.values().sum();
    stats.schema_count = schemas.len() as u16;
    stats.channel_count = channels.len() as u32;
    stats.metadata_count = metadata_indexes.len() as u32;
    if stats.message_count > 0 {
        stats.message_start_time = t_min;
        stats.message_end_time = t_max;
    }
    let summary_start = out.pos;
    let mut groups = Vec::new();
    let mut group = |out: &mut Out, opcode: u8, bodies: Vec<Vec<u8>>| -> Result<()> {
        if bodies.is_empty() {
            return Ok(());
        }
        let mut g = Vec::new();
        for b in &bodies {
            put(&mut g, opcode, b);
        }
        let at = out.emit(&g)?;
        groups.push(SummaryOffset {
            group_opcode: opcode,
            group_start: at,
            group_length: g.len() as u64,
        });
        Ok(())
    };
    group(&mut out, op::SCHEMA, schemas.into_values().collect())?;
    group(&mut out, op::CHANNEL, channels.into_values().collect())?;
    group(&mut out, op::STATISTICS, vec![body(&stats)])?;
    group(
        &mut out,
        op::CHUNK_INDEX,
        chunk_indexes.iter().map(body).collect(),
    )?;
    group(
        &mut out,
        op::METADATA_INDEX,
        metadata_indexes.iter().map(body).collect(),
    )?;
    let summary_offset_start = out.pos;
    buf.clear();
    for g in &groups {
        put(&mut buf, op::SUMMARY_OFFSET, &body(g));
    }
    put(
        &mut buf,
        op::FOOTER,
        &body(&Footer {
            summary_start,
            summary_offset_start,
            summary_crc: 0,
        }),
    );
    buf.extend_from_slice(mcap::MAGIC);
    out.emit(&buf)?;
    out.w.flush().map_err(|e| LogError::io(output, e))?;
    out.w
        .into_inner()
        .map_err(|e| LogError::io(output, e.into_error()))?
        .sync_all()
        .map_err(|e| LogError::io(output, e))?;
    Ok(Some(report))
}

fn copy(
    reader: &LogReader,
    input: &Path,
    output: &Path,
    file: std::fs::File,
) -> Result<RecoverReport> {
    let werr = |source| LogError::Write {
        path: output.to_path_buf(),
        cause: source,
    };
    let mut w = write_options(Some(CHUNK_SIZE))
        .create(BufWriter::with_capacity(1 << 16, file))
        .map_err(werr)?;
    let mut schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut report = RecoverReport::empty(input, output, reader);
    let mut totals = SampleTotals::default();
    // A payload that is not a sample: the output gets no totals record (and `log info`
    // scans it, reporting the bad payload).
    let mut totals_valid = true;
    let mut walk = reader.walk();
    walk.skip_bad_chunks = true;
    while let Some(()) = walk.advance()? {
        for r in walk.records() {
            match r {
                // The input's totals describe the input; the output gets its own.
                Record::Metadata(m) if m.name == TOTALS_METADATA_NAME => {}
                Record::Metadata(m) => {
                    w.write_metadata(&m).map_err(werr)?;
                    report.metadata += 1;
                }
                Record::Schema { header, data } => {
                    let id = w
                        .add_schema(&header.name, &header.encoding, &data)
                        .map_err(werr)?;
                    schemas.insert(header.id, id);
                }
                Record::Channel(c) => {
                    let schema = if c.schema_id == 0 {
                        0
                    } else {
                        match schemas.get(&c.schema_id) {
                            Some(&s) => s,
                            None => continue,
                        }
                    };
                    let id = w
                        .add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)
                        .map_err(werr)?;
                    channels.insert(c.id, id);
                }
                Record::Message { header, data } => {
                    let Some(&channel_id) = channels.get(&header.channel_id) else {
                        continue;
                    };
                    w.write_to_known_channel(
                        &MessageHeader {
                            channel_id,
                            ..header
                        },
                        &data,
                    )
                    .map_err(werr)?;
                    match walk.channels.kind(header.channel_id) {
                        Kind::Sample => {
                            report.samples += 1;
                            if let Ok(s) = walk.channels.decode_sample(header.channel_id, &data) {
                                report.first_seq.get_or_insert(s.seq);
                                report.last_seq = Some(s.seq);
                                totals.push(s.seq, s.flags, header.log_time);
                            } else {
                                totals_valid = false;
                            }
                        }
                        Kind::Event => report.events += 1,
                        Kind::Model | Kind::Other => report.other_messages += 1,
                    }
                }
                _ => {}
            }
        }
    }
    report.chunks = walk.chunks();
    report.kept_bytes = walk.good_until();
    report.cut = walk.cut.clone();
    report.corrupt_chunks = walk.skipped.clone();
    if totals_valid {
        w.write_metadata(&totals.to_metadata()).map_err(werr)?;
    }
    w.finish().map_err(werr)?;
    let mut inner = w.into_inner();
    inner.flush().map_err(|e| LogError::io(output, e))?;
    inner
        .into_inner()
        .map_err(|e| LogError::io(output, e.into_error()))?
        .sync_all()
        .map_err(|e| LogError::io(output, e))?;
    Ok(report)
}
