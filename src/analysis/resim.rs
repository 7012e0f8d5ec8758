//! Re-simulation of a recorded run (docs/cli.md, `replay --resim`).
//!
//! [`resimulate`] runs the daemon's own [`ControlLoop`] ([`LoopHarness`]) with a
//! fresh controller built from the logged config on the [`ReplayDaq`] backend: each
//! cycle reads the logged position (or the logged fault, see [`Resimulator`]), the
//! logged commands enter the command queue before the cycle they took effect at, and
//! the loop's last cycle is its shutdown where the log has one. The commanded
//! current is compared bit for bit with the log (docs/mcap.md `current`, f32). The
//! daemon hands the controller exactly the f32 it logs as `position`, so on an
//! intact log the result is bit-identical.
//!
//! A log with hysteresis model swaps (docs/mcap.md `/msm/model`) is re-simulated with
//! each swap handed to the loop's model port before the cycle it ran from
//! ([`Resimulator::with_models`]), built as the daemon built it, so the loop swaps at
//! the same cycle boundary, after that cycle's commands.
//!
//! [`rerun`] runs the logged command timeline on the mock rig (docs/control.md §5) with other
//! settings, on the daemon's own control loop like [`crate::sim::run`].

use crate::analysis::metrics::{Metrics, SegmentMetrics};
use crate::config::Config;
use crate::control::trajectory::{
    PlayTable, Trajectory, TrajectoryBounds, TrajectoryError, TrajectoryPoints,
};
use crate::control::{flags, Command, Limits, Reference};
use crate::daq::replay::{FeedFull, Recorded, ReplayDaq, ReplayFeed};
use crate::daq::{DaqError, DaqFault};
use crate::log::schema::event_seq;
use crate::model::{ModelRecord, ModelSource};
use crate::rt::control_loop::COMMANDS_PER_CYCLE;
use crate::rt::{ControlLoop, CycleTiming, LoopHarness, LoopPorts, PortSizes};
use crate::sample::{LoopEvent, SafeReason, Sample};
use crate::sim::{SimError, Sink, VirtualLoop};
use serde::Serialize;
use std::collections::HashMap;

/// What reading a log's next sample may fail with (the reader's own error).
pub type ReadError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why a log cannot be re-simulated or re-run.
#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    #[error(
        "events are not in cycle order: an event of cycle {later} follows one of cycle {earlier}"
    )]
    EventsOutOfOrder { earlier: u64, later: u64 },
    #[error(
        "the log starts at seq {0}: resim needs the run from its first cycle \
         (a rotated file continues an earlier one)"
    )]
    StartsLate(u64),
    #[error("sample seq {seq} follows seq {after}: the samples are not in cycle order")]
    SamplesOutOfOrder { seq: u64, after: u64 },
    #[error("sample seq {seq} follows the loop's shutdown at seq {shutdown}")]
    AfterShutdown { seq: u64, shutdown: u64 },
    #[error(
        "{count} commands applied at seq {seq}: the loop applies at most {max} per cycle, \
         so this is no log of this loop"
    )]
    TooManyCommands { seq: u64, count: usize, max: usize },
    #[error("the logged backend: {0}")]
    Backend(#[from] DaqError),
    #[error(transparent)]
    Feed(#[from] FeedFull),
    #[error("reading sample {index}: {error}")]
    Read { index: usize, error: ReadError },
    #[error("the logged rate must be positive, got {0} Hz")]
    BadRate(f64),
    #[error("settle time must be a finite, non-negative duration, got {0} s")]
    BadSettle(f64),
    #[error("the log holds no samples to re-run")]
    NoSamples,
    #[error("cycle {seq}: {error}")]
    Sim { seq: u64, error: SimError },
    #[error(transparent)]
    Run(#[from] SimError),
    #[error(
        "cycle {seq} plays trajectory table {table}, which is not in this log (a rotated \
         file continues an earlier one)"
    )]
    MissingTrajectory { seq: u64, table: u64 },
    #[error("cycle {seq}: the logged trajectory table {table}: {error}")]
    BadTrajectory {
        seq: u64,
        table: u64,
        error: TrajectoryError,
    },
    #[error("the logged model of swap {change}: {error}")]
    Model {
        change: u64,
        error: crate::model::ModelError,
    },
    #[error(
        "model swap {change} ran from cycle {seq}, before this log's samples: resim needs \
         the run from its first cycle"
    )]
    ModelBefore { seq: u64, change: u64 },
    #[error(
        "cycle {0}: two logged model swaps in one cycle overfill the loop's model or weights port"
    )]
    ModelPortFull(u64),
}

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
    /// Cycles missing from the log (seq gaps): run on the last position, not
    /// compared. After a gap the controller's state is no longer the logged one.
    pub gap_cycles: u64,
    /// Logged `applied` commands the fresh loop dropped: the log and the controller
    /// disagree (another version or config).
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

