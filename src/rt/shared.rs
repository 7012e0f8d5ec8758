//! State the control thread publishes for the tokio side (status, watchdog), all
//! atomics: the control thread never locks. Plus the command path into the loop.

use super::handoff::HandoffSender;
use super::stats::Histogram;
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
