//! The control thread: each cycle reads the DAQ, runs [`Controller::step`], writes
//! the DAQ and pushes the sample onto a wait-free queue. It never allocates, locks,
//! logs or waits on anything but the period (host-clocked) or the device's sample
//! (device-clocked). Overruns keep the absolute schedule: missed periods are
//! counted, not replayed.

use super::clock::{monotonic_ns, sleep_until, wall_ns};
use super::harness::LoopEnds;
use super::setup::{self, SetupError, SetupReport};
use super::shared::LoopShared;
use crate::control::{
    flags, Command, Controller, LearnReason, LearnState, LearnStatus, Mode, Reference,
};
use crate::daq::{Clocking, Daq, DaqError, DaqFault};
use crate::sample::{LoopEvent, SafeReason, Sample};
use std::sync::atomic::{AtomicBool, Ordering::*};
use std::sync::Arc;

/// Commands applied per cycle at most (the rest wait for the next cycle).
pub const COMMANDS_PER_CYCLE: usize = 8;

/// Overrun events are reported at most this often, cycles = rate_hz (once a second).
const OVERRUN_REPORT_SECONDS: u64 = 1;

/// Everything the control thread owns, allocated before the first cycle. Built
/// with its ports by [`super::LoopHarness`].
pub struct ControlLoop {
    pub controller: Controller,
    pub daq: Box<dyn Daq>,
    ends: LoopEnds,
    period_ns: u64,
    rate_hz: f64,
    safe_after: u32,
    consecutive_faults: u32,
    last_position: f64,
    safe_state: bool,
    overruns_unreported: u64,
    missed_unreported: u64,
    last_overrun_report: u64,
    /// Readings refused as not finite (published with the backend's counters).
    non_finite: u64,
    /// (seq, monotonic ns) at the start of the current rate-measuring window.
    rate_window: (u64, u64),
    /// Simulation: log times are `epoch + seq·Ts` and cycle times 0, so the samples
    /// depend on nothing but the config, the seed and the commands.
    virtual_epoch_ns: Option<u64>,
    /// The learner's status last published (docs/control.md §8): stored again only
    /// when it changes, and a switch-off by the divergence monitor is an event.
    learn_last: LearnStatus,
}

/// Real-time settings of the thread (from `[loop]`).
#[derive(Debug, Clone, Copy)]
pub struct RtSettings {
    pub priority: i32,
    pub cpu: Option<usize>,
    pub require_realtime: bool,
    pub mlocked: bool,
    pub dma_latency_held: bool,
}

/// What a cycle's timing was, ns.
#[derive(Debug, Clone, Copy, Default)]
pub struct CycleTiming {
    pub wake_latency_ns: u64,
    pub cycle_ns: u64,
    pub overrun: bool,
}

impl ControlLoop {
    pub(super) fn new(
        controller: Controller,
        daq: Box<dyn Daq>,
        ends: LoopEnds,
        rate_hz: f64,
    ) -> Self {
        let safe_after = daq.safe_after_faults().max(1);
        ends.shared
            .device_clocked
            .store(daq.clocking() == Clocking::Device, Relaxed);
        let learn_last = controller.learning();
        ends.shared.learn.store(&learn_last);
        Self {
            controller,
            daq,
            ends,
            period_ns: (1e9 / rate_hz).round() as u64,
            rate_hz,
            safe_after,
            consecutive_faults: 0,
            last_position: 0.0,
            safe_state: false,
            overruns_unreported: 0,
            missed_unreported: 0,
            last_overrun_report: 0,
            non_finite: 0,
            rate_window: (0, 0),
            virtual_epoch_ns: None,
            learn_last,
        }
    }

    /// Run on virtual time (the simulator): see the field's doc.
    pub fn with_virtual_time(mut self, epoch_ns: u64) -> Self {
        self.virtual_epoch_ns = Some(epoch_ns);
        self
    }

    /// What the loop publishes (the same [`LoopShared`] its ports hold).
    pub fn shared(&self) -> &Arc<LoopShared> {
        &self.ends.shared
    }

    fn event(&mut self, e: LoopEvent) {
        // A full event queue loses the event, never blocks the loop.
        let _ = self.ends.events.push(e);
    }

