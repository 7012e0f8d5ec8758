//! State the control thread publishes for the tokio side (status, watchdog), all
//! atomics: the control thread never locks. Plus the command path into the loop.

use super::handoff::HandoffSender;
use super::stats::Histogram;
use crate::control::learn::{LearnReason, LearnState, LearnStatus};
use crate::control::trajectory::{PlayTable, TrajectorySlot};
use crate::control::{Command, Mode, Reference};
use crate::daq::DaqCounters;
use crate::sample::Sample;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicU8, Ordering::*};
use std::sync::{Mutex, OnceLock};

/// What the real-time setup achieved (docs/protocol.md `status.realtime`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RealtimeInfo {
    pub fifo: bool,
    pub priority: i32,
    pub mlocked: bool,
    /// Pinned CPU, if any.
    pub cpu: Option<usize>,
    pub dma_latency_held: bool,
}

/// `N` words behind a seqlock: one writer (the control thread) never waits, readers
/// retry until they saw a whole, unchanged copy.
pub struct Seqlock<const N: usize> {
    version: AtomicU64,
    words: [AtomicU64; N],
}

impl<const N: usize> Default for Seqlock<N> {
    fn default() -> Self {
        Self {
            version: AtomicU64::new(0),
            words: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }
}

impl<const N: usize> Seqlock<N> {
    /// Publish `w` (the single writer only).
    #[inline]
    pub fn store(&self, w: [u64; N]) {
        let v = self.version.load(Relaxed);
        self.version.store(v.wrapping_add(1), Relaxed);
        std::sync::atomic::fence(Release);
        for (a, b) in self.words.iter().zip(w) {
            a.store(b, Relaxed);
        }
        self.version.store(v.wrapping_add(2), Release);
    }

    /// The last whole copy published.
    pub fn load(&self) -> [u64; N] {
        loop {
            let v0 = self.version.load(Acquire);
            if v0 % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let w: [u64; N] = std::array::from_fn(|i| self.words[i].load(Relaxed));
            std::sync::atomic::fence(Acquire);
            if self.version.load(Relaxed) == v0 {
                return w;
            }
        }
    }
}

/// The latest sample, behind a seqlock (single writer: the control thread): one word per
/// field of the [`Sample`] field table.
#[derive(Default)]
pub struct SampleCell(Seqlock<{ Sample::COUNT }>);

impl SampleCell {
    #[inline]
    pub fn store(&self, s: &Sample) {
        self.0.store(s.to_words());
    }

    pub fn load(&self) -> Sample {
        Sample::from_words(&self.0.load())
    }
}

/// DAQ counters as atomics.
#[derive(Default)]
pub struct DaqCells {
    cells: [AtomicU64; 11],
}

impl DaqCells {
    pub fn store(&self, c: &DaqCounters) {
        let v = [
            c.faults,
            c.timeouts,
            c.parse_errors,
            c.crc_errors,
            c.seq_gaps,
            c.late,
            c.watchdog,
            c.over_range,
            c.reconnects,
            c.frame_loss,
            c.non_finite,
        ];
        for (a, b) in self.cells.iter().zip(v) {
            a.store(b, Relaxed);
        }
    }

