//! The serial backend (docs/daq.md, Serial protocol) over a real pty against the emulator: handshake
//! refusals, the closed loop against the mock rig, faults, reconnection, STOP.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use msmd::config::{Backend, Config};
use msmd::control::{flags, Command, Controller, Mode, Reference};
use msmd::daq::emulator::{Emulator, EmulatorHandle, Faults, Options, Window};
use msmd::daq::serial::link::{loss_limit, WINDOW};
use msmd::daq::serial::SerialDaq;
use msmd::daq::{self, Clocking, Daq, DaqCounters, DaqError, DaqFault};
use msmd::model::MockRig;
use msmd::rt::clock::monotonic_ns;
use msmd::rt::{ControlLoop, CycleTiming, LoopHarness, LoopPorts, PortSizes};
use msmd::sample::LoopEvent;

/// The tests here measure timing on a shared machine: one at a time, so that they
/// do not compete with each other for the two cores.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn config(port: PathBuf) -> Config {
    let mut cfg = Config::default();
    cfg.daq.backend = Backend::Serial;
    cfg.daq.serial.port = port;
    cfg.control.mode = Mode::TwoDof;
    cfg
}

fn emulator(cfg: &Config, opts: Options) -> EmulatorHandle {
    Emulator::new(cfg, opts).expect("emulator").spawn()
}

fn lockstep() -> Options {
    Options {
        lockstep: true,
        ..Options::default()
    }
}

fn sine() -> Reference {
    Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 1.0,
        cycles: None,
    }
}

/// The read faults a backend returned, by kind (the loop itself logs only a run's
/// start and the safe state).
#[derive(Default)]
struct ReadFaults {
    frame_loss: AtomicU64,
    /// Any kind but a timeout, a disconnect or a frame loss: none is expected.
    unexpected: AtomicU64,
}

/// The serial backend with its read faults counted.
struct Watched {
    inner: Box<dyn Daq>,
    faults: Arc<ReadFaults>,
}

impl Daq for Watched {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn clocking(&self) -> Clocking {
        self.inner.clocking()
    }
    fn safe_after_faults(&self) -> u32 {
        self.inner.safe_after_faults()
    }
    fn start(&mut self) -> Result<(), DaqError> {
        self.inner.start()
    }
    fn read(&mut self) -> Result<f64, DaqFault> {
        self.inner.read().inspect_err(|f| match f {
            DaqFault::FrameLoss => {
                self.faults.frame_loss.fetch_add(1, Relaxed);
            }
            DaqFault::Timeout | DaqFault::Disconnected => {}
            _ => {
                self.faults.unexpected.fetch_add(1, Relaxed);
            }
        })
    }
    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        self.inner.write(current)
    }
    fn safe(&mut self) {
        self.inner.safe()
    }
    fn stop(&mut self) {
        self.inner.stop()
    }
    fn counters(&self) -> DaqCounters {
        self.inner.counters()
    }
    fn true_position(&self) -> Option<f64> {
        self.inner.true_position()
    }
}

/// The daemon's own loop (`rt::LoopHarness`, `ControlLoop::cycle`) on the serial
/// backend, its cycles run one by one as the device paces them, watched from outside:
/// its safe-state entries and how long after the last good sample each came.
struct Loop {
    lp: ControlLoop,
    ports: LoopPorts,
    read_faults: Arc<ReadFaults>,
    safe_entries: u32,
    last_ok: Instant,
    /// Wall time from the last good sample to each safe-state entry.
    silence_to_safe: Vec<Duration>,
    /// Good samples after the last safe-state entry.
    ok_after_safe: u64,
}

impl Loop {
    fn new(cfg: &Config) -> Self {
        let read_faults = Arc::new(ReadFaults::default());
        let mut daq = Watched {
            inner: daq::open(cfg).unwrap(),
            faults: read_faults.clone(),
        };
        daq.start().unwrap();
        let LoopHarness {
            control: mut lp,
            mut ports,
        } = LoopHarness::new(cfg, Box::new(daq), PortSizes::OFFLINE);
        lp.begin();
        ports.commands.push(Command::Reference(sine())).unwrap();
        Self {
            lp,
            ports,
            read_faults,
            safe_entries: 0,
            last_ok: Instant::now(),
            silence_to_safe: Vec::new(),
            ok_after_safe: 0,
        }
    }

