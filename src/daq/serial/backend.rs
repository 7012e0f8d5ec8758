//! The device-clocked serial backend (docs/daq.md, Serial protocol): HELLO/HELLO_ACK check, START, one
//! COMMAND per SAMPLE, counters, reconnection, STOP on exit.
//!
//! The port is opened and configured with the `serialport` crate; the per-cycle path
//! polls and reads its descriptor directly into fixed buffers, so [`Daq::read`] and
//! [`Daq::write`] never allocate. Only a reconnection attempt (at most one every
//! [`RECONNECT_INTERVAL`], and only while the device is gone) allocates.
//!
//! Counters ([`DaqCounters`]): `timeouts` — reads with no SAMPLE within `timeout_ms`;
//! `crc_errors` — frames dropped as corrupt (CRC, COBS, length or an unknown message)
//! plus the device's own "corrupt frame received" flags; `seq_gaps` — samples missing
//! between two received seq numbers; `late`, `watchdog`, `over_range` — SAMPLE status
//! flags; `reconnects` — successful re-handshakes; `frame_loss` — cycles refused
//! because too many recent frames were lost; `faults` — failed cycles of any kind (a
//! timeout, a cycle while disconnected, a failed write, a refused cycle).
//!
//! Two rules end in the safe state. `safe_after_timeouts` consecutive timeouts catch
//! a device that fell silent. A link that still delivers but loses many frames is
//! caught by [`LinkQuality`]: once `ceil(max_frame_loss · 64)` of the last 64 frames
//! were lost or damaged, [`Daq::read`] returns [`DaqFault::FrameLoss`] (the sample
//! is still answered, with the safe 0 A) until the window is clean enough again.
//!
//! A cycle while the device is gone blocks for `timeout_ms` like a timeout, so the
//! device-clocked loop keeps its pace and reaches its safe state after
//! `safe_after_timeouts` cycles; [`Daq::write`] after a timeout or a disconnection
//! sends nothing (there is no sample to answer).

use std::os::fd::{AsRawFd, RawFd};
use std::time::{Duration, Instant};

use serialport::{ClearBuffer, SerialPort, TTYPort};

use super::framing::{encode_frame, Decoder, Event, MAX_FRAME, MAX_PAYLOAD};
use super::link::{loss_limit, LinkQuality};
use super::protocol::{status, DeviceMsg, HostMsg, PROTOCOL_VERSION};
use crate::config::{Config, SerialConfig};
use crate::daq::{claim, Clocking, Daq, DaqCounters, DaqError, DaqFault};

/// Budget of the HELLO/HELLO_ACK exchange at [`Daq::start`] (a USB device may take a
/// moment to answer after the port opens). Reconnections use `timeout_ms` instead.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(1);

/// Shortest time between two reconnection attempts while the device is gone.
pub const RECONNECT_INTERVAL: Duration = Duration::from_millis(20);

/// How long [`Daq::stop`] waits for STOP_ACK.
const STOP_ACK_TIMEOUT: Duration = Duration::from_millis(100);

/// What the device announced in its HELLO_ACK.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    pub name: String,
    pub protocol: u8,
    pub rate_hz: u32,
    pub adc_bits: u8,
    pub dac_bits: u8,
}

/// Why the device could not be opened or refused the handshake (docs/daq.md, serial
/// protocol 1: HELLO, HELLO_ACK, START).
#[derive(Debug, thiserror::Error)]
pub enum SerialError {
    #[error("cannot open serial port {path}: {error}")]
    Open {
        path: String,
        error: serialport::Error,
    },
    #[error("serial: {0}")]
    Claim(DaqError),
    #[error("serial port {path}: sending {msg} failed: {fault}")]
    Send {
        path: String,
        msg: &'static str,
        fault: DaqFault,
    },
    #[error("serial device at {path} did not answer HELLO within {ms} ms")]
    NoAnswer { path: String, ms: u128 },
    #[error("serial device at {path}: {fault} during HELLO")]
    Hello { path: String, fault: DaqFault },
    #[error(
        "serial device `{}` at {path} speaks protocol {}, msmd speaks protocol {PROTOCOL_VERSION}",
        .device.name, .device.protocol
    )]
    Protocol { path: String, device: DeviceInfo },
    #[error(
        "serial device `{}` at {path} samples at {} Hz but loop.rate_hz is {loop_hz} Hz; \
         set loop.rate_hz to the device's rate",
        .device.name, .device.rate_hz
    )]
    Rate {
        path: String,
        device: DeviceInfo,
        loop_hz: f64,
    },
    #[error(
        "serial device `{}` at {path} announces a {}-bit DAC; protocol 1 carries 1 to 16 bits",
        .device.name, .device.dac_bits
    )]
    DacBits { path: String, device: DeviceInfo },
}