    pub fn load(&self) -> DaqCounters {
        let v = self.cells.each_ref().map(|a| a.load(Relaxed));
        DaqCounters {
            faults: v[0],
            timeouts: v[1],
            parse_errors: v[2],
            crc_errors: v[3],
            seq_gaps: v[4],
            late: v[5],
            watchdog: v[6],
            over_range: v[7],
            reconnects: v[8],
            frame_loss: v[9],
            non_finite: v[10],
        }
    }
}

/// The reference in force, behind a seqlock (single writer: the control thread), so
/// `status` shows what the loop runs — also a reference from the config at start.
#[derive(Default)]
pub struct ReferenceCell(Seqlock<6>);

impl ReferenceCell {
    #[inline]
    pub fn store(&self, r: &Reference) {
        let none = f64::NAN;
        let (kind, v): (u64, [f64; 5]) = match *r {
            Reference::Step { value } => (0, [value, 0.0, 0.0, 0.0, 0.0]),
            Reference::Ramp { value, rate } => (1, [value, rate, 0.0, 0.0, 0.0]),
            Reference::Sine {
                offset,
                amplitude,
                frequency,
                cycles,
            } => (
                2,
                [offset, amplitude, frequency, cycles.unwrap_or(none), 0.0],
            ),
            Reference::Triangle {
                offset,
                amplitude,
                frequency,
                cycles,
            } => (
                3,
                [offset, amplitude, frequency, cycles.unwrap_or(none), 0.0],
            ),
            Reference::Chirp {
                offset,
                amplitude,
                f0,
                f1,
                duration,
            } => (4, [offset, amplitude, f0, f1, duration]),
            Reference::Hold => (5, [0.0; 5]),
            Reference::Trajectory {
                table,
                duration,
                repeat,
            } => (6, [table, duration, repeat, 0.0, 0.0]),
        };
        let mut w = [kind; 6];
        for (a, x) in w[1..].iter_mut().zip(v) {
            *a = x.to_bits();
        }
        self.0.store(w);
    }

    pub fn load(&self) -> Reference {
        let w = self.0.load();
        let f = |i: usize| f64::from_bits(w[i]);
        let cycles = |i: usize| Some(f(i)).filter(|c| !c.is_nan());
        match w[0] {
            0 => Reference::Step { value: f(1) },
            1 => Reference::Ramp {
                value: f(1),
                rate: f(2),
            },
            2 => Reference::Sine {
                offset: f(1),
                amplitude: f(2),
                frequency: f(3),
                cycles: cycles(4),
            },
            3 => Reference::Triangle {
                offset: f(1),
                amplitude: f(2),
                frequency: f(3),
                cycles: cycles(4),
            },
            4 => Reference::Chirp {
                offset: f(1),
                amplitude: f(2),
                f0: f(3),
                f1: f(4),
                duration: f(5),
            },
            6 => Reference::Trajectory {
                table: f(1),
                duration: f(2),
                repeat: f(3),
            },
            _ => Reference::Hold,
        }
    }
}

/// The learner's status (docs/control.md §8), behind a seqlock (single writer: the
/// control thread, which stores it only when it changed).
#[derive(Default)]
pub struct LearnCell(Seqlock<10>);

/// A reason as words: its kind (0 none), then up to three numbers.
fn reason_words(r: Option<LearnReason>) -> (u64, [f64; 3]) {
    use LearnReason as R;
    match r {
        None => (0, [0.0; 3]),
        Some(R::Disabled) => (1, [0.0; 3]),
        Some(R::Command) => (2, [0.0; 3]),
        Some(R::Diverged { from, to, periods }) => (3, [from, to, periods as f64]),
        Some(R::NotPeriodic) => (4, [0.0; 3]),
        Some(R::PeriodTooLong { period, max }) => (5, [period, max, 0.0]),
        Some(R::PeriodTooShort { period }) => (6, [period, 0.0, 0.0]),
        Some(R::NoFeedforward) => (7, [0.0; 3]),
        Some(R::NotPositionMode) => (8, [0.0; 3]),
        Some(R::Finished) => (9, [0.0; 3]),
        Some(R::Saturated) => (10, [0.0; 3]),
        Some(R::DaqFault) => (11, [0.0; 3]),
        Some(R::SafeState) => (12, [0.0; 3]),
    }
}

fn reason_of(kind: u64, v: [f64; 3]) -> Option<LearnReason> {
    use LearnReason as R;
    Some(match kind {
        1 => R::Disabled,
        2 => R::Command,
        3 => R::Diverged {
            from: v[0],
            to: v[1],
            periods: v[2] as u32,
        },
        4 => R::NotPeriodic,
        5 => R::PeriodTooLong {
            period: v[0],
            max: v[1],
        },
        6 => R::PeriodTooShort { period: v[0] },
        7 => R::NoFeedforward,
        8 => R::NotPositionMode,
        9 => R::Finished,
        10 => R::Saturated,
        11 => R::DaqFault,
        12 => R::SafeState,
        _ => return None,
    })
}

impl LearnCell {
    #[inline]
    pub fn store(&self, l: &LearnStatus) {
        let state = match l.state {
            LearnState::Off => 0,
            LearnState::Waiting => 1,
            LearnState::Learning => 2,
            LearnState::Holding => 3,
        };
        let (kind, v) = reason_words(l.reason);
        self.0.store([
            state,
            l.periods as u64,
            l.last_rms.unwrap_or(f64::NAN).to_bits(),
            l.lead_s.to_bits(),
            l.worst_phase_deg.to_bits(),
            kind,
            v[0].to_bits(),
            v[1].to_bits(),
            v[2].to_bits(),
            l.feedback_scale.to_bits(),
        ]);
    }