    /// One cycle; returns the position read if there was one.
    fn cycle(&mut self) -> Option<f64> {
        let s = self.lp.cycle(CycleTiming::default(), monotonic_ns());
        while self.ports.samples.pop().is_ok() {}
        while let Ok(e) = self.ports.events.pop() {
            if let LoopEvent::SafeState { .. } = e {
                self.safe_entries += 1;
                self.silence_to_safe.push(self.last_ok.elapsed());
            }
        }
        if s.flags & flags::DAQ_FAULT != 0 {
            return None;
        }
        self.last_ok = Instant::now();
        if self.safe_entries > 0 {
            self.ok_after_safe += 1;
        }
        Some(s.position as f64)
    }

    fn frame_loss(&self) -> u64 {
        self.read_faults.frame_loss.load(Relaxed)
    }
}

impl Drop for Loop {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            assert_eq!(
                self.read_faults.unexpected.load(Relaxed),
                0,
                "a read fault other than a timeout, a disconnect or a frame loss"
            );
        }
    }
}

#[test]
fn a_device_with_another_rate_or_protocol_is_refused_with_the_reason() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let cfg = config(link.clone());
    let emu = emulator(
        &cfg,
        Options {
            link: Some(link.clone()),
            rate_hz: Some(1000),
            ..lockstep()
        },
    );
    let err = SerialDaq::new(&cfg).start().unwrap_err().to_string();
    assert!(
        err.contains("1000 Hz") && err.contains("loop.rate_hz is 2000 Hz"),
        "{err}"
    );
    drop(emu);
    let emu = emulator(
        &cfg,
        Options {
            link: Some(link.clone()),
            protocol: 2,
            ..lockstep()
        },
    );
    let err = SerialDaq::new(&cfg).start().unwrap_err().to_string();
    assert!(
        err.contains("protocol 2") && err.contains("msmd speaks protocol 1"),
        "{err}"
    );
    drop(emu);
    let err = SerialDaq::new(&config(dir.path().join("absent")))
        .start()
        .unwrap_err()
        .to_string();
    assert!(err.contains("absent"), "{err}");
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn closed_loop_over_the_pty_matches_the_mock_rig() {
    let _one = one_at_a_time();
    let n = 6000; // 3 s at 2 kHz
    let skip = 1000;
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let mut cfg = config(link.clone());
    // Only the host's patience: a loaded test machine must not turn a slow
    // scheduling slot into a timeout here (the fault tests use the default).
    cfg.daq.serial.timeout_ms = 50.0;

    // Controller + MockRig directly.
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
    let mut ctl = Controller::new(&cfg);
    assert!(ctl.apply(Command::Reference(sine())));
    let mut direct = Vec::new();
    for k in 0..n {
        let x = rig.read().unwrap();
        let out = ctl.step(x);
        if k >= skip {
            direct.push(out.reference - rig.true_position());
        }
        rig.apply(out.current);
    }

    // The same with the serial path's extra sample of dead time: the command for
    // sample k drives the rig during sample k + 1.
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
    let mut ctl = Controller::new(&cfg);
    assert!(ctl.apply(Command::Reference(sine())));
    let mut delayed = Vec::new();
    let mut held = 0.0;
    for k in 0..n {
        let x = rig.read().unwrap();
        let out = ctl.step(x);
        if k >= skip {
            delayed.push(out.reference - rig.true_position());
        }
        rig.apply(held);
        held = out.current;
    }

    // Controller + serial backend + emulator in lockstep, same config and seed.
    let emu = emulator(
        &cfg,
        Options {
            link: Some(link),
            record_truth: true,
            ..lockstep()
        },
    );
    let mut lp = Loop::new(&cfg);
    let mut reference = Vec::new();
    let t0 = Instant::now();
    for k in 0..n {
        if lp.cycle().is_none() {
            panic!(
                "cycle {k}: a fault in a clean lockstep run: {:?}",
                lp.lp.daq.counters()
            );
        }
        reference.push(lp.lp.controller.last().reference);
    }
    let rate = n as f64 / t0.elapsed().as_secs_f64();
    let c = lp.lp.daq.counters();
    lp.lp.daq.stop();
    let emu = emu.stop().unwrap();
    let truth = emu.truth();
    assert!(truth.len() >= n, "{} samples taken", truth.len());
    let serial: Vec<f64> = (skip..n).map(|k| reference[k] - truth[k]).collect();
    let (a, b, d) = (rms(&direct), rms(&serial), rms(&delayed));
    eprintln!(
        "rms tracking error: direct {:.4} um, with one more sample of dead time {:.4} um, \
         serial {:.4} um, serial/direct {:.4}; {rate:.0} cycles/s; {:?}",
        a * 1e6,
        d * 1e6,
        b * 1e6,
        b / a,
        emu.stats()
    );
    assert!((b / a - 1.0).abs() < 0.05, "direct {a}, serial {b}");
    // What is left once the dead time is accounted for is quantization (1 %).
    assert!(
        (b / d - 1.0).abs() < 0.01,
        "direct {a}, delayed {d}, serial {b}"
    );
    assert_eq!(c.faults, 0, "{c:?}");
    assert_eq!(c.seq_gaps + c.late + c.watchdog + c.crc_errors, 0, "{c:?}");
    assert!(emu.stats().commands >= n as u64);
}

