//! Per-segment tracking metrics, streaming in constant memory: the one definition
//! `simulate`, `demo` and `replay` all print. The tracking error is
//! `reference − position` (the measured position, as a lab would see it); settling
//! and overshoot of steps use the filtered position, since the sensor noise alone
//! (σ ≈ 8 µm on the seed's rig) exceeds any useful settling band.

use crate::control::{flags, Mode, Reference};
use crate::sample::Sample;
use serde::Serialize;
use std::collections::VecDeque;

/// Window at the end of a segment over which the steady-state error is averaged, s.
pub const STEADY_WINDOW_S: f64 = 0.5;

/// Settling band: 2 % of the step, at least this, m.
pub const MIN_SETTLE_BAND_M: f64 = 5e-6;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentMetrics {
    /// The reference's description.
    pub label: String,
    pub mode: String,
    pub start_s: f64,
    pub duration_s: f64,
    /// Samples after the settle window that entered the error statistics.
    pub samples: u64,
    pub rms_m: f64,
    pub max_m: f64,
    /// Mean error over the last [`STEADY_WINDOW_S`] of the segment, m.
    pub steady_state_m: f64,
    /// Step segments: time until the error stays inside the settling band, s.
    pub settling_s: Option<f64>,
    /// Step segments: overshoot beyond the target relative to the step, %.
    pub overshoot_pct: Option<f64>,
    /// Time with the command saturated, s.
    pub saturated_s: f64,
    pub overruns: u64,
    pub daq_faults: u64,
}

struct Open {
    label: String,
    reference: Reference,
    step_from: f64,
    start_seq: Option<u64>,
    start_t: f64,
    last_t: f64,
    mode: Option<u8>,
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
    ts: f64,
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
        let tail_len = ((STEADY_WINDOW_S * self.rate_hz) as usize).max(1);
        self.open = Some(Open {
            label: reference.describe(),
            reference,
            step_from: self.last_reference,
            start_seq: None,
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
            ts: 1.0 / self.rate_hz,
        });
    }

    pub fn push(&mut self, s: &Sample) {
        self.last_reference = s.reference as f64;
        let Some(o) = self.open.as_mut() else { return };
        if o.start_seq.is_none() {
            o.start_seq = Some(s.seq);
            o.start_t = s.t;
        }
        o.last_t = s.t;
        o.mode.get_or_insert(s.mode);
        if s.flags & flags::SATURATED != 0 {
            o.saturated += 1;
        }
        if s.flags & flags::OVERRUN != 0 {
            o.overruns += 1;
        }
        if s.flags & flags::DAQ_FAULT != 0 {
            o.faults += 1;
        }
        if !Mode::from_u8(s.mode).is_some_and(Mode::is_position) {
            return;
        }
        let e = s.reference as f64 - s.position as f64;
        let since = s.t - o.start_t;
        if let Reference::Step { value } = o.reference {
            let band = (0.02 * (value - o.step_from).abs()).max(MIN_SETTLE_BAND_M);
            let xf = s.position_filtered as f64;
            if (value - xf).abs() > band {
                o.last_outside_t = Some(since);
            }
            // Overshoot: how far past the target in the direction of the step.
            let past = (xf - value) * (value - o.step_from).signum();
            o.extreme = o.extreme.max(past);
        }
        if o.tail.len() == o.tail_len {
            o.tail.pop_front();
        }
        o.tail.push_back(e);
        if since + 1e-12 < self.settle_s {
            return;
        }
        o.n += 1;
        o.sum_sq += e * e;
        o.max = o.max.max(e.abs());
    }

    fn close(&mut self) {
        let Some(o) = self.open.take() else { return };
        if o.start_seq.is_none() {
            return;
        }
        let steady = if o.tail.is_empty() {
            0.0
        } else {
            o.tail.iter().sum::<f64>() / o.tail.len() as f64
        };
        let step = match o.reference {
            Reference::Step { value } => Some((value - o.step_from).abs()),
            _ => None,
        };
        self.done.push(SegmentMetrics {
            label: o.label,
            mode: o
                .mode
                .and_then(Mode::from_u8)
                .map(|m| m.as_str().to_string())
                .unwrap_or_default(),
            start_s: o.start_t,
            duration_s: o.last_t - o.start_t + o.ts,
            samples: o.n,
            rms_m: if o.n > 0 {
                (o.sum_sq / o.n as f64).sqrt()
            } else {
                f64::NAN
            },
            max_m: if o.n > 0 { o.max } else { f64::NAN },
            steady_state_m: steady,
            settling_s: step.map(|_| o.last_outside_t.map_or(0.0, |t| t + o.ts)),
            overshoot_pct: step.map(|d| {
                if d > 0.0 {
                    100.0 * o.extreme.max(0.0) / d
                } else {
                    0.0
                }
            }),
            saturated_s: o.saturated as f64 * o.ts,
            overruns: o.overruns,
            daq_faults: o.faults,
        });
    }

    /// Close the last segment and return all.
    pub fn finish(mut self) -> Vec<SegmentMetrics> {
        self.close();
        self.done
    }
}

/// The table `simulate` and `replay` print.
pub fn table(segments: &[SegmentMetrics]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<3} {:<6} {:>7} {:>7} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6}  reference",
        "#", "mode", "start", "dur", "rms", "max", "steady", "settle", "over", "sat"
    );
    let _ = writeln!(
        out,
        "{:<3} {:<6} {:>7} {:>7} {:>9} {:>9} {:>9} {:>8} {:>7} {:>6}",
        "", "", "s", "s", "um", "um", "um", "ms", "%", "s"
    );
    for (i, s) in segments.iter().enumerate() {
        let _ = writeln!(
            out,
            "{:<3} {:<6} {:>7.2} {:>7.2} {:>9.2} {:>9.2} {:>9.2} {:>8} {:>7} {:>6.2}  {}",
            i + 1,
            s.mode,
            s.start_s,
            s.duration_s,
            s.rms_m * 1e6,
            s.max_m * 1e6,
            s.steady_state_m * 1e6,
            s.settling_s
                .map_or("-".into(), |v| format!("{:.0}", v * 1e3)),
            s.overshoot_pct.map_or("-".into(), |v| format!("{v:.1}")),
            s.saturated_s,
            s.label
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, r: f32, x: f32) -> Sample {
        Sample {
            seq,
            t: seq as f64 / 1000.0,
            mode: Mode::Pi as u8,
            reference: r,
            position: x,
            position_filtered: x,
            ..Default::default()
        }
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
        assert!(s.rms_m < 1e-9 && s.max_m < 1e-9);
        assert!((s.overshoot_pct.unwrap() - 10.0).abs() < 0.01);
        // Inside the 5 µm band from k = 76 (1.1e-4 − 1e-5·26/50 = 1.048e-4 ≤ 1.05e-4).
        let settle = s.settling_s.unwrap();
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
        assert!((s.steady_state_m - 3e-6).abs() < 1e-12);
        assert!((s.rms_m - 3e-6).abs() < 1e-12);
        assert!(s.settling_s.is_none());
    }
}
