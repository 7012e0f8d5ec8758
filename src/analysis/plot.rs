//! Figures of a recorded run (`msmctl replay --plot`), drawn with plotters as PNG or
//! SVG (chosen by the file's extension) and laid out for a paper:
//!
//! - (a) the reference, the measured and the filtered position over time;
//! - (b) the tracking error on a robust range — the 1st to 99th percentile of the
//!   error once each segment has settled, widened by half that span — so the
//!   steady error fills the panel; what lies beyond (the start-up transient) is
//!   clipped at the panel's edge and marked with a triangle and its peak value;
//! - (c) the current and its parts u_ff and u_pi;
//! - (d) the current–position loop (the hysteresis figure) as a line of the
//!   filtered position, one colour per segment, on axes fitted to the data.
//!
//! The segments — where a reference took effect or the mode changed, from the
//! log's events exactly as `replay` numbers them in its table — are shaded across
//! (a)–(c) by mode and labelled in a strip above (a) with their number, mode and
//! reference. Every legend sits outside the plotting areas: in each panel's
//! caption row, and below (d) for the segments. A window ([`PlotOptions::from`],
//! [`PlotOptions::to`] or [`PlotOptions::segment`]) keeps only part of the log.
//!
//! [`PlotData`] decimates while streaming, in memory bounded whatever the length
//! of the log: the time series keep min/max per bucket (at least one bucket per
//! pixel column; buckets merge pairwise when the log outgrows them), the loop
//! keeps points that moved at least a fraction of the axes (the fraction doubles
//! when the points outgrow their cap), the error's percentiles come from a
//! fixed histogram. Only the segment list grows, with the log's events.
//!
//! Text is drawn in DejaVu Sans, embedded through the `dejavu` crate (it has the
//! µ, − and · glyphs the labels use), so no system font is needed; [`FONT_ENV`]
//! names another TTF/OTF file to use instead.

use crate::config::Config;
use crate::control::{Command, Mode, Reference};
use crate::log::schema::event_seq;
use crate::sample::{LoopEvent, Sample};

/// What can go wrong building or drawing a figure; each names the option or file.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("--segment {n}: the log has {applied} segment{s}", s = plural(*.applied))]
    NoSuchSegment { n: usize, applied: usize },
    #[error("a plot needs at least 16 columns, got {0}")]
    TooFewColumns(usize),
    #[error(transparent)]
    Events(#[from] crate::analysis::replay::ReplayError),
    #[error("plot size {0}x{1} is too small (at least 400x300)")]
    TooSmall(u32, u32),
    #[error("plot size {0}x{1} is too large (at most 20000x20000)")]
    TooLarge(u32, u32),
    #[error("{name} {value} s: a plot window's end must be a finite, non-negative time")]
    WindowEnd { name: &'static str, value: f64 },
    #[error("--from {0} s must be before --to {1} s")]
    WindowOrder(f64, f64),
    #[error("--segment 0: segments are numbered from 1, as replay prints them")]
    SegmentZero,
    #[error("--segment {0} and --from/--to both choose the plot window: give one")]
    SegmentAndTime(usize),
    #[error("settle time {0} s must be finite and not negative")]
    Settle(f64),
    #[error("plot file `{0}` must end in .png or .svg")]
    Format(String),
    /// The figures' font could not be loaded (which and why).
    #[error("{0}")]
    Font(String),
    #[error("no samples to plot")]
    NoSamples,
    #[error("--segment {n}: the log has {segments} segment{s} with samples", s = plural(*.segments))]
    NoSamplesInSegment { n: usize, segments: usize },
    #[error("no samples in the plot window {from} .. {to} (the log spans {start} s .. {end} s)")]
    NoSamplesInWindow {
        from: String,
        to: String,
        start: String,
        end: String,
    },
    /// plotters failed (its message).
    #[error("{0}")]
    Draw(String),
    #[error("renaming {from} to {to}: {source}")]
    Rename {
        from: String,
        to: String,
        source: std::io::Error,
    },
    #[error("drawing {path}: {source}")]
    Drawing {
        path: String,
        source: Box<PlotError>,
    },
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

impl<E: std::error::Error + Send + Sync> From<plotters::drawing::DrawingAreaErrorKind<E>>
    for PlotError
{
    fn from(e: plotters::drawing::DrawingAreaErrorKind<E>) -> Self {
        PlotError::Draw(e.to_string())
    }
}

type Result<T, E = PlotError> = std::result::Result<T, E>;
use plotters::coord::ranged1d::{BoldPoints, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;
use std::sync::OnceLock;

/// Environment variable naming a TTF/OTF file to draw the text with instead of
/// the embedded DejaVu Sans.
pub const FONT_ENV: &str = "MSMD_PLOT_FONT";

/// Series kept per bucket.
const N: usize = 9;
const REFERENCE: usize = 0;
const POSITION: usize = 1;
const FILTERED: usize = 2;
const TRACKING: usize = 3;
const PI_ERROR: usize = 4;
const U_FF: usize = 5;
const U_PI: usize = 6;
const CURRENT: usize = 7;
const CURRENT_REFERENCE: usize = 8;

/// Bins of the error histogram behind the robust error range.
const HIST_BINS: usize = 8192;

/// Most points the loop line keeps before it thins itself.
const LOOP_CAP: usize = 40_000;

/// First decimation step of the loop line, as a fraction of the configured
/// current and position spans (well under a pixel of the panel).
const LOOP_STEP: f32 = 1.0 / 2000.0;

/// Text sizes at the default 1600×1000 (pixels; scaled with the figure): large
/// enough to read with the figure at a page's width.
const TICK: f64 = 16.0;
const DESC: f64 = 17.0;
const CAPTION: f64 = 17.0;
const LEGEND: f64 = 16.0;
const STRIP: f64 = 15.0;
const NOTE: f64 = 16.0;
const TITLE: f64 = 21.0;

/// Segments listed under the loop panel; more are summarised in one line.
const LEGEND_SEGMENTS: usize = 8;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    t0: f64,
    t1: f64,
    n: u64,
    min: [f32; N],
    max: [f32; N],
}

impl Bucket {
    fn new(t: f64) -> Self {
        Self {
            t0: t,
            t1: t,
            n: 0,
            min: [f32::INFINITY; N],
            max: [f32::NEG_INFINITY; N],
        }
    }

    fn add(&mut self, i: usize, v: f32) {
        if v.is_finite() {
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
        }
    }

    fn has(&self, i: usize) -> bool {
        self.min[i] <= self.max[i]
    }

    fn merge(a: &Bucket, b: &Bucket) -> Bucket {
        let mut m = *a;
        m.t1 = b.t1;
        m.n += b.n;
        for i in 0..N {
            m.min[i] = a.min[i].min(b.min[i]);
            m.max[i] = a.max[i].max(b.max[i]);
        }
        m
    }
}

/// Which part of the log a figure shows.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Window {
    All,
    /// Log time, s, both ends included.
    Time(Option<f64>, Option<f64>),
    /// Segment number, from 1.
    Segment(usize),
}

/// A stretch of the log with one mode and one reference: shaded and labelled.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Band {
    t0: f64,
    t1: f64,
    mode: Mode,
    /// The segment's number as `replay` prints it (none before the first reference).
    segment: Option<usize>,
    reference: Option<Reference>,
}

impl Band {
    fn label(&self) -> String {
        let mode = mode_name(self.mode);
        match (self.segment, self.reference) {
            (Some(n), Some(r)) if self.mode != Mode::Off => {
                format!("{n} {mode}: {}", reference_label(&r, self.mode))
            }
            (Some(n), _) => format!("{n} {mode}"),
            (None, _) => mode.to_string(),
        }
    }

    fn short_label(&self) -> String {
        match self.segment {
            Some(n) => n.to_string(),
            None => mode_name(self.mode).to_string(),
        }
    }
}

fn mode_name(mode: Mode) -> &'static str {
    mode.as_str()
}

/// A number for a label: at most 4 significant digits, no trailing zeros.
fn num(v: f64) -> String {
    significant(v, 4)
}