/// docs/daq.md, Serial protocol host side. Build with [`SerialDaq::new`], then [`Daq::start`].
pub struct SerialDaq {
    cfg: SerialConfig,
    rate_hz: f64,
    timeout: Duration,
    port: Option<TTYPort>,
    fd: RawFd,
    decoder: Decoder,
    rx: [u8; 512],
    rx_pos: usize,
    rx_len: usize,
    tx: [u8; MAX_FRAME],
    /// The SAMPLE seq the next [`Daq::write`] answers.
    pending: Option<u32>,
    last_seq: Option<u32>,
    link: LinkQuality,
    loss_limit: u32,
    dac_max: f64,
    device: Option<DeviceInfo>,
    counters: DaqCounters,
    next_reconnect: Instant,
}

impl SerialDaq {
    /// Nothing is opened here; [`Daq::start`] opens the port and handshakes.
    pub fn new(cfg: &Config) -> Self {
        Self {
            cfg: cfg.daq.serial.clone(),
            rate_hz: cfg.loop_.rate_hz,
            timeout: Duration::from_secs_f64(cfg.daq.serial.timeout_ms * 1e-3),
            port: None,
            fd: -1,
            decoder: Decoder::new(),
            rx: [0; 512],
            rx_pos: 0,
            rx_len: 0,
            tx: [0; MAX_FRAME],
            pending: None,
            last_seq: None,
            link: LinkQuality::default(),
            loss_limit: loss_limit(cfg.daq.serial.max_frame_loss),
            dac_max: 0.0,
            device: None,
            counters: DaqCounters::default(),
            next_reconnect: Instant::now(),
        }
    }

    /// What the device announced at the last successful handshake.
    pub fn device(&self) -> Option<&DeviceInfo> {
        self.device.as_ref()
    }

    /// Whether the port is open (false while the device is gone).
    pub fn connected(&self) -> bool {
        self.port.is_some()
    }

    /// DAC code for `current` (A): `clamp(round(current / current_scale) −
    /// current_offset, 0, 2^dac_bits − 1)` (docs/daq.md, Serial protocol); not-a-number commands 0 A.
    pub fn dac_code(&self, current: f64) -> u16 {
        let current = if current.is_finite() { current } else { 0.0 };
        let code = (current / self.cfg.current_scale).round() - self.cfg.current_offset;
        code.clamp(0.0, self.dac_max).round() as u16
    }

    /// Position for an ADC reading, m: `(adc + position_offset) · position_scale`.
    pub fn position(&self, adc: i32) -> f64 {
        (adc as f64 + self.cfg.position_offset) * self.cfg.position_scale
    }

    fn path(&self) -> String {
        self.cfg.port.display().to_string()
    }

    fn drop_port(&mut self) {
        self.port = None;
        self.fd = -1;
        self.pending = None;
        self.rx_pos = 0;
        self.rx_len = 0;
        self.decoder.reset();
    }

    /// Open the port, HELLO, check the HELLO_ACK, START. Allocates (start-up and
    /// reconnection only).
    fn connect(&mut self, budget: Duration) -> Result<(), SerialError> {
        let path = self.path();
        let port = serialport::new(path.as_str(), self.cfg.baud)
            .timeout(self.timeout)
            .open_native()
            .map_err(|error| SerialError::Open {
                path: path.clone(),
                error,
            })?;
        claim::claim_fd(&port, &self.cfg.port).map_err(SerialError::Claim)?;
        let _ = port.clear(ClearBuffer::All);
        self.fd = port.as_raw_fd();
        self.port = Some(port);
        self.rx_pos = 0;
        self.rx_len = 0;
        self.decoder.reset();
        let result = self.handshake(budget, &path);
        if result.is_err() {
            self.drop_port();
        }
        result
    }

