//! A serial DAQ device emulator (docs/daq.md, Serial protocol, device side of protocol 1) on a
//! pseudo-terminal: the mock rig of docs/control.md §5 behind the ADC/DAC quantization of
//! `[daq.serial]`, streaming on its own timer or in lockstep, with faults on request.
//! `msmctl emulate serial` runs it; tests run it in a thread ([`Emulator::spawn`]).
//!
//! Device timing as docs/daq.md, Serial protocol states it: sample k is taken, sent, and the DAC value
//! in force during the period after it is the one commanded for sample k − 1, so the
//! loop sees one sample more dead time than the mock backend.

use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};

use super::serial::framing::{encode_frame, Decoder, Event, MAX_FRAME, MAX_PAYLOAD};
use super::serial::protocol::{status, DeviceMsg, HostMsg, PROTOCOL_VERSION};
use crate::config::{Config, SerialConfig};
use crate::model::MockRig;
use crate::rng::Rng;

/// A fault window in device time (samples since the emulator started / rate), s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub at_s: f64,
    pub for_s: f64,
}

/// Faults injected on request (`--fault`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Faults {
    /// Probability per frame sent that one byte of it is corrupted.
    pub corrupt: f64,
    /// Probability per sample that it is not sent (its seq is skipped).
    pub drop: f64,
    /// Probability per sample that the previous sample's command is treated as
    /// arriving late: the DAC keeps its value and the LATE bit is set.
    pub late: f64,
    /// The device falls silent: on its timer it keeps sampling but sends nothing (the
    /// host sees a seq gap after); in lockstep it waits `for_s` of wall time.
    pub stall: Option<Window>,
    /// The pty is closed at `at_s` and a new one opened `for_s` (wall time) later, at
    /// the same link path.
    pub disconnect: Option<Window>,
}

/// How the emulator behaves.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// The next sample only after the command for the previous one (or after
    /// `lockstep_wait_s`, then flagged late): deterministic and as fast as the host.
    pub lockstep: bool,
    /// Overrides `daq.mock.seed`.
    pub seed: Option<u64>,
    /// Symlink kept pointing at the current pty slave.
    pub link: Option<PathBuf>,
    pub faults: Faults,
    /// No valid COMMAND for this long: DAC forced to 0 and the WATCHDOG bit set, s.
    pub watchdog_s: f64,
    /// In lockstep, how long the device waits for a command before it samples anyway
    /// (and flags it late); `None` = 1.5 × `daq.serial.timeout_ms`, so that a sample
    /// the host never got costs it one timeout, not a safe state.
    pub lockstep_wait_s: Option<f64>,
    /// Protocol version announced (1; others only to test refusals).
    pub protocol: u8,
    /// Rate announced; `None` = `loop.rate_hz`.
    pub rate_hz: Option<u32>,
    pub adc_bits: u8,
    pub dac_bits: u8,
    pub name: String,
    /// Print each pty path on stdout (one line, flushed).
    pub announce: bool,
    /// Keep the rig's true (noise-free) position of every sample taken, for tests.
    pub record_truth: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            lockstep: false,
            seed: None,
            link: None,
            faults: Faults::default(),
            watchdog_s: 0.01,
            lockstep_wait_s: None,
            protocol: PROTOCOL_VERSION,
            rate_hz: None,
            adc_bits: 24,
            dac_bits: 16,
            name: "msmctl emulate serial".into(),
            announce: false,
            record_truth: false,
        }
    }
}

/// What the emulator did, for tests and the exit summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EmulatorStats {
    /// Samples taken (the rig advanced this many periods).
    pub samples: u64,
    pub sent: u64,
    pub dropped: u64,
    pub corrupted: u64,
    /// Frames sent but refused by a full pty buffer (no reader).
    pub overflowed: u64,
    pub commands: u64,
    pub late: u64,
    pub watchdog: u64,
    pub over_range: u64,
    /// Corrupt frames received from the host.
    pub rx_corrupt: u64,
    pub stalls: u64,
    pub disconnects: u64,
    pub starts: u64,
}