/// `v` with at most `digits` significant digits (whole numbers keep all theirs),
/// no trailing zeros, a true minus sign.
fn significant(v: f64, digits: i32) -> String {
    if v == 0.0 || !v.is_finite() {
        return if v.is_finite() {
            "0".into()
        } else {
            v.to_string()
        };
    }
    let digits = (digits - 1 - v.abs().log10().floor() as i32).clamp(0, 9) as usize;
    let s = format!("{v:.digits$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    s.replace('-', "\u{2212}")
}

/// The reference in the units of the mode it ran in: µm in position modes, A in
/// current mode.
fn reference_label(r: &Reference, mode: Mode) -> String {
    let position = mode.is_position();
    let (k, unit) = if position { (1e6, "µm") } else { (1.0, "A") };
    let v = |x: f64| num(x * k);
    let cycles = |c: Option<f64>| {
        c.map(|c| format!(", {} cycles", num(c)))
            .unwrap_or_default()
    };
    match *r {
        Reference::Step { value } => format!("step {} {unit}", v(value)),
        Reference::Ramp { value, rate } => {
            format!("ramp to {} {unit} at {} {unit}/s", v(value), v(rate))
        }
        Reference::Sine {
            offset,
            amplitude,
            frequency,
            cycles: c,
        } => format!(
            "sine {} ± {} {unit}, {} Hz{}",
            v(offset),
            v(amplitude),
            num(frequency),
            cycles(c)
        ),
        Reference::Triangle {
            offset,
            amplitude,
            frequency,
            cycles: c,
        } => format!(
            "triangle {} ± {} {unit}, {} Hz{}",
            v(offset),
            v(amplitude),
            num(frequency),
            cycles(c)
        ),
        Reference::Chirp {
            offset,
            amplitude,
            f0,
            f1,
            duration,
        } => format!(
            "chirp {} ± {} {unit}, {}–{} Hz in {} s",
            v(offset),
            v(amplitude),
            num(f0),
            num(f1),
            num(duration)
        ),
        Reference::Hold => "hold".into(),
        Reference::Trajectory {
            table,
            duration,
            repeat,
        } => format!(
            "trajectory {} ({} s, {} ×)",
            num(table),
            num(duration),
            num(repeat)
        ),
    }
}

/// A stretch of the loop line in one colour.
#[derive(Debug, Clone, Copy)]
struct Run {
    /// Index of its first point.
    start: usize,
    band: usize,
    /// It goes on from the previous run's last point (no sample left out between).
    joined: bool,
}

/// The current–position loop as a polyline in bounded memory.
struct LoopPath {
    /// (current A, filtered position m).
    points: Vec<(f32, f32)>,
    runs: Vec<Run>,
    /// The latest sample when it was not kept: its run ends there.
    tail: Option<(f32, f32)>,
    /// Samples were left out since the last point: the next one starts a new run.
    broken: bool,
    /// 1 / the configured spans, to measure moves as fractions of the axes.
    scale: (f32, f32),
    step: f32,
    cap: usize,
}

impl LoopPath {
    fn new(current_span: f64, position_span: f64, cap: usize) -> Self {
        Self {
            points: Vec::new(),
            runs: Vec::new(),
            tail: None,
            broken: false,
            scale: (1.0 / current_span as f32, 1.0 / position_span as f32),
            step: LOOP_STEP,
            cap,
        }
    }

    fn far(&self, a: (f32, f32), b: (f32, f32), step: f32) -> bool {
        ((a.0 - b.0) * self.scale.0).abs() > step || ((a.1 - b.1) * self.scale.1).abs() > step
    }

    /// A sample left out (mode off, outside the window): the line breaks here.
    fn gap(&mut self) {
        self.broken = true;
    }

    fn push(&mut self, p: (f32, f32), band: usize) {
        if !(p.0.is_finite() && p.1.is_finite()) {
            self.gap();
            return;
        }
        if self.broken || self.runs.last().is_none_or(|r| r.band != band) {
            if let Some(t) = self.tail.take() {
                self.points.push(t);
            }
            self.runs.push(Run {
                start: self.points.len(),
                band,
                joined: !self.broken && !self.runs.is_empty(),
            });
            self.points.push(p);
            self.broken = false;
        } else if self.far(*self.points.last().unwrap(), p, self.step) {
            self.points.push(p);
            self.tail = None;
        } else {
            self.tail = Some(p);
        }
        if self.points.len() > self.cap {
            self.thin();
        }
    }

    fn end_of(&self, k: usize) -> usize {
        self.runs.get(k + 1).map_or(self.points.len(), |r| r.start)
    }

    /// Double the step and re-decimate what is kept; each run keeps its first and
    /// last point.
    fn thin(&mut self) {
        self.step *= 2.0;
        let mut points = Vec::with_capacity(self.cap / 2 + 2 * self.runs.len() + 1);
        let mut runs = Vec::with_capacity(self.runs.len());
        for (k, run) in self.runs.iter().enumerate() {
            let end = self.end_of(k);
            runs.push(Run {
                start: points.len(),
                ..*run
            });
            points.push(self.points[run.start]);
            for (j, &p) in self.points[run.start + 1..end].iter().enumerate() {
                let last = run.start + 1 + j == end - 1;
                if last || self.far(*points.last().unwrap(), p, self.step) {
                    points.push(p);
                }
            }
        }
        self.points = points;
        self.runs = runs;
    }

    fn len(&self) -> usize {
        self.points.len() + usize::from(self.tail.is_some())
    }

    /// Each run as a polyline, ending where the next begins when that one is joined.
    fn polylines(&self) -> Vec<(usize, Vec<(f32, f32)>)> {
        let mut out = Vec::with_capacity(self.runs.len());
        for (k, run) in self.runs.iter().enumerate() {
            let end = self.end_of(k);
            let mut line = self.points[run.start..end].to_vec();
            match self.runs.get(k + 1) {
                Some(next) if next.joined => line.push(self.points[next.start]),
                Some(_) => {}
                None => line.extend(self.tail),
            }
            out.push((run.band, line));
        }
        out
    }

    fn range(&self) -> Option<((f64, f64), (f64, f64))> {
        let mut r: Option<((f64, f64), (f64, f64))> = None;
        for &(i, x) in self.points.iter().chain(self.tail.iter()) {
            let (i, x) = (i as f64, x as f64);
            r = Some(match r {
                None => ((i, i), (x, x)),
                Some(((i0, i1), (x0, x1))) => ((i0.min(i), i1.max(i)), (x0.min(x), x1.max(x))),
            });
        }
        r
    }
}

/// A fixed histogram of the error, for its percentiles.
struct ErrorHistogram {
    bins: Vec<u32>,
    half_range: f64,
    n: u64,
}

impl ErrorHistogram {
    fn new(half_range: f64) -> Self {
        Self {
            bins: vec![0; HIST_BINS],
            half_range,
            n: 0,
        }
    }

    fn add(&mut self, e: f64) {
        if !e.is_finite() {
            return;
        }
        let k = ((e + self.half_range) / (2.0 * self.half_range) * HIST_BINS as f64).floor();
        let k = (k.max(0.0) as usize).min(HIST_BINS - 1);
        self.bins[k] = self.bins[k].saturating_add(1);
        self.n += 1;
    }

    /// The value below which a fraction `q` of the errors lie (bin centre), m.
    fn quantile(&self, q: f64) -> Option<f64> {
        if self.n == 0 {
            return None;
        }
        let target = (q * self.n as f64).ceil().max(1.0) as u64;
        let mut seen = 0u64;
        for (k, &c) in self.bins.iter().enumerate() {
            seen += c as u64;
            if seen >= target {
                let w = 2.0 * self.half_range / HIST_BINS as f64;
                return Some(-self.half_range + (k as f64 + 0.5) * w);
            }
        }
        None
    }
}

/// A shaded stretch of the figure: one mode, one reference.
#[derive(Debug, Clone, PartialEq)]
pub struct Shaded {
    pub start_s: f64,
    /// Where its last sample's cycle ends, s.
    pub end_s: f64,
    /// The segment's number in `replay`'s table (none before the first reference).
    pub segment: Option<usize>,
    pub mode: String,
    /// As the strip and the loop's legend show it.
    pub label: String,
}

/// The streaming, decimated content of the figures.
pub struct PlotData {
    buckets: Vec<Bucket>,
    open: Option<Bucket>,
    capacity: usize,
    per_bucket: u64,
    window: Window,
    settle_s: f64,
    events: Vec<LoopEvent>,
    next_event: usize,
    /// A reference applied and waiting for its first sample.
    pending: Option<Reference>,
    /// Segments started so far (numbered as `replay` numbers them).
    segments: usize,
    reference: Option<Reference>,
    mode: Option<Mode>,
    /// When the present mode and reference took effect, s.
    since_t: f64,
    bands: Vec<Band>,
    /// The last sample was inside the window: the next one extends its band.
    band_open: bool,
    /// Settled errors: reference − measured position, and the PI error.
    errors: [ErrorHistogram; 2],
    path: LoopPath,
    samples: u64,
    log_span: Option<(f64, f64)>,
    ts: f64,
    filter_hz: f64,
    filter_reference: bool,
}

impl PlotData {
    /// The whole log, without its events (segments then follow the modes only).
    /// `columns`: the time resolution wanted (the plot's width in pixels is
    /// plenty); at least 16. Memory stays bounded whatever the length of the log.
    pub fn new(cfg: &Config, columns: usize) -> Result<Self> {
        Self::build(
            cfg,
            columns,
            &[],
            Window::All,
            PlotOptions::default().settle_s,
        )
    }

    /// The figure of a log with its events (in log order, as `replay` reads them):
    /// segments are numbered as `replay` numbers them, and `opts`'s window
    /// ([`PlotOptions::from`], [`PlotOptions::to`] or [`PlotOptions::segment`])
    /// keeps only the samples it covers. Checks `opts` before any sample is read.
    pub fn for_log(cfg: &Config, events: &[LoopEvent], opts: &PlotOptions) -> Result<Self> {
        opts.check()?;
        let window = match (opts.segment, opts.from, opts.to) {
            (Some(n), _, _) => {
                let applied = events
                    .iter()
                    .filter(|e| {
                        matches!(
                            e,
                            LoopEvent::Applied {
                                command: Command::Reference(_),
                                ..
                            }
                        )
                    })
                    .count();
                if n > applied {
                    return Err(PlotError::NoSuchSegment { n, applied });
                }
                Window::Segment(n)
            }
            (None, None, None) => Window::All,
            (None, from, to) => Window::Time(from, to),
        };
        Self::build(
            cfg,
            (opts.width as usize).max(16),
            events,
            window,
            opts.settle_s,
        )
    }

    fn build(
        cfg: &Config,
        columns: usize,
        events: &[LoopEvent],
        window: Window,
        settle_s: f64,
    ) -> Result<Self> {
        if columns < 16 {
            return Err(PlotError::TooFewColumns(columns));
        }
        crate::analysis::replay::check_events(events)?;
        let c = &cfg.control;
        let span = c.position_max - c.position_min;
        Ok(Self {
            buckets: Vec::with_capacity(2 * columns),
            open: None,
            capacity: 2 * columns,
            per_bucket: 1,
            window,
            settle_s,
            events: events.to_vec(),
            next_event: 0,
            pending: None,
            segments: 0,
            reference: None,
            mode: None,
            since_t: 0.0,
            bands: Vec::new(),
            band_open: false,
            errors: [
                ErrorHistogram::new(2.0 * span),
                ErrorHistogram::new(2.0 * span),
            ],
            path: LoopPath::new(c.current_max, span, LOOP_CAP),
            samples: 0,
            log_span: None,
            ts: cfg.period_s(),
            filter_hz: c.filter_hz,
            filter_reference: c.filter_reference,
        })
    }

    /// Samples inside the window.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Buckets held: between `columns` and `2·columns` once the log is long enough.
    pub fn buckets(&self) -> usize {
        self.buckets.len() + usize::from(self.open.is_some())
    }

    /// Points the loop line keeps (bounded, see the module's description).
    pub fn loop_points(&self) -> usize {
        self.path.len()
    }

    /// The shaded stretches, in order.
    pub fn segments(&self) -> Vec<Shaded> {
        self.bands
            .iter()
            .map(|b| Shaded {
                start_s: b.t0,
                end_s: b.t1,
                segment: b.segment,
                mode: mode_name(b.mode).to_string(),
                label: b.label(),
            })
            .collect()
    }

    fn take_events(&mut self, seq: u64) {
        while let Some(e) = self.events.get(self.next_event) {
            if event_seq(e) > seq {
                break;
            }
            self.next_event += 1;
            if let LoopEvent::Applied {
                command: Command::Reference(r),
                ..
            } = *e
            {
                self.pending = Some(r);
            }
        }
    }

    fn inside(&self, t: f64) -> bool {
        match self.window {
            Window::All => true,
            Window::Time(from, to) => {
                from.is_none_or(|f| t >= f - 1e-9) && to.is_none_or(|e| t <= e + 1e-9)
            }
            Window::Segment(n) => self.segments == n,
        }
    }

    pub fn push(&mut self, s: &Sample) {
        self.take_events(s.seq);
        let mut new_band = false;
        if let Some(r) = self.pending.take() {
            self.segments += 1;
            self.reference = Some(r);
            new_band = true;
        }
        if self.mode != Some(s.mode) {
            self.mode = Some(s.mode);
            new_band = true;
        }
        if new_band {
            self.since_t = s.t;
        }
        self.log_span = Some(match self.log_span {
            None => (s.t, s.t + self.ts),
            Some((a, _)) => (a, s.t + self.ts),
        });
        let off_in_a_segment_window =
            matches!(self.window, Window::Segment(_)) && s.mode == Mode::Off;
        if !self.inside(s.t) || off_in_a_segment_window {
            self.band_open = false;
            self.path.gap();
            return;
        }
        self.samples += 1;
        if new_band || !self.band_open {
            self.bands.push(Band {
                t0: s.t,
                t1: s.t + self.ts,
                mode: s.mode,
                // Mode off ends a segment in `replay`'s table: an off stretch belongs
                // to none.
                segment: (self.segments > 0 && s.mode != Mode::Off).then_some(self.segments),
                reference: self.reference,
            });
            self.band_open = true;
        } else if let Some(b) = self.bands.last_mut() {
            b.t1 = s.t + self.ts;
        }
        let position_mode = s.mode.is_position();
        let b = self.open.get_or_insert_with(|| Bucket::new(s.t));
        b.t1 = s.t;
        b.n += 1;
        if position_mode {
            b.add(REFERENCE, s.reference);
            b.add(TRACKING, s.reference - s.position);
            b.add(PI_ERROR, s.error);
        } else if s.mode == Mode::Current {
            b.add(CURRENT_REFERENCE, s.reference);
        }
        b.add(POSITION, s.position);
        b.add(FILTERED, s.position_filtered);
        b.add(U_FF, s.u_ff);
        b.add(U_PI, s.u_pi);
        b.add(CURRENT, s.current);
        if b.n == self.per_bucket {
            let done = *b;
            self.open = None;
            self.buckets.push(done);
            if self.buckets.len() == self.capacity {
                for k in 0..self.capacity / 2 {
                    self.buckets[k] = Bucket::merge(&self.buckets[2 * k], &self.buckets[2 * k + 1]);
                }
                self.buckets.truncate(self.capacity / 2);
                self.per_bucket *= 2;
            }
        }
        if position_mode && s.t + 1e-12 >= self.since_t + self.settle_s {
            self.errors[0].add(s.reference as f64 - s.position as f64);
            self.errors[1].add(s.error as f64);
        }
        // Mode off drives nothing (0 A): the loop leaves it out.
        if s.mode == Mode::Off {
            self.path.gap();
        } else {
            self.path
                .push((s.current, s.position_filtered), self.bands.len() - 1);
        }
    }

    fn all_buckets(&self) -> impl Iterator<Item = &Bucket> {
        self.buckets.iter().chain(self.open.iter())
    }

    /// Lowest and highest value of the series over the window.
    fn range(&self, series: &[usize]) -> Option<(f64, f64)> {
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        for b in self.all_buckets() {
            for &i in series {
                if b.has(i) {
                    lo = lo.min(b.min[i]);
                    hi = hi.max(b.max[i]);
                }
            }
        }
        (lo <= hi).then_some((lo as f64, hi as f64))
    }

    /// The min/max envelope of one series as polylines (a break where the series
    /// is absent, e.g. outside position modes), scaled by `k` and clamped to `clamp`.
    fn envelope(&self, i: usize, k: f64, clamp: (f64, f64)) -> Vec<Vec<(f64, f64)>> {
        let mut runs = Vec::new();
        let mut run: Vec<(f64, f64)> = Vec::new();
        let c = |v: f64| v.clamp(clamp.0, clamp.1);
        for (j, b) in self.all_buckets().enumerate() {
            if !b.has(i) {
                if !run.is_empty() {
                    runs.push(std::mem::take(&mut run));
                }
                continue;
            }
            let t = 0.5 * (b.t0 + b.t1);
            let (lo, hi) = (c(b.min[i] as f64 * k), c(b.max[i] as f64 * k));
            if j % 2 == 0 {
                run.extend([(t, lo), (t, hi)]);
            } else {
                run.extend([(t, hi), (t, lo)]);
            }
        }
        if !run.is_empty() {
            runs.push(run);
        }
        runs
    }

    /// The time axis: the window's samples, s.
    fn time_range(&self) -> (f64, f64) {
        let first = self.all_buckets().next().map_or(0.0, |b| b.t0);
        let last = self.all_buckets().last().map_or(1.0, |b| b.t1) + self.ts;
        (first, last.max(first + self.ts))
    }

    /// The error panel's range, µm: the 1st–99th percentile of each settled error
    /// (reference − measured position, PI error), together, widened by 3/4 of that
    /// span on each side (zero always inside) — or the whole error's range when that
    /// is narrower, or when too little has settled.
    fn error_range(&self) -> Option<(f64, f64)> {
        let full = self.range(&[TRACKING, PI_ERROR])?;
        let full = (full.0 * 1e6, full.1 * 1e6);
        let mut band: Option<(f64, f64)> = None;
        for h in &self.errors {
            if let (Some(p1), Some(p99), true) = (h.quantile(0.01), h.quantile(0.99), h.n >= 200) {
                let (p1, p99) = (p1 * 1e6, p99 * 1e6);
                band = Some(band.map_or((p1, p99), |(a, b)| (a.min(p1), b.max(p99))));
            }
        }
        let Some((p1, p99)) = band else {
            return Some(padded(full));
        };
        let m = (0.75 * (p99 - p1)).max(1.0);
        let robust = ((p1 - m).min(-m), (p99 + m).max(m));
        if full.0 >= robust.0 && full.1 <= robust.1 {
            Some(padded(full))
        } else {
            Some(robust)
        }
    }

    /// Stretches where the error leaves `range` (µm): (time of the peak s, peak µm),
    /// one per contiguous stretch on each side.
    fn clipped(&self, range: (f64, f64)) -> Vec<(f64, f64)> {
        let mut out: Vec<(f64, f64)> = Vec::new();
        // (above?, t of the peak, peak) of the stretch being followed.
        let mut run: Option<(bool, f64, f64)> = None;
        for b in self.all_buckets() {
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for i in [TRACKING, PI_ERROR] {
                if b.has(i) {
                    lo = lo.min(b.min[i] as f64 * 1e6);
                    hi = hi.max(b.max[i] as f64 * 1e6);
                }
            }
            let t = 0.5 * (b.t0 + b.t1);
            let here = if hi > range.1 {
                Some((true, hi))
            } else if lo < range.0 {
                Some((false, lo))
            } else {
                None
            };
            match (run, here) {
                (Some((up, _, peak)), Some((now_up, v))) if up == now_up => {
                    if (up && v > peak) || (!up && v < peak) {
                        run = Some((up, t, v));
                    }
                }
                (_, h) => {
                    if let Some((_, tp, peak)) = run.take() {
                        out.push((tp, peak));
                    }
                    run = h.map(|(up, v)| (up, t, v));
                }
            }
        }
        if let Some((_, tp, peak)) = run {
            out.push((tp, peak));
        }
        out
    }
}

/// Size, title and window of the figure.
#[derive(Debug, Clone)]
pub struct PlotOptions {
    pub width: u32,
    pub height: u32,
    pub title: String,
    /// Keep samples from this log time on, s (as `replay`'s `start` column).
    pub from: Option<f64>,
    /// Keep samples up to this log time, s.
    pub to: Option<f64>,
    /// Keep only this segment, numbered from 1 as in `replay`'s table; excludes
    /// `from` and `to`.
    pub segment: Option<usize>,
    /// The error panel's range leaves out this long after each change of segment
    /// or mode (the transient), s.
    pub settle_s: f64,
    /// Draw the legends (they never cover the data; without them the layout is
    /// the same).
    pub legends: bool,
}

impl Default for PlotOptions {
    fn default() -> Self {
        Self {
            width: 1600,
            height: 1000,
            title: String::new(),
            from: None,
            to: None,
            segment: None,
            settle_s: 1.0,
            legends: true,
        }
    }
}

impl PlotOptions {
    /// Every field checked, each error naming it.
    pub fn check(&self) -> Result<()> {
        if self.width < 400 || self.height < 300 {
            return Err(PlotError::TooSmall(self.width, self.height));
        }
        if self.width > 20_000 || self.height > 20_000 {
            return Err(PlotError::TooLarge(self.width, self.height));
        }
        for (name, v) in [("--from", self.from), ("--to", self.to)] {
            if let Some(v) = v {
                if !v.is_finite() || v < 0.0 {
                    return Err(PlotError::WindowEnd { name, value: v });
                }
            }
        }
        if let (Some(a), Some(b)) = (self.from, self.to) {
            if a >= b {
                return Err(PlotError::WindowOrder(a, b));
            }
        }
        if let Some(n) = self.segment {
            if n == 0 {
                return Err(PlotError::SegmentZero);
            }
            if self.from.is_some() || self.to.is_some() {
                return Err(PlotError::SegmentAndTime(n));
            }
        }
        if !self.settle_s.is_finite() || self.settle_s < 0.0 {
            return Err(PlotError::Settle(self.settle_s));
        }
        Ok(())
    }
}

/// The image format, from the file name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Png,
    Svg,
}