/// The events in cycle order, as the loop emits them.
fn check_order(events: &[LoopEvent]) -> Result<(), ResimError> {
    match events
        .windows(2)
        .find(|w| event_seq(&w[1]) < event_seq(&w[0]))
    {
        Some(w) => Err(ResimError::EventsOutOfOrder {
            earlier: event_seq(&w[0]),
            later: event_seq(&w[1]),
        }),
        None => Ok(()),
    }
}

/// What the log says about one cycle, from its events.
#[derive(Default)]
struct CycleEvents {
    commands: usize,
    /// A run of read faults starts here (`daq_fault`).
    fault_starts: bool,
    /// The read succeeded after a run of faults (`daq_recovered`).
    recovered: bool,
    /// The loop entered its safe state for frame loss (that read was a frame loss).
    frame_loss: bool,
    /// The loop's last cycle (`safe_state` with reason `shutdown`).
    shutdown: bool,
}

/// The streaming form of [`resimulate`]: push the samples in order, then
/// [`Self::finish`].
///
/// Which cycles were read faults comes from the events, as the loop logged them: a
/// run of faults starts at a `daq_fault` event and ends at the next `daq_recovered`
/// (docs/mcap.md); the fault is a frame loss where the loop entered its safe state
/// for one, else a timeout (the safe-state rule counts both alike). A cycle flagged
/// `daq_fault` outside such a run was a failed write. The safe state after faults is
/// then the loop's own doing, by the logged backend's rule.
pub struct Resimulator<'a> {
    control: ControlLoop,
    ports: LoopPorts,
    feed: ReplayFeed,
    events: &'a [LoopEvent],
    next_event: usize,
    next_seq: u64,
    last_position: f64,
    in_fault_run: bool,
    shutdown_at: Option<u64>,
    report: ResimReport,
    /// The log's trajectory tables by number (docs/mcap.md, `trajectory`).
    tables: HashMap<u64, TrajectoryPoints>,
    cfg: Config,
    /// The logged model swaps (change > 0) by the cycle they ran from, and the next one.
    models: Vec<ModelRecord>,
    next_model: usize,
}

impl<'a> Resimulator<'a> {
    /// The log's trajectory tables ([`crate::log::schema::parse_trajectory`]): a
    /// logged `trajectory` reference is played on its table, sent to the loop before
    /// the command as the daemon sent it.
    pub fn with_trajectories(mut self, tables: &[(u64, TrajectoryPoints)]) -> Self {
        self.tables.extend(tables.iter().cloned());
        self
    }

    /// Rebuild table `table` as the daemon did (the same points, the same
    /// resampling) and send it to the loop.
    fn send_table(&mut self, seq: u64, table: u64, repeat: f64) -> Result<(), ResimError> {
        let points = self
            .tables
            .get(&table)
            .ok_or(ResimError::MissingTrajectory { seq, table })?;
        let bounds = TrajectoryBounds::for_rig(
            points.unit,
            &Limits::from_config(&self.cfg),
            self.cfg.control.slew_a_per_s,
            self.cfg.learn.max_period_s,
        );
        let trajectory = Trajectory::new(points, &bounds, repeat > 1.0)
            .map_err(|error| ResimError::BadTrajectory { seq, table, error })?;
        // The loop has taken the previous one by now: the ring has room.
        let _ = self.ports.trajectories.send(Box::new(Some(PlayTable {
            id: table,
            trajectory,
        })));
        Ok(())
    }