/// Why the emulator could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error("emulator: adc_bits must be 1..=32 and dac_bits 1..=16, got {adc} and {dac}")]
    Bits { adc: u8, dac: u8 },
    #[error("emulator: fault {name} is a probability in [0, 1], got {p}")]
    Probability { name: &'static str, p: f64 },
    #[error(
        "emulator: watchdog_s and lockstep_wait_s must be positive, got {watchdog_s} and \
         {lockstep_wait_s:?}"
    )]
    Timing {
        watchdog_s: f64,
        lockstep_wait_s: Option<f64>,
    },
    #[error("emulator: fault {name} needs at_s ≥ 0 and for_s > 0, got {at_s} and {for_s}")]
    Window {
        name: &'static str,
        at_s: f64,
        for_s: f64,
    },
    #[error("{what}: {errno}")]
    Pty {
        what: &'static str,
        errno: nix::errno::Errno,
    },
    #[error("cannot create the link {}: {error}", path.display())]
    Link {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("the emulator thread panicked")]
    Panicked,
}

struct Pty {
    master: OwnedFd,
    /// Held open so the master never sees a hang-up between host sessions.
    slave: OwnedFd,
    path: PathBuf,
}

fn open_pty(link: Option<&Path>) -> Result<Pty, EmulatorError> {
    let pty = |what| move |errno| EmulatorError::Pty { what, errno };
    let r = nix::pty::openpty(None, None).map_err(pty("cannot open a pseudo-terminal"))?;
    let mut t = tcgetattr(r.slave.as_fd()).map_err(pty("tcgetattr on the pty"))?;
    cfmakeraw(&mut t);
    tcsetattr(r.slave.as_fd(), SetArg::TCSANOW, &t).map_err(pty("raw mode on the pty"))?;
    let path = nix::unistd::ttyname(r.slave.as_fd()).map_err(pty("ttyname of the pty"))?;
    // SAFETY: fcntl on an open descriptor.
    unsafe {
        let fd = r.master.as_raw_fd();
        let fl = libc::fcntl(fd, libc::F_GETFL);
        libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK);
    }
    if let Some(link) = link {
        let tmp = link.with_extension("msmd-link-tmp");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&path, &tmp).map_err(|error| EmulatorError::Link {
            path: tmp.clone(),
            error,
        })?;
        std::fs::rename(&tmp, link).map_err(|error| EmulatorError::Link {
            path: link.to_path_buf(),
            error,
        })?;
    }
    Ok(Pty {
        master: r.master,
        slave: r.slave,
        path,
    })
}

/// The device. Build with [`Emulator::new`]; [`Emulator::run`] until a stop flag.
pub struct Emulator {
    opts: Options,
    serial: SerialConfig,
    rig: MockRig,
    rng: Rng,
    pty: Option<Pty>,
    decoder: Decoder,
    rate_hz: u32,
    period: Duration,
    lockstep_wait: Duration,
    streaming: bool,
    seq: u32,
    /// The latest COMMAND received: (seq, dac).
    cmd: Option<(u32, u16)>,
    dac: u16,
    last_valid_cmd: Instant,
    corrupt_rx: bool,
    stall_done: bool,
    disconnect_done: bool,
    next_tick: Instant,
    stats: EmulatorStats,
    truth: Vec<f64>,
}

impl Emulator {
    /// Open the pty (and the link) and build the rig from `[model]`, `[daq.mock]`.
    pub fn new(cfg: &Config, opts: Options) -> Result<Self, EmulatorError> {
        if !(1..=32).contains(&opts.adc_bits) || !(1..=16).contains(&opts.dac_bits) {
            return Err(EmulatorError::Bits {
                adc: opts.adc_bits,
                dac: opts.dac_bits,
            });
        }
        for (name, p) in [
            ("corrupt", opts.faults.corrupt),
            ("drop", opts.faults.drop),
            ("late", opts.faults.late),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(EmulatorError::Probability { name, p });
            }
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(opts.watchdog_s) || !opts.lockstep_wait_s.is_none_or(positive) {
            return Err(EmulatorError::Timing {
                watchdog_s: opts.watchdog_s,
                lockstep_wait_s: opts.lockstep_wait_s,
            });
        }
        for (name, w) in [
            ("stall", opts.faults.stall),
            ("disconnect", opts.faults.disconnect),
        ] {
            if let Some(w) = w {
                if !(w.at_s.is_finite() && w.at_s >= 0.0 && positive(w.for_s)) {
                    return Err(EmulatorError::Window {
                        name,
                        at_s: w.at_s,
                        for_s: w.for_s,
                    });
                }
            }
        }
        let mut mock = cfg.daq.mock.clone();
        if let Some(seed) = opts.seed {
            mock.seed = seed;
        }
        let rig = MockRig::new(&cfg.model, &mock, cfg.loop_.rate_hz);
        let rng = Rng::new(mock.seed ^ 0x5E71_A15E_71A1_5E71);
        let pty = open_pty(opts.link.as_deref())?;
        let rate_hz = opts.rate_hz.unwrap_or(cfg.loop_.rate_hz.round() as u32);
        let lockstep_wait = Duration::from_secs_f64(
            opts.lockstep_wait_s
                .unwrap_or(cfg.daq.serial.timeout_ms * 1.5e-3),
        );
        let emu = Self {
            serial: cfg.daq.serial.clone(),
            rig,
            rng,
            pty: Some(pty),
            decoder: Decoder::new(),
            rate_hz,
            period: Duration::from_secs_f64(1.0 / cfg.loop_.rate_hz),
            lockstep_wait,
            streaming: false,
            seq: 0,
            cmd: None,
            dac: 0,
            last_valid_cmd: Instant::now(),
            corrupt_rx: false,
            stall_done: false,
            disconnect_done: false,
            next_tick: Instant::now(),
            stats: EmulatorStats::default(),
            truth: Vec::new(),
            opts,
        };
        emu.announce();
        Ok(emu)
    }