    fn handshake(&mut self, budget: Duration, path: &str) -> Result<(), SerialError> {
        let deadline = Instant::now() + budget;
        let path = path.to_string();
        self.send(HostMsg::Hello)
            .map_err(|fault| SerialError::Send {
                path: path.clone(),
                msg: "HELLO",
                fault,
            })?;
        let info = loop {
            match self.next_frame(deadline) {
                Ok(()) => {}
                Err(DaqFault::Timeout) => {
                    return Err(SerialError::NoAnswer {
                        path,
                        ms: budget.as_millis(),
                    })
                }
                Err(fault) => return Err(SerialError::Hello { path, fault }),
            }
            if let Ok(DeviceMsg::HelloAck {
                protocol,
                rate_hz,
                adc_bits,
                dac_bits,
                name,
            }) = DeviceMsg::parse(self.decoder.payload())
            {
                break DeviceInfo {
                    name: name.to_string(),
                    protocol,
                    rate_hz,
                    adc_bits,
                    dac_bits,
                };
            }
        };
        if info.protocol != PROTOCOL_VERSION {
            return Err(SerialError::Protocol { path, device: info });
        }
        if info.rate_hz as f64 != self.rate_hz {
            return Err(SerialError::Rate {
                path,
                device: info,
                loop_hz: self.rate_hz,
            });
        }
        if !(1..=16).contains(&info.dac_bits) {
            return Err(SerialError::DacBits { path, device: info });
        }
        self.dac_max = ((1u32 << info.dac_bits) - 1) as f64;
        self.device = Some(info);
        self.send(HostMsg::Start)
            .map_err(|fault| SerialError::Send {
                path,
                msg: "START",
                fault,
            })?;
        self.pending = None;
        self.last_seq = None;
        self.link.reset();
        Ok(())
    }

    /// Frame and write one message.
    fn send(&mut self, msg: HostMsg) -> Result<(), DaqFault> {
        if self.port.is_none() {
            return Err(DaqFault::Disconnected);
        }
        let mut payload = [0u8; MAX_PAYLOAD];
        let n = msg.encode(&mut payload);
        let len = encode_frame(&payload[..n], &mut self.tx).map_err(|_| DaqFault::Parse)?;
        let mut off = 0;
        while off < len {
            // SAFETY: fd is the open port's descriptor; the buffer is valid for len − off bytes.
            let r = unsafe {
                libc::write(
                    self.fd,
                    self.tx[off..].as_ptr() as *const libc::c_void,
                    len - off,
                )
            };
            if r > 0 {
                off += r as usize;
                continue;
            }
            let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
            match errno {
                libc::EINTR | libc::EAGAIN => continue,
                libc::EIO | libc::ENXIO | libc::ENODEV | libc::EPIPE => {
                    return Err(DaqFault::Disconnected)
                }
                e => return Err(DaqFault::Io(e)),
            }
        }
        Ok(())
    }