impl Format {
    pub fn of(path: &Path) -> Result<Format> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            _ => Err(PlotError::Format(path.display().to_string())),
        }
    }
}

/// A rectangle of the image, pixels, `x1` and `y1` excluded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rect {
    pub x0: i32,
    pub y0: i32,
    pub x1: i32,
    pub y1: i32,
}

impl Rect {
    pub fn intersects(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }

    pub fn contains(&self, x: i32, y: i32) -> bool {
        (self.x0..self.x1).contains(&x) && (self.y0..self.y1).contains(&y)
    }

    fn of(r: (std::ops::Range<i32>, std::ops::Range<i32>)) -> Rect {
        Rect {
            x0: r.0.start,
            y0: r.1.start,
            x1: r.0.end,
            y1: r.1.end,
        }
    }
}

/// Where [`render`] put things, and the ranges it chose.
#[derive(Debug, Clone, Default)]
pub struct Layout {
    pub width: u32,
    pub height: u32,
    /// The plotting areas (inside the axes) of panels (a), (b), (c), (d).
    pub panels: [Rect; 4],
    /// The segment strip above (a).
    pub strip: Rect,
    /// Every legend's box.
    pub legends: Vec<Rect>,
    /// The time axis, s.
    pub time_range: (f64, f64),
    /// The error panel's range, µm, when the window has position-mode samples.
    pub error_range: Option<(f64, f64)>,
    /// Errors beyond that range, marked at its edge: (time s, peak µm).
    pub clipped: Vec<(f64, f64)>,
    /// The loop panel's axes: current A, filtered position µm.
    pub loop_range: ((f64, f64), (f64, f64)),
}

struct FontChoice {
    family: &'static str,
    what: String,
}

/// Why the figures' font did not load (kept for the life of the process, like the font).
#[derive(Debug, Clone, thiserror::Error)]
enum FontError {
    #[error("cannot read the plot font {path} (from {FONT_ENV}): {error}")]
    Read { path: String, error: String },
    #[error("{path} (from {FONT_ENV}) is not a TrueType/OpenType font")]
    NotAFont { path: String },
    #[error("the embedded DejaVu Sans did not load")]
    Embedded,
}

static FONT: OnceLock<Result<FontChoice, FontError>> = OnceLock::new();

