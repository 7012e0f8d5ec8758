//! Per-segment tracking metrics, streaming in constant memory: the one definition
//! `simulate`, `demo` and `replay` all print.
//!
//! What a segment's errors measure follows its mode: in the position modes (pi, ff,
//! 2dof) `reference − position`, the *measured* position as a lab would see it; in
//! mode `current` `reference − current`, the commanded current in A (what the
//! current reference asks of the loop: it differs where the command is clamped or
//! slew-limited). RMS, max and the steady-state mean use the samples after the
//! settle window; settling and overshoot of steps use the *filtered* position (the
//! sensor noise alone, σ ≈ 8 µm on the seed's rig, exceeds any useful settling band),
//! or the current in mode current.
//!
//! A segment starts where a reference takes effect and ends at the next one. A mode
//! change inside it ends it too: to mode off the tracking simply ends; to a mode of
//! the other kind (position ↔ current) the controller holds where the actuator is,
//! and a `hold` segment begins; between position modes the reference runs on, in a
//! segment of its own (no step metrics there). So no segment mixes µm and A.

use crate::control::reference::lab_units;
use crate::control::{flags, Mode, Reference};
use crate::sample::Sample;
use serde::Serialize;
use std::collections::VecDeque;

/// Window at the end of a segment over which the steady-state error is averaged, s.
/// A step that leaves its settling band inside this window never settled.
pub const STEADY_WINDOW_S: f64 = 0.5;

/// Settling band: 2 % of the step, at least this, m.
pub const MIN_SETTLE_BAND_M: f64 = 5e-6;

/// Settling band of a current step in mode current: 2 % of the step, at least this, A.
pub const MIN_SETTLE_BAND_A: f64 = 0.01;

/// What a segment's error statistics measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Tracked {
    /// reference − measured position, m (modes pi, ff, 2dof).
    Position,
    /// reference − commanded current, A (mode current).
    Current,
}

impl Tracked {
    fn of(mode: Mode) -> Option<Tracked> {
        match mode {
            Mode::Current => Some(Tracked::Current),
            m if m.is_position() => Some(Tracked::Position),
            _ => None,
        }
    }

    /// The SI unit of the error statistics.
    pub fn unit(self) -> &'static str {
        match self {
            Tracked::Position => "m",
            Tracked::Current => "A",
        }
    }

    fn min_band(self) -> f64 {
        match self {
            Tracked::Position => MIN_SETTLE_BAND_M,
            Tracked::Current => MIN_SETTLE_BAND_A,
        }
    }
}

/// How a step segment settled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Settling {
    /// Inside the band from this time on, s from the segment's start.
    After(f64),
    /// Outside the band within the segment's last [`STEADY_WINDOW_S`] (or its last
    /// half, if shorter): it never settled in the segment.
    Never,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentMetrics {
    /// The reference's description.
    pub label: String,
    pub mode: String,
    pub start_s: f64,
    pub duration_s: f64,
    /// What `rms`, `max` and `steady_state` measure, in the unit of [`Tracked::unit`].
    pub tracks: Tracked,
    pub unit: &'static str,
    /// The settle window the statistics skipped at the start, s.
    pub settle_s: f64,
    /// Samples after the settle window that entered the error statistics.
    pub samples: u64,
    /// RMS and max |error| after the settle window; `None`: no sample after it.
    pub rms: Option<f64>,
    pub max: Option<f64>,
    /// Mean error over the last [`STEADY_WINDOW_S`] of the segment after the settle
    /// window; `None`: no sample after it.
    pub steady_state: Option<f64>,
    /// Step segments: when the error entered its settling band for good.
    pub settling: Option<Settling>,
    /// The settling band used, in the unit of `tracks`.
    pub settle_band: Option<f64>,
    /// Step segments: overshoot beyond the target relative to the step, %.
    pub overshoot_pct: Option<f64>,
    /// Time with the command saturated, s.
    pub saturated_s: f64,
    pub overruns: u64,
    pub daq_faults: u64,
    /// RMS of reference − the mock rig's true position (`position_true`) after the
    /// settle window, m; `None` where the log has no truth (a real rig) or in mode current.
    pub rms_truth: Option<f64>,
    /// Periodic references in a position mode: the RMS of each whole period (the
    /// learning curve, docs/control.md §8).
    pub periods: Option<PeriodCurve>,
}

