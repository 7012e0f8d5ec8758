//! Re-simulation of a recorded run (docs/cli.md, `replay --resim`).
//!
//! [`resimulate`] feeds the log's recorded positions back through a fresh
//! [`Controller`] built from the logged config, applying the logged commands at the
//! cycles they took effect, in the order [`crate::rt::ControlLoop::cycle`] does
//! (commands first, then the reading, then [`Controller::step`]), and compares the
//! commanded current bit for bit with the log (docs/mcap.md `current`, f32). The daemon
//! hands the controller exactly the f32 it logs as `position`, so on an intact log
//! the result is bit-identical.
//!
//! [`rerun`] runs the logged command timeline on the mock rig (docs/control.md §5) with other
//! settings, on the daemon's own control loop like [`crate::sim::run`].

use crate::analysis::metrics::{Metrics, SegmentMetrics};
use crate::config::Config;
use crate::control::{Command, Controller};
use crate::log::schema::event_seq;
use crate::sample::{LoopEvent, Sample};
use crate::sim::{Sink, VirtualLoop};
use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;

/// The first cycle whose current differs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mismatch {
    pub seq: u64,
    /// The current in the log, A.
    pub logged: f32,
    /// The current the controller computes again, A.
    pub resimulated: f32,
}

/// What [`resimulate`] found.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct ResimReport {
    /// Logged cycles whose current was compared.
    pub cycles: u64,
    /// Cycles whose current differs in any bit.
    pub mismatches: u64,
    pub first_mismatch: Option<Mismatch>,
    /// Cycles missing from the log (seq gaps): stepped on the last position, not
    /// compared. After a gap the controller's state is no longer the logged one.
    pub gap_cycles: u64,
    /// Logged `applied` commands the fresh controller refused: the log and the
    /// controller disagree (another version or config).
    pub refused_commands: u64,
}

impl ResimReport {
    /// Every compared cycle identical, nothing missing or refused.
    pub fn is_exact(&self) -> bool {
        self.cycles > 0
            && self.mismatches == 0
            && self.gap_cycles == 0
            && self.refused_commands == 0
    }

    pub fn text(&self) -> String {
        let mut s = format!(
            "resim: {} cycles compared, {} mismatches",
            self.cycles, self.mismatches
        );
        if let Some(m) = self.first_mismatch {
            s += &format!(
                ", first at seq {} (logged {} A, resimulated {} A)",
                m.seq, m.logged, m.resimulated
            );
        }
        if self.gap_cycles > 0 {
            s += &format!(", {} cycles missing from the log", self.gap_cycles);
        }
        if self.refused_commands > 0 {
            s += &format!(
                ", {} logged commands refused by the controller",
                self.refused_commands
            );
        }
        s
    }
}

/// The streaming form of [`resimulate`]: push the samples in order, then
/// [`Self::finish`].
pub struct Resimulator<'a> {
    controller: Controller,
    events: &'a [LoopEvent],
    next_event: usize,
    next_seq: u64,
    last_position: f64,
    report: ResimReport,
}

impl<'a> Resimulator<'a> {
    /// `cfg`: the run's config (the log's metadata); `events` in log order.
    pub fn new(events: &'a [LoopEvent], cfg: &Config) -> Result<Self> {
        crate::analysis::replay::check_events(events)?;
        Ok(Self {
            controller: Controller::new(cfg),
            events,
            next_event: 0,
            next_seq: 0,
            last_position: 0.0,
            report: ResimReport::default(),
        })
    }

    /// What the control loop did at the start of cycle `seq`, before the step:
    /// applied commands in order, and the safe state (`Command::Stop`) it entered
    /// after DAQ faults or at shutdown.
    fn apply_events(&mut self, seq: u64) {
        while let Some(e) = self.events.get(self.next_event) {
            if event_seq(e) > seq {
                break;
            }
            self.next_event += 1;
            match *e {
                LoopEvent::Applied { command, .. } => {
                    let applied = self.controller.apply(command);
                    self.report.refused_commands += u64::from(!applied);
                }
                LoopEvent::SafeState { .. } => {
                    self.controller.apply(Command::Stop);
                }
                _ => {}
            }
        }
    }

    /// The next sample of the log (increasing `seq`, starting at 0).
    pub fn push(&mut self, s: &Sample) -> Result<()> {
        if self.next_seq == 0 && self.report.cycles == 0 && s.seq != 0 {
            bail!(
                "the log starts at seq {}: resim needs the run from its first cycle \
                 (a rotated file continues an earlier one)",
                s.seq
            );
        }
        if s.seq < self.next_seq {
            bail!(
                "sample seq {} follows seq {}: the samples are not in cycle order",
                s.seq,
                self.next_seq - 1
            );
        }
        while self.next_seq < s.seq {
            self.apply_events(self.next_seq);
            self.controller.step(self.last_position);
            self.next_seq += 1;
            self.report.gap_cycles += 1;
        }
        self.apply_events(s.seq);
        // The position the controller saw: the loop logs exactly the f32 it passed
        // to the step, also when a DAQ fault made it reuse the last reading.
        let x = s.position as f64;
        let current = self.controller.step(x).current as f32;
        self.last_position = x;
        self.next_seq += 1;
        self.report.cycles += 1;
        if current.to_bits() != s.current.to_bits() {
            self.report.mismatches += 1;
            self.report.first_mismatch.get_or_insert(Mismatch {
                seq: s.seq,
                logged: s.current,
                resimulated: current,
            });
        }
        Ok(())
    }