/// Register the figures' font once: the file named by [`FONT_ENV`] if set, else the
/// embedded DejaVu Sans. Returns what is used (for messages).
pub fn ensure_font() -> Result<String> {
    font().map(|f| f.what.clone())
}

fn font() -> Result<&'static FontChoice> {
    FONT.get_or_init(|| match std::env::var_os(FONT_ENV) {
        Some(p) => {
            let path = std::path::PathBuf::from(p);
            let bytes = std::fs::read(&path).map_err(|e| FontError::Read {
                path: path.display().to_string(),
                error: e.to_string(),
            })?;
            // plotters keeps fonts for the life of the process: leaked once, by design.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            for style in [FontStyle::Normal, FontStyle::Bold] {
                plotters::style::register_font("sans-serif", style, bytes).map_err(|_| {
                    FontError::NotAFont {
                        path: path.display().to_string(),
                    }
                })?;
            }
            Ok(FontChoice {
                family: "sans-serif",
                what: path.display().to_string(),
            })
        }
        None => {
            // The SVG names the family: DejaVu Sans where the viewer has it.
            let family = "DejaVu Sans, sans-serif";
            for (style, bytes) in [
                (FontStyle::Normal, dejavu::sans::regular()),
                (FontStyle::Bold, dejavu::sans::bold()),
            ] {
                plotters::style::register_font(family, style, bytes)
                    .map_err(|_| FontError::Embedded)?;
            }
            Ok(FontChoice {
                family,
                what: "DejaVu Sans (embedded)".into(),
            })
        }
    })
    .as_ref()
    .map_err(|e| PlotError::Font(e.to_string()))
}

/// Draw the four panels of `data` to `out` (`.png` or `.svg`). The window is
/// the one `data` was built with; `opts` gives the size, title and legends.
pub fn render(data: &PlotData, out: &Path, opts: &PlotOptions) -> Result<Layout> {
    let format = Format::of(out)?;
    opts.check()?;
    if data.samples == 0 {
        match (data.window, data.log_span) {
            (_, None) => return Err(PlotError::NoSamples),
            (Window::Segment(n), _) => {
                return Err(PlotError::NoSamplesInSegment {
                    n,
                    segments: data.segments,
                })
            }
            (Window::Time(from, to), Some((a, b))) => {
                return Err(PlotError::NoSamplesInWindow {
                    from: from.map_or("the start".into(), |v| format!("{v} s")),
                    to: to.map_or("the end".into(), |v| format!("{v} s")),
                    start: num(a),
                    end: num(b),
                })
            }
            (Window::All, _) => return Err(PlotError::NoSamples),
        }
    }
    write_figure(
        &Overview { data, opts },
        out,
        format,
        (opts.width, opts.height),
    )
}

/// A figure that can draw itself on any plotters backend.
trait Figure {
    /// What drawing it tells (the overview's layout, nothing for the learning curves).
    type Drawn;
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        family: &'static str,
        raster: bool,
    ) -> Result<Self::Drawn>
    where
        DB::ErrorType: 'static;
}

/// Draw `figure` to `out` in `format`: beside `out` first and renamed over it once
/// complete, so a failure leaves no partial figure. (The partial file keeps the
/// extension: the PNG encoder picks the format by it.)
fn write_figure<F: Figure>(
    figure: &F,
    out: &Path,
    format: Format,
    size: (u32, u32),
) -> Result<F::Drawn> {
    let font = font()?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ext = match format {
        Format::Png => "png",
        Format::Svg => "svg",
    };
    let partial = out.with_file_name(format!(".{name}.partial.{ext}"));
    let drawn = match format {
        Format::Png => {
            let root = BitMapBackend::new(&partial, size).into_drawing_area();
            figure
                .draw(&root, font.family, true)
                .and_then(|d| root.present().map(|_| d).map_err(Into::into))
        }
        Format::Svg => {
            let root = SVGBackend::new(&partial, size).into_drawing_area();
            figure
                .draw(&root, font.family, false)
                .and_then(|d| root.present().map(|_| d).map_err(Into::into))
        }
    };
    drawn
        .and_then(|d| {
            std::fs::rename(&partial, out).map_err(|source| PlotError::Rename {
                from: partial.display().to_string(),
                to: out.display().to_string(),
                source,
            })?;
            Ok(d)
        })
        .inspect_err(|_| {
            let _ = std::fs::remove_file(&partial);
        })
        .map_err(|e| PlotError::Drawing {
            path: out.display().to_string(),
            source: Box::new(e),
        })
}

/// The overview figure of [`render`].
struct Overview<'a> {
    data: &'a PlotData,
    opts: &'a PlotOptions,
}

impl Figure for Overview<'_> {
    type Drawn = Layout;
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        family: &'static str,
        raster: bool,
    ) -> Result<Layout>
    where
        DB::ErrorType: 'static,
    {
        draw(root, self.data, self.opts, family, raster)
    }
}

/// The learning-curve figure of [`render_learning`].
struct Learning<'a> {
    curves: &'a [LearningCurve],
    opts: &'a PlotOptions,
}

impl Figure for Learning<'_> {
    type Drawn = ();
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        family: &'static str,
        raster: bool,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        draw_learning(root, self.curves, self.opts, family, raster)
    }
}

fn padded((lo, hi): (f64, f64)) -> (f64, f64) {
    let span = hi - lo;
    if span > 0.0 {
        (lo - 0.05 * span, hi + 0.05 * span)
    } else {
        let d = if lo != 0.0 { lo.abs() * 0.1 } else { 1.0 };
        (lo - d, hi + d)
    }
}

/// Decimals that show the axis' tick step exactly (none for whole steps).
fn tick_decimals(range: (f64, f64), labels: usize) -> usize {
    let points = RangedCoordf64::from(range.0..range.1).key_points(BoldPoints(labels));
    let step = points
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    if !step.is_finite() || step <= 0.0 {
        return 0;
    }
    (0..6)
        .find(|&d| {
            let x = step * 10f64.powi(d as i32);
            (x - x.round()).abs() < 1e-6 * x.max(1.0)
        })
        .unwrap_or(6)
}

/// A tick label: `decimals` places, a true minus sign, no "−0".
fn tick(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        return s.trim_start_matches('-').to_string();
    }
    s.replace('-', "\u{2212}")
}

/// Sizes in pixels, scaled with the figure.
struct Style {
    family: &'static str,
    k: f64,
    /// A bitmap: lines wider than a pixel are drawn as 1-pixel lines side by side.
    /// (plotters turns a wide polyline into one polygon, and the envelope's
    /// vertical reversals make that polygon spike out of the panel.)
    raster: bool,
}

impl Style {
    /// The style of a figure of `opts`' size: sizes scale with it from 1600 × 1000 px.
    fn new(opts: &PlotOptions, family: &'static str, raster: bool) -> Self {
        Self {
            family,
            k: (opts.width as f64 / 1600.0)
                .min(opts.height as f64 / 1000.0)
                .clamp(0.4, 4.0),
            raster,
        }
    }

    fn px(&self, base: f64) -> i32 {
        (base * self.k).round().max(1.0) as i32
    }

    fn font(&self, base: f64) -> TextStyle<'static> {
        self.sized(base * self.k)
    }

    /// A text style of `size` pixels (at least 8), not scaled.
    fn sized(&self, size: f64) -> TextStyle<'static> {
        (self.family, size.max(8.0)).into_font().color(&BLACK)
    }

    fn bold(&self, base: f64) -> TextStyle<'static> {
        (self.family, (base * self.k).max(9.0), FontStyle::Bold)
            .into_font()
            .color(&BLACK)
    }
}

const INK: RGBColor = RGBColor(30, 30, 30);
const GRID: RGBColor = RGBColor(228, 228, 228);
const MEASURED: RGBColor = RGBColor(160, 196, 232);
const FILTERED_C: RGBColor = RGBColor(20, 80, 170);
const TRACKING_C: RGBColor = RGBColor(240, 170, 160);
const PI_ERROR_C: RGBColor = RGBColor(180, 25, 25);
const U_FF_C: RGBColor = RGBColor(40, 150, 70);
const U_PI_C: RGBColor = RGBColor(235, 135, 20);
const CURRENT_REF_C: RGBColor = RGBColor(150, 150, 150);
const CLIP_C: RGBColor = RGBColor(120, 0, 0);

/// The shading of a mode: off grey, current purple, pi orange, ff green, 2dof blue.
fn mode_tint(mode: Mode) -> RGBColor {
    match mode {
        Mode::Off => RGBColor(140, 140, 140),
        Mode::Current => RGBColor(150, 100, 200),
        Mode::Pi => RGBColor(255, 150, 40),
        Mode::Ff => RGBColor(60, 170, 60),
        Mode::TwoDof => RGBColor(40, 120, 200),
    }
}

/// The loop line's colour of each band: mode off grey, the others in turn from a
/// palette.
fn band_colors(bands: &[Band]) -> Vec<RGBColor> {
    const PALETTE: [RGBColor; 8] = [
        RGBColor(31, 90, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 150, 44),
        RGBColor(148, 80, 189),
        RGBColor(230, 120, 10),
        RGBColor(140, 86, 75),
        RGBColor(210, 80, 170),
        RGBColor(23, 160, 180),
    ];
    let mut n = 0;
    bands
        .iter()
        .map(|b| {
            if b.mode == Mode::Off {
                RGBColor(130, 130, 130)
            } else {
                n += 1;
                PALETTE[(n - 1) % PALETTE.len()]
            }
        })
        .collect()
}

#[derive(Clone)]
enum Key {
    Line(RGBColor, u32),
    /// A triangle, as the marks of errors beyond the range.
    Marker(RGBColor),
    /// A dot, as the start of the loop.
    Dot(RGBColor),
}

/// Legend entries in a row ending at `right` and starting no further left than
/// `left` (the text shrinks to fit), vertically centred on `cy` (pixels of
/// `area`); returns the box drawn.
fn legend_row<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    st: &Style,
    entries: &[(String, Key)],
    (left, right): (i32, i32),
    cy: i32,
) -> Result<Rect>
where
    DB::ErrorType: 'static,
{
    let (line, gap, sep) = (st.px(24.0), st.px(6.0), st.px(18.0));
    let measure = |size: f64| -> Result<(TextStyle<'static>, Vec<i32>, i32)> {
        let text = st.sized(size);
        let widths: Vec<i32> = entries
            .iter()
            .map(|(l, _)| area.estimate_text_size(l, &text).map(|(w, _)| w as i32))
            .collect::<Result<_, _>>()?;
        let total =
            widths.iter().map(|w| line + gap + w).sum::<i32>() + sep * (entries.len() as i32 - 1);
        Ok((text, widths, total))
    };
    let mut size = LEGEND * st.k;
    let (mut text, mut widths, mut total) = measure(size)?;
    let room = (right - left).max(1);
    if total > room {
        // Only the text shrinks: the keys and gaps keep their size.
        let fixed = entries.len() as i32 * (line + gap) + sep * (entries.len() as i32 - 1);
        let words: i32 = widths.iter().sum();
        size *= ((room - fixed).max(1) as f64 / words.max(1) as f64).min(1.0);
        (text, widths, total) = measure(size)?;
    }
    let mut x = right - total;
    let x_start = x;
    let h = st.px(10.0);
    for ((label, key), w) in entries.iter().zip(&widths) {
        draw_key(area, key, (x, cy), line, st)?;
        area.draw_text(
            label,
            &text.pos(Pos::new(HPos::Left, VPos::Center)),
            (x + line + gap, cy),
        )?;
        x += line + gap + w + sep;
    }
    let (bx, by) = area.get_base_pixel();
    Ok(Rect {
        x0: bx + x_start,
        y0: by + cy - h,
        x1: bx + x - sep,
        y1: by + cy + h,
    })
}