/// What a per-period RMS measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CurveBasis {
    /// reference − `position_true`: the mock rig's truth, free of the sensor noise.
    Truth,
    /// The filtered error the PI acts on (`error`): where the log has no truth.
    FilteredError,
}

impl CurveBasis {
    pub fn describe(self) -> &'static str {
        match self {
            CurveBasis::Truth => "reference − true position (position_true, the mock rig's truth)",
            CurveBasis::FilteredError => {
                "the filtered error e (no true position in this log: a real rig)"
            }
        }
    }
}

/// The RMS error of each whole period of a periodic segment, from the segment's start
/// (where the reference took effect, as the learner counts periods).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeriodCurve {
    /// The reference's period, s.
    pub period_s: f64,
    pub basis: CurveBasis,
    /// RMS per whole period, m; the first period carries the start transient.
    pub rms: Vec<f64>,
}

/// Per-period sums: Σe² and n for the truth and the filtered error.
#[derive(Debug, Clone, Copy, Default)]
struct PeriodSums {
    truth_sq: f64,
    truth_n: u64,
    error_sq: f64,
    n: u64,
}

struct Open {
    label: String,
    reference: Reference,
    /// Step metrics: (from, to) of the step, in the unit tracked.
    step: Option<(f64, f64)>,
    start_t: f64,
    last_t: f64,
    /// Mode of the first sample, and what it tracks.
    mode: Option<(Mode, Tracked)>,
    n: u64,
    sum_sq: f64,
    max: f64,
    tail: VecDeque<f64>,
    tail_len: usize,
    last_outside_t: Option<f64>,
    extreme: f64,
    saturated: u64,
    overruns: u64,
    faults: u64,
    truth_sq: f64,
    truth_n: u64,
    /// The reference's period when the segment starts with it (not a continuation).
    period: Option<f64>,
    sums: Vec<PeriodSums>,
}

/// Feed samples in order; call [`Metrics::segment`] where a reference takes effect.
pub struct Metrics {
    settle_s: f64,
    rate_hz: f64,
    open: Option<Open>,
    done: Vec<SegmentMetrics>,
    last_reference: f64,
}

impl Metrics {
    pub fn new(rate_hz: f64, settle_s: f64) -> Self {
        Self {
            settle_s,
            rate_hz,
            open: None,
            done: Vec::new(),
            last_reference: 0.0,
        }
    }

    /// A new segment starts with the next sample: `reference` took effect.
    pub fn segment(&mut self, reference: Reference) {
        self.close();
        let step = match reference {
            Reference::Step { value } => Some((self.last_reference, value)),
            _ => None,
        };
        let period = reference.period().filter(|p| p.is_finite() && *p > 0.0);
        self.open(reference.describe(), reference, step, period);
    }

    fn open(
        &mut self,
        label: String,
        reference: Reference,
        step: Option<(f64, f64)>,
        period: Option<f64>,
    ) {
        let tail_len = ((STEADY_WINDOW_S * self.rate_hz) as usize).max(1);
        self.open = Some(Open {
            label,
            reference,
            step,
            start_t: 0.0,
            last_t: 0.0,
            mode: None,
            n: 0,
            sum_sq: 0.0,
            max: 0.0,
            tail: VecDeque::with_capacity(tail_len),
            tail_len,
            last_outside_t: None,
            extreme: 0.0,
            saturated: 0,
            overruns: 0,
            faults: 0,
            truth_sq: 0.0,
            truth_n: 0,
            period,
            sums: Vec::new(),
        });
    }

