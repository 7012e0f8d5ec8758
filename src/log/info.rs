//! `msmctl log info`: what a log holds. A file msmd finished carries its
//! sample totals in an `msmd.totals` metadata record and an MCAP summary (statistics,
//! chunk and metadata indexes) at its end: those are read, plus the few chunks that hold
//! events. Any other file (unfinished, recovered by an older build, from another tool)
//! is scanned sample by sample, which gives the same counts.

use super::reader::{Channels, Cut, Kind, LogReader};
use super::records::{self, finish_raw, Scanner, Unit};
use super::schema::parse_event;
use super::{LogError, LogMeta, Result};
use crate::control::flags;
use crate::sample::LoopEvent;
use mcap::records::{op, Metadata, Record};
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Name of the metadata record in which a finished file carries its [`SampleTotals`].
pub const TOTALS_METADATA_NAME: &str = "msmd.totals";

/// Counts over the samples of a file, as `log info` reports them; the writer keeps them
/// as it writes and stores them at the end ([`TOTALS_METADATA_NAME`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SampleTotals {
    pub samples: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    pub seq_gaps: u64,
    pub missing_samples: u64,
    pub saturated: u64,
    pub overrun: u64,
    pub daq_fault: u64,
    pub safe_state: u64,
    pub first_log_time_ns: Option<u64>,
    pub last_log_time_ns: u64,
}

const TOTAL_KEYS: [&str; 11] = [
    "samples",
    "first_seq",
    "last_seq",
    "seq_gaps",
    "missing_samples",
    "saturated",
    "overrun",
    "daq_fault",
    "safe_state",
    "first_log_time_ns",
    "last_log_time_ns",
];

/// Why a `msmd.totals` record cannot be read back: the key that is missing or not a count.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TotalsError {
    #[error("its {TOTALS_METADATA_NAME} record has no key `{0}`")]
    MissingKey(&'static str),
    #[error("its {TOTALS_METADATA_NAME} record's `{key}` = {value:?} is not a count")]
    NotACount { key: &'static str, value: String },
    /// A count that is never absent is empty.
    #[error("its {TOTALS_METADATA_NAME} record's `{0}` is empty")]
    Empty(&'static str),
}

impl SampleTotals {
    /// Count one sample (in file order).
    #[inline]
    pub fn push(&mut self, seq: u64, f: u8, log_time_ns: u64) {
        if let Some(prev) = self.last_seq {
            if seq != prev.wrapping_add(1) {
                self.seq_gaps += 1;
                self.missing_samples += seq.saturating_sub(prev.wrapping_add(1));
            }
        }
        self.first_seq.get_or_insert(seq);
        self.last_seq = Some(seq);
        self.first_log_time_ns.get_or_insert(log_time_ns);
        self.last_log_time_ns = log_time_ns;
        self.samples += 1;
        self.saturated += u64::from(f & flags::SATURATED != 0);
        self.overrun += u64::from(f & flags::OVERRUN != 0);
        self.daq_fault += u64::from(f & flags::DAQ_FAULT != 0);
        self.safe_state += u64::from(f & flags::SAFE_STATE != 0);
    }

    /// The `msmd.totals` metadata record (absent seqs and times as empty strings).
    pub fn to_metadata(&self) -> Metadata {
        let opt = |v: Option<u64>| v.map_or(String::new(), |v| v.to_string());
        let values = [
            self.samples.to_string(),
            opt(self.first_seq),
            opt(self.last_seq),
            self.seq_gaps.to_string(),
            self.missing_samples.to_string(),
            self.saturated.to_string(),
            self.overrun.to_string(),
            self.daq_fault.to_string(),
            self.safe_state.to_string(),
            opt(self.first_log_time_ns),
            self.last_log_time_ns.to_string(),
        ];
        Metadata {
            name: TOTALS_METADATA_NAME.into(),
            metadata: TOTAL_KEYS
                .iter()
                .map(|k| k.to_string())
                .zip(values)
                .collect(),
        }
    }

    /// Read a `msmd.totals` record back; the key that is missing or not a count.
    pub fn from_metadata(m: &Metadata) -> std::result::Result<Self, TotalsError> {
        let get = |k: &'static str| -> std::result::Result<Option<u64>, TotalsError> {
            let v = m.metadata.get(k).ok_or(TotalsError::MissingKey(k))?;
            if v.is_empty() {
                return Ok(None);
            }
            v.parse().map(Some).map_err(|_| TotalsError::NotACount {
                key: k,
                value: v.clone(),
            })
        };
        let req = |k: &'static str| get(k)?.ok_or(TotalsError::Empty(k));
        Ok(SampleTotals {
            samples: req("samples")?,
            first_seq: get("first_seq")?,
            last_seq: get("last_seq")?,
            seq_gaps: req("seq_gaps")?,
            missing_samples: req("missing_samples")?,
            saturated: req("saturated")?,
            overrun: req("overrun")?,
            daq_fault: req("daq_fault")?,
            safe_state: req("safe_state")?,
            first_log_time_ns: get("first_log_time_ns")?,
            last_log_time_ns: req("last_log_time_ns")?,
        })
    }
}

/// The summary of one log file.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LogInfo {
    pub file: PathBuf,
    pub bytes: u64,
    /// The file has its summary (the writer finished it).
    pub complete: bool,
    /// Where an unfinished file stops being readable.
    pub cut_at: Option<u64>,
    pub cut_reason: Option<String>,
    pub version: String,
    pub backend: String,
    /// The control rate of the metadata, Hz; `None` when it is not a usable rate
    /// (0, negative, NaN, infinite or above 100 kHz), and then `rate_note` says so.
    pub rate_hz: Option<f64>,
    pub rate_note: Option<String>,
    pub samples: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    /// Controller time covered, s: (last − first + 1) / rate_hz; `None` without a
    /// usable rate (the wall-clock span still says how long the run was).
    pub duration_s: Option<f64>,
    /// Wall-clock span of the samples' log times, s.
    pub wall_s: f64,
    /// Places where seq jumps (or goes back).
    pub seq_gaps: u64,
    /// Samples missing in those jumps.
    pub missing_samples: u64,
    /// Samples the recorder reported lost (`samples_lost` events).
    pub lost_reported: u64,
    pub saturated: u64,
    pub overrun: u64,
    pub daq_fault: u64,
    pub safe_state: u64,
    pub events: u64,
    pub event_kinds: BTreeMap<String, u64>,
    /// How the counts were found: `summary` (the totals record and the MCAP summary of a
    /// finished file) or `scan: why` (every sample read).
    pub read_from: String,
    pub config_toml: String,
}