fn draw_key<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    key: &Key,
    (x, cy): (i32, i32),
    line: i32,
    st: &Style,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    match *key {
        Key::Line(c, w) => area.draw(&PathElement::new(
            vec![(x, cy), (x + line, cy)],
            c.stroke_width(st.px(w as f64).max(1) as u32),
        ))?,
        Key::Marker(c) => {
            let s = st.px(5.0);
            let m = x + line / 2;
            area.draw(&Polygon::new(
                vec![(m - s, cy + s / 2), (m + s, cy + s / 2), (m, cy - s)],
                c.filled(),
            ))?
        }
        Key::Dot(c) => area.draw(&Circle::new((x + line / 2, cy), st.px(4.0), c.filled()))?,
    }
    Ok(())
}

/// A time-series panel's series: index, label, colour, line width, scale.
type Series<'a> = (usize, &'a str, RGBColor, u32, f64);

struct TimePanel<'a> {
    caption: &'a str,
    y_desc: &'a str,
    series: &'a [Series<'a>],
    /// Fixed y range (else the series' range, padded).
    y_range: Option<(f64, f64)>,
    x_desc: bool,
    empty_note: &'a str,
}

/// Draws one time panel with its caption and legend row; returns its plotting
/// area and its legend's box.
#[allow(clippy::too_many_arguments)]
fn time_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    data: &PlotData,
    p: &TimePanel,
    t_range: (f64, f64),
    st: &Style,
    opts: &PlotOptions,
    extra_keys: &[(String, Key)],
    clipped: &[(f64, f64)],
) -> Result<(Rect, Option<Rect>)>
where
    DB::ErrorType: 'static,
{
    // Series absent or identically zero (u_ff and u_pi in current mode) are left out.
    let present: Vec<&Series> = p
        .series
        .iter()
        .filter(|(i, ..)| data.range(&[*i]).is_some_and(|r| r != (0.0, 0.0)))
        .collect();
    let (y0, y1) = match p.y_range {
        Some(r) => r,
        None => {
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            for (i, _, _, _, k) in &present {
                if let Some((a, b)) = data.range(&[*i]) {
                    lo = lo.min(a * k).min(b * k);
                    hi = hi.max(a * k).max(b * k);
                }
            }
            if present.is_empty() {
                (-1.0, 1.0)
            } else {
                padded((lo, hi))
            }
        }
    };
    let caption_h = st.px(32.0);
    let (head, body) = area.split_vertically(caption_h);
    // No ticks on an empty panel: its range means nothing.
    let y_labels = if present.is_empty() {
        0
    } else {
        ((body.dim_in_pixel().1 as f64 / (45.0 * st.k)) as usize).clamp(3, 8)
    };
    let x_labels = ((body.dim_in_pixel().0 as f64 / (80.0 * st.k)) as usize).clamp(3, 12);
    let mut chart = ChartBuilder::on(&body)
        .margin_right(st.px(16.0))
        .margin_top(st.px(4.0))
        .x_label_area_size(st.px(if p.x_desc { 54.0 } else { 30.0 }))
        .y_label_area_size(st.px(80.0))
        .build_cartesian_2d(t_range.0..t_range.1, y0..y1)?;
    shade(&mut chart, &data.bands, (y0, y1))?;
    let (dx, dy) = (
        tick_decimals(t_range, x_labels),
        tick_decimals((y0, y1), y_labels.max(1)),
    );
    let fx = move |v: &f64| tick(*v, dx);
    let fy = move |v: &f64| tick(*v, dy);
    let mut mesh = chart.configure_mesh();
    mesh.x_labels(x_labels)
        .y_labels(y_labels)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .y_desc(p.y_desc)
        .label_style(st.font(TICK))
        .axis_desc_style(st.font(DESC))
        .bold_line_style(GRID)
        .light_line_style(TRANSPARENT)
        .axis_style(INK);
    if p.x_desc {
        mesh.x_desc("time t (s)");
    }
    mesh.draw()?;
    for &&(i, _, color, width, k) in &present {
        for run in data.envelope(i, k, (y0, y1)) {
            polyline(&chart, &run, color, st.px(width as f64).max(1) as u32, st)?;
        }
    }
    let plot = Rect::of(chart.plotting_area().get_pixel_range());
    // Errors beyond the range: a triangle at the edge, the largest ones with their value.
    if !clipped.is_empty() {
        let s = st.px(6.0);
        let area_px = chart.plotting_area().strip_coord_spec();
        let (bx, by) = area_px.get_base_pixel();
        for &(t, v) in clipped {
            let up = v > y1;
            let (px, py) = chart.backend_coord(&(t, if up { y1 } else { y0 }));
            // Inside the panel even at its left or right end.
            let (x, y) = (px.clamp(plot.x0 + s, plot.x1 - 1 - s) - bx, py - by);
            let tri = if up {
                vec![(x - s, y + s + s / 2), (x + s, y + s + s / 2), (x, y)]
            } else {
                vec![(x - s, y - s - s / 2), (x + s, y - s - s / 2), (x, y)]
            };
            area_px.draw(&Polygon::new(tri, CLIP_C.filled()))?;
        }
        let mut order: Vec<&(f64, f64)> = clipped.iter().collect();
        order.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
        let text = st.font(STRIP).color(&CLIP_C);
        let mut placed: Vec<Rect> = Vec::new();
        for &&(t, v) in order.iter().take(6) {
            let (px, py) = chart.backend_coord(&(t, if v > y1 { y1 } else { y0 }));
            // Beside its triangle, wherever that was moved to stay in the panel.
            let px = px.clamp(plot.x0 + s, plot.x1 - 1 - s);
            let label = format!("{} µm", significant(v, 3));
            let (w, h) = area_px.estimate_text_size(&label, &text)?;
            let (w, h) = (w as i32, h as i32);
            let x = (px + s + st.px(3.0)).min(plot.x1 - w - 2);
            let y = if v > y1 { py + s / 2 } else { py - s / 2 - h };
            let r = Rect {
                x0: x - 2,
                y0: y - 2,
                x1: x + w + 2,
                y1: y + h + 2,
            };
            if placed.iter().any(|o| o.intersects(&r)) {
                continue;
            }
            placed.push(r);
            area_px.draw(&Rectangle::new(
                [(r.x0 - bx, r.y0 - by), (r.x1 - bx, r.y1 - by)],
                WHITE.mix(0.8).filled(),
            ))?;
            area_px.draw_text(
                &label,
                &text.pos(Pos::new(HPos::Left, VPos::Top)),
                (x - bx, y - by),
            )?;
        }
    }
    if present.is_empty() {
        let (w, h) = body.dim_in_pixel();
        body.draw_text(
            p.empty_note,
            &st.font(NOTE)
                .color(&RGBColor(110, 110, 110))
                .pos(Pos::new(HPos::Center, VPos::Center)),
            (w as i32 / 2, h as i32 / 2),
        )?;
    }
    // Caption and legend in the row above the plotting area.
    let (hx, _) = head.get_base_pixel();
    let cy = caption_h / 2 + st.px(2.0);
    let caption = st.bold(CAPTION);
    head.draw_text(
        p.caption,
        &caption.pos(Pos::new(HPos::Left, VPos::Center)),
        (plot.x0 - hx, cy),
    )?;
    let after_caption =
        plot.x0 - hx + head.estimate_text_size(p.caption, &caption)?.0 as i32 + st.px(24.0);
    let legend = if opts.legends && !present.is_empty() {
        let mut entries: Vec<(String, Key)> = present
            .iter()
            .map(|&&(_, label, color, width, _)| {
                (label.to_string(), Key::Line(color, width.max(2)))
            })
            .collect();
        entries.extend(extra_keys.iter().cloned());
        Some(legend_row(
            &head,
            st,
            &entries,
            (after_caption, plot.x1 - hx),
            cy,
        )?)
    } else {
        None
    };
    Ok((plot, legend))
}

/// A line through `points` (chart coordinates), `width` pixels wide.
fn polyline<DB: DrawingBackend>(
    chart: &ChartContext<DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    points: &[(f64, f64)],
    color: RGBColor,
    width: u32,
    st: &Style,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    if !st.raster {
        let area = chart.plotting_area();
        area.draw(&PathElement::new(
            points.to_vec(),
            color.stroke_width(width),
        ))?;
        return Ok(());
    }
    // Own rasterisation: plotters drops pixels of short 1-pixel segments that
    // rise to the right (a slow loop drawn dotted) and turns wide ones into a
    // polygon that spikes at the envelope's reversals.
    let area = chart.plotting_area().strip_coord_spec();
    let (bx, by) = area.get_base_pixel();
    let mut pixels: Vec<(i32, i32)> = Vec::new();
    let mut last: Option<(i32, i32)> = None;
    for p in points {
        let (x, y) = chart.backend_coord(p);
        let to = (x - bx, y - by);
        match last {
            None => pixels.push(to),
            Some(from) if from != to => line_pixels(from, to, &mut pixels),
            Some(_) => {}
        }
        last = Some(to);
    }
    let w = width.max(1) as i32;
    let (lo, hi) = (-(w - 1) / 2, w / 2);
    let (aw, ah) = area.dim_in_pixel();
    let mut pen: Vec<(i32, i32)> = Vec::new();
    for dx in lo..=hi {
        for dy in lo..=hi {
            // The corners left out of a 3×3 or wider pen: rounder lines.
            if !(w > 2 && (dx == lo || dx == hi) && (dy == lo || dy == hi)) {
                pen.push((dx, dy));
            }
        }
    }
    let mut drawn = std::collections::HashSet::new();
    for &(x, y) in &pixels {
        for &(dx, dy) in &pen {
            let q = (x + dx, y + dy);
            // A pen as wide as the line may reach a pixel past the panel's edge.
            if q.0 >= -1 && q.1 >= -1 && q.0 <= aw as i32 && q.1 <= ah as i32 && drawn.insert(q) {
                area.draw_pixel(q, &color)?;
            }
        }
    }
    Ok(())
}

