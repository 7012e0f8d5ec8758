//! [`LogReader`]: streams an msmd MCAP log chunk by chunk in bounded memory.
//! A finished file and an unfinished (crashed) one read the same way: sequentially, up to
//! the last complete chunk, with chunks decompressed on several threads and handed out in
//! file order.

use super::records::{self, default_workers, finish_raw, message, Pipeline, Raw, Scanner, Unit};
use super::schema::{self, SampleLayout};
use super::{LogError, LogMeta, Result};
use crate::sample::Sample;
use mcap::records::{op, Metadata, Record};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Which topic a channel carries, as far as msmd cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Sample,
    Event,
    /// `/msm/model` (JSON, docs/mcap.md).
    Model,
    Other,
}

/// A sample schema's text (to recognise it when it is repeated) and its layout.
type SampleSchema = (Vec<u8>, Arc<SampleLayout>);

/// Schemas and channels as they appear in the stream.
#[derive(Debug, Default)]
pub(crate) struct Channels {
    /// The kind of each schema, with the layout of a sample schema (and its text, so a
    /// schema repeated in every chunk is parsed once).
    schemas: HashMap<u16, (Kind, Option<SampleSchema>)>,
    /// Indexed by channel id (looked up once per message).
    channels: Vec<Kind>,
    /// The sample layout of each sample channel, indexed by channel id.
    layouts: Vec<Option<Arc<SampleLayout>>>,
}

impl Channels {
    pub fn observe(&mut self, r: &Record) {
        match r {
            Record::Schema { header, data } => {
                if let Some((Kind::Sample, Some((text, _)))) = self.schemas.get(&header.id) {
                    if text[..] == data[..] {
                        return;
                    }
                }
                let entry = if header.name == schema::SAMPLE_SCHEMA_NAME {
                    match SampleLayout::from_record(&header.encoding, data) {
                        Ok(l) => (Kind::Sample, Some((data.to_vec(), Arc::new(l)))),
                        Err(_) => (Kind::Other, None),
                    }
                } else if header.name == schema::EVENT_SCHEMA_NAME {
                    (Kind::Event, None)
                } else {
                    (Kind::Other, None)
                };
                self.schemas.insert(header.id, entry);
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id);
                let layout = schema.and_then(|(_, l)| l.as_ref().map(|(_, l)| l.clone()));
                let kind = match schema.map(|(k, _)| *k) {
                    Some(Kind::Sample)
                        if c.topic == schema::SAMPLE_TOPIC
                            && c.message_encoding == schema::SAMPLE_MESSAGE_ENCODING =>
                    {
                        Kind::Sample
                    }
                    Some(Kind::Event)
                        if c.topic == schema::EVENT_TOPIC
                            && c.message_encoding == schema::EVENT_MESSAGE_ENCODING =>
                    {
                        Kind::Event
                    }
                    _ if c.topic == schema::MODEL_TOPIC
                        && c.message_encoding == schema::MODEL_MESSAGE_ENCODING =>
                    {
                        Kind::Model
                    }
                    _ => Kind::Other,
                };
                let i = usize::from(c.id);
                if self.channels.len() <= i {
                    self.channels.resize(i + 1, Kind::Other);
                    self.layouts.resize(i + 1, None);
                }
                self.channels[i] = kind;
                self.layouts[i] = if kind == Kind::Sample { layout } else { None };
            }
            _ => {}
        }
    }

    #[inline]
    pub fn kind(&self, channel: u16) -> Kind {
        self.channels
            .get(usize::from(channel))
            .copied()
            .unwrap_or(Kind::Other)
    }

    /// The layout of a sample channel's schema (`None` for other channels).
    #[inline]
    pub fn layout(&self, channel: u16) -> Option<&SampleLayout> {
        self.layouts.get(usize::from(channel))?.as_deref()
    }

    /// Decode a payload of a sample channel by its file's schema.
    #[inline]
    pub fn decode_sample(
        &self,
        channel: u16,
        data: &[u8],
    ) -> std::result::Result<Sample, schema::DecodeError> {
        match self.layout(channel) {
            Some(l) => l.decode(data),
            None => schema::decode(data),
        }
    }
}