    /// The pty slave the host opens (the link if one was asked for).
    pub fn path(&self) -> PathBuf {
        match (&self.opts.link, &self.pty) {
            (Some(l), _) => l.clone(),
            (None, Some(p)) => p.path.clone(),
            (None, None) => PathBuf::new(),
        }
    }

    /// The pty slave itself (changes after a disconnect).
    pub fn tty_path(&self) -> Option<&Path> {
        self.pty.as_ref().map(|p| p.path.as_path())
    }

    pub fn stats(&self) -> EmulatorStats {
        self.stats
    }

    pub fn rig(&self) -> &MockRig {
        &self.rig
    }

    /// The true position of every sample taken, m (with [`Options::record_truth`]).
    pub fn truth(&self) -> &[f64] {
        &self.truth
    }

    fn announce(&self) {
        if self.opts.announce {
            if let Some(p) = &self.pty {
                use std::io::Write;
                let mut out = std::io::stdout().lock();
                let _ = writeln!(out, "{}", p.path.display());
                let _ = out.flush();
            }
        }
    }

    /// Run in a thread until the returned handle is stopped or dropped.
    pub fn spawn(mut self) -> EmulatorHandle {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let path = self.path();
        let thread = std::thread::Builder::new()
            .name("serial-emulator".into())
            .spawn(move || self.run(&flag).map(|_| self))
            .expect("spawn the emulator thread");
        EmulatorHandle {
            stop,
            thread: Some(thread),
            path,
        }
    }