/// The pixels from `a` (excluded, already drawn) to `b` (included), Bresenham.
fn line_pixels(a: (i32, i32), b: (i32, i32), out: &mut Vec<(i32, i32)>) {
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = ((b.0 - a.0).signum(), (b.1 - a.1).signum());
    let (mut x, mut y, mut err) = (a.0, a.1, dx + dy);
    while (x, y) != b {
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
        out.push((x, y));
    }
}

/// The bands shaded by mode, with a thin line where one ends and the next begins.
fn shade<DB: DrawingBackend>(
    chart: &mut ChartContext<DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    bands: &[Band],
    (y0, y1): (f64, f64),
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    chart.draw_series(bands.iter().map(|b| {
        Rectangle::new(
            [(b.t0, y0), (b.t1, y1)],
            mode_tint(b.mode).mix(0.09).filled(),
        )
    }))?;
    chart.draw_series(
        bands
            .iter()
            .skip(1)
            .map(|b| PathElement::new(vec![(b.t0, y0), (b.t0, y1)], RGBColor(150, 150, 150))),
    )?;
    Ok(())
}

/// The segment strip: each band's box (mode tint) with its number, mode and
/// reference, and a swatch of its colour in the loop panel.
fn strip<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    data: &PlotData,
    plot: Rect,
    t_range: (f64, f64),
    st: &Style,
) -> Result<Rect>
where
    DB::ErrorType: 'static,
{
    let (bx, by) = area.get_base_pixel();
    let (_, h) = area.dim_in_pixel();
    let (top, bottom) = (st.px(6.0), h as i32 - st.px(2.0));
    let x_of = |t: f64| {
        let f = (t - t_range.0) / (t_range.1 - t_range.0);
        (plot.x0 as f64 + f * (plot.x1 - plot.x0) as f64).round() as i32 - bx
    };
    let text = st.font(STRIP);
    let swatch = st.px(14.0);
    let colors = band_colors(&data.bands);
    for (k, b) in data.bands.iter().enumerate() {
        let (x0, x1) = (x_of(b.t0).max(plot.x0 - bx), x_of(b.t1).min(plot.x1 - bx));
        if x1 <= x0 {
            continue;
        }
        let tint = mode_tint(b.mode);
        area.draw(&Rectangle::new(
            [(x0, top), (x1, bottom)],
            tint.mix(0.28).filled(),
        ))?;
        area.draw(&Rectangle::new([(x0, top), (x1, bottom)], tint.mix(0.9)))?;
        let cy = (top + bottom) / 2;
        // Mode off has no line in the loop panel, so no swatch.
        let swatch = if b.mode == Mode::Off { 0 } else { swatch };
        for label in [b.label(), b.short_label()] {
            let (w, _) = area.estimate_text_size(&label, &text)?;
            let need = w as i32 + swatch + st.px(14.0);
            if need <= x1 - x0 {
                let x = (x0 + x1 - need) / 2 + st.px(7.0);
                if swatch > 0 {
                    let c = colors[k];
                    area.draw(&PathElement::new(
                        vec![(x, cy), (x + swatch, cy)],
                        c.stroke_width(st.px(3.0).max(1) as u32),
                    ))?;
                }
                let gap = if swatch > 0 { st.px(4.0) } else { 0 };
                area.draw_text(
                    &label,
                    &text.pos(Pos::new(HPos::Left, VPos::Center)),
                    (x + swatch + gap, cy),
                )?;
                break;
            }
        }
    }
    Ok(Rect {
        x0: plot.x0,
        y0: by + top,
        x1: plot.x1,
        y1: by + bottom,
    })
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    data: &PlotData,
    opts: &PlotOptions,
    family: &'static str,
    raster: bool,
) -> Result<Layout>
where
    DB::ErrorType: 'static,
{
    let st = Style::new(opts, family, raster);
    root.fill(&WHITE)?;
    let body = if opts.title.is_empty() {
        root.margin(st.px(6.0), st.px(6.0), st.px(6.0), st.px(6.0))
    } else {
        let title_h = st.px(38.0);
        let (head, rest) = root.split_vertically(title_h);
        let (w, _) = head.dim_in_pixel();
        head.draw_text(
            &opts.title,
            &st.font(TITLE).pos(Pos::new(HPos::Center, VPos::Center)),
            (w as i32 / 2, title_h / 2 + st.px(4.0)),
        )?;
        rest.margin(0, st.px(6.0), st.px(6.0), st.px(6.0))
    };
    let (bw, _) = body.dim_in_pixel();
    let (left, right) = body.split_horizontally(bw * 62 / 100);
    let strip_h = st.px(32.0);
    let (strip_area, panels) = left.split_vertically(strip_h);
    let ph = panels.dim_in_pixel().1 as i32;
    let extra = st.px(24.0);
    let each = (ph - extra) / 3;
    let (a_area, rest) = panels.split_vertically(each);
    let (b_area, c_area) = rest.split_vertically(each);
    let t_range = data.time_range();
    let um = 1e6;
    let filtered = format!("filtered x_f ({} Hz)", num(data.filter_hz));
    let mut layout = Layout {
        width: opts.width,
        height: opts.height,
        time_range: t_range,
        ..Default::default()
    };
    let (pa, la) = time_panel(
        &a_area,
        data,
        &TimePanel {
            caption: "(a) position",
            y_desc: "position (µm)",
            series: &[
                (POSITION, "measured x", MEASURED, 1, um),
                (FILTERED, &filtered, FILTERED_C, 3, um),
                (REFERENCE, "reference x*", INK, 1, um),
            ],
            y_range: None,
            x_desc: false,
            empty_note: "",
        },
        t_range,
        &st,
        opts,
        &[],
        &[],
    )?;
    let error_range = data.error_range();
    let clipped = error_range.map_or_else(Vec::new, |r| data.clipped(r));
    let e_label = if data.filter_reference {
        "PI error e = F·x* − x_f"
    } else {
        "PI error e = x* − x_f"
    };
    let clip_key = [("beyond the range".to_string(), Key::Marker(CLIP_C))];
    let (pb, lb) = time_panel(
        &b_area,
        data,
        &TimePanel {
            caption: "(b) tracking error",
            y_desc: "error (µm)",
            series: &[
                (TRACKING, "x* − x (measured)", TRACKING_C, 1, um),
                (PI_ERROR, e_label, PI_ERROR_C, 2, um),
            ],
            y_range: error_range,
            x_desc: false,
            empty_note: "no samples in a position mode",
        },
        t_range,
        &st,
        opts,
        if clipped.is_empty() { &[] } else { &clip_key },
        &clipped,
    )?;
    let (pc, lc) = time_panel(
        &c_area,
        data,
        &TimePanel {
            caption: "(c) current",
            y_desc: "current (A)",
            series: &[
                (
                    CURRENT_REFERENCE,
                    "reference (current mode)",
                    CURRENT_REF_C,
                    4,
                    1.0,
                ),
                (U_FF, "feedforward u_ff", U_FF_C, 2, 1.0),
                (U_PI, "PI u_pi", U_PI_C, 2, 1.0),
                (CURRENT, "current i", INK, 1, 1.0),
            ],
            y_range: None,
            x_desc: true,
            empty_note: "",
        },
        t_range,
        &st,
        opts,
        &[],
        &[],
    )?;
    layout.strip = strip(&strip_area, data, pa, t_range, &st)?;
    let (pd, ld) = loop_panel(&right, data, &st, opts, strip_h)?;
    layout.panels = [pa, pb, pc, pd.0];
    layout.loop_range = pd.1;
    layout.legends = [la, lb, lc].into_iter().flatten().chain(ld).collect();
    layout.error_range = error_range;
    layout.clipped = clipped;
    Ok(layout)
}

/// (d) the current–position loop: the filtered position against the current, one
/// colour per segment (as in the strip), the segments listed below.
type LoopPanel = ((Rect, ((f64, f64), (f64, f64))), Vec<Rect>);