    /// Wait for the next complete, valid frame (then in `decoder.payload()`).
    fn next_frame(&mut self, deadline: Instant) -> Result<(), DaqFault> {
        loop {
            while self.rx_pos < self.rx_len {
                let b = self.rx[self.rx_pos];
                self.rx_pos += 1;
                match self.decoder.push(b) {
                    Event::Frame => return Ok(()),
                    Event::Error(_) => self.counters.crc_errors += 1,
                    Event::Pending => {}
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(DaqFault::Timeout);
            }
            self.fill(deadline - now)?;
        }
    }

    /// One poll + read of whatever arrived, waiting at most `wait`.
    fn fill(&mut self, wait: Duration) -> Result<(), DaqFault> {
        let mut pfd = libc::pollfd {
            fd: self.fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: wait.as_secs() as libc::time_t,
            tv_nsec: wait.subsec_nanos() as libc::c_long,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask.
        let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if r == 0 {
            return Err(DaqFault::Timeout);
        }
        if r < 0 {
            let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
            return if errno == libc::EINTR {
                Ok(())
            } else {
                Err(DaqFault::Io(errno))
            };
        }
        if pfd.revents & libc::POLLIN == 0 {
            return Err(DaqFault::Disconnected);
        }
        // SAFETY: rx is valid for its length; fd is the open port.
        let n = unsafe {
            libc::read(
                self.fd,
                self.rx.as_mut_ptr() as *mut libc::c_void,
                self.rx.len(),
            )
        };
        if n > 0 {
            self.rx_pos = 0;
            self.rx_len = n as usize;
            return Ok(());
        }
        if n == 0 {
            return Err(DaqFault::Disconnected);
        }
        let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
        match errno {
            libc::EINTR | libc::EAGAIN => Ok(()),
            libc::EIO | libc::ENXIO | libc::ENODEV => Err(DaqFault::Disconnected),
            e => Err(DaqFault::Io(e)),
        }
    }

    /// Wait for the next SAMPLE until `deadline`; counts what it sees.
    fn next_sample(&mut self, deadline: Instant) -> Result<f64, DaqFault> {
        loop {
            match self.next_frame(deadline) {
                Ok(()) => {}
                Err(DaqFault::Timeout) => {
                    self.counters.timeouts += 1;
                    self.counters.faults += 1;
                    return Err(DaqFault::Timeout);
                }
                Err(f) => {
                    self.drop_port();
                    self.next_reconnect = Instant::now() + RECONNECT_INTERVAL;
                    self.counters.faults += 1;
                    return Err(f);
                }
            }
            let (seq, adc, st) = match DeviceMsg::parse(self.decoder.payload()) {
                Ok(DeviceMsg::Sample {
                    seq, adc, status, ..
                }) => (seq, adc, status),
                Ok(_) => continue,
                Err(_) => {
                    self.counters.crc_errors += 1;
                    continue;
                }
            };
            let mut lost = 0;
            if let Some(last) = self.last_seq {
                let missing = seq.wrapping_sub(last.wrapping_add(1));
                if missing != 0 {
                    lost = if missing < 1 << 31 { missing } else { 1 };
                    self.counters.seq_gaps += lost as u64;
                }
            }
            self.link.received(lost);
            self.last_seq = Some(seq);
            self.pending = Some(seq);
            if st & status::WATCHDOG != 0 {
                self.counters.watchdog += 1;
            }
            if st & status::LATE != 0 {
                self.counters.late += 1;
            }
            if st & status::CORRUPT_RX != 0 {
                self.counters.crc_errors += 1;
                self.link.damaged();
            }
            if st & status::OVER_RANGE != 0 {
                self.counters.over_range += 1;
            }
            if self.link.lost() >= self.loss_limit {
                self.counters.frame_loss += 1;
                self.counters.faults += 1;
                return Err(DaqFault::FrameLoss);
            }
            return Ok(self.position(adc));
        }
    }

    /// A cycle while the device is gone: at most one reconnection attempt per
    /// [`RECONNECT_INTERVAL`], the whole cycle bounded by `timeout_ms`.
    fn reconnect_cycle(&mut self) -> Result<f64, DaqFault> {
        let start = Instant::now();
        let deadline = start + self.timeout;
        if start >= self.next_reconnect {
            self.next_reconnect = start + RECONNECT_INTERVAL;
            // Still gone: the next attempt after RECONNECT_INTERVAL.
            if self.connect(self.timeout).is_ok() {
                self.counters.reconnects += 1;
                return self.next_sample(deadline);
            }
        }
        let now = Instant::now();
        if now < deadline {
            std::thread::sleep(deadline - now);
        }
        self.counters.faults += 1;
        Err(DaqFault::Disconnected)
    }
}

/// `msmd --zero-output` on serial: open the port, claim it, send COMMAND with the
/// code for 0 A and STOP (on which the board sets its DAC to 0, docs/wiring.md), and
/// wait briefly for STOP_ACK. No handshake: a board in any state takes STOP.
pub fn zero_output(
    port_path: &std::path::Path,
    baud: u32,
    current_offset: f64,
) -> Result<String, DaqError> {
    let path = port_path.display().to_string();
    let port = serialport::new(path.as_str(), baud)
        .timeout(STOP_ACK_TIMEOUT)
        .open_native()
        .map_err(|e| DaqError(format!("serial: cannot open serial port {path}: {e}")))?;
    claim::claim_fd(&port, port_path).map_err(|e| DaqError(format!("serial: {e}")))?;
    let fd = port.as_raw_fd();
    let zero = (-current_offset).round().clamp(0.0, u16::MAX as f64) as u16;
    for msg in [HostMsg::Command { seq: 0, dac: zero }, HostMsg::Stop] {
        let mut payload = [0u8; MAX_PAYLOAD];
        let n = msg.encode(&mut payload);
        let mut frame = [0u8; MAX_FRAME];
        let len = encode_frame(&payload[..n], &mut frame)
            .map_err(|e| DaqError(format!("serial: cannot frame {msg:?}: {e:?}")))?;
        write_all_fd(fd, &frame[..len])
            .map_err(|e| DaqError(format!("serial: writing {msg:?} to {path} failed: {e}")))?;
    }
    let deadline = Instant::now() + STOP_ACK_TIMEOUT * 2;
    let mut decoder = Decoder::new();
    let mut buf = [0u8; 256];
    while Instant::now() < deadline {
        let left = deadline.saturating_duration_since(Instant::now());
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one pollfd on the open port.
        let r = unsafe { libc::poll(&mut pfd, 1, left.as_millis().max(1) as libc::c_int) };
        if r <= 0 {
            continue;
        }
        // SAFETY: reading into a stack buffer of its length from the open port.
        let n = unsafe { libc::read(fd, buf.as_mut_ptr() as *mut libc::c_void, buf.len()) };
        if n <= 0 {
            break;
        }
        for &b in &buf[..n as usize] {
            if let Event::Frame = decoder.push(b) {
                if let Ok(DeviceMsg::StopAck) = DeviceMsg::parse(decoder.payload()) {
                    return Ok(format!(
                        "serial: sent COMMAND code {zero} (0 A) and STOP to {path}; the board acknowledged"
                    ));
                }
            }
        }
    }
    Ok(format!(
        "serial: sent COMMAND code {zero} (0 A) and STOP to {path}; no STOP_ACK within {} ms \
         (the board's own watchdog zeroes its DAC when commands stop)",
        (STOP_ACK_TIMEOUT * 2).as_millis()
    ))
}

fn write_all_fd(fd: RawFd, mut bytes: &[u8]) -> std::io::Result<()> {
    while !bytes.is_empty() {
        // SAFETY: writing from a live slice of its length to an open descriptor.
        let r = unsafe { libc::write(fd, bytes.as_ptr() as *const libc::c_void, bytes.len()) };
        if r > 0 {
            bytes = &bytes[r as usize..];
            continue;
        }
        let e = std::io::Error::last_os_error();
        if !matches!(e.raw_os_error(), Some(libc::EINTR) | Some(libc::EAGAIN)) {
            return Err(e);
        }
    }
    Ok(())
}

impl Daq for SerialDaq {
    fn name(&self) -> &'static str {
        "serial"
    }

    fn clocking(&self) -> Clocking {
        Clocking::Device
    }

    fn safe_after_faults(&self) -> u32 {
        self.cfg.safe_after_timeouts
    }

    fn start(&mut self) -> Result<(), DaqError> {
        self.connect(HANDSHAKE_TIMEOUT.max(self.timeout))
            .map_err(|e| DaqError(e.to_string()))
    }

    fn read(&mut self) -> Result<f64, DaqFault> {
        if self.port.is_none() {
            return self.reconnect_cycle();
        }
        let deadline = Instant::now() + self.timeout;
        self.next_sample(deadline)
    }

    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        let Some(seq) = self.pending.take() else {
            return Ok(());
        };
        let dac = self.dac_code(current);
        self.send(HostMsg::Command { seq, dac }).inspect_err(|&f| {
            self.counters.faults += 1;
            if f == DaqFault::Disconnected {
                self.drop_port();
                self.next_reconnect = Instant::now() + RECONNECT_INTERVAL;
            }
        })
    }

    fn safe(&mut self) {
        if let Some(seq) = self.pending.take().or(self.last_seq) {
            let dac = self.dac_code(0.0);
            let _ = self.send(HostMsg::Command { seq, dac });
        }
    }

    fn stop(&mut self) {
        if self.port.is_none() {
            return;
        }
        self.safe();
        if self.send(HostMsg::Stop).is_ok() {
            let deadline = Instant::now() + STOP_ACK_TIMEOUT;
            while self.next_frame(deadline).is_ok() {
                if let Ok(DeviceMsg::StopAck) = DeviceMsg::parse(self.decoder.payload()) {
                    break;
                }
            }
        }
        self.drop_port();
    }

    fn counters(&self) -> DaqCounters {
        self.counters
    }
}

impl Drop for SerialDaq {
    fn drop(&mut self) {
        self.stop();
    }
}