/// Where and why reading stopped before the end of the data section.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cut {
    /// Byte offset of the first record not used.
    pub offset: u64,
    pub what: String,
}

/// An msmd log opened for reading.
#[derive(Debug)]
pub struct LogReader {
    path: PathBuf,
    meta: LogMeta,
    complete: bool,
    len: u64,
    workers: usize,
}

pub(crate) fn parse_meta(path: &Path, m: &Metadata) -> Result<LogMeta> {
    let key = |k: &str| {
        m.metadata.get(k).cloned().ok_or_else(|| LogError::NotMsmd {
            path: path.to_path_buf(),
            reason: format!("its `msmd` metadata record has no key `{k}`"),
        })
    };
    let rate = key("rate_hz")?;
    let rate_hz: f64 = rate.trim().parse().map_err(|_| LogError::NotMsmd {
        path: path.to_path_buf(),
        reason: format!("its metadata `rate_hz` = {rate:?} is not a number"),
    })?;
    Ok(LogMeta {
        config_toml: key("config")?,
        version: key("version")?,
        backend: key("backend")?,
        rate_hz,
    })
}

impl LogReader {
    /// Open an msmd log: it must be an MCAP file with the `msmd/Sample` schema of this
    /// version and the `msmd` metadata record. An unfinished file (no summary) opens too;
    /// see [`LogReader::is_complete`].
    pub fn open(path: &Path) -> Result<LogReader> {
        let mut sc = Scanner::open(path)?;
        let mut meta = None;
        let mut sample_schema = false;
        let mut wrong: Option<String> = None;
        let mut names: Vec<String> = Vec::new();
        let mut zstd = None;
        loop {
            let raw = sc.next_raw()?;
            match finish_raw(raw, &mut zstd) {
                u @ (Unit::Record { .. } | Unit::Chunk { .. }) => {
                    let mut messages = false;
                    for (opcode, body) in u.records() {
                        match opcode {
                            op::MESSAGE => messages = true,
                            op::METADATA | op::SCHEMA => {}
                            _ => continue,
                        }
                        match mcap::parse_record(opcode, body) {
                            Ok(Record::Metadata(m)) if m.name == schema::METADATA_NAME => {
                                meta = Some(parse_meta(path, &m)?)
                            }
                            Ok(Record::Schema { header, data }) => {
                                names.push(header.name.clone());
                                if header.name == schema::SAMPLE_SCHEMA_NAME {
                                    match SampleLayout::from_record(&header.encoding, &data) {
                                        Ok(_) => sample_schema = true,
                                        Err(e) => wrong = Some(e.to_string()),
                                    }
                                }
                            }
                            _ => {}
                        }
                    }
                    if (meta.is_some() && sample_schema) || messages {
                        break;
                    }
                }
                Unit::End => break,
                Unit::BadChunk { offset, what } => {
                    if !sample_schema || meta.is_none() {
                        return Err(LogError::Corrupt {
                            path: path.to_path_buf(),
                            offset,
                            reason: format!("{what}, before the msmd/Sample schema and metadata"),
                        });
                    }
                    break;
                }
                Unit::Stop { offset, what } => {
                    if !sample_schema || meta.is_none() {
                        if what.contains("declares") {
                            // An absurd length, not a cut: say what it is.
                            return Err(LogError::Corrupt {
                                path: path.to_path_buf(),
                                offset,
                                reason: format!(
                                    "{what}; this is before the msmd/Sample schema and metadata"
                                ),
                            });
                        }
                        return Err(LogError::Truncated {
                            path: path.to_path_buf(),
                            offset,
                            what: format!(
                                "{what}; it ends before the msmd/Sample schema and metadata, \
                                 so it holds no samples"
                            ),
                            recoverable: false,
                        });
                    }
                    break;
                }
            }
        }
        if let Some(reason) = wrong {
            return Err(LogError::NotMsmd {
                path: path.to_path_buf(),
                reason,
            });
        }
        if !sample_schema {
            names.dedup();
            return Err(LogError::NotMsmd {
                path: path.to_path_buf(),
                reason: if names.is_empty() {
                    "it has no msmd/Sample schema (no schemas at all)".into()
                } else {
                    format!(
                        "it has no msmd/Sample schema (schemas: {})",
                        names.join(", ")
                    )
                },
            });
        }
        let Some(meta) = meta else {
            return Err(LogError::NotMsmd {
                path: path.to_path_buf(),
                reason: "it has no `msmd` metadata record".into(),
            });
        };
        Ok(LogReader {
            path: path.to_path_buf(),
            meta,
            complete: sc.complete,
            len: sc.len,
            workers: default_workers(),
        })
    }