    /// Commands waiting in the queue, applied at this cycle boundary.
    fn apply_commands(&mut self) {
        for _ in 0..COMMANDS_PER_CYCLE {
            let Ok(cmd) = self.ends.commands.pop() else {
                break;
            };
            let seq = self.controller.seq();
            if let Command::Reference(Reference::Trajectory { .. }) = cmd {
                // Its table was sent just before it: swap it in now, at the cycle the
                // command takes effect (docs/control.md §7); the one it replaces goes
                // back to the sender. A trajectory still running on the old table
                // (this command refused) holds: its table number no longer matches.
                self.ends
                    .trajectories
                    .take(self.controller.trajectory_slot());
            }
            if self.controller.apply(cmd) {
                if let Command::Mode(m) = cmd {
                    if m != Mode::Off {
                        self.safe_state = false;
                    }
                }
                if let Command::Stop = cmd {
                    self.event(LoopEvent::SafeState {
                        seq,
                        reason: SafeReason::Stop,
                    });
                }
                self.event(LoopEvent::Applied { seq, command: cmd });
            } else {
                self.event(LoopEvent::Dropped { seq, command: cmd });
            }
        }
    }

    /// A new hysteresis model, if one was sent: swapped in at this cycle boundary
    /// (after the commands), the replaced feedforward handed back in the spare box.
    fn swap_model(&mut self) {
        let ends = &mut self.ends;
        if !ends.model.take(&mut ends.model_slot) {
            return;
        }
        let seq = self.controller.seq();
        let slot = &mut *ends.model_slot;
        self.controller.swap_feedforward(&mut slot.ff);
        ends.model_in_force.publish(slot.change, seq);
        let (change, source) = (slot.change, slot.source);
        let operators = self.controller.feedforward().model().len() as u32;
        self.event(LoopEvent::Model {
            seq,
            change,
            source,
            operators,
        });
    }

    /// One cycle after the wake-up: commands, a model swap, read, step, write, publish.
    #[inline]
    pub fn cycle(&mut self, timing: CycleTiming, wake_ns: u64) -> Sample {
        self.apply_commands();
        self.swap_model();
        let seq = self.controller.seq();
        // An adapted weight set, between two cycles (docs/control.md §9): a swap of boxes,
        // the limits below stay in force whatever the weights.
        let controller = &mut self.controller;
        let picked = self
            .ends
            .weights
            .pick_up(seq, |gamma| controller.set_checked_model_weights(gamma));
        if let Some(change) = picked.filter(|&c| c > 0) {
            // Registered in the model book: the model in force is that swap now.
            self.ends.model_in_force.publish(change, seq);
            let operators = self.controller.feedforward().model().len() as u32;
            self.event(LoopEvent::Model {
                seq,
                change,
                source: crate::model::ModelSource::Adapt,
                operators,
            });
        }
        let mut f = 0u8;
        // A reading that is not a finite number never reaches the filter and the PI:
        // it is a DAQ fault like any other.
        let reading = self.daq.read().and_then(|x| {
            if x.is_finite() {
                Ok(x)
            } else {
                self.non_finite += 1;
                Err(DaqFault::NonFinite)
            }
        });
        let position_true = self.daq.true_position().map_or(f32::NAN, |x| x as f32);
        match reading {
            Ok(x) => {
                if self.consecutive_faults > 0 {
                    let faults = self.consecutive_faults;
                    self.event(LoopEvent::DaqRecovered { seq, faults });
                }
                self.consecutive_faults = 0;
                // The controller sees what the log stores, so a replay is bit-exact.
                self.last_position = x as f32 as f64;
            }
            Err(fault) => {
                self.consecutive_faults += 1;
                f |= flags::DAQ_FAULT;
                // Stepped on the last good reading: nothing to learn from it.
                self.controller.note_daq_fault();
                if self.consecutive_faults == 1 {
                    self.event(LoopEvent::DaqFault {
                        seq,
                        consecutive: 1,
                    });
                }
                // `>=`: a mode command during a run of faults is undone the
                // next faulted cycle, not left running on a stale position.
                let reason = if fault == DaqFault::FrameLoss {
                    Some(SafeReason::FrameLoss)
                } else if self.consecutive_faults >= self.safe_after {
                    Some(SafeReason::DaqFaults(self.consecutive_faults))
                } else {
                    None
                };
                if let (Some(reason), false) = (reason, self.safe_state) {
                    self.controller.apply(Command::Stop);
                    self.safe_state = true;
                    self.event(LoopEvent::SafeState { seq, reason });
                }
            }
        }
        let out = self.controller.step(self.last_position);
        if self.daq.write(out.current).is_err() {
            f |= flags::DAQ_FAULT;
        }
        if out.saturated {
            f |= flags::SATURATED;
        }
        if timing.overrun {
            f |= flags::OVERRUN;
        }
        if self.safe_state {
            f |= flags::SAFE_STATE;
        }
        let (cycle_ns, log_time_ns) = match self.virtual_epoch_ns {
            Some(epoch) => (0, epoch + seq * self.period_ns),
            None => (
                monotonic_ns().saturating_sub(wake_ns).max(timing.cycle_ns),
                wall_ns(),
            ),
        };
        let sample = Sample {
            flags: f,
            wake_latency_us: timing.wake_latency_ns as f32 / 1e3,
            cycle_time_us: cycle_ns as f32 / 1e3,
            position_true,
            log_time_ns,
            ..Sample::of_output(seq, self.rate_hz, self.controller.mode(), &out)
        };
        self.publish(&sample, timing.wake_latency_ns, cycle_ns);
        self.publish_learning(seq);
        if self.virtual_epoch_ns.is_none() {
            self.measure_rate(seq, wake_ns);
        }
        sample
    }

