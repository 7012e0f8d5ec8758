//! Replay of a recorded run: the per-segment metrics of
//! [`crate::analysis::metrics`] recomputed from the samples of a log, the run's
//! totals, CSV export of chosen [`Sample`] fields and the side-by-side comparison
//! table of several runs (the seed's Fig. 9 for real runs).
//!
//! Everything streams: samples are pushed one at a time ([`Summarizer::push`],
//! [`CsvWriter::push`]) and nothing grows with the length of the log, so a 1-hour
//! log (7.2 M samples at 2 kHz) replays in constant memory. Samples and events are
//! those of the MCAP log of docs/mcap.md; segments start where an applied reference
//! command took effect, exactly as the simulator feeds [`Metrics::segment`].

use crate::analysis::metrics::{Metrics, SegmentMetrics};
use crate::config::Config;
use crate::control::{flags, Command};
use crate::log::schema::event_seq;
use crate::sample::{FieldType, LoopEvent, SafeReason, Sample};
use serde::Serialize;
use std::io::Write;

/// What can go wrong replaying a log or exporting its samples.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(
        "events are not in cycle order: an event of cycle {later} follows one of cycle {earlier}"
    )]
    EventsOutOfOrder { earlier: u64, later: u64 },
    #[error("sample seq {seq} follows seq {last}: the samples are not in cycle order")]
    SamplesOutOfOrder { seq: u64, last: u64 },
    #[error("settle time must be a finite, non-negative duration, got {0} s")]
    Settle(f64),
    /// The sample source failed (a corrupt chunk, an unreadable file).
    #[error("reading sample {index}: {source}")]
    Sample {
        index: u64,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("--fields `{0}` has an empty field name (valid: {valid})", valid = Field::valid_names())]
    EmptyFieldName(String),
    #[error("unknown field `{0}` in --fields (valid: {valid})", valid = Field::valid_names())]
    UnknownField(String),
    #[error("field `{0}` is given twice in --fields")]
    FieldTwice(String),
    #[error("no fields to export (valid: {valid})", valid = Field::valid_names())]
    NoFields,
    #[error("{what}: {source}")]
    Io {
        what: &'static str,
        source: std::io::Error,
    },
    #[error("Parquet: {0}")]
    Parquet(#[from] parquet::errors::ParquetError),
}

type Result<T, E = ReplayError> = std::result::Result<T, E>;

fn io(what: &'static str) -> impl FnOnce(std::io::Error) -> ReplayError {
    move |source| ReplayError::Io { what, source }
}

/// Totals of a whole run (docs/mcap.md `flags` and `/msm/event`).
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Totals {
    /// Samples in the log.
    pub samples: u64,
    pub first_seq: Option<u64>,
    pub last_seq: Option<u64>,
    /// From the first to the end of the last sample's cycle, s.
    pub duration_s: f64,
    /// Places where `seq` jumps by more than one (docs/mcap.md: there should be none).
    pub seq_gaps: u64,
    /// Cycles missing in those gaps.
    pub missing_samples: u64,
    /// Samples flagged `overrun`.
    pub overrun_cycles: u64,
    /// Periods skipped by overruns, from the `overruns` events.
    pub missed_periods: u64,
    /// Time with the command saturated, s.
    pub saturated_s: f64,
    /// Samples flagged `daq_fault`.
    pub daq_fault_cycles: u64,
    /// Fault episodes (`daq_fault` events).
    pub daq_fault_events: u64,
    /// Time in the safe state, s.
    pub safe_state_s: f64,
    /// Safe-state entries by the operator's `stop`.
    pub safe_state_stops: u64,
    /// Safe-state entries after consecutive DAQ faults.
    pub safe_state_faults: u64,
    /// Samples the control thread could not queue (the largest `samples_lost` count).
    pub samples_lost: u64,
    /// Commands applied, and commands dropped because they no longer fitted the mode.
    pub commands_applied: u64,
    pub commands_dropped: u64,
}

/// What [`summarize`] returns.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    pub rate_hz: f64,
    pub settle_s: f64,
    pub segments: Vec<SegmentMetrics>,
    pub totals: Totals,
}

/// Checks that the events are in cycle order (the order the loop emitted them).
pub fn check_events(events: &[LoopEvent]) -> Result<()> {
    for w in events.windows(2) {
        let (a, b) = (event_seq(&w[0]), event_seq(&w[1]));
        if b < a {
            return Err(ReplayError::EventsOutOfOrder {
                earlier: a,
                later: b,
            });
        }
    }
    Ok(())
}

