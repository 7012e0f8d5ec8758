//! [`McapLog`]: one MCAP file of docs/mcap.md, written synchronously (by `msmctl simulate`
//! directly and by the daemon's recorder thread).
//!
//! Chunks are built in memory and reach the file whole (zstd, single-threaded), so a
//! crash leaves complete chunks followed by at most one cut record: exactly what
//! [`crate::log::recover`] can complete.

use super::schema::{self, Level};
use super::{LogError, LogMeta, Result};
use crate::sample::{LoopEvent, Sample};
use mcap::records::{MessageHeader, Metadata};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::Arc;

/// A chunk closes at every [`McapLog::flush`] and after this many messages (about
/// 0.8 MB uncompressed), so the file always knows which samples are in complete chunks.
pub const CHUNK_MESSAGES: u64 = 8192;
/// Target uncompressed chunk size of files written by [`crate::log::recover`].
pub const CHUNK_SIZE: u64 = 1024 * 1024;
/// zstd level of the chunks.
pub const ZSTD_LEVEL: u32 = 3;

/// The MCAP options of every msmd file: zstd chunks built in memory (no seeking back),
/// compressed on the calling thread, with message, chunk and metadata indexes.
/// `chunk_size` None: chunks close only when the writer is flushed.
pub(crate) fn write_options(chunk_size: Option<u64>) -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(ZSTD_LEVEL)
        .compression_threads(0)
        .chunk_size(chunk_size)
        .disable_seeking(true)
        .library(format!("msmd {}", env!("CARGO_PKG_VERSION")))
}

/// Create `path`, refusing to replace anything there.
pub(crate) fn create_new(path: &Path) -> Result<File> {
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| {
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                LogError::Exists {
                    path: path.to_path_buf(),
                }
            } else {
                LogError::io(path, e)
            }
        })
}

/// What [`McapLog::finish`] reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogSummary {
    pub path: PathBuf,
    pub samples: u64,
    pub events: u64,
    /// File size, bytes.
    pub bytes: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
}

/// What [`McapLog::abandon`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Abandoned {
    pub path: PathBuf,
    /// Samples handed to the file.
    pub samples: u64,
    /// Of those, samples in complete chunks on disk.
    pub on_disk: u64,
}