fn loop_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    data: &PlotData,
    st: &Style,
    opts: &PlotOptions,
    top: i32,
) -> Result<LoopPanel>
where
    DB::ErrorType: 'static,
{
    let lines = data.path.polylines();
    let colors = band_colors(&data.bands);
    // Runs come in band order (a band's runs are consecutive).
    let mut keys: Vec<usize> = Vec::new();
    for (band, _) in &lines {
        if keys.last() != Some(band) {
            keys.push(*band);
        }
    }
    let listed = keys.len().min(LEGEND_SEGMENTS);
    let rows = listed + usize::from(keys.len() > listed);
    let row_h = st.px(24.0);
    // The same space with or without the legend: the layout does not depend on it.
    let legend_h = if rows > 0 {
        rows as i32 * row_h + st.px(16.0)
    } else {
        0
    };
    let (_, h) = area.dim_in_pixel();
    let area = area.margin(top, 0, st.px(20.0), 0);
    let (upper, below) = area.split_vertically(h as i32 - top - legend_h);
    let caption_h = st.px(32.0);
    let (head, body) = upper.split_vertically(caption_h);
    let ((i0, i1), (x0, x1)) = match data.path.range() {
        Some(((i0, i1), (x0, x1))) => (padded((i0, i1)), padded((x0 * 1e6, x1 * 1e6))),
        None => ((0.0, 1.0), (0.0, 1.0)),
    };
    let x_labels = ((body.dim_in_pixel().0 as f64 / (80.0 * st.k)) as usize).clamp(3, 10);
    let y_labels = ((body.dim_in_pixel().1 as f64 / (60.0 * st.k)) as usize).clamp(3, 12);
    let mut chart = ChartBuilder::on(&body)
        .margin_right(st.px(16.0))
        .margin_top(st.px(4.0))
        .x_label_area_size(st.px(54.0))
        .y_label_area_size(st.px(80.0))
        .build_cartesian_2d(i0..i1, x0..x1)?;
    let (dx, dy) = (
        tick_decimals((i0, i1), x_labels),
        tick_decimals((x0, x1), y_labels),
    );
    let fx = move |v: &f64| tick(*v, dx);
    let fy = move |v: &f64| tick(*v, dy);
    chart
        .configure_mesh()
        .x_labels(x_labels)
        .y_labels(y_labels)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .x_desc("current i (A)")
        .y_desc("filtered position x_f (µm)")
        .label_style(st.font(TICK))
        .axis_desc_style(st.font(DESC))
        .bold_line_style(GRID)
        .light_line_style(TRANSPARENT)
        .axis_style(INK)
        .draw()?;
    for (band, line) in &lines {
        let points: Vec<(f64, f64)> = line
            .iter()
            .map(|&(i, x)| (i as f64, x as f64 * 1e6))
            .collect();
        polyline(&chart, &points, colors[*band], st.px(2.0).max(1) as u32, st)?;
    }
    if let Some(&(i, x)) = data.path.points.first() {
        chart.draw_series(std::iter::once(Circle::new(
            (i as f64, x as f64 * 1e6),
            st.px(4.0),
            INK.filled(),
        )))?;
    }
    let plot = Rect::of(chart.plotting_area().get_pixel_range());
    if lines.is_empty() {
        let (w, h) = body.dim_in_pixel();
        body.draw_text(
            "no samples with the actuator driven (all in mode off)",
            &st.font(NOTE)
                .color(&RGBColor(110, 110, 110))
                .pos(Pos::new(HPos::Center, VPos::Center)),
            (w as i32 / 2, h as i32 / 2),
        )?;
    }
    let (hx, _) = head.get_base_pixel();
    let cy = caption_h / 2 + st.px(2.0);
    let caption = st.bold(CAPTION);
    let title = "(d) current–position loop";
    head.draw_text(
        title,
        &caption.pos(Pos::new(HPos::Left, VPos::Center)),
        (plot.x0 - hx, cy),
    )?;
    let after_caption =
        plot.x0 - hx + head.estimate_text_size(title, &caption)?.0 as i32 + st.px(24.0);
    let mut legends = Vec::new();
    if opts.legends && !lines.is_empty() {
        let first = [("start".to_string(), Key::Dot(INK))];
        legends.push(legend_row(
            &head,
            st,
            &first,
            (after_caption, plot.x1 - hx),
            cy,
        )?);
    }
    if opts.legends && legend_h > 0 {
        let (bx, by) = below.get_base_pixel();
        let text = st.font(LEGEND);
        let line = st.px(24.0);
        let x = plot.x0 - bx;
        let mut y = st.px(10.0) + row_h / 2;
        let mut right = x;
        for &k in keys.iter().take(listed) {
            let b = &data.bands[k];
            let c = colors[k];
            draw_key(&below, &Key::Line(c, 3), (x, y), line, st)?;
            let label = b.label();
            let (w, _) = below.estimate_text_size(&label, &text)?;
            below.draw_text(
                &label,
                &text.pos(Pos::new(HPos::Left, VPos::Center)),
                (x + line + st.px(6.0), y),
            )?;
            right = right.max(x + line + st.px(6.0) + w as i32);
            y += row_h;
        }
        if keys.len() > listed {
            let more = format!(
                "… {} more segments (choose one with a window)",
                keys.len() - listed
            );
            let (w, _) = below.estimate_text_size(&more, &text)?;
            below.draw_text(
                &more,
                &text.pos(Pos::new(HPos::Left, VPos::Center)),
                (x + line + st.px(6.0), y),
            )?;
            right = right.max(x + line + st.px(6.0) + w as i32);
            y += row_h;
        }
        legends.push(Rect {
            x0: bx + x,
            y0: by + st.px(10.0),
            x1: bx + right,
            y1: by + y - row_h / 2,
        });
    }
    Ok(((plot, ((i0, i1), (x0, x1))), legends))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64) -> Sample {
        let t = seq as f64 / 2000.0;
        Sample {
            seq,
            t,
            mode: Mode::TwoDof,
            reference: 2e-4,
            position: (2e-4 + 1e-4 * (t * 3.0).sin()) as f32,
            position_filtered: (2e-4 + 1e-4 * (t * 3.0).sin()) as f32,
            current: 2.5,
            ..Default::default()
        }
    }

    #[test]
    fn buckets_stay_bounded_and_keep_the_extremes() {
        let cfg = Config::default();
        let mut p = PlotData::new(&cfg, 100).unwrap();
        let mut hi = f32::NEG_INFINITY;
        for k in 0..1_000_003u64 {
            let mut s = sample(k);
            if k == 777_777 {
                s.position = 4e-4;
            }
            hi = hi.max(s.position);
            p.push(&s);
            assert!(p.buckets() <= 201);
        }
        assert!(p.buckets() >= 100, "{}", p.buckets());
        let (_, top) = p.range(&[POSITION]).unwrap();
        assert_eq!(top as f32, hi);
        let n: u64 = p.all_buckets().map(|b| b.n).sum();
        assert_eq!(n, 1_000_003);
        // Reference only exists in position modes: a current-mode stretch breaks it.
        let mut q = PlotData::new(&cfg, 16).unwrap();
        for k in 0..100 {
            let mut s = sample(k);
            if (40..60).contains(&k) {
                s.mode = Mode::Current;
            }
            q.push(&s);
        }
        let all = (f64::NEG_INFINITY, f64::INFINITY);
        assert_eq!(q.envelope(REFERENCE, 1.0, all).len(), 2);
        assert_eq!(q.envelope(CURRENT_REFERENCE, 1.0, all).len(), 1);
        // Three bands: 2dof, current, 2dof again.
        assert_eq!(q.bands.len(), 3);
        assert_eq!(q.segments()[1].label, "current");
    }

    #[test]
    fn the_loop_line_stays_bounded_and_keeps_its_ends() {
        let mut path = LoopPath::new(5.0, 450e-6, 1000);
        // 200 loops of a noisy ellipse: far more moves than the cap.
        let n = 200_000;
        let at = |k: usize| {
            let ph = k as f64 / 1000.0 * std::f64::consts::TAU;
            let i = 2.5 + 2.0 * ph.cos() + 0.01 * ((k * 7919) % 13) as f64 / 13.0;
            let x = 200e-6 + 150e-6 * ph.sin();
            (i as f32, x as f32)
        };
        for k in 0..n {
            path.push(at(k), usize::from(k >= n / 2));
        }
        assert!(path.len() <= 1001, "{}", path.len());
        assert!(path.len() > 200, "{}", path.len());
        let lines = path.polylines();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[0].1.first(), Some(&at(0)));
        // The first colour's line ends where the second's begins, which ends at the
        // last sample.
        assert_eq!(lines[0].1.last(), lines[1].1.first());
        assert_eq!(lines[1].1.last(), Some(&at(n - 1)));
        let ((i0, i1), (x0, x1)) = path.range().unwrap();
        assert!(i0 < 0.52 && i1 > 4.49, "{i0} {i1}");
        assert!(x0 < 50.5e-6 && x1 > 349.5e-6, "{x0} {x1}");
        // A gap (mode off, outside the window) breaks the line: a new run, not joined.
        path.push((f32::NAN, 1.0), 1);
        path.push((1.0, 1e-4), 1);
        path.push((1.1, 1e-4), 1);
        let lines = path.polylines();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[1].1.last(), Some(&at(n - 1)));
        assert_eq!(lines[2].1, [(1.0, 1e-4), (1.1, 1e-4)]);
    }

    #[test]
    fn the_error_range_is_set_by_the_settled_error_not_the_transient() {
        let cfg = Config::default();
        let mut p = PlotData::new(&cfg, 200).unwrap();
        // 0.2 s of a 200 µm start-up error, then ±10 µm for 4 s.
        for k in 0..8400u64 {
            let mut s = sample(k);
            let e = if k < 400 {
                200e-6 * (1.0 - k as f64 / 400.0)
            } else {
                10e-6 * ((k as f64 * 0.37).sin())
            };
            s.reference = 2e-4;
            s.position = (2e-4 - e) as f32;
            s.error = (0.5 * e) as f32;
            p.push(&s);
        }
        let (lo, hi) = p.error_range().unwrap();
        assert!(
            (-25.0..-10.0).contains(&lo) && (10.0..25.0).contains(&hi),
            "{lo} {hi}"
        );
        let clipped = p.clipped((lo, hi));
        assert_eq!(clipped.len(), 1, "{clipped:?}");
        let (t, peak) = clipped[0];
        assert!(t < 0.01 && (peak - 200.0).abs() < 0.5, "{t} {peak}");
        // With nothing settled (all within the settle time), the whole range is used.
        let mut q = PlotData::new(&cfg, 200).unwrap();
        for k in 0..400u64 {
            let mut s = sample(k);
            s.position = (2e-4 - 200e-6 * (1.0 - k as f64 / 400.0)) as f32;
            q.push(&s);
        }
        let (_, hi) = q.error_range().unwrap();
        assert!(hi > 200.0, "{hi}");
    }

    #[test]
    fn ticks_are_clean() {
        assert_eq!(tick(350.0, 0), "350");
        assert_eq!(tick(-50.0, 0), "\u{2212}50");
        assert_eq!(tick(-0.0001, 1), "0.0");
        assert_eq!(tick(2.5, 1), "2.5");
        assert_eq!(tick_decimals((0.0, 400.0), 6), 0);
        assert_eq!(tick_decimals((0.4, 3.4), 8), 1);
        assert_eq!(tick_decimals((3.0, 3.2), 6), 2);
        assert_eq!(num(200.0), "200");
        assert_eq!(num(1.5e2), "150");
        assert_eq!(num(0.25), "0.25");
        assert_eq!(num(-11.3), "\u{2212}11.3");
        let sine = Reference::Sine {
            offset: 2e-4,
            amplitude: 1.5e-4,
            frequency: 1.0,
            cycles: None,
        };
        assert_eq!(
            reference_label(&sine, Mode::TwoDof),
            "sine 200 ± 150 µm, 1 Hz"
        );
        let tri = Reference::Triangle {
            offset: 2.5,
            amplitude: 2.5,
            frequency: 0.5,
            cycles: None,
        };
        assert_eq!(
            reference_label(&tri, Mode::Current),
            "triangle 2.5 ± 2.5 A, 0.5 Hz"
        );
    }

    #[test]
    fn bad_options_are_refused_by_name() {
        let e = Format::of(Path::new("fig.jpg")).unwrap_err().to_string();
        assert!(e.contains("fig.jpg") && e.contains(".png"), "{e}");
        assert_eq!(Format::of(Path::new("a/FIG.SVG")).unwrap(), Format::Svg);
        let cfg = Config::default();
        let p = PlotData::new(&cfg, 16).unwrap();
        let e = render(&p, Path::new("x.png"), &PlotOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no samples"), "{e}");
        assert!(PlotData::new(&cfg, 3).is_err());
        let bad = |o: PlotOptions, what: &str| {
            let e = PlotData::for_log(&cfg, &[], &o).err().unwrap().to_string();
            assert!(e.contains(what), "{what}: {e}");
        };
        let d = PlotOptions::default;
        bad(
            PlotOptions {
                from: Some(5.0),
                to: Some(3.0),
                ..d()
            },
            "--from 5 s must be before --to 3 s",
        );
        bad(
            PlotOptions {
                to: Some(f64::NAN),
                ..d()
            },
            "--to NaN",
        );
        bad(
            PlotOptions {
                from: Some(-1.0),
                ..d()
            },
            "--from -1",
        );
        bad(
            PlotOptions {
                segment: Some(0),
                ..d()
            },
            "--segment 0",
        );
        bad(
            PlotOptions {
                segment: Some(1),
                from: Some(1.0),
                ..d()
            },
            "give one",
        );
        bad(
            PlotOptions {
                segment: Some(1),
                ..d()
            },
            "--segment 1: the log has 0 segments",
        );
        bad(PlotOptions { width: 100, ..d() }, "100x1000 is too small");
    }

    #[test]
    fn the_learning_figure_places_the_learning_events_and_is_drawn_whole() {
        use crate::analysis::metrics::Metrics;
        use crate::control::LearnCommand;
        let r = Reference::Sine {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 2.0,
            cycles: None,
        };
        let mut m = Metrics::new(2000.0, 0.0);
        m.segment(r);
        for k in 0..2000 * 5 {
            let mut s = sample(k);
            s.mode = Mode::TwoDof;
            s.position_true = s.reference - 1e-6 / (1 + k / 1000) as f32;
            m.push(&s);
        }
        let segments = m.finish();
        let events = [
            LoopEvent::Applied {
                seq: 2500,
                command: Command::Learn(LearnCommand::On),
            },
            LoopEvent::LearningOff {
                seq: 9000,
                from: 1e-6,
                to: 2e-6,
                periods: 3,
            },
        ];
        let curves = learning_curves(&segments, &events, 2000.0);
        assert_eq!(curves.len(), 1);
        let c = &curves[0];
        assert_eq!(c.rms.len(), 10, "ten whole periods of 0.5 s");
        // Seq 2500 is 1.25 s into the segment: 2.5 periods of 0.5 s.
        assert_eq!(
            c.marks,
            [
                (2.5, "learn on".to_string()),
                (9.0, "monitor: learning off".to_string())
            ]
        );
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run.png");
        assert_eq!(learning_path(&out), dir.path().join("run.learning.png"));
        let path = learning_path(&out);
        render_learning(&curves, &path, &PlotOptions::default()).unwrap();
        let png = std::fs::read(&path).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let svg = dir.path().join("run.learning.svg");
        render_learning(&curves, &svg, &PlotOptions::default()).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("learn on") && text.contains("monitor: learning off"));
        assert!(render_learning(&[], &svg, &PlotOptions::default()).is_err());
    }

    #[test]
    fn a_figure_that_cannot_be_written_leaves_nothing_behind() {
        let cfg = Config::default();
        let mut p = PlotData::new(&cfg, 400).unwrap();
        for k in 0..2000 {
            p.push(&sample(k));
        }
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("no-such-dir").join("fig.png");
        let e = format!(
            "{:#}",
            render(&p, &missing, &PlotOptions::default()).unwrap_err()
        );
        assert!(e.contains("fig.png"), "{e}");
        // A directory where the figure should go: drawn, then not renamed over it.
        let taken = dir.path().join("fig.svg");
        std::fs::create_dir(&taken).unwrap();
        let e = format!(
            "{:#}",
            render(&p, &taken, &PlotOptions::default()).unwrap_err()
        );
        assert!(e.contains("fig.svg"), "{e}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, ["fig.svg"], "a partial figure was left");
        // And where it can go, the figure is complete, at any size allowed.
        for (w, h) in [(1600, 1000), (400, 300), (700, 1400), (3200, 2000)] {
            let ok = dir.path().join(format!("ok-{w}x{h}.png"));
            let opts = PlotOptions {
                width: w,
                height: h,
                title: "a title".into(),
                ..Default::default()
            };
            let l = render(&p, &ok, &opts).unwrap();
            let png = std::fs::read(&ok).unwrap();
            assert_eq!(&png[1..4], b"PNG");
            let size = |k: usize| u32::from_be_bytes(png[k..k + 4].try_into().unwrap());
            assert_eq!((size(16), size(20)), (w, h));
            for r in l.panels {
                assert!(r.x0 >= 0 && r.y0 >= 0 && r.x1 <= w as i32 && r.y1 <= h as i32);
                assert!(r.x1 > r.x0 && r.y1 > r.y0, "{w}x{h}: {r:?}");
            }
        }
    }
}