    pub fn push(&mut self, s: &Sample) {
        self.last_reference = s.reference as f64;
        let Some(o) = self.open.as_ref() else { return };
        let Some(tracks) = Tracked::of(s.mode) else {
            // Mode off tracks nothing: a segment that starts there is dropped, and
            // mode off (a stop, the safe state, the end of a run) ends one.
            if o.mode.is_some() {
                self.close();
            } else {
                self.open = None;
            }
            return;
        };
        if let Some((_, was)) = o.mode.filter(|&(m, _)| m != s.mode) {
            let (label, reference) = if was == tracks {
                let name = s.mode.as_str();
                (format!("{} (continued in {name})", o.label), o.reference)
            } else {
                ("hold (after the mode change)".to_string(), Reference::Hold)
            };
            self.close();
            // A continuation's phase is not the reference's start: no period curve.
            self.open(label, reference, None, None);
        }
        let settle_s = self.settle_s;
        let Some(o) = self.open.as_mut() else { return };
        if o.mode.is_none() {
            o.mode = Some((s.mode, tracks));
            o.start_t = s.t;
        }
        o.last_t = s.t;
        if s.flags & flags::SATURATED != 0 {
            o.saturated += 1;
        }
        if s.flags & flags::OVERRUN != 0 {
            o.overruns += 1;
        }
        if s.flags & flags::DAQ_FAULT != 0 {
            o.faults += 1;
        }
        let (measured, settling_signal) = match tracks {
            Tracked::Position => (s.position as f64, s.position_filtered as f64),
            Tracked::Current => (s.current as f64, s.current as f64),
        };
        let e = s.reference as f64 - measured;
        let since = s.t - o.start_t;
        let truth = s.position_true as f64;
        let e_truth = (tracks == Tracked::Position && truth.is_finite())
            .then_some(s.reference as f64 - truth);
        if let (Some(p), Tracked::Position) = (o.period, tracks) {
            // Half a sample of slack: t is seq/rate, the period rarely a whole number.
            let k = ((since + 0.5 / self.rate_hz) / p).floor() as usize;
            if o.sums.len() <= k {
                o.sums.resize(k + 1, PeriodSums::default());
            }
            let ps = &mut o.sums[k];
            ps.n += 1;
            let ef = s.error as f64;
            if ef.is_finite() {
                ps.error_sq += ef * ef;
            }
            if let Some(et) = e_truth {
                ps.truth_sq += et * et;
                ps.truth_n += 1;
            }
        }
        if let Some((from, value)) = o.step {
            let band = (0.02 * (value - from).abs()).max(tracks.min_band());
            if (value - settling_signal).abs() > band {
                o.last_outside_t = Some(since);
            }
            // Overshoot: how far past the target in the direction of the step.
            let past = (settling_signal - value) * (value - from).signum();
            o.extreme = o.extreme.max(past);
        }
        if since + 1e-12 < settle_s {
            return;
        }
        if o.tail.len() == o.tail_len {
            o.tail.pop_front();
        }
        o.tail.push_back(e);
        o.n += 1;
        o.sum_sq += e * e;
        o.max = o.max.max(e.abs());
        if let Some(et) = e_truth {
            o.truth_sq += et * et;
            o.truth_n += 1;
        }
    }

    fn close(&mut self) {
        let Some(o) = self.open.take() else { return };
        let Some((mode, tracks)) = o.mode else { return };
        let ts = 1.0 / self.rate_hz;
        let duration = o.last_t - o.start_t + ts;
        let steady = (!o.tail.is_empty()).then(|| o.tail.iter().sum::<f64>() / o.tail.len() as f64);
        let confirm = STEADY_WINDOW_S.min(duration / 2.0);
        let settling = o.step.map(|_| match o.last_outside_t {
            None => Settling::After(0.0),
            Some(t) if t + ts > duration - confirm => Settling::Never,
            Some(t) => Settling::After(t + ts),
        });
        self.done.push(SegmentMetrics {
            label: o.label,
            mode: mode.as_str().to_string(),
            start_s: o.start_t,
            duration_s: duration,
            tracks,
            unit: tracks.unit(),
            settle_s: self.settle_s,
            samples: o.n,
            rms: (o.n > 0).then(|| (o.sum_sq / o.n as f64).sqrt()),
            max: (o.n > 0).then_some(o.max),
            steady_state: steady,
            settling,
            settle_band: o
                .step
                .map(|(from, to)| (0.02 * (to - from).abs()).max(tracks.min_band())),
            overshoot_pct: o.step.map(|(from, to)| {
                let d = (to - from).abs();
                if d > 0.0 {
                    100.0 * o.extreme.max(0.0) / d
                } else {
                    0.0
                }
            }),
            saturated_s: o.saturated as f64 * ts,
            overruns: o.overruns,
            daq_faults: o.faults,
            // Only where every sample after the settle window had the truth.
            rms_truth: (o.truth_n > 0 && o.truth_n == o.n)
                .then(|| (o.truth_sq / o.truth_n as f64).sqrt()),
            periods: o
                .period
                .and_then(|p| period_curve(p, &o.sums, self.rate_hz)),
        });
    }