impl LogInfo {
    /// What `path` holds: from its summary when it is a finished msmd file with a
    /// totals record, else by reading every sample ([`LogInfo::scan`]).
    pub fn read(path: &Path) -> Result<LogInfo> {
        let r = LogReader::open(path)?;
        let why = if r.is_complete() {
            match from_summary(&r)? {
                Ok(info) => return Ok(info),
                Err(why) => why.to_string(),
            }
        } else {
            "unfinished, no summary".to_string()
        };
        Self::scan_reader(&r, why)
    }

    /// Read `path` once, sample by sample.
    pub fn scan(path: &Path) -> Result<LogInfo> {
        let r = LogReader::open(path)?;
        Self::scan_reader(&r, "asked to".into())
    }

    fn empty(r: &LogReader, read_from: String) -> LogInfo {
        let LogMeta {
            config_toml,
            version,
            backend,
            rate_hz,
        } = r.meta().clone();
        let (rate_hz, rate_note) = usable_rate(rate_hz);
        LogInfo {
            file: r.path().to_path_buf(),
            bytes: r.len(),
            complete: r.is_complete(),
            cut_at: None,
            cut_reason: None,
            version,
            backend,
            rate_hz,
            rate_note,
            samples: 0,
            first_seq: None,
            last_seq: None,
            duration_s: None,
            wall_s: 0.0,
            seq_gaps: 0,
            missing_samples: 0,
            lost_reported: 0,
            saturated: 0,
            overrun: 0,
            daq_fault: 0,
            safe_state: 0,
            events: 0,
            event_kinds: BTreeMap::new(),
            read_from,
            config_toml,
        }
    }

    /// Fill in the sample counts.
    fn set_totals(&mut self, t: &SampleTotals) {
        self.samples = t.samples;
        self.first_seq = t.first_seq;
        self.last_seq = t.last_seq;
        self.seq_gaps = t.seq_gaps;
        self.missing_samples = t.missing_samples;
        self.saturated = t.saturated;
        self.overrun = t.overrun;
        self.daq_fault = t.daq_fault;
        self.safe_state = t.safe_state;
        self.duration_s = match (t.first_seq, t.last_seq, self.rate_hz) {
            (Some(a), Some(b), Some(rate)) => Some((b.saturating_sub(a) + 1) as f64 / rate),
            (_, _, Some(_)) => Some(0.0),
            _ => None,
        };
        if let Some(t0) = t.first_log_time_ns {
            self.wall_s = t.last_log_time_ns.saturating_sub(t0) as f64 * 1e-9;
        }
    }