    pub fn finish(self) -> ResimReport {
        self.report
    }
}

/// Re-run the controller on the recorded positions and compare the currents.
pub fn resimulate(
    samples: impl Iterator<Item = Result<Sample>>,
    events: &[LoopEvent],
    cfg: &Config,
) -> Result<ResimReport> {
    let mut r = Resimulator::new(events, cfg)?;
    for (i, sample) in samples.enumerate() {
        let sample = sample.with_context(|| format!("reading sample {}", i + 1))?;
        r.push(&sample)?;
    }
    Ok(r.finish())
}

/// What [`rerun`] produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rerun {
    pub metrics: Vec<SegmentMetrics>,
    pub samples: u64,
    /// Logged commands the other settings refused (e.g. outside their limits).
    pub dropped_commands: u64,
    /// Logged `gains` commands left out: the other settings' gains stay in force.
    pub gains_skipped: u64,
}

/// The logged command timeline (every `applied` mode, reference and stop at its
/// cycle, rescaled in time if `cfg` has another rate) run on the mock rig of `cfg`
/// for the same duration, `cycles` samples at `logged_rate_hz`; metrics as
/// [`crate::sim::run`] computes them. Logged `gains` commands are left out, so the
/// gains compared are those of `cfg`. The last cycle is the loop's shutdown, as in
/// a logged run.
pub fn rerun(
    events: &[LoopEvent],
    logged_rate_hz: f64,
    cycles: u64,
    cfg: &Config,
    settle_s: f64,
    sink: &mut dyn Sink,
) -> Result<Rerun> {
    crate::analysis::replay::check_events(events)?;
    if !(logged_rate_hz.is_finite() && logged_rate_hz > 0.0) {
        bail!("the logged rate must be positive, got {logged_rate_hz} Hz");
    }
    if !settle_s.is_finite() || settle_s < 0.0 {
        bail!("settle time must be a finite, non-negative duration, got {settle_s} s");
    }
    if cycles == 0 {
        bail!("the log holds no samples to re-run");
    }
    let rate = cfg.loop_.rate_hz;
    let scale = rate / logged_rate_hz;
    let to_seq = |seq: u64| {
        if scale == 1.0 {
            seq
        } else {
            (seq as f64 * scale).round() as u64
        }
    };
    let n = to_seq(cycles).max(1);
    let mut gains_skipped = 0;
    let commands: Vec<(u64, Command)> = events
        .iter()
        .filter_map(|e| match *e {
            LoopEvent::Applied {
                command: Command::Gains { .. },
                ..
            } => {
                gains_skipped += 1;
                None
            }
            LoopEvent::Applied { seq, command } => Some((to_seq(seq), command)),
            _ => None,
        })
        .collect();
    let mut metrics = Metrics::new(rate, settle_s);
    let mut vl = VirtualLoop::new(cfg);
    let mut next = 0;
    for seq in 0..n - 1 {
        while let Some(&(at, cmd)) = commands.get(next) {
            if at > seq {
                break;
            }
            vl.command(cmd).map_err(|e| anyhow!("cycle {seq}: {e}"))?;
            next += 1;
        }
        vl.cycle(&mut metrics, sink)?;
    }
    let dropped = vl.dropped;
    let samples = vl.finish(&mut metrics, sink)?;
    Ok(Rerun {
        metrics: metrics.finish(),
        samples,
        dropped_commands: dropped,
        gains_skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Mode, Reference};

    #[test]
    fn a_tampered_current_is_found_at_its_cycle() {
        let mut cfg = Config::default();
        cfg.control.mode = Mode::Pi;
        let r = Reference::Step { value: 1e-4 };
        let events = [LoopEvent::Applied {
            seq: 0,
            command: Command::Reference(r),
        }];
        // The log a controller would write for a position stuck at 50 µm (the f32
        // the log stores is what the controller saw).
        let x = 5e-5f32;
        let mut c = Controller::new(&cfg);
        c.apply(Command::Reference(r));
        let mut log: Vec<Sample> = (0..200u64)
            .map(|seq| {
                let o = c.step(x as f64);
                Sample {
                    seq,
                    position: x,
                    current: o.current as f32,
                    ..Default::default()
                }
            })
            .collect();
        let ok = resimulate(log.iter().copied().map(Ok), &events, &cfg).unwrap();
        assert!(ok.is_exact(), "{ok:?}");
        assert_eq!(ok.cycles, 200);
        let logged = log[120].current;
        log[120].current = f32::from_bits(logged.to_bits() ^ 1);
        let bad = resimulate(log.iter().copied().map(Ok), &events, &cfg).unwrap();
        assert_eq!(bad.mismatches, 1);
        assert_eq!(bad.first_mismatch.unwrap().seq, 120);
        assert_eq!(bad.first_mismatch.unwrap().resimulated, logged);
        // A missing command changes every cycle after it.
        let none = resimulate(log.iter().copied().map(Ok), &[], &cfg).unwrap();
        assert_eq!(none.first_mismatch.unwrap().seq, 0);
    }

    #[test]
    fn a_log_not_starting_at_cycle_zero_is_refused() {
        let cfg = Config::default();
        let s = Sample {
            seq: 10,
            ..Default::default()
        };
        let e = resimulate([Ok(s)].into_iter(), &[], &cfg).unwrap_err();
        assert!(e.to_string().contains("starts at seq 10"), "{e}");
    }
}