/// One curve of the learning figure ([`render_learning`]): a periodic segment's RMS
/// per whole period (docs/control.md §8), and the learning events inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct LearningCurve {
    /// The segment's number as `replay` prints it, from 1.
    pub segment: usize,
    /// The reference, in lab units.
    pub label: String,
    pub basis: crate::analysis::metrics::CurveBasis,
    /// RMS of period 1, 2, …, m.
    pub rms: Vec<f64>,
    /// (position in periods since the segment's start, what happened): `learn on`,
    /// `off`, `reset` commands and the divergence monitor's switch-off.
    pub marks: Vec<(f64, String)>,
}

/// The learning curves of a log's periodic segments, with the learning events of
/// `events` placed on them (controller time seq / `rate_hz`, as the segments').
pub fn learning_curves(
    segments: &[crate::analysis::metrics::SegmentMetrics],
    events: &[LoopEvent],
    rate_hz: f64,
) -> Vec<LearningCurve> {
    let mut out = Vec::new();
    for (i, s) in segments.iter().enumerate() {
        let Some(c) = &s.periods else { continue };
        let end = s.start_s + s.duration_s;
        let marks = events
            .iter()
            .filter_map(|e| {
                let what = match *e {
                    LoopEvent::Applied {
                        command: Command::Learn(a),
                        ..
                    } => format!("learn {}", a.as_str()),
                    LoopEvent::LearningOff { .. } => "monitor: learning off".to_string(),
                    _ => return None,
                };
                let t = event_seq(e) as f64 / rate_hz;
                (t >= s.start_s && t < end).then(|| ((t - s.start_s) / c.period_s, what))
            })
            .collect();
        out.push(LearningCurve {
            segment: i + 1,
            label: crate::control::reference::lab_units(&s.label, false),
            basis: c.basis,
            rms: c.rms.clone(),
            marks,
        });
    }
    out
}

/// Where `replay --plot OUT` draws the learning curves: beside OUT, `.learning` before
/// the extension (`run.png` → `run.learning.png`).
pub fn learning_path(out: &Path) -> std::path::PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ext = out
        .extension()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    out.with_file_name(format!("{stem}.learning.{ext}"))
}

/// The learning figure: the RMS of each whole period against the period, one line with
/// markers per periodic segment, the learning events as vertical lines; drawn beside
/// the file and renamed over it as [`render`] does.
pub fn render_learning(curves: &[LearningCurve], out: &Path, opts: &PlotOptions) -> Result<()> {
    let format = Format::of(out)?;
    opts.check()?;
    if curves.iter().all(|c| c.rms.is_empty()) {
        return Err(PlotError::NoSamples);
    }
    write_figure(
        &Learning { curves, opts },
        out,
        format,
        (opts.width, opts.height),
    )
}

/// Colours of the learning curves, in segment order.
const CURVE_COLORS: [RGBColor; 4] = [FILTERED_C, PI_ERROR_C, U_FF_C, U_PI_C];

fn draw_learning<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    curves: &[LearningCurve],
    opts: &PlotOptions,
    family: &'static str,
    raster: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    use crate::analysis::metrics::CurveBasis;
    let st = Style::new(opts, family, raster);
    root.fill(&WHITE)?;
    let title = if opts.title.is_empty() {
        "learning curve: rms per period".to_string()
    } else {
        format!("{}: learning curve", opts.title)
    };
    let title_h = st.px(38.0);
    let (head, rest) = root.split_vertically(title_h);
    let (w, _) = head.dim_in_pixel();
    head.draw_text(
        &title,
        &st.font(TITLE).pos(Pos::new(HPos::Center, VPos::Center)),
        (w as i32 / 2, title_h / 2 + st.px(4.0)),
    )?;
    let body = rest.margin(0, st.px(6.0), st.px(16.0), st.px(6.0));
    let caption_h = st.px(32.0);
    let (caption, plot_area) = body.split_vertically(caption_h);
    let periods = curves.iter().map(|c| c.rms.len()).max().unwrap_or(1) as f64;
    let top = curves
        .iter()
        .flat_map(|c| c.rms.iter())
        .fold(0.0f64, |m, r| m.max(r * 1e6));
    let (y0, y1) = (0.0, if top > 0.0 { top * 1.08 } else { 1.0 });
    let truth = curves.iter().all(|c| c.basis == CurveBasis::Truth);
    let y_desc = if truth {
        "rms per period of x* − x_true (µm)"
    } else {
        "rms per period of e (µm)"
    };
    let x_labels = ((plot_area.dim_in_pixel().0 as f64 / (80.0 * st.k)) as usize).clamp(3, 20);
    let y_labels = ((plot_area.dim_in_pixel().1 as f64 / (60.0 * st.k)) as usize).clamp(3, 12);
    let mut chart = ChartBuilder::on(&plot_area)
        .margin_right(st.px(24.0))
        .margin_top(st.px(4.0))
        .x_label_area_size(st.px(54.0))
        .y_label_area_size(st.px(80.0))
        .build_cartesian_2d(0.0..periods, y0..y1)?;
    let dy = tick_decimals((y0, y1), y_labels);
    let fx = |v: &f64| format!("{v:.0}");
    let fy = move |v: &f64| tick(*v, dy);
    chart
        .configure_mesh()
        .x_labels(x_labels)
        .y_labels(y_labels)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .x_desc("periods since the segment's reference took effect")
        .y_desc(y_desc)
        .label_style(st.font(TICK))
        .axis_desc_style(st.font(DESC))
        .bold_line_style(GRID)
        .light_line_style(TRANSPARENT)
        .axis_style(INK)
        .draw()?;
    let mut keys = Vec::new();
    for (i, c) in curves.iter().enumerate() {
        let color = CURVE_COLORS[i % CURVE_COLORS.len()];
        // Period k spans (k − 1, k]: its point sits in its middle.
        let points: Vec<(f64, f64)> = c
            .rms
            .iter()
            .enumerate()
            .map(|(k, r)| (k as f64 + 0.5, r * 1e6))
            .collect();
        polyline(&chart, &points, color, st.px(2.0).max(1) as u32, &st)?;
        chart.draw_series(
            points
                .iter()
                .map(|&p| Circle::new(p, st.px(4.0), color.filled())),
        )?;
        for (at, what) in &c.marks {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(*at, y0), (*at, y1)],
                color.stroke_width(st.px(1.0).max(1) as u32),
            )))?;
            let (px, py) = chart.backend_coord(&(*at, y1));
            root.draw_text(
                what,
                &st.font(NOTE).pos(Pos::new(HPos::Left, VPos::Top)),
                (px + st.px(6.0), py + st.px(6.0) + i as i32 * st.px(22.0)),
            )?;
        }
        keys.push((format!("{} {}", c.segment, c.label), Key::Line(color, 2)));
    }
    let (cw, _) = caption.dim_in_pixel();
    caption.draw_text(
        if truth {
            "against the mock rig's true position (position_true)"
        } else {
            "against the filtered error e (the log has no true position)"
        },
        &st.bold(CAPTION).pos(Pos::new(HPos::Left, VPos::Center)),
        (st.px(80.0), caption_h / 2),
    )?;
    if opts.legends {
        legend_row(
            &caption,
            &st,
            &keys,
            (cw as i32 / 2, cw as i32 - st.px(24.0)),
            caption_h / 2,
        )?;
    }
    Ok(())
}