    /// Publish the cycles per second over each whole second of cycles.
    #[inline]
    fn measure_rate(&mut self, seq: u64, now_ns: u64) {
        let (seq0, t0) = self.rate_window;
        if t0 == 0 {
            self.rate_window = (seq, now_ns);
            return;
        }
        let dt = now_ns.saturating_sub(t0);
        if dt >= 1_000_000_000 {
            let hz = (seq - seq0) as f64 * 1e9 / dt as f64;
            self.ends.shared.set_measured_rate_hz(hz);
            self.rate_window = (seq, now_ns);
        }
    }

    fn publish(&mut self, s: &Sample, wake_latency_ns: u64, cycle_ns: u64) {
        if self.ends.samples.push(*s).is_err() {
            self.ends.shared.samples_lost.fetch_add(1, Relaxed);
            let lost = self.ends.shared.samples_lost.load(Relaxed);
            if lost.is_power_of_two() {
                self.event(LoopEvent::SamplesLost {
                    seq: s.seq,
                    samples: lost,
                });
            }
        }
        let sh = &self.ends.shared;
        sh.last.store(s);
        sh.mode.store(s.mode as u8, Relaxed);
        sh.safe_state.store(self.safe_state, Relaxed);
        sh.daq_consecutive_faults
            .store(self.consecutive_faults, Relaxed);
        sh.wake_latency.record(wake_latency_ns);
        sh.cycle_time.record(cycle_ns);
        let mut counters = self.daq.counters();
        counters.non_finite = self.non_finite;
        counters.faults += self.non_finite;
        sh.daq.store(&counters);
        sh.reference.store(self.controller.reference());
        sh.cycles.store(s.seq + 1, Release);
    }

    /// Publish the learner's status when it changed; the divergence monitor's
    /// switch-off is an event, with its finding (docs/control.md §8.4).
    #[inline]
    fn publish_learning(&mut self, seq: u64) {
        let now = self.controller.learning();
        if now == self.learn_last {
            return;
        }
        if let (LearnState::Off, Some(LearnReason::Diverged { from, to, periods })) =
            (now.state, now.reason)
        {
            if self.learn_last.state != LearnState::Off {
                self.event(LoopEvent::LearningOff {
                    seq,
                    from,
                    to,
                    periods,
                });
            }
        }
        self.ends.shared.learn.store(&now);
        self.learn_last = now;
    }

    /// Count an overrun and report it, rate-limited.
    fn overrun(&mut self, missed: u64, seq: u64) {
        self.ends.shared.overruns.fetch_add(1, Relaxed);
        self.ends.shared.missed_periods.fetch_add(missed, Relaxed);
        self.overruns_unreported += 1;
        self.missed_unreported += missed;
        let every = (self.rate_hz as u64 * OVERRUN_REPORT_SECONDS).max(1);
        if seq >= self.last_overrun_report + every || self.last_overrun_report == 0 {
            let (overruns, missed_periods) = (self.overruns_unreported, self.missed_unreported);
            self.event(LoopEvent::Overruns {
                seq,
                overruns,
                missed_periods,
            });
            self.overruns_unreported = 0;
            self.missed_unreported = 0;
            self.last_overrun_report = seq.max(1);
        }
    }