/// The streaming form of [`summarize`]: push the samples in order, then
/// [`Self::finish`].
pub struct Summarizer<'a> {
    events: &'a [LoopEvent],
    next_event: usize,
    metrics: Metrics,
    rate_hz: f64,
    settle_s: f64,
    totals: Totals,
    saturated: u64,
    safe: u64,
    /// Reference segments started so far (the one of the last sample pushed), and its label.
    segment: u32,
    label: String,
}

impl<'a> Summarizer<'a> {
    /// `events` in the order of the log; metrics start `settle_s` into each segment
    /// (as `simulate` and `demo` compute them).
    pub fn new(events: &'a [LoopEvent], cfg: &Config, settle_s: f64) -> Result<Self> {
        if !settle_s.is_finite() || settle_s < 0.0 {
            return Err(ReplayError::Settle(settle_s));
        }
        check_events(events)?;
        let rate_hz = cfg.loop_.rate_hz;
        Ok(Self {
            events,
            next_event: 0,
            metrics: Metrics::new(rate_hz, settle_s),
            rate_hz,
            settle_s,
            totals: Totals::default(),
            saturated: 0,
            safe: 0,
            segment: 0,
            label: String::new(),
        })
    }

    /// Events of cycles up to `seq` (all of them with `None`).
    fn take_events(&mut self, seq: Option<u64>) {
        while let Some(e) = self.events.get(self.next_event) {
            if seq.is_some_and(|s| event_seq(e) > s) {
                break;
            }
            self.next_event += 1;
            let t = &mut self.totals;
            match *e {
                LoopEvent::Applied { command, .. } => {
                    t.commands_applied += 1;
                    if let (Command::Reference(r), Some(_)) = (command, seq) {
                        self.metrics.segment(r);
                        self.segment += 1;
                        self.label = r.describe();
                    }
                }
                LoopEvent::Dropped { .. } => t.commands_dropped += 1,
                LoopEvent::DaqFault { .. } => t.daq_fault_events += 1,
                LoopEvent::SafeState { reason, .. } => match reason {
                    SafeReason::Stop => t.safe_state_stops += 1,
                    SafeReason::DaqFaults(_) | SafeReason::FrameLoss => t.safe_state_faults += 1,
                    SafeReason::Shutdown => {}
                },
                LoopEvent::Overruns { missed_periods, .. } => t.missed_periods += missed_periods,
                LoopEvent::SamplesLost { samples, .. } => {
                    t.samples_lost = t.samples_lost.max(samples)
                }
                LoopEvent::Started { .. }
                | LoopEvent::DaqRecovered { .. }
                | LoopEvent::Model { .. }
                | LoopEvent::Stopped { .. } => {}
            }
        }
    }

    /// The next sample of the log. Samples must come in increasing `seq`.
    pub fn push(&mut self, s: &Sample) -> Result<()> {
        if let Some(last) = self.totals.last_seq {
            if s.seq <= last {
                return Err(ReplayError::SamplesOutOfOrder { seq: s.seq, last });
            }
            if s.seq > last + 1 {
                self.totals.seq_gaps += 1;
                self.totals.missing_samples += s.seq - last - 1;
            }
        } else {
            self.totals.first_seq = Some(s.seq);
        }
        self.totals.last_seq = Some(s.seq);
        self.take_events(Some(s.seq));
        self.metrics.push(s);
        let t = &mut self.totals;
        t.samples += 1;
        if s.flags & flags::SATURATED != 0 {
            self.saturated += 1;
        }
        if s.flags & flags::OVERRUN != 0 {
            t.overrun_cycles += 1;
        }
        if s.flags & flags::DAQ_FAULT != 0 {
            t.daq_fault_cycles += 1;
        }
        if s.flags & flags::SAFE_STATE != 0 {
            self.safe += 1;
        }
        Ok(())
    }

    /// The segment of the last sample pushed: its number (1 for the first reference
    /// segment, as in the metrics table; 0 before any) and label (empty before any).
    pub fn segment(&self) -> (u32, &str) {
        (self.segment, &self.label)
    }

    /// The samples pushed so far.
    pub fn samples(&self) -> u64 {
        self.totals.samples
    }

    pub fn finish(mut self) -> ReplayReport {
        self.take_events(None);
        let ts = 1.0 / self.rate_hz;
        let mut totals = self.totals;
        if let (Some(a), Some(b)) = (totals.first_seq, totals.last_seq) {
            totals.duration_s = (b - a + 1) as f64 * ts;
        }
        totals.saturated_s = self.saturated as f64 * ts;
        totals.safe_state_s = self.safe as f64 * ts;
        ReplayReport {
            rate_hz: self.rate_hz,
            settle_s: self.settle_s,
            segments: self.metrics.finish(),
            totals,
        }
    }
}