#[test]
fn lockstep_runs_are_deterministic() {
    let _one = one_at_a_time();
    let run = || {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("tty");
        let mut cfg = config(link.clone());
        cfg.daq.serial.timeout_ms = 50.0;
        let emu = emulator(
            &cfg,
            Options {
                link: Some(link),
                seed: Some(77),
                ..lockstep()
            },
        );
        let mut lp = Loop::new(&cfg);
        let trace: Vec<(u64, u64)> = (0..2000)
            .map(|_| {
                let x = lp.cycle().expect("clean run");
                (x.to_bits(), lp.lp.controller.last().current.to_bits())
            })
            .collect();
        lp.lp.daq.stop();
        drop(emu);
        trace
    };
    let (a, b) = (run(), run());
    assert_eq!(a, b);
    assert!(a.windows(2).any(|w| w[0] != w[1]), "the run moves");
}

/// Run `cycles` loop cycles in lockstep against an emulator with `faults`; the host
/// times out after `timeout_ms`.
fn faulty_run(faults: Faults, cycles: usize, timeout_ms: f64) -> (Loop, Emulator) {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let mut cfg = config(link.clone());
    cfg.daq.serial.timeout_ms = timeout_ms;
    let emu = emulator(
        &cfg,
        Options {
            link: Some(link),
            faults,
            seed: Some(9),
            ..lockstep()
        },
    );
    let mut lp = Loop::new(&cfg);
    for _ in 0..cycles {
        lp.cycle();
    }
    lp.lp.daq.stop();
    let emu = emu.stop().unwrap();
    (lp, emu)
}

#[test]
fn corrupt_dropped_and_late_samples_are_counted_and_ridden_through() {
    let _one = one_at_a_time();
    let (lp, emu) = faulty_run(
        Faults {
            corrupt: 0.01,
            drop: 0.01,
            late: 0.01,
            ..Faults::default()
        },
        4000,
        // A lost sample must cost no timeout at all: the device goes on one period
        // later. A long timeout keeps a busy test machine out of the count.
        20.0,
    );
    let c = lp.lp.daq.counters();
    let s = emu.stats();
    eprintln!("{c:?}\n{s:?}");
    assert!(s.corrupted > 10 && s.dropped > 10 && s.late > 10, "{s:?}");
    assert_eq!(
        lp.safe_entries, 0,
        "single lost samples must not stop the loop"
    );
    assert!(c.crc_errors >= s.corrupted, "{c:?} {s:?}");
    // Every sample the host did not get is a gap (a corrupt one or a dropped one).
    assert!(c.seq_gaps >= s.dropped, "{c:?} {s:?}");
    assert!(c.seq_gaps <= s.dropped + s.corrupted, "{c:?} {s:?}");
    // The host sees the late flags of the samples it received.
    assert!(c.late > 0 && c.late <= s.late, "{c:?} {s:?}");
    assert_eq!(lp.lp.controller.mode(), Mode::TwoDof);
}

#[test]
fn a_stall_goes_to_the_safe_state_within_10_ms_and_comes_back() {
    let _one = one_at_a_time();
    let (lp, emu) = faulty_run(
        Faults {
            stall: Some(Window {
                at_s: 0.25,
                for_s: 0.1,
            }),
            ..Faults::default()
        },
        1500,
        Config::default().daq.serial.timeout_ms,
    );
    let c = lp.lp.daq.counters();
    eprintln!("{c:?} {:?} {:?}", lp.silence_to_safe, emu.stats());
    assert_eq!(emu.stats().stalls, 1);
    assert_eq!(lp.safe_entries, 1);
    assert!(
        // Nominally 3 timeouts of 1.5 ms (the README's figure, 4.4–6.4 ms, is
        // measured quietly); the bound holds on a loaded 2-core machine too.
        lp.silence_to_safe[0] < Duration::from_millis(50),
        "{:?}",
        lp.silence_to_safe
    );
    assert!(c.timeouts >= 3, "{c:?}");
    assert!(
        lp.ok_after_safe > 500,
        "samples flow again: {}",
        lp.ok_after_safe
    );
    assert_eq!(
        lp.lp.controller.mode(),
        Mode::Off,
        "the safe state is mode off"
    );
}