    fn count_event(&mut self, v: &serde_json::Value) {
        self.events += 1;
        let kind = v
            .get("event")
            .and_then(|k| k.as_str())
            .unwrap_or("other")
            .to_string();
        *self.event_kinds.entry(kind).or_default() += 1;
        if let Some(LoopEvent::SamplesLost { samples, .. }) = parse_event(v) {
            self.lost_reported += samples;
        }
    }

    fn scan_reader(r: &LogReader, why: String) -> Result<LogInfo> {
        let mut info = Self::empty(r, format!("scan: {why}"));
        let mut totals = SampleTotals::default();
        let mut it = r.samples();
        for s in it.by_ref() {
            let s = s?;
            totals.push(s.seq, s.flags, s.log_time_ns);
        }
        if let Some(Cut { offset, what }) = it.cut() {
            info.cut_at = Some(*offset);
            info.cut_reason = Some(what.clone());
        }
        info.set_totals(&totals);
        for (_, v) in r.events()? {
            info.count_event(&v);
        }
        Ok(info)
    }

    /// Samples missing from the file: the larger of the seq-gap count and the losses the
    /// `samples_lost` events report (a queue loss shows up as both).
    pub fn dropped(&self) -> u64 {
        self.missing_samples.max(self.lost_reported)
    }
}

/// The highest control rate msmd runs at (the config's limit), Hz.
const MAX_RATE_HZ: f64 = 100_000.0;

/// The metadata's rate if it can be one (finite, positive, at most [`MAX_RATE_HZ`]),
/// else `None` and why.
fn usable_rate(rate_hz: f64) -> (Option<f64>, Option<String>) {
    if rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ {
        (Some(rate_hz), None)
    } else {
        (
            None,
            Some(format!(
                "its metadata rate_hz = {rate_hz} is not a control rate (0 < rate <= \
                 {MAX_RATE_HZ} Hz): rate unknown, controller time not computed"
            )),
        )
    }
}

impl std::fmt::Display for LogInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let opt = |v: Option<u64>| v.map_or("-".to_string(), |v| v.to_string());
        writeln!(
            f,
            "file        {} ({} bytes)",
            self.file.display(),
            self.bytes
        )?;
        match (&self.cut_at, &self.cut_reason) {
            _ if self.complete => writeln!(f, "complete    yes (has its summary)")?,
            (Some(at), Some(why)) => writeln!(
                f,
                "complete    no: readable up to byte {at} ({why}); `msmctl log recover` writes a complete copy"
            )?,
            _ => writeln!(
                f,
                "complete    no summary (the writer did not finish); `msmctl log recover` writes a complete copy"
            )?,
        }
        match (self.rate_hz, &self.rate_note) {
            (Some(rate), _) => writeln!(
                f,
                "msmd        {} · backend {} · {rate} Hz",
                self.version, self.backend
            )?,
            (None, note) => writeln!(
                f,
                "msmd        {} · backend {} · rate unknown ({})",
                self.version,
                self.backend,
                note.as_deref().unwrap_or("no rate")
            )?,
        }
        match self.duration_s {
            Some(d) => writeln!(
                f,
                "duration    {d:.3} s controller time, {:.3} s wall clock",
                self.wall_s
            )?,
            None => writeln!(
                f,
                "duration    unknown controller time (no usable rate), {:.3} s wall clock",
                self.wall_s
            )?,
        }
        writeln!(
            f,
            "samples     {} (seq {} … {})",
            self.samples,
            opt(self.first_seq),
            opt(self.last_seq)
        )?;
        writeln!(
            f,
            "seq gaps    {} ({} samples missing; {} reported lost by the recorder)",
            self.seq_gaps, self.missing_samples, self.lost_reported
        )?;
        writeln!(f, "dropped     {}", self.dropped())?;
        writeln!(f, "read from   {}", self.read_from)?;
        writeln!(
            f,
            "flags       saturated {} · overrun {} · daq_fault {} · safe_state {}",
            self.saturated, self.overrun, self.daq_fault, self.safe_state
        )?;
        let kinds: Vec<String> = self
            .event_kinds
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect();
        if kinds.is_empty() {
            writeln!(f, "events      {}", self.events)?;
        } else {
            writeln!(f, "events      {} ({})", self.events, kinds.join(", "))?;
        }
        writeln!(f, "config:")?;
        for line in self.config_toml.lines() {
            writeln!(f, "  {line}")?;
        }
        Ok(())
    }
}