/// A `Write + Seek` that tracks the size of what it has been given.
struct Counting<W> {
    inner: W,
    pos: u64,
    size: Arc<AtomicU64>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        if self.pos > self.size.load(Relaxed) {
            self.size.store(self.pos, Relaxed);
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Write + Seek> Seek for Counting<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        if pos == SeekFrom::Current(0) {
            return Ok(self.pos);
        }
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}

type Inner = mcap::Writer<Counting<BufWriter<File>>>;

/// One MCAP log file being written (docs/mcap.md).
pub struct McapLog {
    writer: Inner,
    path: PathBuf,
    size: Arc<AtomicU64>,
    sample_channel: u16,
    event_channel: u16,
    model_channel: u16,
    /// `/msm/model` messages written.
    models: u64,
    buf: Vec<u8>,
    samples: u64,
    events: u64,
    /// Samples in chunks that reached the file.
    durable: u64,
    /// File size after the last successful flush: a record boundary.
    durable_bytes: u64,
    /// Messages in the open chunk.
    in_chunk: u64,
    first_seq: Option<u64>,
    last_seq: Option<u64>,
    /// Counts of the samples written, for the totals record `finish` writes.
    totals: super::info::SampleTotals,
}

impl McapLog {
    /// Create `path` (refusing if it exists: a log is never overwritten) and write the
    /// header, the `msmd` metadata, the schemas and channels, flushed as the first chunk.
    pub fn create(path: &Path, meta: &LogMeta) -> Result<McapLog> {
        let file = create_new(path)?;
        let size = Arc::new(AtomicU64::new(0));
        let sink = Counting {
            inner: BufWriter::with_capacity(1 << 16, file),
            pos: 0,
            size: size.clone(),
        };
        let werr = |source| LogError::Write {
            path: path.to_path_buf(),
            cause: source,
        };
        let mut writer = write_options(None).create(sink).map_err(werr)?;
        let metadata = BTreeMap::from([
            ("config".to_string(), meta.config_toml.clone()),
            ("version".to_string(), meta.version.clone()),
            ("backend".to_string(), meta.backend.clone()),
            ("rate_hz".to_string(), format!("{}", meta.rate_hz)),
        ]);
        writer
            .write_metadata(&Metadata {
                name: schema::METADATA_NAME.into(),
                metadata,
            })
            .map_err(werr)?;
        let sample_schema = writer
            .add_schema(
                schema::SAMPLE_SCHEMA_NAME,
                schema::SAMPLE_SCHEMA_ENCODING,
                schema::SAMPLE_SCHEMA.as_bytes(),
            )
            .map_err(werr)?;
        let event_schema = writer
            .add_schema(
                schema::EVENT_SCHEMA_NAME,
                schema::EVENT_SCHEMA_ENCODING,
                schema::EVENT_SCHEMA.as_bytes(),
            )
            .map_err(werr)?;
        let model_schema = writer
            .add_schema(
                schema::MODEL_SCHEMA_NAME,
                schema::MODEL_SCHEMA_ENCODING,
                schema::model_schema().as_bytes(),
            )
            .map_err(werr)?;
        let none = BTreeMap::new();
        let sample_channel = writer
            .add_channel(
                sample_schema,
                schema::SAMPLE_TOPIC,
                schema::SAMPLE_MESSAGE_ENCODING,
                &none,
            )
            .map_err(werr)?;
        let event_channel = writer
            .add_channel(
                event_schema,
                schema::EVENT_TOPIC,
                schema::EVENT_MESSAGE_ENCODING,
                &none,
            )
            .map_err(werr)?;
        let model_channel = writer
            .add_channel(
                model_schema,
                schema::MODEL_TOPIC,
                schema::MODEL_MESSAGE_ENCODING,
                &none,
            )
            .map_err(werr)?;
        let mut log = McapLog {
            writer,
            path: path.to_path_buf(),
            size,
            sample_channel,
            event_channel,
            model_channel,
            models: 0,
            buf: Vec::with_capacity(4096),
            samples: 0,
            events: 0,
            durable: 0,
            durable_bytes: 0,
            in_chunk: 0,
            first_seq: None,
            last_seq: None,
            totals: Default::default(),
        };
        log.flush()?;
        Ok(log)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn werr(&self, source: mcap::McapError) -> LogError {
        LogError::Write {
            path: self.path.clone(),
            cause: source,
        }
    }

    /// Append one sample to `/msm/sample`; log_time = publish_time = `s.log_time_ns`.
    pub fn write_sample(&mut self, s: &Sample) -> Result<()> {
        self.buf.clear();
        schema::encode(s, &mut self.buf);
        let header = MessageHeader {
            channel_id: self.sample_channel,
            sequence: s.seq as u32,
            log_time: s.log_time_ns,
            publish_time: s.log_time_ns,
        };
        // Counted even if the write fails: `samples - durable_samples` is what a
        // failure loses.
        self.samples += 1;
        if let Err(e) = self.writer.write_to_known_channel(&header, &self.buf) {
            return Err(self.werr(e));
        }
        self.first_seq.get_or_insert(s.seq);
        self.last_seq = Some(s.seq);
        self.totals.push(s.seq, s.flags, s.log_time_ns);
        self.count_message()
    }

    fn write_json(&mut self, fields: &schema::Fields, log_time_ns: u64) -> Result<()> {
        self.buf.clear();
        schema::write_fields(fields, &mut self.buf);
        let header = MessageHeader {
            channel_id: self.event_channel,
            sequence: self.events as u32,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        if let Err(e) = self.writer.write_to_known_channel(&header, &self.buf) {
            return Err(self.werr(e));
        }
        self.events += 1;
        self.count_message()
    }

    /// Append a loop event to `/msm/event` as foxglove.Log JSON ([`schema::event_fields`]).
    pub fn write_event(&mut self, ev: &LoopEvent, log_time_ns: u64) -> Result<()> {
        self.write_json(&schema::event_fields(ev, log_time_ns), log_time_ns)
    }

    /// Append the model in force from `record.seq` on to `/msm/model` (docs/mcap.md).
    pub fn write_model(
        &mut self,
        record: &crate::model::ModelRecord,
        log_time_ns: u64,
    ) -> Result<()> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, record).expect("JSON to memory");
        let header = MessageHeader {
            channel_id: self.model_channel,
            sequence: self.models as u32,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        if let Err(e) = self.writer.write_to_known_channel(&header, &self.buf) {
            return Err(self.werr(e));
        }
        self.models += 1;
        self.count_message()
    }

    /// Append a daemon text event (`event: "note"`) to `/msm/event`.
    pub fn write_note(&mut self, level: Level, message: &str, log_time_ns: u64) -> Result<()> {
        self.write_json(
            &schema::note_fields(level, message, log_time_ns),
            log_time_ns,
        )
    }

    fn count_message(&mut self) -> Result<()> {
        self.in_chunk += 1;
        if self.in_chunk >= CHUNK_MESSAGES {
            self.flush()?;
        }
        Ok(())
    }

    /// Close the open chunk and push everything to the file: a crash after this
    /// returns loses nothing written before it.
    pub fn flush(&mut self) -> Result<()> {
        if let Err(e) = self.writer.flush() {
            return Err(self.werr(e));
        }
        self.durable = self.samples;
        self.durable_bytes = self.size.load(Relaxed);
        self.in_chunk = 0;
        Ok(())
    }

    /// Samples in complete chunks handed to the file (all but the open chunk's).
    pub fn durable_samples(&self) -> u64 {
        self.durable
    }

    /// Bytes handed to the file so far (the open chunk is not counted until it closes).
    pub fn bytes_written(&self) -> u64 {
        self.size.load(Relaxed)
    }

    /// Samples handed to this file so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Give up on a file after a write error: close it without a summary, then count
    /// the samples it holds in complete chunks (those of the last flush that failed
    /// half-way may have made it). The file stays as it is for `msmctl log recover`.
    pub fn abandon(self) -> Abandoned {
        let McapLog {
            writer,
            path,
            samples,
            durable,
            durable_bytes,
            sample_channel,
            ..
        } = self;
        // The writer's drop tries to finish the file; after an I/O error that fails
        // too, and whatever it managed is counted below.
        drop(writer);
        let mut on_disk = durable;
        if let Ok(sc) = super::records::Scanner::resume_at(&path, durable_bytes) {
            on_disk += sc.count_messages(sample_channel);
        }
        Abandoned {
            path,
            samples,
            on_disk: on_disk.min(samples),
        }
    }

    /// Write the summary and footer, flush and close the file.
    pub fn finish(mut self) -> Result<LogSummary> {
        let totals = self.totals.to_metadata();
        if let Err(e) = self
            .writer
            .write_metadata(&totals)
            .and_then(|()| self.writer.finish().map(drop))
        {
            return Err(self.werr(e));
        }
        let mut sink = self.writer.into_inner();
        sink.flush().map_err(|e| LogError::io(&self.path, e))?;
        let file = sink
            .inner
            .into_inner()
            .map_err(|e| LogError::io(&self.path, e.into_error()))?;
        drop(file);
        Ok(LogSummary {
            bytes: self.size.load(Relaxed),
            path: self.path,
            samples: self.samples,
            events: self.events,
            first_seq: self.first_seq,
            last_seq: self.last_seq,
        })
    }
}
