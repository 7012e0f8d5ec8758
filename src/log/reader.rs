//! [`LogReader`]: streams an msmd MCAP log (docs/mcap.md) chunk by chunk in constant memory.
//! A finished file and an unfinished (crashed) one read the same way: sequentially, up to
//! the last complete chunk.

use super::records::{Scanner, Step};
use super::schema;
use super::{LogError, LogMeta, Result};
use crate::sample::Sample;
use mcap::records::{Metadata, Record};
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

/// Which topic a channel carries, as far as msmd cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    Sample,
    Event,
    Other,
}

/// Schemas and channels as they appear in the stream.
#[derive(Debug, Default)]
pub(crate) struct Channels {
    schemas: HashMap<u16, Kind>,
    channels: HashMap<u16, Kind>,
}

impl Channels {
    pub fn observe(&mut self, r: &Record) {
        match r {
            Record::Schema { header, data } => {
                let kind = if header.name == schema::SAMPLE_SCHEMA_NAME
                    && header.encoding == schema::SAMPLE_SCHEMA_ENCODING
                    && std::str::from_utf8(data).is_ok_and(schema::is_sample_schema)
                {
                    Kind::Sample
                } else if header.name == schema::EVENT_SCHEMA_NAME {
                    Kind::Event
                } else {
                    Kind::Other
                };
                self.schemas.insert(header.id, kind);
            }
            Record::Channel(c) => {
                let kind = match self.schemas.get(&c.schema_id) {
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
                    _ => Kind::Other,
                };
                self.channels.insert(c.id, kind);
            }
            _ => {}
        }
    }