/// The most bytes of summary section read (about 0.35 KiB per chunk: a million chunks).
const MAX_SUMMARY_BYTES: u64 = 512 << 20;

/// What the summary section of a finished file says, as far as msmd uses it.
pub(crate) struct SummarySection {
    pub channels: Channels,
    pub stats: Option<mcap::records::Statistics>,
    /// In file order.
    pub chunk_indexes: Vec<mcap::records::ChunkIndex>,
    /// Offset and length of the `msmd.totals` metadata record.
    pub totals_at: Option<(u64, u64)>,
}

impl SummarySection {
    /// Messages on channels of `kind`, from the statistics.
    pub fn count(&self, kind: Kind) -> Option<u64> {
        let stats = self.stats.as_ref()?;
        Some(
            stats
                .channel_message_counts
                .iter()
                .filter(|(&c, _)| self.channels.kind(c) == kind)
                .map(|(_, &n)| n)
                .sum(),
        )
    }

    /// Call `f` with (chunk offset, log time, payload) of every message on channels of
    /// `kind`, in file order, decoding only the chunks whose message indexes list such a
    /// channel; stops once `expected` messages were seen.
    pub fn for_each_in_chunks(
        &self,
        path: &Path,
        kind: Kind,
        expected: u64,
        mut f: impl FnMut(u64, u64, &[u8]) -> Result<()>,
    ) -> Result<u64> {
        let mut zstd = None;
        let mut seen = 0;
        for c in &self.chunk_indexes {
            if seen >= expected {
                break;
            }
            if !c
                .message_index_offsets
                .keys()
                .any(|&ch| self.channels.kind(ch) == kind)
            {
                continue;
            }
            let corrupt = |offset: u64, reason: String| LogError::Corrupt {
                path: path.to_path_buf(),
                offset,
                reason,
            };
            let mut sc = Scanner::resume_at(path, c.chunk_start_offset)?;
            match finish_raw(sc.next_raw()?, &mut zstd) {
                u @ Unit::Chunk { .. } => {
                    for (opcode, body) in u.records() {
                        if opcode != op::MESSAGE {
                            continue;
                        }
                        let (ch, t, data) = records::message(body);
                        if self.channels.kind(ch) == kind {
                            seen += 1;
                            f(c.chunk_start_offset, t, data)?;
                        }
                    }
                }
                Unit::BadChunk { offset, what } | Unit::Stop { offset, what } => {
                    return Err(corrupt(offset, what))
                }
                _ => {
                    return Err(corrupt(
                        c.chunk_start_offset,
                        "its chunk index points to no chunk".into(),
                    ))
                }
            }
        }
        Ok(seen)
    }
}

/// Why a finished file's summary does not give its counts (the file is then scanned,
/// and `log info` says why: `read_from` is `scan: ` and this).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub(crate) enum UnusableSummary {
    #[error("it is too short to have a summary")]
    TooShort,
    #[error("its footer points to no summary section")]
    NoSummarySection,
    #[error(
        "its summary section is {bytes} bytes, more than the {mib} MiB read whole",
        mib = MAX_SUMMARY_BYTES >> 20
    )]
    TooLarge { bytes: u64 },
    #[error("its summary has no {TOTALS_METADATA_NAME} record (not written by this msmd)")]
    NoTotals,
    #[error("its summary has no statistics record")]
    NoStatistics,
    #[error("its statistics count {statistics} samples, its totals {totals}")]
    SampleCounts { statistics: u64, totals: u64 },
    /// The statistics' event count against the events in the indexed chunks.
    #[error("its statistics count {statistics} events, its indexed chunks hold {chunks}")]
    EventCounts { statistics: u64, chunks: u64 },
}