    /// Close the last segment and return all.
    pub fn finish(mut self) -> Vec<SegmentMetrics> {
        self.close();
        self.done
    }
}

/// The whole periods of `sums` as RMS values: a period is whole when it has at least
/// ⌊T·rate⌋ samples (the last, cut off by the next segment, is left out). Against the
/// truth when every sample of those periods had it, else the filtered error.
fn period_curve(period: f64, sums: &[PeriodSums], rate_hz: f64) -> Option<PeriodCurve> {
    let whole = ((period * rate_hz).floor() as u64).max(1);
    let done: Vec<&PeriodSums> = sums.iter().take_while(|p| p.n >= whole).collect();
    if done.is_empty() {
        return None;
    }
    let truth = done.iter().all(|p| p.truth_n == p.n);
    let rms = done
        .iter()
        .map(|p| {
            let sq = if truth { p.truth_sq } else { p.error_sq };
            (sq / p.n as f64).sqrt()
        })
        .collect();
    Some(PeriodCurve {
        period_s: period,
        basis: if truth {
            CurveBasis::Truth
        } else {
            CurveBasis::FilteredError
        },
        rms,
    })
}

/// Per segment, the tracking RMS against the true position next to the measured one
/// (where the log has the truth), and the learning curve of each periodic segment: the
/// lines `replay` prints under its table.
pub fn truth_and_curves(segments: &[SegmentMetrics]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let um = |v: Option<f64>| v.map_or(NO_DATA.to_string(), |x| format!("{:.2}", x * 1e6));
    let truth: Vec<(usize, &SegmentMetrics)> = segments
        .iter()
        .enumerate()
        .filter(|(_, s)| s.rms_truth.is_some())
        .collect();
    if !truth.is_empty() {
        out += "rms against the true position (position_true, the mock rig's truth; no sensor noise), after the settle window:\n";
        for (i, s) in truth {
            let _ = writeln!(
                out,
                "  {}: rms true {} um, measured {} um",
                i + 1,
                um(s.rms_truth),
                um(s.rms)
            );
        }
    }
    for (i, s) in segments.iter().enumerate() {
        let Some(c) = &s.periods else { continue };
        let _ = writeln!(
            out,
            "learning curve of segment {} ({} periods of {} s): rms per period (um) of {}",
            i + 1,
            c.rms.len(),
            c.period_s,
            c.basis.describe()
        );
        for (row, chunk) in c.rms.chunks(CURVE_PER_LINE).enumerate() {
            let first = row * CURVE_PER_LINE + 1;
            let head: String = (first..first + chunk.len())
                .map(|p| format!("{p:>6}"))
                .collect();
            let vals: String = chunk.iter().map(|r| format!("{:>6.2}", r * 1e6)).collect();
            let _ = writeln!(out, "  period{head}");
            let _ = writeln!(out, "  rms   {vals}");
        }
    }
    out
}

/// Periods per line of a learning curve in [`truth_and_curves`].
const CURVE_PER_LINE: usize = 20;

/// A segment's statistics as table cells: position errors in µm (the tables' unit),
/// current errors in A with the unit written out; `—` where there is no sample
/// after the settle window, `never` for a step that never settled, `-` where the
/// metric does not apply (settling and overshoot of a non-step). [`notes`] says why.
#[derive(Debug, Clone, PartialEq)]
pub struct Cells {
    pub rms: String,
    pub max: String,
    pub steady: String,
    pub settle: String,
    pub over: String,
}

/// Marks a missing statistic in a table.
pub const NO_DATA: &str = "—";