/// Per-segment metrics and totals of a recorded run, streaming the samples once.
/// `cfg` is the run's config (the log's metadata); `settle_s` as for `simulate`.
pub fn summarize<E: Into<Box<dyn std::error::Error + Send + Sync>>>(
    samples: impl Iterator<Item = Result<Sample, E>>,
    events: &[LoopEvent],
    cfg: &Config,
    settle_s: f64,
) -> Result<ReplayReport> {
    let mut s = Summarizer::new(events, cfg, settle_s)?;
    for (i, sample) in samples.enumerate() {
        let sample = sample.map_err(|e| ReplayError::Sample {
            index: i as u64 + 1,
            source: e.into(),
        })?;
        s.push(&sample)?;
    }
    Ok(s.finish())
}

/// The totals as text, lab units.
/// One hysteresis model of a run (docs/mcap.md `/msm/model`): from which cycle it ran,
/// where it came from and its size.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelLine {
    pub seq: u64,
    /// Its first cycle's time since the start, s.
    pub t_s: f64,
    pub change: u64,
    pub source: crate::model::ModelSource,
    pub operators: usize,
    pub dc_gain: f64,
}

/// The models of a log in the order they ran, at `rate_hz`.
pub fn model_lines(models: &[crate::model::ModelRecord], rate_hz: f64) -> Vec<ModelLine> {
    models
        .iter()
        .map(|r| ModelLine {
            seq: r.seq,
            t_s: r.seq as f64 / rate_hz,
            change: r.change,
            source: r.source,
            operators: r.model.operators(),
            dc_gain: r.model.dc_gain,
        })
        .collect()
}

/// A line per model: which model ran when.
pub fn models_text(lines: &[ModelLine]) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    for l in lines {
        let _ = writeln!(
            s,
            "model {} from seq {} (t = {:.3} s): {}, {} operators, dc_gain {:.6e} m/A",
            l.change, l.seq, l.t_s, l.source, l.operators, l.dc_gain
        );
    }
    s
}

pub fn totals_text(t: &Totals) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let seqs = match (t.first_seq, t.last_seq) {
        (Some(a), Some(b)) => format!("seq {a}..={b}"),
        _ => "no samples".into(),
    };
    let _ = writeln!(
        s,
        "duration {:.3} s, {} samples ({seqs}), {} seq gaps ({} missing), {} lost in the queue",
        t.duration_s, t.samples, t.seq_gaps, t.missing_samples, t.samples_lost
    );
    let _ = writeln!(
        s,
        "overruns {} cycles ({} periods missed), saturated {:.3} s, DAQ faults {} cycles in {} episodes",
        t.overrun_cycles, t.missed_periods, t.saturated_s, t.daq_fault_cycles, t.daq_fault_events
    );
    let _ = writeln!(
        s,
        "safe state {:.3} s ({} stops, {} after DAQ faults), commands {} applied, {} dropped",
        t.safe_state_s,
        t.safe_state_stops,
        t.safe_state_faults,
        t.commands_applied,
        t.commands_dropped
    );
    s
}

/// Several runs side by side (the seed's Fig. 9): one row per run × segment.
pub fn comparison_table(runs: &[(&str, &[SegmentMetrics])]) -> String {
    use std::fmt::Write;
    let width = runs
        .iter()
        .map(|(n, _)| n.chars().count())
        .max()
        .unwrap_or(0)
        .max(4);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<width$} {:>3} {:<6} {:>9} {:>9} {:>9} {:>8} {:>7}  reference",
        "run", "#", "mode", "rms", "max", "steady", "settle", "over"
    );
    let _ = writeln!(
        out,
        "{:<width$} {:>3} {:<6} {:>9} {:>9} {:>9} {:>8} {:>7}",
        "", "", "", "um", "um", "um", "ms", "%"
    );
    for (name, segments) in runs {
        for (i, s) in segments.iter().enumerate() {
            let c = s.cells();
            let _ = writeln!(
                out,
                "{:<width$} {:>3} {:<6} {:>9} {:>9} {:>9} {:>8} {:>7}  {}",
                name,
                i + 1,
                s.mode,
                c.rms,
                c.max,
                c.steady,
                c.settle,
                c.over,
                crate::control::reference::lab_units(
                    &s.label,
                    s.tracks == crate::analysis::metrics::Tracked::Current
                )
            );
        }
    }
    out
}