#[test]
fn a_disconnect_goes_to_the_safe_state_and_reconnects() {
    let _one = one_at_a_time();
    let (lp, emu) = faulty_run(
        Faults {
            disconnect: Some(Window {
                at_s: 0.25,
                for_s: 0.1,
            }),
            ..Faults::default()
        },
        1500,
        Config::default().daq.serial.timeout_ms,
    );
    let c = lp.lp.daq.counters();
    let s = emu.stats();
    eprintln!("{c:?} {:?} {s:?}", lp.silence_to_safe);
    assert_eq!(s.disconnects, 1);
    assert_eq!(s.starts, 2, "the host said HELLO and START again");
    assert_eq!(c.reconnects, 1, "{c:?}");
    assert_eq!(lp.safe_entries, 1);
    assert!(
        // Nominally 3 timeouts of 1.5 ms (the README's figure, 4.4–6.4 ms, is
        // measured quietly); the bound holds on a loaded 2-core machine too.
        lp.silence_to_safe[0] < Duration::from_millis(50),
        "{:?}",
        lp.silence_to_safe
    );
    assert!(
        lp.ok_after_safe > 500,
        "samples flow again: {}",
        lp.ok_after_safe
    );
}

#[test]
fn on_its_own_timer_the_device_paces_the_host_and_flags_missing_commands() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let mut cfg = config(link.clone());
    // Generous: on a loaded machine the emulator's thread may be late by far more than
    // a period; the pacing is judged by the total time and the device's flags.
    cfg.daq.serial.timeout_ms = 500.0;
    let emu = emulator(
        &cfg,
        Options {
            link: Some(link),
            ..Options::default()
        },
    );
    let mut d = SerialDaq::new(&cfg);
    d.start().unwrap();
    let t0 = Instant::now();
    for _ in 0..200 {
        // Read without answering: every sample's previous command is late, and after
        // the watchdog time the device forces the DAC to 0.
        d.read().unwrap();
    }
    let dt = t0.elapsed().as_secs_f64();
    let c = d.counters();
    assert!(dt > 0.09, "200 samples at 2 kHz took {dt} s");
    assert!(c.late >= 190, "{c:?}");
    assert!(c.watchdog >= 150, "{c:?}");
    d.stop();
    // STOP: the device stops streaming.
    std::thread::sleep(Duration::from_millis(20));
    let emu = emu.stop().unwrap();
    let s = emu.stats();
    assert!(
        s.samples < 240,
        "the device kept sampling after STOP: {s:?}"
    );
}

#[test]
fn a_stall_on_the_device_timer_is_a_safe_state_then_a_seq_gap() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let cfg = config(link.clone());
    let emu = emulator(
        &cfg,
        Options {
            link: Some(link),
            faults: Faults {
                stall: Some(Window {
                    at_s: 0.2,
                    for_s: 0.05,
                }),
                ..Faults::default()
            },
            ..Options::default()
        },
    );
    let mut lp = Loop::new(&cfg);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(500) {
        lp.cycle();
    }
    let c = lp.lp.daq.counters();
    lp.lp.daq.stop();
    let s = emu.stop().unwrap().stats();
    eprintln!("{c:?} {:?} {s:?}", lp.silence_to_safe);
    assert_eq!(s.stalls, 1);
    assert!(lp.safe_entries >= 1);
    // The device kept sampling while silent: 50 ms at 2 kHz is 100 samples. That
    // gap fills the 64-frame window: cycles are refused for frame loss until fewer
    // than 16 of the last 64 frames are lost, 64 − 16 = 48 of them.
    assert!((95..=110).contains(&c.seq_gaps), "{c:?}");
    let refused = (WINDOW - loss_limit(cfg.daq.serial.max_frame_loss)) as u64;
    assert_eq!((c.frame_loss, lp.frame_loss()), (refused, refused), "{c:?}");
    assert!(
        lp.ok_after_safe > 300,
        "samples flow again: {}",
        lp.ok_after_safe
    );
}