    pub fn kind(&self, channel: u16) -> Kind {
        self.channels.get(&channel).copied().unwrap_or(Kind::Other)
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
        loop {
            match sc.next_unit()? {
                Step::Records => {
                    let mut messages = false;
                    for r in &sc.records {
                        match r {
                            Record::Metadata(m) if m.name == schema::METADATA_NAME => {
                                meta = Some(parse_meta(path, m)?)
                            }
                            Record::Schema { header, data } => {
                                names.push(header.name.clone());
                                if header.name == schema::SAMPLE_SCHEMA_NAME {
                                    if header.encoding != schema::SAMPLE_SCHEMA_ENCODING {
                                        wrong = Some(format!(
                                            "its msmd/Sample schema is encoded as {:?}, not ros1msg",
                                            header.encoding
                                        ));
                                    } else if !std::str::from_utf8(data)
                                        .is_ok_and(schema::is_sample_schema)
                                    {
                                        wrong = Some(
                                            "its msmd/Sample schema has other fields than this \
                                             version's (docs/mcap.md)"
                                                .into(),
                                        );
                                    } else {
                                        sample_schema = true;
                                    }
                                }
                            }
                            Record::Message { .. } => messages = true,
                            _ => {}
                        }
                    }
                    if (meta.is_some() && sample_schema) || messages {
                        break;
                    }
                }
                Step::End => break,
                Step::BadChunk { offset, what } => {
                    if !sample_schema || meta.is_none() {
                        return Err(LogError::Corrupt {
                            path: path.to_path_buf(),
                            offset,
                            reason: format!("{what}, before the msmd/Sample schema and metadata"),
                        });
                    }
                    break;
                }
                Step::Stop { offset, what } => {
                    if !sample_schema || meta.is_none() {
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
        })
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

    /// Every sample in file order, one chunk in memory at a time. On an unfinished file
    /// the stream ends after the last complete chunk ([`Samples::cut`] says where).
    pub fn samples(&self) -> Samples {
        Samples {
            walk: Walk::new(&self.path),
            pending: VecDeque::new(),
        }
    }

    /// Every `/msm/event` message: (log_time ns, JSON).
    pub fn events(&self) -> Result<Vec<(u64, serde_json::Value)>> {
        let mut walk = Walk::new(&self.path);
        let mut out = Vec::new();
        while let Some(()) = walk.advance()? {
            for m in walk.messages(Kind::Event) {
                let (t, data) = m;
                let v = serde_json::from_slice(data).map_err(|e| LogError::Corrupt {
                    path: self.path.clone(),
                    offset: walk.unit_offset,
                    reason: format!("an /msm/event message is not JSON: {e}"),
                })?;
                out.push((t, v));
            }
        }
        Ok(out)
    }
}

/// Sequential walk over the records of a file, tracking channels.
pub(crate) struct Walk {
    sc: Option<Result<Scanner>>,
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
    done: bool,
}

impl Walk {
    pub fn new(path: &Path) -> Walk {
        Walk {
            sc: None,
            path: path.to_path_buf(),
            channels: Channels::default(),
            unit_offset: 0,
            cut: None,
            complete: false,
            skip_bad_chunks: false,
            skipped: Vec::new(),
            done: false,
        }
    }

    /// Read the next unit (a record, or a whole chunk); `None` at the end.
    pub fn advance(&mut self) -> Result<Option<()>> {
        if self.done {
            return Ok(None);
        }
        if self.sc.is_none() {
            self.sc = Some(Scanner::open(&self.path));
        }
        let sc = match self.sc.as_mut().expect("set above") {
            Ok(sc) => sc,
            Err(_) => {
                self.done = true;
                let Some(Err(e)) = self.sc.take() else {
                    unreachable!()
                };
                return Err(e);
            }
        };
        self.complete = sc.complete;
        loop {
            self.unit_offset = sc.offset;
            match sc.next_unit()? {
                Step::Records => {
                    for r in &sc.records {
                        self.channels.observe(r);
                    }
                    return Ok(Some(()));
                }
                Step::End => {
                    self.done = true;
                    return Ok(None);
                }
                Step::BadChunk { offset, what } if self.skip_bad_chunks => {
                    self.skipped.push(Cut { offset, what });
                }
                Step::BadChunk { offset, what } => {
                    self.done = true;
                    return Err(LogError::Corrupt {
                        path: self.path.clone(),
                        offset,
                        reason: format!("{what}; `msmctl log recover` copies the rest without it"),
                    });
                }
                Step::Stop { offset, what } => {
                    self.done = true;
                    if sc.complete {
                        return Err(LogError::Corrupt {
                            path: self.path.clone(),
                            offset,
                            reason: what,
                        });
                    }
                    self.cut = Some(Cut { offset, what });
                    return Ok(None);
                }
            }
        }
    }

    /// The records of the unit last read.
    pub fn records(&self) -> &[Record<'static>] {
        match &self.sc {
            Some(Ok(sc)) => &sc.records,
            _ => &[],
        }
    }

    /// Chunks read so far.
    pub fn chunks(&self) -> u64 {
        match &self.sc {
            Some(Ok(sc)) => sc.chunks,
            _ => 0,
        }
    }

    /// End offset of the last complete record read.
    pub fn good_until(&self) -> u64 {
        match &self.sc {
            Some(Ok(sc)) => sc.good_until,
            _ => 0,
        }
    }

    /// (log_time, payload) of the unit's messages on channels of `kind`.
    pub fn messages(&self, kind: Kind) -> impl Iterator<Item = (u64, &[u8])> {
        self.records().iter().filter_map(move |r| match r {
            Record::Message { header, data } if self.channels.kind(header.channel_id) == kind => {
                Some((header.log_time, &data[..]))
            }
            _ => None,
        })
    }
}

/// The samples of a log, streamed ([`LogReader::samples`]).
pub struct Samples {
    walk: Walk,
    pending: VecDeque<Result<Sample>>,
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
            if let Some(s) = self.pending.pop_front() {
                return Some(s);
            }
            match self.walk.advance() {
                Err(e) => return Some(Err(e)),
                Ok(None) => return None,
                Ok(Some(())) => {
                    let offset = self.walk.unit_offset;
                    let path = &self.walk.path;
                    for (t, data) in self.walk.messages(Kind::Sample) {
                        self.pending.push_back(
                            schema::decode(data)
                                .map(|mut s| {
                                    s.log_time_ns = t;
                                    s
                                })
                                .map_err(|e| LogError::Corrupt {
                                    path: path.clone(),
                                    offset,
                                    reason: e.to_string(),
                                }),
                        );
                    }
                }
            }
        }
    }
}