/// Two runs of the same command timeline side by side (`replay --config OTHER`):
/// one row per segment, the metrics of `a` then of `b`, paired by position.
pub fn side_by_side(
    a_name: &str,
    a: &[SegmentMetrics],
    b_name: &str,
    b: &[SegmentMetrics],
) -> String {
    use std::fmt::Write;
    let cells = |s: Option<&SegmentMetrics>| match s.map(SegmentMetrics::cells) {
        Some(c) => format!(
            "{:>8} {:>8} {:>8} {:>7} {:>6}",
            c.rms, c.max, c.steady, c.settle, c.over
        ),
        None => format!("{:>8} {:>8} {:>8} {:>7} {:>6}", "-", "-", "-", "-", "-"),
    };
    let head = |name: &str| {
        let name: String = name.chars().take(41).collect();
        format!("{name:^41}")
    };
    let units = format!(
        "{:>8} {:>8} {:>8} {:>7} {:>6}",
        "rms um", "max um", "stdy um", "setl ms", "over %"
    );
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<3} {:<6} | {} | {}",
        "",
        "",
        head(a_name),
        head(b_name)
    );
    let _ = writeln!(
        out,
        "{:<3} {:<6} | {units} | {units}  reference",
        "#", "mode"
    );
    for i in 0..a.len().max(b.len()) {
        let (x, y) = (a.get(i), b.get(i));
        let seg = x.or(y).expect("one of the two has segment i");
        let _ = writeln!(
            out,
            "{:<3} {:<6} | {} | {}  {}",
            i + 1,
            seg.mode,
            cells(x),
            cells(y),
            crate::control::reference::lab_units(
                &seg.label,
                seg.tracks == crate::analysis::metrics::Tracked::Current
            )
        );
    }
    out
}

/// A field of [`Sample`] for the CSV export: an index into the field table
/// [`Sample::FIELDS`] (docs/mcap.md names).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field(usize);

/// Left out of [`Field::DEFAULT`]: the timing fields.
const NOT_BY_DEFAULT: [&str; 3] = ["wake_latency_us", "cycle_time_us", "log_time_ns"];

impl Field {
    /// Every field, in table order.
    pub const ALL: [Field; Sample::COUNT] = {
        let mut all = [Field(0); Sample::COUNT];
        let mut i = 0;
        while i < Sample::COUNT {
            all[i] = Field(i);
            i += 1;
        }
        all
    };

    /// Exported when no `--fields` are given: everything but the timing fields.
    pub fn defaults() -> Vec<Field> {
        Field::ALL
            .into_iter()
            .filter(|f| !NOT_BY_DEFAULT.contains(&f.name()))
            .collect()
    }

    /// The field called `name`.
    pub fn by_name(name: &str) -> Option<Field> {
        Sample::index_of(name).map(Field)
    }

    pub fn name(self) -> &'static str {
        Sample::FIELDS[self.0].name
    }

    fn valid_names() -> String {
        Field::ALL.map(Field::name).join(", ")
    }

    /// A comma-separated list like `seq,t,reference,position`.
    pub fn parse_list(text: &str) -> Result<Vec<Field>> {
        let mut out = Vec::new();
        for name in text.split(',').map(str::trim) {
            if name.is_empty() {
                return Err(ReplayError::EmptyFieldName(text.to_string()));
            }
            let Some(f) = Field::by_name(name) else {
                return Err(ReplayError::UnknownField(name.to_string()));
            };
            if out.contains(&f) {
                return Err(ReplayError::FieldTwice(name.to_string()));
            }
            out.push(f);
        }
        Ok(out)
    }

    /// The value as CSV text: integers exact (mode as its constant), floats in their
    /// shortest round-trip form (the f32 the log stores, not a widened f64).
    #[inline]
    fn write(self, s: &Sample, out: &mut Vec<u8>) {
        let w = s.word(self.0);
        match Sample::FIELDS[self.0].ty {
            FieldType::U8 | FieldType::U64 => write_int(out, w),
            FieldType::F32 => write_float(out, f32::from_bits(w as u32)),
            FieldType::F64 => write_float(out, f64::from_bits(w)),
        }
    }
}

/// An integer, exact (the digits serde_json writes).
#[inline]
fn write_int(out: &mut Vec<u8>, v: impl itoa::Integer) {
    out.extend_from_slice(itoa::Buffer::new().format(v).as_bytes());
}