    /// The logged `/msm/model` messages: each swap (the start's model, change 0, is the
    /// config's) is handed to the loop before the cycle it ran from.
    pub fn with_models(mut self, models: &[ModelRecord]) -> Result<Self, ResimError> {
        let mut swaps: Vec<ModelRecord> = models.iter().filter(|r| r.change > 0).cloned().collect();
        swaps.sort_by_key(|r| (r.seq, r.change));
        swaps.dedup_by_key(|r| r.change);
        for r in &swaps {
            r.model.validate().map_err(|error| ResimError::Model {
                change: r.change,
                error,
            })?;
        }
        self.models = swaps;
        self.next_model = 0;
        Ok(self)
    }

    /// The logged swaps that ran from cycle `seq` on, queued for the loop.
    fn send_models(&mut self, seq: u64) -> Result<(), ResimError> {
        while let Some(r) = self.models.get(self.next_model) {
            if r.seq > seq {
                break;
            }
            self.next_model += 1;
            if r.seq < seq {
                // Before the samples of this file: not a run from its first cycle.
                return Err(ResimError::ModelBefore {
                    seq: r.seq,
                    change: r.change,
                });
            }
            if r.source == ModelSource::Adapt {
                // An adapted weight set (or an `adapt reset`): the daemon handed it to the
                // loop through the weights port, which swaps only γ
                // (`Feedforward::set_weights`, docs/control.md §9), not through the model
                // port's bumpless model swap; so does the re-simulation.
                self.ports
                    .weights
                    .send_as(&r.model.gamma, r.change)
                    .map_err(|_| ResimError::ModelPortFull(seq))?;
                continue;
            }
            self.ports
                .model
                .send(&self.cfg, &r.model, r.source)
                .map_err(|_| ResimError::ModelPortFull(seq))?;
        }
        Ok(())
    }

    /// `cfg`: the run's config (the log's metadata); `events` in log order.
    pub fn new(events: &'a [LoopEvent], cfg: &Config) -> Result<Self, ResimError> {
        check_order(events)?;
        let (daq, feed) = ReplayDaq::new(cfg)?;
        let LoopHarness { control, ports } =
            LoopHarness::new(cfg, Box::new(daq), PortSizes::OFFLINE);
        let mut control = control.with_virtual_time(0);
        control.begin();
        Ok(Self {
            control,
            ports,
            feed,
            events,
            next_event: 0,
            next_seq: 0,
            last_position: 0.0,
            in_fault_run: false,
            shutdown_at: None,
            report: ResimReport::default(),
            tables: HashMap::new(),
            cfg: cfg.clone(),
            models: Vec::new(),
            next_model: 0,
        })
    }

    /// The events of cycle `seq`: its applied commands queued for the loop, the rest
    /// summed up.
    fn take_events(&mut self, seq: u64) -> Result<CycleEvents, ResimError> {
        let mut c = CycleEvents::default();
        while let Some(e) = self.events.get(self.next_event) {
            if event_seq(e) > seq {
                break;
            }
            self.next_event += 1;
            match *e {
                LoopEvent::Applied { command, .. } => {
                    c.commands += 1;
                    if c.commands > COMMANDS_PER_CYCLE {
                        let count = self.events[self.next_event..]
                            .iter()
                            .take_while(|e| event_seq(e) == seq)
                            .filter(|e| matches!(e, LoopEvent::Applied { .. }))
                            .count()
                            + c.commands;
                        return Err(ResimError::TooManyCommands {
                            seq,
                            count,
                            max: COMMANDS_PER_CYCLE,
                        });
                    }
                    if let Command::Reference(Reference::Trajectory { table, repeat, .. }) = command
                    {
                        self.send_table(seq, table as u64, repeat)?;
                    }
                    // Room for a cycle's commands: the queue is empty between cycles.
                    let _ = self.ports.commands.push(command);
                }
                LoopEvent::DaqFault { .. } => c.fault_starts = true,
                LoopEvent::DaqRecovered { .. } => c.recovered = true,
                LoopEvent::SafeState { reason, .. } => match reason {
                    SafeReason::FrameLoss => c.frame_loss = true,
                    SafeReason::Shutdown => c.shutdown = true,
                    SafeReason::Stop | SafeReason::DaqFaults(_) => {}
                },
                _ => {}
            }
        }
        Ok(c)
    }