    pub fn load(&self) -> LearnStatus {
        let w = self.0.load();
        let f = |i: usize| f64::from_bits(w[i]);
        LearnStatus {
            state: match w[0] {
                1 => LearnState::Waiting,
                2 => LearnState::Learning,
                3 => LearnState::Holding,
                _ => LearnState::Off,
            },
            periods: w[1] as u32,
            last_rms: Some(f(2)).filter(|x| !x.is_nan()),
            lead_s: f(3),
            worst_phase_deg: f(4),
            reason: reason_of(w[5], [f(6), f(7), f(8)]),
            feedback_scale: f(9),
        }
    }
}

/// Everything the control thread publishes.
pub struct LoopShared {
    pub rate_hz: f64,
    pub backend: &'static str,
    /// Cycles completed; also the heartbeat the systemd watchdog checks.
    pub cycles: AtomicU64,
    pub overruns: AtomicU64,
    pub missed_periods: AtomicU64,
    /// Samples lost because the recorder queue was full.
    pub samples_lost: AtomicU64,
    pub mode: AtomicU8,
    pub safe_state: AtomicBool,
    /// Consecutive DAQ faults right now.
    pub daq_consecutive_faults: AtomicU32,
    pub running: AtomicBool,
    pub last: SampleCell,
    pub wake_latency: Histogram,
    pub cycle_time: Histogram,
    pub daq: DaqCells,
    /// The reference the controller runs.
    pub reference: ReferenceCell,
    /// The learner's status (docs/control.md §8).
    pub learn: LearnCell,
    /// Whether the device paces the loop (set once, before the first cycle).
    pub device_clocked: AtomicBool,
    /// Cycles per second over the last whole second of cycles (f64 bits; 0 until
    /// the first second is complete).
    measured_rate_hz: AtomicU64,
    pub realtime: OnceLock<RealtimeInfo>,
}

/// What drives the loop's pace, as `status` reports it (docs/protocol.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LoopClock {
    /// The loop's own absolute-time sleep.
    Timer,
    /// The device's samples, at about the nominal rate.
    Device,
    /// The device answers each command at once (an emulator in lockstep): the loop
    /// runs as fast as the pair can, not at a rate.
    Lockstep,
}

impl LoopClock {
    pub fn as_str(self) -> &'static str {
        match self {
            LoopClock::Timer => "timer",
            LoopClock::Device => "device",
            LoopClock::Lockstep => "lockstep",
        }
    }
}

/// A device-clocked loop measured this much faster than its nominal rate is lockstep.
const LOCKSTEP_RATIO: f64 = 1.25;

impl LoopShared {
    /// The measured rate, Hz (`None` before a whole second of cycles).
    pub fn measured_rate_hz(&self) -> Option<f64> {
        let r = f64::from_bits(self.measured_rate_hz.load(Relaxed));
        (r > 0.0).then_some(r)
    }

    #[inline]
    pub fn set_measured_rate_hz(&self, hz: f64) {
        self.measured_rate_hz.store(hz.to_bits(), Relaxed);
    }

    /// Which clock drives the loop.
    pub fn clock(&self) -> LoopClock {
        if !self.device_clocked.load(Relaxed) {
            return LoopClock::Timer;
        }
        match self.measured_rate_hz() {
            Some(r) if r > self.rate_hz * LOCKSTEP_RATIO => LoopClock::Lockstep,
            _ => LoopClock::Device,
        }
    }