    /// Decode chunks on `n` threads (1: on the reading thread). The samples and events
    /// come out in file order whatever `n`.
    pub fn with_workers(mut self, n: usize) -> Self {
        self.workers = n.max(1);
        self
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `msmd` metadata: config, version, backend, rate.
    pub fn meta(&self) -> &LogMeta {
        &self.meta
    }

    /// The file has its summary and footer (the writer finished it). An unfinished one
    /// reads up to its last complete chunk; `msmctl log recover` makes a complete copy.
    pub fn is_complete(&self) -> bool {
        self.complete
    }

    /// For an unfinished file, what to tell the user: it reads up to its last complete
    /// chunk, and `msmctl log recover` makes a complete copy.
    pub fn warning(&self) -> Option<String> {
        (!self.complete).then(|| {
            format!(
                "{} is unfinished (no summary: its writer was killed or crashed); reading its \
                 complete chunks; `msmctl log recover {}` writes a complete copy",
                self.path.display(),
                self.path.display()
            )
        })
    }

    /// File size, bytes.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub(crate) fn walk(&self) -> Walk {
        Walk::new(&self.path, self.workers)
    }

    /// Every sample in file order, a few chunks in memory at a time. On an unfinished
    /// file the stream ends after the last complete chunk ([`Samples::cut`] says where).
    pub fn samples(&self) -> Samples {
        Samples {
            walk: self.walk(),
            pos: 0,
        }
    }

    /// Every `/msm/event` message: (log_time ns, JSON), in file order. A finished file
    /// decodes only the chunks its summary lists with events (and is walked whole when
    /// the summary does not account for every event).
    pub fn events(&self) -> Result<Vec<(u64, serde_json::Value)>> {
        self.json_messages(Kind::Event, "an /msm/event message is not JSON")
    }

    /// Every `/msm/model` message (docs/mcap.md), in file order: which hysteresis model
    /// ran from which cycle on. Empty for a log of a daemon without the topic. Read like
    /// [`LogReader::events`]: by the summary's chunk index where it accounts for them.
    pub fn models(&self) -> Result<Vec<crate::model::ModelRecord>> {
        let records = self.json_messages(Kind::Model, "an /msm/model message does not read")?;
        Ok(records.into_iter().map(|(_, r)| r).collect())
    }

    /// [`LogReader::events`] by reading every chunk.
    pub fn events_walked(&self) -> Result<Vec<(u64, serde_json::Value)>> {
        self.json_walked(Kind::Event, "an /msm/event message is not JSON")
    }

    /// Every JSON message on channels of `kind`, decoded as `T`: (log_time ns, message),
    /// in file order. From the chunks the summary lists when the file is finished and
    /// its statistics account for every such message; else by a walk of every chunk.
    fn json_messages<T: serde::de::DeserializeOwned>(
        &self,
        kind: Kind,
        what: &str,
    ) -> Result<Vec<(u64, T)>> {
        if self.complete {
            if let Ok(sum) = super::info::read_summary(&self.path, self.len)? {
                if let Some(expected) = sum.count(kind) {
                    let mut out = Vec::new();
                    let seen =
                        sum.for_each_in_chunks(&self.path, kind, expected, |at, t, data| {
                            out.push((t, self.decode_json(data, at, what)?));
                            Ok(())
                        })?;
                    if seen == expected {
                        return Ok(out);
                    }
                }
            }
        }
        self.json_walked(kind, what)
    }

