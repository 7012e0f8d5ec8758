//! DAQ driver trait (docs/daq.md) and its backends. Small and orthogonal: open in
//! [`Daq::start`], one [`Daq::read`] and one [`Daq::write`] per cycle, a safe state,
//! a stop. No method called per cycle may allocate, log or lock.

pub mod claim;
pub mod emulator;
pub mod iio;
pub mod inject;
pub mod mock;
pub mod replay;
pub mod serial;
pub mod zero;

use std::fmt;

use crate::config::{Backend, Config};

/// Who paces the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clocking {
    /// The loop's absolute-time sleep (mock, iio).
    Host,
    /// [`Daq::read`] blocks until the device's next sample (serial).
    Device,
}

/// A per-cycle failure. `Copy` and message-free so the control thread can handle it
/// without allocating; [`fmt::Display`] names it for the tokio side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DaqFault {
    /// No reading this cycle (mock dropout, a sample lost).
    Dropout,
    /// The device did not deliver within its timeout.
    Timeout,
    /// A value read did not parse (IIO garbage).
    Parse,
    /// An I/O error with its errno.
    Io(i32),
    /// The device is gone (port closed, file vanished).
    Disconnected,
    /// The link lost or damaged too many of its recent frames to close a loop over
    /// (`daq.serial.max_frame_loss`): the loop goes to its safe state at once.
    FrameLoss,
    /// The backend returned a reading that is not a finite number (refused by the
    /// loop before it reaches the filter and the PI).
    NonFinite,
}

impl fmt::Display for DaqFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DaqFault::Dropout => f.write_str("no reading (dropout)"),
            DaqFault::Timeout => f.write_str("timeout"),
            DaqFault::Parse => f.write_str("unparsable value"),
            DaqFault::Io(e) => write!(f, "I/O error: {}", std::io::Error::from_raw_os_error(*e)),
            DaqFault::Disconnected => f.write_str("device disconnected"),
            DaqFault::FrameLoss => f.write_str("too many frames lost (daq.serial.max_frame_loss)"),
            DaqFault::NonFinite => f.write_str("a reading that is not a finite number"),
        }
    }
}

/// Start-up failures (open, handshake, calibration): refused with a message.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct DaqError(pub String);

/// Counters a backend keeps; shown by `status` under `daq.faults`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct DaqCounters {
    /// Failed reads or writes of any kind.
    pub faults: u64,
    pub timeouts: u64,
    pub parse_errors: u64,
    pub crc_errors: u64,
    pub seq_gaps: u64,
    pub late: u64,
    pub watchdog: u64,
    pub over_range: u64,
    pub reconnects: u64,
    /// Cycles refused because the link lost too many frames (serial).
    pub frame_loss: u64,
    /// Readings that were not a finite number, refused by the loop (any backend).
    pub non_finite: u64,
}

pub trait Daq: Send {
    /// Backend name as in `daq.backend`.
    fn name(&self) -> &'static str;

    fn clocking(&self) -> Clocking;

    /// Consecutive failed cycles after which the loop goes to its safe state.
    fn safe_after_faults(&self) -> u32;

    /// Open, handshake, calibrate; called once before the first cycle.
    fn start(&mut self) -> Result<(), DaqError>;

    /// The position for this cycle, m. Device-clocked backends block until the
    /// next sample or their timeout.
    fn read(&mut self) -> Result<f64, DaqFault>;

    /// Command the current for this cycle, A.
    fn write(&mut self, current: f64) -> Result<(), DaqFault>;

    /// Put the output at 0 A (after faults and on exit); best effort, never panics.
    fn safe(&mut self);

    /// Leave the device stopped at 0 A; called once at exit.
    fn stop(&mut self);

    fn counters(&self) -> DaqCounters;

    /// The true position of the sample the last [`Daq::read`] measured, m, where the
    /// backend knows it: the mock rig does (its reading is this plus sensor noise), a
    /// real rig does not. It goes into the sample's `position_true`, so that tracking
    /// can be judged against the truth and not against the noisy sensor (docs/mcap.md).
    fn true_position(&self) -> Option<f64> {
        None
    }

    /// A duplicate of the output's descriptor and the bytes that, written at offset 0
    /// with one `pwrite`, put it at 0 A — for the emergency path that runs in a
    /// panic or a fatal signal (`rt::guard`). `None` where there is no such write:
    /// the mock has no output, and a serial board zeroes its DAC by its own watchdog
    /// once commands stop (docs/wiring.md).
    fn emergency_zero(&self) -> Option<EmergencyZero> {
        None
    }
}

/// See [`Daq::emergency_zero`].
pub struct EmergencyZero {
    pub fd: std::os::fd::OwnedFd,
    pub bytes: Vec<u8>,
}

/// The backend `cfg.daq.backend` names, built but not started: the caller calls
/// [`Daq::start`] once, then [`Daq::read`] / [`Daq::write`] per cycle (docs/daq.md).
pub fn open(cfg: &Config) -> Result<Box<dyn Daq>, DaqError> {
    Ok(match cfg.daq.backend {
        Backend::Mock => Box::new(mock::MockDaq::new(cfg)),
        Backend::Iio => Box::new(iio::IioDaq::new(cfg)),
        Backend::Serial => Box::new(serial::SerialDaq::new(cfg)),
    })
}