impl SegmentMetrics {
    /// The error statistic `v` (in the unit tracked) as a table cell.
    pub fn error_cell(&self, v: Option<f64>) -> String {
        match (v, self.tracks) {
            (None, _) => NO_DATA.to_string(),
            (Some(x), Tracked::Position) => format!("{:.2}", x * 1e6),
            (Some(x), Tracked::Current) => format!("{x:.4} A"),
        }
    }

    pub fn cells(&self) -> Cells {
        Cells {
            rms: self.error_cell(self.rms),
            max: self.error_cell(self.max),
            steady: self.error_cell(self.steady_state),
            settle: match self.settling {
                None => "-".into(),
                Some(Settling::Never) => "never".into(),
                Some(Settling::After(t)) => format!("{:.0}", t * 1e3),
            },
            over: self.overshoot_pct.map_or("-".into(), |v| format!("{v:.1}")),
        }
    }

    /// Why cells of this segment are `—` or `never`, one sentence each.
    pub fn notes(&self) -> Vec<String> {
        let mut v = Vec::new();
        if self.rms.is_none() {
            v.push(format!(
                "{NO_DATA}: no sample after the {:.2} s settle window (the segment lasted {:.3} s)",
                self.settle_s, self.duration_s
            ));
        }
        if self.settling == Some(Settling::Never) {
            let band = self.settle_band.unwrap_or(0.0);
            let band = match self.tracks {
                Tracked::Position => format!("±{:.1} um", band * 1e6),
                Tracked::Current => format!("±{band:.3} A"),
            };
            v.push(format!(
                "never settled: outside the {band} band within the last {:.2} s of the {:.2} s segment",
                STEADY_WINDOW_S.min(self.duration_s / 2.0),
                self.duration_s
            ));
        }
        v
    }
}

/// The notes of every segment, each line prefixed by the segment's number (from 1).
pub fn notes(segments: &[SegmentMetrics]) -> String {
    let mut out = String::new();
    for (i, s) in segments.iter().enumerate() {
        for n in s.notes() {
            out += &format!("  {}: {n}\n", i + 1);
        }
    }
    out
}

/// What the error columns of the tables measure.
pub const COLUMNS_NOTE: &str = "rms, max, steady: reference − measured position (um) in pi/ff/2dof, reference − commanded current (A) in current; after the settle window\n\
     settle, over: steps only, from the filtered position (the current in mode current)\n";