    /// [`LogReader::json_messages`] by reading every chunk.
    fn json_walked<T: serde::de::DeserializeOwned>(
        &self,
        kind: Kind,
        what: &str,
    ) -> Result<Vec<(u64, T)>> {
        let mut walk = self.walk();
        let mut out = Vec::new();
        while let Some(()) = walk.advance()? {
            for (t, data) in walk.messages(kind) {
                out.push((t, self.decode_json(data, walk.unit_offset, what)?));
            }
        }
        Ok(out)
    }

    fn decode_json<T: serde::de::DeserializeOwned>(
        &self,
        data: &[u8],
        offset: u64,
        what: &str,
    ) -> Result<T> {
        serde_json::from_slice(data).map_err(|e| LogError::Corrupt {
            path: self.path.clone(),
            offset,
            reason: format!("{what}: {e}"),
        })
    }
}

/// Where the units of a [`Walk`] come from.
enum Source {
    NotOpened,
    Sequential {
        sc: Scanner,
        zstd: Option<zstd::bulk::Decompressor<'static>>,
    },
    Parallel(Pipeline),
    Done,
}

/// Sequential walk over the records of a file, tracking channels.
pub(crate) struct Walk {
    src: Source,
    workers: usize,
    path: PathBuf,
    pub channels: Channels,
    /// Offset of the unit last read.
    pub unit_offset: u64,
    pub cut: Option<Cut>,
    pub complete: bool,
    /// Skip chunks that fail to decompress or their CRC (recover) instead of failing.
    pub skip_bad_chunks: bool,
    /// The chunks skipped.
    pub skipped: Vec<Cut>,
    unit: Option<records::Held>,
    chunks: u64,
    good_until: u64,
}

impl Walk {
    pub fn new(path: &Path, workers: usize) -> Walk {
        Walk {
            src: Source::NotOpened,
            workers,
            path: path.to_path_buf(),
            channels: Channels::default(),
            unit_offset: 0,
            cut: None,
            complete: false,
            skip_bad_chunks: false,
            skipped: Vec::new(),
            unit: None,
            chunks: 0,
            good_until: 0,
        }
    }

    fn next_held(&mut self) -> Result<records::Held> {
        if let Source::NotOpened = self.src {
            let sc = match Scanner::open(&self.path) {
                Ok(sc) => sc,
                Err(e) => {
                    self.src = Source::Done;
                    return Err(e);
                }
            };
            self.complete = sc.complete;
            self.src = if self.workers > 1 {
                Source::Parallel(Pipeline::new(sc, self.workers))
            } else {
                Source::Sequential { sc, zstd: None }
            };
        }
        match &mut self.src {
            Source::Sequential { sc, zstd } => {
                let raw: Raw = sc.next_raw()?;
                if matches!(raw, Raw::Chunk(_)) {
                    sc.chunks += 1;
                }
                Ok(records::Held::plain(
                    finish_raw(raw, zstd),
                    sc.chunks,
                    sc.good_until,
                ))
            }
            Source::Parallel(p) => p.next(),
            Source::NotOpened | Source::Done => Ok(records::Held::plain(
                Unit::End,
                self.chunks,
                self.good_until,
            )),
        }
    }