    /// Serve the host until `stop` is set.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<EmulatorStats, EmulatorError> {
        while !stop.load(Ordering::Relaxed) {
            if !self.streaming {
                self.release_exclusive();
                self.pump(Instant::now() + Duration::from_millis(20));
                continue;
            }
            if self.opts.lockstep {
                let k = self.seq;
                if !self.tick(stop)? {
                    // The host cannot answer a sample it did not get: go on one
                    // period later, as the device on its timer would.
                    let next = Instant::now() + self.period;
                    while Instant::now() < next && !stop.load(Ordering::Relaxed) {
                        self.pump(next);
                    }
                    continue;
                }
                let deadline = Instant::now() + self.lockstep_wait;
                while self.streaming
                    && self.cmd.map(|c| c.0) != Some(k)
                    && Instant::now() < deadline
                    && !stop.load(Ordering::Relaxed)
                {
                    self.pump(deadline);
                }
            } else {
                self.tick(stop)?;
                self.next_tick += self.period;
                let now = Instant::now();
                if self.next_tick + 100 * self.period < now {
                    // Far behind (the machine stalled us): resume from now.
                    self.next_tick = now;
                }
                while Instant::now() < self.next_tick && !stop.load(Ordering::Relaxed) {
                    self.pump(self.next_tick);
                }
            }
        }
        Ok(self.stats)
    }

    /// Device time of the present sample, s.
    fn time(&self) -> f64 {
        self.rig.time()
    }

    fn in_window(&self, w: Option<Window>) -> bool {
        w.is_some_and(|w| {
            let t = self.time();
            t >= w.at_s && t < w.at_s + w.for_s
        })
    }

    /// Take sample `seq`, send it, hold the DAC for one period. Returns whether the
    /// host can answer it (sent intact).
    fn tick(&mut self, stop: &AtomicBool) -> Result<bool, EmulatorError> {
        let f = self.opts.faults.clone();
        if let Some(w) = f.disconnect {
            if !self.disconnect_done && self.time() >= w.at_s {
                self.disconnect_done = true;
                self.disconnect(w.for_s, stop)?;
                return Ok(true);
            }
        }
        let mut stalled = false;
        if let Some(w) = f.stall {
            if self.opts.lockstep {
                if !self.stall_done && self.time() >= w.at_s {
                    self.stall_done = true;
                    self.stats.stalls += 1;
                    let until = Instant::now() + Duration::from_secs_f64(w.for_s);
                    while Instant::now() < until && !stop.load(Ordering::Relaxed) {
                        self.pump(until);
                    }
                }
            } else if self.in_window(f.stall) {
                if !self.stall_done {
                    self.stall_done = true;
                    self.stats.stalls += 1;
                }
                stalled = true;
            }
        }
        let k = self.seq;
        let mut st = 0u8;
        if k > 0 {
            match self.cmd {
                Some((s, d)) if s == k - 1 => {
                    if f.late > 0.0 && self.rng.uniform() < f.late {
                        st |= status::LATE;
                    } else {
                        self.dac = d;
                    }
                }
                Some((_, d)) => {
                    st |= status::LATE;
                    self.dac = d;
                }
                None => st |= status::LATE,
            }
        }
        if self.last_valid_cmd.elapsed().as_secs_f64() > self.opts.watchdog_s {
            self.dac = 0;
            st |= status::WATCHDOG;
            self.release_exclusive();
        }
        if self.corrupt_rx {
            st |= status::CORRUPT_RX;
            self.corrupt_rx = false;
        }
        if self.opts.record_truth {
            self.truth.push(self.rig.true_position());
        }
        let reading = self.rig.read();
        let half = 1i64 << (self.opts.adc_bits - 1);
        let (lo, hi) = (-half, half - 1);
        let adc = match reading {
            Ok(y) => {
                let code = (y / self.serial.position_scale - self.serial.position_offset).round();
                let clamped = code.clamp(lo as f64, hi as f64);
                if clamped != code {
                    st |= status::OVER_RANGE;
                    self.stats.over_range += 1;
                }
                Some(clamped as i32)
            }
            Err(_) => None,
        };
        if st & status::LATE != 0 {
            self.stats.late += 1;
        }
        if st & status::WATCHDOG != 0 {
            self.stats.watchdog += 1;
        }
        let drop = f.drop > 0.0 && self.rng.uniform() < f.drop;
        let intact = match adc {
            Some(adc) if !drop && !stalled => {
                let msg = DeviceMsg::Sample {
                    seq: k,
                    adc,
                    dac_applied: self.dac,
                    status: st,
                };
                let corrupt = f.corrupt > 0.0 && self.rng.uniform() < f.corrupt;
                self.send(&msg, corrupt) && !corrupt
            }
            _ => {
                self.stats.dropped += 1;
                false
            }
        };
        let current = (self.dac as f64 + self.serial.current_offset) * self.serial.current_scale;
        self.rig.apply(current);
        self.seq = k.wrapping_add(1);
        self.stats.samples += 1;
        Ok(intact)
    }

    fn disconnect(&mut self, for_s: f64, stop: &AtomicBool) -> Result<(), EmulatorError> {
        self.pty = None;
        self.streaming = false;
        self.dac = 0;
        self.cmd = None;
        self.decoder.reset();
        self.stats.disconnects += 1;
        let until = Instant::now() + Duration::from_secs_f64(for_s);
        while Instant::now() < until && !stop.load(Ordering::Relaxed) {
            std::thread::sleep((until - Instant::now()).min(Duration::from_millis(10)));
        }
        self.pty = Some(open_pty(self.opts.link.as_deref())?);
        self.announce();
        Ok(())
    }

    /// A host that opened the port exclusively (TIOCEXCL) and died without clearing it
    /// would lock its successor out, since this end keeps the tty alive: while no
    /// host is active the flag is cleared.
    fn release_exclusive(&self) {
        if let Some(p) = &self.pty {
            // SAFETY: TIOCNXCL takes no argument; the descriptor is open.
            unsafe { libc::ioctl(p.slave.as_raw_fd(), libc::TIOCNXCL) };
        }
    }

    /// Frame and write one message; false if it could not be written.
    fn send(&mut self, msg: &DeviceMsg<'_>, corrupt: bool) -> bool {
        let Some(pty) = &self.pty else { return false };
        let mut payload = [0u8; MAX_PAYLOAD];
        let n = msg.encode(&mut payload);
        let mut frame = [0u8; MAX_FRAME];
        let len = encode_frame(&payload[..n], &mut frame).expect("payloads fit a frame");
        if corrupt {
            let i = (self.rng.next_u64() % (len as u64 - 1)) as usize;
            frame[i] ^= 1 + (self.rng.next_u64() % 255) as u8;
            self.stats.corrupted += 1;
        }
        // SAFETY: the master is open; frame is valid for len bytes.
        let r = unsafe {
            libc::write(
                pty.master.as_raw_fd(),
                frame.as_ptr() as *const libc::c_void,
                len,
            )
        };
        if r == len as isize {
            self.stats.sent += 1;
            true
        } else {
            self.stats.overflowed += 1;
            false
        }
    }

    /// Wait for host bytes until `deadline` (one poll) and act on complete frames.
    fn pump(&mut self, deadline: Instant) {
        let Some(pty) = &self.pty else {
            std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
            return;
        };
        let fd = pty.master.as_raw_fd();
        let wait = deadline.saturating_duration_since(Instant::now());
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: wait.as_secs() as libc::time_t,
            tv_nsec: wait.subsec_nanos() as libc::c_long,
        };
        // SAFETY: one valid pollfd and timespec.
        let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if r <= 0 {
            return;
        }
        if pfd.revents & libc::POLLIN == 0 {
            std::thread::sleep(wait.min(Duration::from_millis(1)));
            return;
        }
        let mut buf = [0u8; 1024];
        // SAFETY: buf is valid for its length.
        let n = unsafe { libc::read(fd, buf.as_mut_ptr() as *mut libc::c_void, buf.len()) };
        if n <= 0 {
            return;
        }
        for &b in &buf[..n as usize] {
            match self.decoder.push(b) {
                Event::Frame => self.handle(),
                Event::Error(_) => {
                    self.corrupt_rx = true;
                    self.stats.rx_corrupt += 1;
                }
                Event::Pending => {}
            }
        }
    }

    fn handle(&mut self) {
        let msg = match HostMsg::parse(self.decoder.payload()) {
            Ok(m) => m,
            Err(_) => {
                self.corrupt_rx = true;
                self.stats.rx_corrupt += 1;
                return;
            }
        };
        match msg {
            HostMsg::Hello => {
                let name = self.opts.name.clone();
                let ack = DeviceMsg::HelloAck {
                    protocol: self.opts.protocol,
                    rate_hz: self.rate_hz,
                    adc_bits: self.opts.adc_bits,
                    dac_bits: self.opts.dac_bits,
                    name: &name,
                };
                let _ = self.send(&ack, false);
            }
            HostMsg::Start => {
                self.streaming = true;
                self.seq = 0;
                self.cmd = None;
                self.dac = 0;
                self.last_valid_cmd = Instant::now();
                self.next_tick = Instant::now();
                self.stats.starts += 1;
            }
            HostMsg::Stop => {
                self.streaming = false;
                self.dac = 0;
                self.cmd = None;
                let _ = self.send(&DeviceMsg::StopAck, false);
            }
            HostMsg::Command { seq, dac } => {
                if self.streaming {
                    let max = ((1u32 << self.opts.dac_bits) - 1) as u16;
                    self.cmd = Some((seq, dac.min(max)));
                    self.last_valid_cmd = Instant::now();
                    self.stats.commands += 1;
                }
            }
        }
    }
}

/// An emulator running in its own thread; stopped on [`EmulatorHandle::stop`] or drop.
pub struct EmulatorHandle {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<Emulator, EmulatorError>>>,
    path: PathBuf,
}

impl EmulatorHandle {
    /// The path the host opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stop the thread and return the emulator (its [`Emulator::stats`], rig, truth).
    pub fn stop(mut self) -> Result<Emulator, EmulatorError> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.take().expect("joined once").join() {
            Ok(r) => r,
            Err(_) => Err(EmulatorError::Panicked),
        }
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
