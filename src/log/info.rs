//! `msmctl log info` (SPEC §4, issue 6 item 5): what a log holds, in one streaming pass.

use super::reader::{Cut, LogReader};
use super::schema::parse_event;
use super::{LogMeta, Result};
use crate::control::flags;
use crate::sample::LoopEvent;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
    pub config_toml: String,
}

impl LogInfo {
    /// Read `path` once, sample by sample.
    pub fn scan(path: &Path) -> Result<LogInfo> {
        let r = LogReader::open(path)?;
        let LogMeta {
            config_toml,
            version,
            backend,
            rate_hz,
        } = r.meta().clone();
        let (rate_hz, rate_note) = usable_rate(rate_hz);
        let mut info = LogInfo {
            file: path.to_path_buf(),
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
            config_toml,
        };
        let (mut t_first, mut t_last) = (None, 0u64);
        let mut it = r.samples();
        for s in it.by_ref() {
            let s = s?;
            if let Some(prev) = info.last_seq {
                if s.seq != prev.wrapping_add(1) {
                    info.seq_gaps += 1;
                    info.missing_samples += s.seq.saturating_sub(prev + 1);
                }
            }
            info.first_seq.get_or_insert(s.seq);
            info.last_seq = Some(s.seq);
            t_first.get_or_insert(s.log_time_ns);
            t_last = s.log_time_ns;
            info.samples += 1;
            let f = s.flags;
            info.saturated += u64::from(f & flags::SATURATED != 0);
            info.overrun += u64::from(f & flags::OVERRUN != 0);
            info.daq_fault += u64::from(f & flags::DAQ_FAULT != 0);
            info.safe_state += u64::from(f & flags::SAFE_STATE != 0);
        }
        if let Some(Cut { offset, what }) = it.cut() {
            info.cut_at = Some(*offset);
            info.cut_reason = Some(what.clone());
        }
        info.duration_s = match (info.first_seq, info.last_seq, info.rate_hz) {
            (Some(a), Some(b), Some(rate)) => Some((b.saturating_sub(a) + 1) as f64 / rate),
            (_, _, Some(_)) => Some(0.0),
            _ => None,
        };
        if let Some(t0) = t_first {
            info.wall_s = t_last.saturating_sub(t0) as f64 * 1e-9;
        }
        for (_, v) in r.events()? {
            info.events += 1;
            let kind = v
                .get("event")
                .and_then(|k| k.as_str())
                .unwrap_or("other")
                .to_string();
            *info.event_kinds.entry(kind).or_default() += 1;
            if let Some(LoopEvent::SamplesLost { samples, .. }) = parse_event(&v) {
                info.lost_reported += samples;
            }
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