    /// The loop until `stop` is set; then one last cycle in mode off (0 A), the DAQ
    /// to its safe state and stopped.
    pub fn run(&mut self, stop: &AtomicBool) {
        self.begin();
        let host = self.daq.clocking() == Clocking::Host;
        let period = self.period_ns;
        let mut next = monotonic_ns() + period;
        let mut late = false;
        while !stop.load(Relaxed) {
            let timing;
            let wake;
            if host {
                sleep_until(next);
                wake = monotonic_ns();
                timing = CycleTiming {
                    wake_latency_ns: wake.saturating_sub(next),
                    cycle_ns: 0,
                    overrun: late,
                };
            } else {
                wake = monotonic_ns();
                timing = CycleTiming {
                    wake_latency_ns: 0,
                    cycle_ns: 0,
                    overrun: false,
                };
            }
            let s = self.cycle(timing, wake);
            if host {
                next += period;
                let now = monotonic_ns();
                late = now > next;
                if late {
                    // Skip the wake-ups already past; keep the absolute grid.
                    let missed = (now - next) / period + 1;
                    next += missed * period;
                    self.overrun(missed, s.seq);
                }
            }
        }
        self.shutdown();
    }

    /// Mark the loop running and log its start (called by [`Self::run`]).
    pub fn begin(&mut self) {
        self.ends.shared.running.store(true, Release);
        self.event(LoopEvent::Started {
            seq: self.controller.seq(),
        });
    }

    /// Mode off, one last cycle commanding 0 A (logged), the DAQ safe and stopped.
    pub fn shutdown(&mut self) {
        let seq = self.controller.seq();
        self.controller.apply(Command::Stop);
        self.event(LoopEvent::SafeState {
            seq,
            reason: SafeReason::Shutdown,
        });
        let wake = monotonic_ns();
        let last = self.cycle(CycleTiming::default(), wake);
        self.daq.safe();
        self.daq.stop();
        self.event(LoopEvent::Stopped { seq: last.seq });
        self.ends.shared.running.store(false, Release);
    }
}

/// Why the control thread did not start (it left the output alone: the DAQ was not
/// started, or its own start failed).
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    #[error("loop.require_realtime is set and the real-time setup failed: {}", problems(.0))]
    Realtime(Vec<SetupError>),
    #[error("DAQ {backend} failed to start: {error}")]
    Daq {
        backend: &'static str,
        error: DaqError,
    },
    #[error("cannot spawn the control thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error("the control thread died during setup")]
    Died,
}

fn problems(p: &[SetupError]) -> String {
    p.iter()
        .map(|e| e.to_string())
        .collect::<Vec<_>>()
        .join("; ")
}

/// Start the control thread: real-time setup, `daq.start()`, then [`ControlLoop::run`].
/// Returns once the setup succeeded (or failed, with every reason), so the caller
/// can report READY only when the loop really runs.
pub fn spawn(
    mut lp: ControlLoop,
    rt: RtSettings,
    stop: Arc<AtomicBool>,
) -> Result<(std::thread::JoinHandle<()>, SetupReport), SpawnError> {
    let (tx, rx) = std::sync::mpsc::channel::<Result<SetupReport, SpawnError>>();
    let handle = std::thread::Builder::new()
        .name("msmd-control".into())
        .stack_size(setup::PREFAULT_STACK_BYTES * 4)
        .spawn(move || {
            let report = setup::setup_thread(rt.priority, rt.cpu, rt.mlocked, rt.dma_latency_held);
            let mut problems = report.problems.clone();
            if !rt.mlocked {
                problems.push(SetupError::MemoryNotLocked);
            }
            if rt.require_realtime && !problems.is_empty() {
                let _ = tx.send(Err(SpawnError::Realtime(problems)));
                return;
            }
            if let Err(error) = lp.daq.start() {
                let backend = lp.daq.name();
                let _ = tx.send(Err(SpawnError::Daq { backend, error }));
                return;
            }
            if let Some(z) = lp.daq.emergency_zero() {
                super::guard::EmergencyOutput::arm(z.fd, &z.bytes);
            }
            let _ = lp.shared().realtime.set(report.info);
            let _ = tx.send(Ok(report));
            lp.run(&stop);
        })
        .map_err(SpawnError::Thread)?;
    match rx.recv() {
        Ok(Ok(report)) => Ok((handle, report)),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e)
        }
        Err(_) => {
            let _ = handle.join();
            Err(SpawnError::Died)
        }
    }
}