    pub fn new(rate_hz: f64, backend: &'static str, mode: Mode) -> Self {
        Self {
            rate_hz,
            backend,
            cycles: AtomicU64::new(0),
            overruns: AtomicU64::new(0),
            missed_periods: AtomicU64::new(0),
            samples_lost: AtomicU64::new(0),
            mode: AtomicU8::new(mode as u8),
            safe_state: AtomicBool::new(false),
            daq_consecutive_faults: AtomicU32::new(0),
            running: AtomicBool::new(false),
            last: SampleCell::default(),
            wake_latency: Histogram::new(),
            cycle_time: Histogram::new(),
            daq: DaqCells::default(),
            reference: ReferenceCell::default(),
            learn: LearnCell::default(),
            device_clocked: AtomicBool::new(false),
            measured_rate_hz: AtomicU64::new(0),
            realtime: OnceLock::new(),
        }
    }

    pub fn mode(&self) -> Mode {
        Mode::from_u8(self.mode.load(Relaxed)).unwrap_or(Mode::Off)
    }
}

/// The tokio side's end of the command queue into the loop. Only non-real-time
/// threads lock it; the control thread owns the consumer.
pub struct CommandSender {
    producer: Mutex<rtrb::Producer<Command>>,
    /// The loop's `trajectories` port (docs/control.md §7); `None`: trajectories
    /// cannot be played.
    trajectories: Option<Mutex<HandoffSender<TrajectorySlot>>>,
}

/// Why a trajectory and its command were not queued.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PlayQueueError {
    #[error("this loop takes no trajectories")]
    NoPort,
    #[error("the control loop's queue is full; try again")]
    Full,
}

impl CommandSender {
    pub fn new(producer: rtrb::Producer<Command>) -> Self {
        Self {
            producer: Mutex::new(producer),
            trajectories: None,
        }
    }

    /// With the loop's trajectory port ([`super::LoopPorts::trajectories`]).
    pub fn with_trajectories(mut self, tx: HandoffSender<TrajectorySlot>) -> Self {
        self.trajectories = Some(Mutex::new(tx));
        self
    }

    /// Send `table`, then queue `cmd` (the `Reference::Trajectory` that names it), under
    /// both locks, so that the loop finds the table when it applies the command.
    /// Nothing is queued when either does not fit.
    pub fn send_trajectory(&self, table: PlayTable, cmd: Command) -> Result<(), PlayQueueError> {
        let port = self.trajectories.as_ref().ok_or(PlayQueueError::NoPort)?;
        let mut tx = port.lock().unwrap_or_else(|e| e.into_inner());
        let mut p = self.producer.lock().unwrap_or_else(|e| e.into_inner());
        tx.reclaim();
        if p.slots() == 0 {
            return Err(PlayQueueError::Full);
        }
        tx.send(Box::new(Some(table)))
            .map_err(|_| PlayQueueError::Full)?;
        p.push(cmd).map_err(|_| PlayQueueError::Full)
    }

    /// Queue a validated command; `Err` when the queue is full (answer `busy`).
    pub fn send(&self, cmd: Command) -> Result<(), Command> {
        let mut p = self.producer.lock().unwrap_or_else(|e| e.into_inner());
        p.push(cmd).map_err(|rtrb::PushError::Full(c)| c)
    }
}

#[cfg(test)]
mod learn_cell_tests {
    use super::*;

    #[test]
    fn the_learn_status_round_trips_through_the_cell() {
        let c = LearnCell::default();
        for (state, reason) in [
            (
                LearnState::Off,
                Some(LearnReason::Diverged {
                    from: 1.8e-6,
                    to: 6.0e-6,
                    periods: 5,
                }),
            ),
            (
                LearnState::Waiting,
                Some(LearnReason::PeriodTooLong {
                    period: 20.0,
                    max: 10.0,
                }),
            ),
            (LearnState::Holding, Some(LearnReason::DaqFault)),
            (LearnState::Learning, None),
        ] {
            let l = LearnStatus {
                state,
                periods: 17,
                last_rms: Some(1.25e-6),
                lead_s: 0.0239,
                worst_phase_deg: 13.0,
                reason,
                feedback_scale: 0.1,
            };
            c.store(&l);
            assert_eq!(c.load(), l);
        }
        c.store(&LearnStatus::default());
        assert_eq!(c.load().last_rms, None);
    }
}
