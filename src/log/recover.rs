//! `msmctl log recover` (SPEC §4, §5): copy every complete chunk of an unfinished log
//! into a new, complete MCAP with summary. The input is only read.

use super::info::{SampleTotals, TOTALS_METADATA_NAME};
use super::reader::{Cut, Kind, LogReader};
use super::schema::SAMPLE_LEN;
use super::writer::{create_new, write_options, CHUNK_SIZE};
use super::{LogError, Result};
use mcap::records::{MessageHeader, Record};
use std::collections::HashMap;
use std::io::{BufWriter, Write};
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
    match copy(&reader, input, output, file) {
        Ok(r) => Ok(r),
        Err(e) => {
            // The half-written output is ours; the input is untouched.
            let _ = std::fs::remove_file(output);
            Err(e)
        }
    }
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
    let mut report = RecoverReport {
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
    };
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
                            if data.len() == SAMPLE_LEN {
                                let seq =
                                    u64::from_le_bytes(data[..8].try_into().expect("8 bytes"));
                                report.first_seq.get_or_insert(seq);
                                report.last_seq = Some(seq);
                                totals.push(seq, data[45], header.log_time);
                            } else {
                                totals_valid = false;
                            }
                        }
                        Kind::Event => report.events += 1,
                        Kind::Other => report.other_messages += 1,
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