    /// One cycle of the loop on `logged` (`None`: missing from the log, run on the
    /// last position and not compared).
    fn run_cycle(&mut self, seq: u64, logged: Option<&Sample>) -> Result<(), ResimError> {
        let ev = self.take_events(seq)?;
        if ev.recovered {
            self.in_fault_run = false;
        }
        if ev.fault_starts {
            self.in_fault_run = true;
        }
        let recorded = match logged {
            None => Recorded {
                read: Ok(self.last_position),
                write_fault: false,
            },
            Some(_) if self.in_fault_run => Recorded {
                read: Err(if ev.frame_loss {
                    DaqFault::FrameLoss
                } else {
                    DaqFault::Timeout
                }),
                write_fault: false,
            },
            Some(s) => Recorded {
                read: Ok(s.position as f64),
                write_fault: s.flags & flags::DAQ_FAULT != 0,
            },
        };
        if let Some(s) = logged {
            // The position the controller saw: the loop logs exactly the f32 it
            // passed to the step, also when a fault made it reuse the last reading.
            self.last_position = s.position as f64;
        }
        self.feed.push(recorded)?;
        self.send_models(seq)?;
        if ev.shutdown {
            self.control.shutdown();
            self.shutdown_at = Some(seq);
        } else {
            self.control.cycle(CycleTiming::default(), 0);
        }
        while let Ok(e) = self.ports.events.pop() {
            if let LoopEvent::Dropped { .. } = e {
                self.report.refused_commands += 1;
            }
        }
        let Ok(out) = self.ports.samples.pop() else {
            unreachable!("every cycle of the loop pushes its sample onto an empty queue")
        };
        self.next_seq = seq + 1;
        match logged {
            None => self.report.gap_cycles += 1,
            Some(s) => {
                self.report.cycles += 1;
                if out.current.to_bits() != s.current.to_bits() {
                    self.report.mismatches += 1;
                    self.report.first_mismatch.get_or_insert(Mismatch {
                        seq: s.seq,
                        logged: s.current,
                        resimulated: out.current,
                    });
                }
            }
        }
        Ok(())
    }

    /// The next sample of the log (increasing `seq`, starting at 0).
    pub fn push(&mut self, s: &Sample) -> Result<(), ResimError> {
        if self.next_seq == 0 && s.seq != 0 {
            return Err(ResimError::StartsLate(s.seq));
        }
        if s.seq < self.next_seq {
            return Err(ResimError::SamplesOutOfOrder {
                seq: s.seq,
                after: self.next_seq - 1,
            });
        }
        if let Some(shutdown) = self.shutdown_at {
            return Err(ResimError::AfterShutdown {
                seq: s.seq,
                shutdown,
            });
        }
        while self.next_seq < s.seq {
            self.run_cycle(self.next_seq, None)?;
        }
        self.run_cycle(s.seq, Some(s))
    }

    pub fn finish(self) -> ResimReport {
        self.report
    }
}

/// Re-run the controller on the recorded positions and compare the currents.
pub fn resimulate(
    samples: impl Iterator<Item = Result<Sample, ReadError>>,
    events: &[LoopEvent],
    cfg: &Config,
) -> Result<ResimReport, ResimError> {
    resimulate_with_models(samples, events, &[], cfg)
}