/// A float in its shortest round-trip form (as serde_json writes it); NaN and
/// infinities (which JSON cannot hold) as Rust prints them.
#[inline]
fn write_float<T: zmij::Float + std::fmt::Display + Into<f64> + Copy>(out: &mut Vec<u8>, v: T) {
    if v.into().is_finite() {
        out.extend_from_slice(zmij::Buffer::new().format_finite(v).as_bytes());
    } else {
        out.extend_from_slice(v.to_string().as_bytes());
    }
}

/// CSV export of chosen fields, one line per sample, with a header line.
pub struct CsvWriter<W: Write> {
    out: W,
    fields: Vec<Field>,
    /// The line being built (reused).
    line: Vec<u8>,
}

impl<W: Write> CsvWriter<W> {
    /// Writes the header. Wrap files in a `BufWriter`.
    pub fn new(mut out: W, fields: Vec<Field>) -> Result<Self> {
        if fields.is_empty() {
            return Err(ReplayError::NoFields);
        }
        let header: Vec<&str> = fields.iter().map(|f| f.name()).collect();
        writeln!(out, "{}", header.join(",")).map_err(io("writing the CSV header"))?;
        Ok(Self {
            out,
            fields,
            line: Vec::with_capacity(256),
        })
    }

    pub fn push(&mut self, s: &Sample) -> Result<()> {
        self.line.clear();
        for (i, f) in self.fields.iter().enumerate() {
            if i > 0 {
                self.line.push(b',');
            }
            f.write(s, &mut self.line);
        }
        self.line.push(b'\n');
        self.out.write_all(&self.line).map_err(io("writing CSV"))?;
        Ok(())
    }

    /// Flush and hand back the writer.
    pub fn finish(mut self) -> Result<W> {
        self.out.flush().map_err(io("flushing the CSV"))?;
        Ok(self.out)
    }
}

/// Rows buffered per Parquet row group (about 20 MB of columns).
const PARQUET_ROW_GROUP: usize = 1 << 18;

/// The Parquet schema of the export: the log each row comes from (when several logs go to
/// one file), the reference segment (number and label, as in the metrics table), then
/// every [`Sample`] field of the field table with the log's name and type.
fn parquet_schema(with_run: bool) -> String {
    let mut s = String::from("message msmd_sample {\n");
    if with_run {
        s.push_str("REQUIRED BYTE_ARRAY run (UTF8);\n");
    }
    s.push_str("REQUIRED INT32 segment;\nREQUIRED BYTE_ARRAY label (UTF8);\n");
    for f in Sample::FIELDS {
        let ty = match f.ty {
            FieldType::U8 => "INT32",
            FieldType::U64 => "INT64",
            FieldType::F32 => "FLOAT",
            FieldType::F64 => "DOUBLE",
        };
        let logical = match f.ty {
            FieldType::U8 => " (INTEGER(8, false))",
            FieldType::U64 => " (INTEGER(64, false))",
            FieldType::F32 | FieldType::F64 => "",
        };
        s.push_str(&format!("REQUIRED {ty} {}{logical};\n", f.name));
    }
    s.push('}');
    s
}