/// The table `simulate` and `replay` print, with [`COLUMNS_NOTE`] above and the
/// [`notes`] below it.
pub fn table(segments: &[SegmentMetrics]) -> String {
    use std::fmt::Write;
    let mut out = String::from(COLUMNS_NOTE);
    let _ = writeln!(
        out,
        "{:<3} {:<7} {:>7} {:>7} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6}  reference",
        "#", "mode", "start", "dur", "rms", "max", "steady", "settle", "over", "sat"
    );
    let _ = writeln!(
        out,
        "{:<3} {:<7} {:>7} {:>7} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6}",
        "", "", "s", "s", "um", "um", "um", "ms", "%", "s"
    );
    for (i, s) in segments.iter().enumerate() {
        let c = s.cells();
        let _ = writeln!(
            out,
            "{:<3} {:<7} {:>7.2} {:>7.2} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6.2}  {}",
            i + 1,
            s.mode,
            s.start_s,
            s.duration_s,
            c.rms,
            c.max,
            c.steady,
            c.settle,
            c.over,
            s.saturated_s,
            lab_units(&s.label, s.tracks == Tracked::Current)
        );
    }
    out += &notes(segments);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, r: f32, x: f32) -> Sample {
        Sample {
            seq,
            t: seq as f64 / 1000.0,
            mode: Mode::Pi,
            reference: r,
            position: x,
            position_filtered: x,
            ..Default::default()
        }
    }

    /// A 2 Hz sine at 1 kHz (500 samples a period, 3.5 periods) whose true error halves
    /// every period; the measured position carries ±1 µm of alternating "noise".
    fn learning_run(truth: bool) -> SegmentMetrics {
        let mut m = Metrics::new(1000.0, 0.0);
        let r = Reference::Sine {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 2.0,
            cycles: None,
        };
        m.segment(r);
        for k in 0..1750u64 {
            let t = k as f64 / 1000.0;
            let x_ref = r.value_at(t, 0.0);
            let amp = 8e-6 / 2f64.powi((k / 500) as i32);
            let e_true = amp * (2.0 * std::f64::consts::PI * 2.0 * t).cos();
            let noise = if k % 2 == 0 { 1e-6 } else { -1e-6 };
            let mut s = sample(k, x_ref as f32, (x_ref - e_true + noise) as f32);
            s.error = (e_true / 2.0) as f32;
            s.position_true = if truth {
                (x_ref - e_true) as f32
            } else {
                f32::NAN
            };
            m.push(&s);
        }
        m.finish().remove(0)
    }

    #[test]
    fn the_learning_curve_is_per_whole_period_against_the_truth() {
        let s = learning_run(true);
        let c = s.periods.as_ref().unwrap();
        assert_eq!(c.basis, CurveBasis::Truth);
        assert_eq!(c.period_s, 0.5);
        // Three whole periods; the half period at the end is left out.
        assert_eq!(c.rms.len(), 3);
        for (i, r) in c.rms.iter().enumerate() {
            // RMS of a cosine of amplitude a over whole periods: a/√2.
            let want = 8e-6 / 2f64.powi(i as i32) / 2f64.sqrt();
            assert!(
                (r - want).abs() < 0.02 * want,
                "period {}: {r} vs {want}",
                i + 1
            );
        }
        let truth = s.rms_truth.unwrap();
        let measured = s.rms.unwrap();
        assert!(measured > truth, "the noise is in the measured rms only");
        let text = truth_and_curves(std::slice::from_ref(&s));
        assert!(text.contains("1: rms true"), "{text}");
        assert!(text.contains("of reference − true position"), "{text}");
        assert!(text.contains(&format!("{:>6.2}", c.rms[1] * 1e6)), "{text}");
    }

    #[test]
    fn without_the_truth_the_curve_is_of_the_filtered_error() {
        let s = learning_run(false);
        assert_eq!(s.rms_truth, None);
        let c = s.periods.unwrap();
        assert_eq!(c.basis, CurveBasis::FilteredError);
        let want = 4e-6 / 2f64.sqrt();
        assert!((c.rms[0] - want).abs() < 0.02 * want, "{}", c.rms[0]);
        // A step has no curve.
        let mut m = Metrics::new(1000.0, 0.0);
        m.segment(Reference::Step { value: 1e-4 });
        for k in 0..100 {
            m.push(&sample(k, 1e-4, 1e-4));
        }
        assert_eq!(m.finish()[0].periods, None);
    }

    #[test]
    fn rms_max_settling_and_overshoot_of_a_step() {
        let mut m = Metrics::new(1000.0, 0.1);
        m.segment(Reference::Step { value: 1e-4 });
        // Rises linearly to 1.1e-4 by 50 ms, back to 1e-4 at 100 ms, then exact.
        for k in 0..1000u64 {
            let x = if k < 50 {
                1.1e-4 * k as f64 / 50.0
            } else if k < 100 {
                1.1e-4 - 1e-5 * (k - 50) as f64 / 50.0
            } else {
                1e-4
            };
            m.push(&sample(k, 1e-4, x as f32));
        }
        let s = &m.finish()[0];
        assert_eq!(s.samples, 900);
        assert!(s.rms.unwrap() < 1e-9 && s.max.unwrap() < 1e-9);
        assert!((s.overshoot_pct.unwrap() - 10.0).abs() < 0.01);
        // Inside the 5 µm band from k = 76 (1.1e-4 − 1e-5·26/50 = 1.048e-4 ≤ 1.05e-4).
        let Some(Settling::After(settle)) = s.settling else {
            panic!("{:?}", s.settling)
        };
        assert!((settle - 0.076).abs() < 0.0015, "{settle}");
    }

    #[test]
    fn steady_state_is_the_mean_of_the_tail() {
        let mut m = Metrics::new(1000.0, 0.0);
        m.segment(Reference::Sine {
            offset: 0.0,
            amplitude: 1.0,
            frequency: 1.0,
            cycles: None,
        });
        for k in 0..2000u64 {
            m.push(&sample(k, 3e-6, 0.0));
        }
        let s = &m.finish()[0];
        assert!((s.steady_state.unwrap() - 3e-6).abs() < 1e-12);
        assert!((s.rms.unwrap() - 3e-6).abs() < 1e-12);
        assert!(s.settling.is_none());
    }

    fn in_mode(mut s: Sample, mode: Mode, current: f32) -> Sample {
        s.mode = mode;
        s.current = current;
        s
    }

    #[test]
    fn a_segment_shorter_than_the_settle_window_has_no_statistics_and_says_why() {
        let mut m = Metrics::new(1000.0, 1.0);
        m.segment(Reference::Hold);
        for k in 0..300u64 {
            m.push(&sample(k, 1e-4, 2.5e-4));
        }
        let s = &m.finish()[0];
        assert_eq!(
            (s.samples, s.rms, s.max, s.steady_state),
            (0, None, None, None)
        );
        let t = table(std::slice::from_ref(s));
        println!("{t}");
        assert!(!t.contains("NaN"), "{t}");
        assert!(t.contains(NO_DATA) && t.contains("no sample after the 1.00 s settle window"));
    }

    #[test]
    fn a_step_that_stays_outside_its_band_never_settled() {
        let mut m = Metrics::new(1000.0, 0.1);
        m.segment(Reference::Step { value: 2e-4 });
        // 11 µm short of the target for good: outside the 5 µm band to the end.
        for k in 0..2000u64 {
            let x = if k < 100 { 2e-6 * k as f64 } else { 1.89e-4 };
            m.push(&sample(k, 2e-4, x as f32));
        }
        let s = &m.finish()[0];
        assert_eq!(s.settling, Some(Settling::Never));
        let t = table(std::slice::from_ref(s));
        println!("{t}");
        assert!(t.contains("never") && t.contains("never settled: outside the ±5.0 um band"));
        // One that enters the band only 0.2 s before the end has not settled either.
        let mut m = Metrics::new(1000.0, 0.1);
        m.segment(Reference::Step { value: 2e-4 });
        for k in 0..2000u64 {
            let x = if k < 1800 { 1.89e-4 } else { 2e-4 };
            m.push(&sample(k, 2e-4, x as f32));
        }
        assert_eq!(m.finish()[0].settling, Some(Settling::Never));
    }

    #[test]
    fn current_mode_tracks_the_current_and_a_mode_change_starts_a_segment() {
        let mut m = Metrics::new(1000.0, 0.0);
        m.segment(Reference::Step { value: 2.0 });
        // Mode current: the command follows the reference but 0.1 A short (clamped).
        for k in 0..1000u64 {
            m.push(&in_mode(sample(k, 2.0, 1e-4), Mode::Current, 1.9));
        }
        // Then mode pi: the controller holds at the position, 3 µm off.
        for k in 1000..1500u64 {
            m.push(&in_mode(sample(k, 1.03e-4, 1e-4), Mode::Pi, 1.0));
        }
        // Then a stop: mode off ends the tracking.
        for k in 1500..1600u64 {
            m.push(&in_mode(sample(k, 0.0, 1e-4), Mode::Off, 0.0));
        }
        let segs = m.finish();
        assert_eq!(segs.len(), 2, "{segs:?}");
        let (c, p) = (&segs[0], &segs[1]);
        assert_eq!(
            (c.tracks, c.unit, c.mode.as_str()),
            (Tracked::Current, "A", "current")
        );
        assert!((c.rms.unwrap() - 0.1).abs() < 1e-6, "{c:?}");
        assert_eq!(c.samples, 1000);
        assert_eq!(c.settling, Some(Settling::Never));
        assert_eq!((p.tracks, p.mode.as_str()), (Tracked::Position, "pi"));
        assert_eq!(p.label, "hold (after the mode change)");
        assert!((p.rms.unwrap() - 3e-6).abs() < 1e-9, "{p:?}");
        assert!((p.duration_s - 0.5).abs() < 1e-9);
        let t = table(&segs);
        println!("{t}");
        assert!(t.contains("0.1000 A") && t.contains("3.00"), "{t}");
        assert!(t.contains("measured position") && t.contains("filtered position"));
    }
}