    /// Read the next unit (a record, or a whole chunk); `None` at the end.
    pub fn advance(&mut self) -> Result<Option<()>> {
        self.unit = None;
        loop {
            if let Source::Done = self.src {
                return Ok(None);
            }
            let held = match self.next_held() {
                Ok(h) => h,
                Err(e) => {
                    self.src = Source::Done;
                    return Err(e);
                }
            };
            self.chunks = held.chunks;
            self.good_until = held.good_until;
            match &held.unit {
                Unit::Record { offset, .. } | Unit::Chunk { offset, .. } => {
                    self.unit_offset = *offset;
                    for (opcode, body) in held.unit.records() {
                        if opcode == op::SCHEMA || opcode == op::CHANNEL {
                            if let Ok(r) = mcap::parse_record(opcode, body) {
                                self.channels.observe(&r);
                            }
                        }
                    }
                    self.unit = Some(held);
                    return Ok(Some(()));
                }
                Unit::End => {
                    self.src = Source::Done;
                    return Ok(None);
                }
                Unit::BadChunk { offset, what } if self.skip_bad_chunks => {
                    self.skipped.push(Cut {
                        offset: *offset,
                        what: what.clone(),
                    });
                }
                Unit::BadChunk { offset, what } => {
                    self.src = Source::Done;
                    return Err(LogError::Corrupt {
                        path: self.path.clone(),
                        offset: *offset,
                        reason: format!("{what}; `msmctl log recover` copies the rest without it"),
                    });
                }
                Unit::Stop { offset, what } => {
                    self.src = Source::Done;
                    // An absurd length is corruption, not a cut, except to `recover`,
                    // which keeps what comes before it (and says where it stopped).
                    let absurd = what.contains("declares") && !self.skip_bad_chunks;
                    if self.complete || absurd {
                        return Err(LogError::Corrupt {
                            path: self.path.clone(),
                            offset: *offset,
                            reason: what.clone(),
                        });
                    }
                    self.cut = Some(Cut {
                        offset: *offset,
                        what: what.clone(),
                    });
                    return Ok(None);
                }
            }
        }
    }

    /// The unit last read is a chunk (not one record outside chunks).
    pub fn unit_is_chunk(&self) -> bool {
        matches!(
            self.unit.as_ref().map(|h| &h.unit),
            Some(Unit::Chunk { .. })
        )
    }

    /// The raw (opcode, body) records of the unit last read.
    pub fn raw_records(&self) -> records::Inner<'_> {
        match &self.unit {
            Some(h) => h.unit.records(),
            None => records::Inner::empty(),
        }
    }

    /// The parsed records of the unit last read (those that parse; a chunk's framing and
    /// the records msmd uses were checked when it was read).
    pub fn records(&self) -> impl Iterator<Item = Record<'_>> {
        self.raw_records()
            .filter_map(|(opcode, body)| mcap::parse_record(opcode, body).ok())
    }

    /// Chunks read so far.
    pub fn chunks(&self) -> u64 {
        self.chunks
    }

    /// End offset of the last complete record read.
    pub fn good_until(&self) -> u64 {
        self.good_until
    }

    /// (log_time, payload) of the unit's messages on channels of `kind`.
    pub fn messages(&self, kind: Kind) -> impl Iterator<Item = (u64, &[u8])> {
        self.raw_records().filter_map(move |(opcode, body)| {
            if opcode != op::MESSAGE {
                return None;
            }
            let (channel, t, data) = message(body);
            (self.channels.kind(channel) == kind).then_some((t, data))
        })
    }
}

/// The samples of a log, streamed ([`LogReader::samples`]).
pub struct Samples {
    walk: Walk,
    /// Byte position of the next record in the unit last read.
    pos: usize,
}

impl Samples {
    /// Where an unfinished file stopped being readable, once the stream has ended.
    pub fn cut(&self) -> Option<&Cut> {
        self.walk.cut.as_ref()
    }

    /// Complete chunks read so far.
    pub fn chunks(&self) -> u64 {
        self.walk.chunks()
    }
}

impl Iterator for Samples {
    type Item = Result<Sample>;

    fn next(&mut self) -> Option<Result<Sample>> {
        loop {
            if let Some(h) = &self.walk.unit {
                let mut it = h.unit.records_from(self.pos);
                while let Some((opcode, body)) = it.next() {
                    if opcode != op::MESSAGE {
                        continue;
                    }
                    let (channel, t, data) = message(body);
                    if self.walk.channels.kind(channel) != Kind::Sample {
                        continue;
                    }
                    self.pos = it.pos();
                    return Some(
                        self.walk
                            .channels
                            .decode_sample(channel, data)
                            .map(|mut s| {
                                s.log_time_ns = t;
                                s
                            })
                            .map_err(|e| LogError::Corrupt {
                                path: self.walk.path.clone(),
                                offset: self.walk.unit_offset,
                                reason: e.to_string(),
                            }),
                    );
                }
            }
            self.pos = 0;
            match self.walk.advance() {
                Err(e) => return Some(Err(e)),
                Ok(None) => return None,
                Ok(Some(())) => {}
            }
        }
    }
}