/// [`resimulate`] of a log with hysteresis model swaps (its `/msm/model` messages).
pub fn resimulate_with_models(
    samples: impl Iterator<Item = Result<Sample, ReadError>>,
    events: &[LoopEvent],
    models: &[ModelRecord],
    cfg: &Config,
) -> Result<ResimReport, ResimError> {
    let mut r = Resimulator::new(events, cfg)?.with_models(models)?;
    for (i, sample) in samples.enumerate() {
        let sample = sample.map_err(|error| ResimError::Read {
            index: i + 1,
            error,
        })?;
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
) -> Result<Rerun, ResimError> {
    rerun_played(events, &[], logged_rate_hz, cycles, cfg, settle_s, sink)
}

/// [`rerun`] with the log's trajectory tables: a played trajectory is played again,
/// its table rebuilt under `cfg`'s limits (one they refuse is a dropped command).
pub fn rerun_played(
    events: &[LoopEvent],
    trajectories: &[(u64, TrajectoryPoints)],
    logged_rate_hz: f64,
    cycles: u64,
    cfg: &Config,
    settle_s: f64,
    sink: &mut dyn Sink,
) -> Result<Rerun, ResimError> {
    check_order(events)?;
    if !(logged_rate_hz.is_finite() && logged_rate_hz > 0.0) {
        return Err(ResimError::BadRate(logged_rate_hz));
    }
    if !settle_s.is_finite() || settle_s < 0.0 {
        return Err(ResimError::BadSettle(settle_s));
    }
    if cycles == 0 {
        return Err(ResimError::NoSamples);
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
    let mut refused = 0;
    for seq in 0..n - 1 {
        while let Some(&(at, cmd)) = commands.get(next) {
            if at > seq {
                break;
            }
            next += 1;
            if let Command::Reference(Reference::Trajectory { table, repeat, .. }) = cmd {
                let Some((_, points)) = trajectories.iter().find(|(id, _)| *id as f64 == table)
                else {
                    return Err(ResimError::MissingTrajectory {
                        seq,
                        table: table as u64,
                    });
                };
                let bounds = TrajectoryBounds::for_rig(
                    points.unit,
                    &Limits::from_config(cfg),
                    cfg.control.slew_a_per_s,
                    cfg.learn.max_period_s,
                );
                match Trajectory::new(points, &bounds, repeat > 1.0) {
                    Ok(trajectory) => vl
                        .trajectory(PlayTable {
                            id: table as u64,
                            trajectory,
                        })
                        .map_err(|error| ResimError::Sim { seq, error })?,
                    // Outside the other settings' limits: refused, as the daemon would.
                    Err(_) => {
                        refused += 1;
                        continue;
                    }
                }
            }
            vl.command(cmd)
                .map_err(|error| ResimError::Sim { seq, error })?;
        }
        vl.cycle(&mut metrics, sink)?;
    }
    let dropped = vl.dropped + refused;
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
    use crate::control::{Controller, Mode, Reference};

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

    /// Reads a script (a serial backend's faults: timeouts, frame losses, failed
    /// writes), then a fixed position.
    struct Scripted {
        script: Vec<(Result<f64, DaqFault>, bool)>,
        k: usize,
        safe_after: u32,
        write_fault: bool,
    }

    impl crate::daq::Daq for Scripted {
        fn name(&self) -> &'static str {
            "serial"
        }
        fn clocking(&self) -> crate::daq::Clocking {
            crate::daq::Clocking::Device
        }
        fn safe_after_faults(&self) -> u32 {
            self.safe_after
        }
        fn start(&mut self) -> Result<(), DaqError> {
            Ok(())
        }
        fn read(&mut self) -> Result<f64, DaqFault> {
            let (r, w) = self
                .script
                .get(self.k)
                .copied()
                .unwrap_or((Ok(2e-4), false));
            self.k += 1;
            self.write_fault = w;
            r
        }
        fn write(&mut self, _: f64) -> Result<(), DaqFault> {
            if self.write_fault {
                Err(DaqFault::Io(5))
            } else {
                Ok(())
            }
        }
        fn safe(&mut self) {}
        fn stop(&mut self) {}
        fn counters(&self) -> crate::daq::DaqCounters {
            Default::default()
        }
    }

    #[test]
    fn a_serial_run_with_timeouts_frame_losses_and_failed_writes_is_bit_identical() {
        let mut cfg = Config::default();
        cfg.daq.backend = crate::config::Backend::Serial;
        let n = cfg.daq.serial.safe_after_timeouts as usize;
        let x = |k: usize| 2e-4 + 1e-4 * (k as f64 * 0.01).sin();
        let mut script: Vec<_> = (0..600).map(|k| (Ok(x(k)), false)).collect();
        // Fewer timeouts than the rule counts, ridden through; a failed write; a
        // frame loss (safe at once); a run of timeouts long enough for the rule,
        // with a mode command in it (undone by the next faulted cycle).
        for step in &mut script[100..100 + n - 1] {
            step.0 = Err(DaqFault::Timeout);
        }
        script[120].1 = true;
        script[150].0 = Err(DaqFault::FrameLoss);
        for step in &mut script[300..300 + 3 * n] {
            step.0 = Err(DaqFault::Timeout);
        }
        let daq = Scripted {
            script,
            k: 0,
            safe_after: cfg.daq.serial.safe_after_timeouts,
            write_fault: false,
        };
        let LoopHarness { control, mut ports } =
            LoopHarness::new(&cfg, Box::new(daq), PortSizes::OFFLINE);
        let mut lp = control.with_virtual_time(0);
        lp.begin();
        let sine = Command::Reference(Reference::Sine {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 2.0,
            cycles: None,
        });
        let timeline = [
            (0, Command::Mode(Mode::TwoDof)),
            (0, sine),
            (200, Command::Mode(Mode::TwoDof)),
            (200, sine),
            (300 + n as u64 + 1, Command::Mode(Mode::Pi)),
            (500, Command::Mode(Mode::Pi)),
            (500, Command::Reference(Reference::Step { value: 1e-4 })),
        ];
        let (mut samples, mut events) = (Vec::new(), Vec::new());
        for seq in 0..599u64 {
            for (_, c) in timeline.iter().filter(|(at, _)| *at == seq) {
                ports.commands.push(*c).unwrap();
            }
            lp.cycle(CycleTiming::default(), 0);
            while let Ok(e) = ports.events.pop() {
                events.push(e);
            }
            while let Ok(s) = ports.samples.pop() {
                samples.push(s);
            }
        }
        lp.shutdown();
        events.extend(std::iter::from_fn(|| ports.events.pop().ok()));
        samples.extend(std::iter::from_fn(|| ports.samples.pop().ok()));
        let reasons: Vec<SafeReason> = events
            .iter()
            .filter_map(|e| match *e {
                LoopEvent::SafeState { reason, .. } => Some(reason),
                _ => None,
            })
            .collect();
        assert_eq!(
            reasons,
            [
                SafeReason::FrameLoss,
                SafeReason::DaqFaults(n as u32),
                SafeReason::DaqFaults(n as u32 + 2),
                SafeReason::Shutdown
            ],
            "{events:?}"
        );
        assert!(samples[120].flags & flags::DAQ_FAULT != 0);
        let r = resimulate(samples.iter().copied().map(Ok), &events, &cfg).unwrap();
        assert!(r.is_exact(), "{}", r.text());
        assert_eq!(r.cycles, 600);
        // Replayed as a mock log (its rule: 20 faults), the run of timeouts no
        // longer reaches the safe state where the serial one did.
        let mock = Config::default();
        let r = resimulate(samples.iter().copied().map(Ok), &events, &mock).unwrap();
        assert_eq!(
            r.first_mismatch.map(|m| m.seq),
            Some(300 + n as u64 - 1),
            "{}",
            r.text()
        );
    }

    /// A played trajectory (docs/control.md §7) re-simulates bit for bit on the table
    /// the log holds; without it, the resimulation says which table is missing.
    #[test]
    fn a_played_trajectory_is_bit_identical_on_its_logged_table() {
        use crate::control::trajectory::TrajectoryUnit;
        use crate::daq::mock::MockDaq;
        use crate::sim::NullSink;
        let cfg = Config::default();
        let LoopHarness {
            control: lp,
            mut ports,
        } = LoopHarness::new(&cfg, Box::new(MockDaq::new(&cfg)), PortSizes::OFFLINE);
        let mut lp = lp.with_virtual_time(0);
        lp.begin();
        // 0.25025 s: not a whole number of cycles.
        let points = TrajectoryPoints {
            unit: TrajectoryUnit::Position,
            points: vec![(0.0, 1e-4), (0.1, 2.5e-4), (0.2, 1.5e-4), (0.25025, 1e-4)],
            lines: vec![1, 2, 3, 4],
        };
        let bounds = TrajectoryBounds::for_rig(
            points.unit,
            &Limits::from_config(&cfg),
            cfg.control.slew_a_per_s,
            cfg.learn.max_period_s,
        );
        let table = PlayTable {
            id: 4,
            trajectory: Trajectory::new(&points, &bounds, true).unwrap(),
        };
        let play = Command::Reference(Reference::Trajectory {
            table: 4.0,
            duration: 0.25025,
            repeat: 3.0,
        });
        let (mut samples, mut events) = (Vec::new(), Vec::new());
        let mut table = Some(table);
        for seq in 0..2500u64 {
            if seq == 100 {
                ports.commands.push(Command::Mode(Mode::TwoDof)).unwrap();
            }
            if seq == 500 {
                ports
                    .trajectories
                    .send(Box::new(Some(table.take().unwrap())))
                    .unwrap();
                ports.commands.push(play).unwrap();
            }
            lp.cycle(CycleTiming::default(), 0);
            events.extend(std::iter::from_fn(|| ports.events.pop().ok()));
            samples.extend(std::iter::from_fn(|| ports.samples.pop().ok()));
        }
        lp.shutdown();
        events.extend(std::iter::from_fn(|| ports.events.pop().ok()));
        samples.extend(std::iter::from_fn(|| ports.samples.pop().ok()));
        assert!(events
            .iter()
            .any(|e| matches!(e, LoopEvent::Applied { command, .. } if *command == play)));
        // The trajectory ran: three passes of its values, then its end.
        let r = |seq: usize| samples[seq].reference as f64;
        assert!((r(500 + 200) - 2.5e-4).abs() < 1e-9, "{}", r(700));
        assert!((r(500 + 200 + 501) - 2.5e-4).abs() < 1e-6, "{}", r(1201));
        assert!(samples[2400].reference == 1e-4_f32);
        let logged = [(4u64, points.clone())];
        let run = |tables: &[(u64, TrajectoryPoints)]| {
            let mut rs = Resimulator::new(&events, &cfg)
                .unwrap()
                .with_trajectories(tables);
            for s in &samples {
                rs.push(s)?;
            }
            Ok::<_, ResimError>(rs.finish())
        };
        let report = run(&logged).unwrap();
        assert!(report.is_exact(), "{}", report.text());
        assert_eq!(report.refused_commands, 0);
        match run(&[]) {
            Err(ResimError::MissingTrajectory { seq: 500, table: 4 }) => {}
            other => panic!("{other:?}"),
        }
        // Another table under that number is found out.
        let mut other = points.clone();
        other.points[1].1 = 2.4e-4;
        let report = run(&[(4, other)]).unwrap();
        assert!(!report.is_exact());
        // `replay --config OTHER` plays it again; settings whose limits the table
        // breaks refuse it.
        let n = samples.len() as u64;
        let rate = cfg.loop_.rate_hz;
        let again = rerun_played(&events, &logged, rate, n, &cfg, 0.5, &mut NullSink).unwrap();
        assert_eq!((again.samples, again.dropped_commands), (n, 0));
        let mut tight = cfg.clone();
        tight.control.position_max = 2e-4;
        let r = rerun_played(&events, &logged, rate, n, &tight, 0.5, &mut NullSink).unwrap();
        assert_eq!(r.dropped_commands, 1);
        assert!(matches!(
            rerun(&events, rate, n, &cfg, 0.5, &mut NullSink),
            Err(ResimError::MissingTrajectory { table: 4, .. })
        ));
    }
}