/// The values of one [`Sample`] field in a row group, in its Parquet physical type.
enum Column {
    I32(Vec<i32>),
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Column {
    fn of(ty: FieldType) -> Column {
        match ty {
            FieldType::U8 => Column::I32(Vec::new()),
            FieldType::U64 => Column::I64(Vec::new()),
            FieldType::F32 => Column::F32(Vec::new()),
            FieldType::F64 => Column::F64(Vec::new()),
        }
    }

    /// Append a field's word ([`Sample::word`]); u64 keeps its bits in the INT64.
    #[inline]
    fn push(&mut self, w: u64) {
        match self {
            Column::I32(v) => v.push(w as i32),
            Column::I64(v) => v.push(w as i64),
            Column::F32(v) => v.push(f32::from_bits(w as u32)),
            Column::F64(v) => v.push(f64::from_bits(w)),
        }
    }

    fn clear(&mut self) {
        match self {
            Column::I32(v) => v.clear(),
            Column::I64(v) => v.clear(),
            Column::F32(v) => v.clear(),
            Column::F64(v) => v.clear(),
        }
    }

    fn write(
        &self,
        col: &mut parquet::file::writer::SerializedColumnWriter<'_>,
    ) -> parquet::errors::Result<usize> {
        use parquet::data_type::{DoubleType, FloatType, Int32Type, Int64Type};
        match self {
            Column::I32(v) => col.typed::<Int32Type>().write_batch(v, None, None),
            Column::I64(v) => col.typed::<Int64Type>().write_batch(v, None, None),
            Column::F32(v) => col.typed::<FloatType>().write_batch(v, None, None),
            Column::F64(v) => col.typed::<DoubleType>().write_batch(v, None, None),
        }
    }
}

/// The columns of one row group.
struct Columns {
    run: Vec<parquet::data_type::ByteArray>,
    segment: Vec<i32>,
    label: Vec<parquet::data_type::ByteArray>,
    /// One per field of [`Sample::FIELDS`].
    fields: Vec<Column>,
}

impl Default for Columns {
    fn default() -> Self {
        Self {
            run: Vec::new(),
            segment: Vec::new(),
            label: Vec::new(),
            fields: Sample::FIELDS.iter().map(|f| Column::of(f.ty)).collect(),
        }
    }
}

/// Parquet export (`replay --parquet`): one row per sample, zstd-compressed (level 1) columns,
/// written a row group at a time.
pub struct ParquetWriter {
    out: parquet::file::writer::SerializedFileWriter<std::fs::File>,
    with_run: bool,
    cols: Columns,
    /// The run and label of the rows being pushed, shared by every row (no copy per row).
    run: parquet::data_type::ByteArray,
    label: (u32, parquet::data_type::ByteArray),
    rows: u64,
}

impl ParquetWriter {
    /// A new Parquet file on `file`; `with_run` adds the `run` column (several logs).
    pub fn new(file: std::fs::File, with_run: bool) -> Result<Self> {
        use parquet::basic::{Compression, Encoding, ZstdLevel};
        use parquet::schema::types::ColumnPath;
        let schema = parquet::schema::parser::parse_message_type(&parquet_schema(with_run))?;
        let mut props = parquet::file::properties::WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(1)?))
            .set_dictionary_enabled(false)
            // Min/max per column chunk (what readers prune row groups by), not per page.
            .set_statistics_enabled(parquet::file::properties::EnabledStatistics::Chunk)
            .set_max_row_group_row_count(Some(PARQUET_ROW_GROUP))
            .set_created_by(format!("msmd {}", env!("CARGO_PKG_VERSION")));
        for c in ["run", "label"] {
            props = props.set_column_dictionary_enabled(ColumnPath::from(c), true);
        }
        props =
            props.set_column_encoding(ColumnPath::from("segment"), Encoding::DELTA_BINARY_PACKED);
        for f in Sample::FIELDS {
            let encoding = if f.ty.is_float() {
                Encoding::BYTE_STREAM_SPLIT
            } else {
                Encoding::DELTA_BINARY_PACKED
            };
            props = props.set_column_encoding(ColumnPath::from(f.name), encoding);
        }
        let out = parquet::file::writer::SerializedFileWriter::new(
            file,
            std::sync::Arc::new(schema),
            std::sync::Arc::new(props.build()),
        )?;
        Ok(Self {
            out,
            with_run,
            cols: Columns::default(),
            run: "".into(),
            label: (0, "".into()),
            rows: 0,
        })
    }

    /// The `run` value of the rows pushed from now on.
    pub fn set_run(&mut self, run: &str) {
        self.run = run.into();
    }

    /// One sample of segment `segment` (number, label).
    pub fn push(&mut self, s: &Sample, segment: (u32, &str)) -> Result<()> {
        if self.label.0 != segment.0 || self.rows == 0 {
            self.label = (segment.0, segment.1.into());
        }
        let c = &mut self.cols;
        if self.with_run {
            c.run.push(self.run.clone());
        }
        c.segment.push(segment.0 as i32);
        c.label.push(self.label.1.clone());
        for (i, col) in c.fields.iter_mut().enumerate() {
            col.push(s.word(i));
        }
        self.rows += 1;
        if c.segment.len() >= PARQUET_ROW_GROUP {
            self.flush_group()?;
        }
        Ok(())
    }

    fn flush_group(&mut self) -> Result<()> {
        use parquet::data_type::{ByteArrayType, Int32Type};
        if self.cols.segment.is_empty() {
            return Ok(());
        }
        let c = std::mem::take(&mut self.cols);
        let mut rg = self.out.next_row_group()?;
        // The columns in schema order: `run` when there is one, segment, label, the fields.
        let mut k = usize::from(!self.with_run);
        while let Some(mut col) = rg.next_column()? {
            match k {
                0 => col.typed::<ByteArrayType>().write_batch(&c.run, None, None),
                1 => col.typed::<Int32Type>().write_batch(&c.segment, None, None),
                2 => col
                    .typed::<ByteArrayType>()
                    .write_batch(&c.label, None, None),
                _ => c.fields[k - 3].write(&mut col),
            }?;
            col.close()?;
            k += 1;
        }
        rg.close()?;
        // Keep the buffers' capacity for the next group.
        let mut c = c;
        c.run.clear();
        c.segment.clear();
        c.label.clear();
        c.fields.iter_mut().for_each(Column::clear);
        self.cols = c;
        Ok(())
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Write the last row group and the footer.
    pub fn finish(mut self) -> Result<u64> {
        self.flush_group()?;
        self.out.close()?;
        Ok(self.rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Mode, Reference};

    type Item = std::result::Result<Sample, crate::log::LogError>;

    fn sample(seq: u64, flags: u8) -> Sample {
        Sample {
            seq,
            t: seq as f64 / 2000.0,
            mode: Mode::Pi,
            reference: 1e-4,
            position: 0.9e-4,
            position_filtered: 0.9e-4,
            flags,
            ..Default::default()
        }
    }

    #[test]
    fn totals_count_gaps_flags_and_events() {
        let cfg = Config::default();
        let r = Reference::Step { value: 1e-4 };
        let events = [
            LoopEvent::Started { seq: 0 },
            LoopEvent::Applied {
                seq: 0,
                command: Command::Reference(r),
            },
            LoopEvent::DaqFault {
                seq: 3,
                consecutive: 1,
            },
            LoopEvent::Dropped {
                seq: 5,
                command: Command::Reference(r),
            },
            LoopEvent::Stopped { seq: 99 },
        ];
        let samples = (0..10u64).filter(|&k| k != 4 && k != 7 && k != 8).map(|k| {
            let f = match k {
                3 => flags::DAQ_FAULT | flags::SATURATED,
                9 => flags::SAFE_STATE | flags::OVERRUN,
                _ => 0,
            };
            Ok::<_, crate::log::LogError>(sample(k, f))
        });
        let rep = summarize(samples, &events, &cfg, 0.0).unwrap();
        let t = &rep.totals;
        assert_eq!(t.samples, 7);
        assert_eq!((t.first_seq, t.last_seq), (Some(0), Some(9)));
        assert_eq!((t.seq_gaps, t.missing_samples), (2, 3));
        assert_eq!(t.duration_s, 10.0 / 2000.0);
        assert_eq!((t.daq_fault_cycles, t.daq_fault_events), (1, 1));
        assert_eq!(t.overrun_cycles, 1);
        assert_eq!(t.saturated_s, 1.0 / 2000.0);
        assert_eq!(t.safe_state_s, 1.0 / 2000.0);
        assert_eq!((t.commands_applied, t.commands_dropped), (1, 1));
        assert_eq!(rep.segments.len(), 1);
        assert_eq!(rep.segments[0].samples, 7);
        assert!((rep.segments[0].rms.unwrap() - 1e-5).abs() < 1e-9);
    }

    #[test]
    fn out_of_order_samples_and_events_are_refused() {
        let cfg = Config::default();
        let e = summarize(
            [Item::Ok(sample(5, 0)), Ok(sample(5, 0))].into_iter(),
            &[],
            &cfg,
            0.0,
        )
        .unwrap_err();
        assert!(e.to_string().contains("not in cycle order"), "{e}");
        let events = [LoopEvent::Stopped { seq: 9 }, LoopEvent::Started { seq: 0 }];
        let e = summarize(std::iter::empty::<Item>(), &events, &cfg, 0.0).unwrap_err();
        assert!(
            e.to_string().contains("events are not in cycle order"),
            "{e}"
        );
        let e = summarize(std::iter::empty::<Item>(), &[], &cfg, -1.0).unwrap_err();
        assert!(e.to_string().contains("settle"), "{e}");
        let e = summarize(
            [Ok(sample(0, 0)), Err("chunk 3 is corrupt")].into_iter(),
            &[],
            &cfg,
            0.0,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("chunk 3 is corrupt"), "{e:#}");
    }

    #[test]
    fn fields_parse_and_name_the_valid_ones() {
        assert_eq!(
            Field::parse_list("seq, t,current").unwrap(),
            ["seq", "t", "current"].map(|n| Field::by_name(n).unwrap())
        );
        let e = Field::parse_list("seq,positon").unwrap_err().to_string();
        assert!(
            e.contains("`positon`") && e.contains("position_filtered"),
            "{e}"
        );
        assert!(Field::parse_list("seq,,t").is_err());
        assert!(Field::parse_list("t,t")
            .unwrap_err()
            .to_string()
            .contains("twice"));
        for f in Field::ALL {
            assert_eq!(Field::parse_list(f.name()).unwrap(), vec![f]);
        }
    }

    #[test]
    fn every_field_of_the_table_is_a_csv_and_parquet_column() {
        let names: Vec<&str> = Field::ALL.iter().map(|f| f.name()).collect();
        let table: Vec<&str> = Sample::FIELDS.iter().map(|f| f.name).collect();
        assert_eq!(names, table);
        let defaults: Vec<&str> = Field::defaults().iter().map(|f| f.name()).collect();
        assert_eq!(defaults.len(), Sample::COUNT - NOT_BY_DEFAULT.len());
        assert!(!defaults.contains(&"log_time_ns") && defaults.contains(&"position"));
        for with_run in [false, true] {
            let schema =
                parquet::schema::parser::parse_message_type(&parquet_schema(with_run)).unwrap();
            let cols: Vec<&str> = schema.get_fields().iter().map(|f| f.name()).collect();
            let head = if with_run {
                vec!["run", "segment", "label"]
            } else {
                vec!["segment", "label"]
            };
            assert_eq!(cols, [head, table.clone()].concat());
        }
    }

    #[test]
    fn csv_holds_the_exact_values() {
        let mut s = sample(7, flags::SATURATED);
        s.current = 1.234_567_8;
        s.log_time_ns = 1_700_000_000_123_456_789;
        let mut w = CsvWriter::new(
            Vec::new(),
            Field::parse_list("seq,t,current,flags,log_time_ns").unwrap(),
        )
        .unwrap();
        w.push(&s).unwrap();
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("seq,t,current,flags,log_time_ns"));
        let row: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(row[0], "7");
        assert_eq!(row[1].parse::<f64>().unwrap(), s.t);
        assert_eq!(
            row[2].parse::<f32>().unwrap().to_bits(),
            s.current.to_bits()
        );
        assert_eq!(row[3], "1");
        assert_eq!(row[4], "1700000000123456789");
        assert!(lines.next().is_none());
        // Every f32 comes back bit for bit; non-finite values stay readable.
        let mut w = CsvWriter::new(Vec::new(), Field::parse_list("position,t").unwrap()).unwrap();
        let values: Vec<f32> = (0..2000u32)
            .map(|k| f32::from_bits(0x3000_0000 + k * 0x0012_3457))
            .chain([0.0, -0.0, 1e-38, f32::MAX, f32::NAN, f32::INFINITY])
            .collect();
        for &v in &values {
            w.push(&Sample {
                position: v,
                t: v as f64 / 3.0,
                ..Default::default()
            })
            .unwrap();
        }
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        for (line, &v) in text.lines().skip(1).zip(&values) {
            let (x, t) = line.split_once(',').unwrap();
            let x: f32 = x.parse().unwrap();
            let t: f64 = t.parse().unwrap();
            if v.is_nan() {
                assert!(x.is_nan() && t.is_nan(), "{line}");
            } else {
                assert_eq!(x.to_bits(), v.to_bits(), "{line}");
                assert_eq!(t.to_bits(), (v as f64 / 3.0).to_bits(), "{line}");
            }
        }
    }

    #[test]
    fn comparison_table_has_a_row_per_run_and_segment() {
        let cfg = Config::default();
        let events = [LoopEvent::Applied {
            seq: 0,
            command: Command::Reference(Reference::Step { value: 1e-4 }),
        }];
        let rep = summarize((0..100).map(|k| Item::Ok(sample(k, 0))), &events, &cfg, 0.0).unwrap();
        let t = comparison_table(&[("a.mcap", &rep.segments), ("bb.mcap", &rep.segments)]);
        let rows: Vec<&str> = t.lines().skip(2).collect();
        assert_eq!(rows.len(), 2);
        assert!(rows[0].starts_with("a.mcap") && rows[1].starts_with("bb.mcap"));
        assert!(rows[0].contains("10.00"), "{t}");
        let t = side_by_side("logged", &rep.segments, "other.toml", &[]);
        let rows: Vec<&str> = t.lines().collect();
        assert_eq!(rows.len(), 3, "{t}");
        assert!(rows[0].contains("logged") && rows[0].contains("other.toml"));
        assert!(rows[2].contains("10.00") && rows[2].contains(" - "), "{t}");
    }
}