/// The summary section of a finished file (`Ok(Err(why))` when there is none to use).
pub(crate) fn read_summary(
    path: &Path,
    len: u64,
) -> Result<std::result::Result<SummarySection, UnusableSummary>> {
    let io = |e| LogError::io(path, e);
    let corrupt = |offset: u64, reason: String| LogError::Corrupt {
        path: path.to_path_buf(),
        offset,
        reason,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    if len < 8 + 29 + 8 {
        return Ok(Err(UnusableSummary::TooShort));
    }
    // Footer: opcode, length, summary_start, summary_offset_start, crc; then the magic.
    let footer_at = len - 8 - 29;
    f.seek(SeekFrom::Start(footer_at + 9)).map_err(io)?;
    let mut footer = [0u8; 20];
    f.read_exact(&mut footer).map_err(io)?;
    let summary_start = u64::from_le_bytes(footer[..8].try_into().expect("8 bytes"));
    if summary_start == 0 {
        return Ok(Err(UnusableSummary::NoSummarySection));
    }
    if summary_start < 8 || summary_start > footer_at {
        return Err(corrupt(
            footer_at,
            format!("its footer's summary start {summary_start} is outside the file"),
        ));
    }
    if footer_at - summary_start > MAX_SUMMARY_BYTES {
        return Ok(Err(UnusableSummary::TooLarge {
            bytes: footer_at - summary_start,
        }));
    }
    let mut summary = vec![0u8; (footer_at - summary_start) as usize];
    f.seek(SeekFrom::Start(summary_start)).map_err(io)?;
    f.read_exact(&mut summary).map_err(io)?;
    let mut out = SummarySection {
        channels: Channels::default(),
        stats: None,
        chunk_indexes: Vec::new(),
        totals_at: None,
    };
    let mut at = 0usize;
    while at < summary.len() {
        let offset = summary_start + at as u64;
        if summary.len() - at < 9 {
            return Err(corrupt(offset, "a summary record is cut".into()));
        }
        let opcode = summary[at];
        let rec_len = u64::from_le_bytes(summary[at + 1..at + 9].try_into().expect("8 bytes"));
        if rec_len > (summary.len() - at - 9) as u64 {
            return Err(corrupt(
                offset,
                format!(
                    "a {} record in the summary declares {rec_len} bytes, more than the \
                     summary holds",
                    records::op_name(opcode)
                ),
            ));
        }
        let body = &summary[at + 9..at + 9 + rec_len as usize];
        at += 9 + rec_len as usize;
        if !matches!(
            opcode,
            op::SCHEMA | op::CHANNEL | op::STATISTICS | op::CHUNK_INDEX | op::METADATA_INDEX
        ) {
            continue;
        }
        let rec = mcap::parse_record(opcode, body).map_err(|e| {
            corrupt(
                offset,
                format!(
                    "its summary's {} record does not parse: {e}",
                    records::op_name(opcode)
                ),
            )
        })?;
        match rec {
            Record::Schema { .. } | Record::Channel(_) => out.channels.observe(&rec),
            Record::Statistics(s) => out.stats = Some(s),
            Record::ChunkIndex(c) => out.chunk_indexes.push(c),
            Record::MetadataIndex(m) if m.name == TOTALS_METADATA_NAME => {
                out.totals_at = Some((m.offset, m.length))
            }
            _ => {}
        }
    }
    out.chunk_indexes.sort_by_key(|c| c.chunk_start_offset);
    Ok(Ok(out))
}

/// [`LogInfo`] of a finished file from its totals record and summary: `Ok(Err(why))`
/// when the file does not have what it takes (then it is scanned instead).
fn from_summary(r: &LogReader) -> Result<std::result::Result<LogInfo, UnusableSummary>> {
    let path = r.path();
    let len = r.len();
    let io = |e| LogError::io(path, e);
    let corrupt = |offset: u64, reason: String| LogError::Corrupt {
        path: path.to_path_buf(),
        offset,
        reason,
    };
    let sum = match read_summary(path, len)? {
        Ok(s) => s,
        Err(why) => return Ok(Err(why)),
    };
    let totals_at = sum.totals_at;
    let mut f = std::fs::File::open(path).map_err(io)?;
    let Some((t_off, t_len)) = totals_at else {
        return Ok(Err(UnusableSummary::NoTotals));
    };
    let (Some(samples), Some(events_expected)) = (sum.count(Kind::Sample), sum.count(Kind::Event))
    else {
        return Ok(Err(UnusableSummary::NoStatistics));
    };
    if !(9..=records::MAX_RECORD_BYTES).contains(&t_len) || t_off.saturating_add(t_len) > len {
        return Err(corrupt(
            t_off,
            format!("its {TOTALS_METADATA_NAME} index gives {t_len} bytes at byte {t_off}"),
        ));
    }
    let mut rec = vec![0u8; t_len as usize];
    f.seek(SeekFrom::Start(t_off)).map_err(io)?;
    f.read_exact(&mut rec).map_err(io)?;
    let totals = match mcap::parse_record(rec[0], &rec[9..]) {
        Ok(Record::Metadata(m)) if rec[0] == op::METADATA => {
            SampleTotals::from_metadata(&m).map_err(|e| corrupt(t_off, e.to_string()))?
        }
        _ => {
            return Err(corrupt(
                t_off,
                format!("its {TOTALS_METADATA_NAME} index points to no metadata record"),
            ))
        }
    };
    // The totals must agree with the MCAP statistics, or the file is scanned.
    if samples != totals.samples {
        return Ok(Err(UnusableSummary::SampleCounts {
            statistics: samples,
            totals: totals.samples,
        }));
    }
    let mut info = LogInfo::empty(r, "summary".into());
    info.set_totals(&totals);
    // Events: only the chunks whose message indexes list an event channel.
    let mut values = Vec::new();
    sum.for_each_in_chunks(path, Kind::Event, events_expected, |at, _, data| {
        let v: serde_json::Value = serde_json::from_slice(data)
            .map_err(|e| corrupt(at, format!("an /msm/event message is not JSON: {e}")))?;
        values.push(v);
        Ok(())
    })?;
    for v in &values {
        info.count_event(v);
    }
    if info.events != events_expected {
        return Ok(Err(UnusableSummary::EventCounts {
            statistics: events_expected,
            chunks: info.events,
        }));
    }
    Ok(Ok(info))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn totals_refusal(m: &Metadata) -> String {
        SampleTotals::from_metadata(m).unwrap_err().to_string()
    }

    /// The refusals word for word: `log info` reports them as the file's corruption.
    #[test]
    fn totals_refusals_read_as_before() {
        let t = SampleTotals {
            samples: 3,
            first_seq: Some(7),
            last_seq: Some(9),
            ..SampleTotals::default()
        };
        let m = t.to_metadata();
        assert_eq!(SampleTotals::from_metadata(&m).unwrap(), t);
        let with = |k: &str, v: &str| {
            let mut m = m.clone();
            m.metadata.insert(k.into(), v.into());
            m
        };
        assert_eq!(
            totals_refusal(&Metadata {
                name: TOTALS_METADATA_NAME.into(),
                metadata: Default::default(),
            }),
            "its msmd.totals record has no key `samples`"
        );
        assert_eq!(
            totals_refusal(&with("seq_gaps", "x")),
            "its msmd.totals record's `seq_gaps` = \"x\" is not a count"
        );
        assert_eq!(
            totals_refusal(&with("samples", "")),
            "its msmd.totals record's `samples` is empty"
        );
    }

    /// Why the summary is not used, word for word: `log info` shows it after `scan: `.
    #[test]
    fn unusable_summaries_read_as_before() {
        for (why, text) in [
            (
                UnusableSummary::NoTotals,
                "its summary has no msmd.totals record (not written by this msmd)",
            ),
            (
                UnusableSummary::NoStatistics,
                "its summary has no statistics record",
            ),
            (
                UnusableSummary::SampleCounts {
                    statistics: 500,
                    totals: 501,
                },
                "its statistics count 500 samples, its totals 501",
            ),
            (
                UnusableSummary::EventCounts {
                    statistics: 4,
                    chunks: 3,
                },
                "its statistics count 4 events, its indexed chunks hold 3",
            ),
        ] {
            assert_eq!(why.to_string(), text);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        let why = |len: u64| match read_summary(&path, len).unwrap() {
            Ok(_) => panic!("a summary"),
            Err(why) => why.to_string(),
        };
        std::fs::write(&path, [0; 10]).unwrap();
        assert_eq!(why(10), "it is too short to have a summary");
        std::fs::write(&path, [0; 64]).unwrap();
        assert_eq!(why(64), "its footer points to no summary section");
        // A sparse file with a footer whose summary starts at byte 8.
        let len = 600u64 << 20;
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(len).unwrap();
        let mut f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.seek(SeekFrom::Start(len - 8 - 29 + 9)).unwrap();
        std::io::Write::write_all(&mut f, &8u64.to_le_bytes()).unwrap();
        drop(f);
        assert_eq!(
            why(len),
            format!(
                "its summary section is {} bytes, more than the 512 MiB read whole",
                len - 8 - 29 - 8
            )
        );
    }
}
