//! What the control thread hands to the recorder every cycle (docs/mcap.md), and the
//! events it reports. Plain `Copy` data: pushing one never allocates.

use crate::control::{Command, Mode};

/// One control cycle, the payload of `/msm/sample` (field order of docs/mcap.md).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    /// Control cycle index since loop start, no gaps.
    pub seq: u64,
    /// Controller time seq / rate_hz, s.
    pub t: f64,
    /// [`Mode`] as its MCAP constant.
    pub mode: u8,
    pub reference: f32,
    pub position: f32,
    pub position_filtered: f32,
    pub error: f32,
    pub u_ff: f32,
    pub u_pi: f32,
    pub current: f32,
    /// [`crate::control::flags`].
    pub flags: u8,
    pub wake_latency_us: f32,
    pub cycle_time_us: f32,
    /// Wall clock when the sample was taken, ns since the Unix epoch (MCAP log_time).
    pub log_time_ns: u64,
}

impl Sample {
    pub fn mode(&self) -> Option<Mode> {
        Mode::from_u8(self.mode)
    }
}

/// Why the loop went to its safe state (mode off, 0 A).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeReason {
    /// The operator's `stop`.
    Stop,
    /// The DAQ failed this many cycles in a row.
    DaqFaults(u32),
    /// The DAQ link lost too many of its recent frames ([`crate::daq::DaqFault::FrameLoss`]).
    FrameLoss,
    /// Shutdown (SIGTERM/SIGINT).
    Shutdown,
}

/// Something the control thread reports besides samples, stamped with the cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopEvent {
    /// The loop started (first cycle).
    Started {
        seq: u64,
    },
    /// A command took effect at the start of cycle `seq`.
    Applied {
        seq: u64,
        command: Command,
    },
    /// A validated command no longer fitted the mode when it arrived and was dropped.
    Dropped {
        seq: u64,
        command: Command,
    },
    /// The DAQ failed at cycle `seq` (ridden through with the last reading).
    DaqFault {
        seq: u64,
        consecutive: u32,
    },
    /// The DAQ delivers again after `faults` failed cycles.
    DaqRecovered {
        seq: u64,
        faults: u32,
    },
    SafeState {
        seq: u64,
        reason: SafeReason,
    },
    /// Overruns since the last report (rate-limited to one event per second).
    Overruns {
        seq: u64,
        overruns: u64,
        missed_periods: u64,
    },
    /// The sample queue was full: samples lost (the recorder fell behind).
    SamplesLost {
        seq: u64,
        samples: u64,
    },
    /// The loop stopped after cycle `seq`.
    Stopped {
        seq: u64,
    },
}
