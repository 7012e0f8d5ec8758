//! The real `msmd` binary with the serial backend, in lockstep with the device
//! emulator over a pseudo-terminal: the same closed-loop result as
//! `msmctl simulate`, and a stalled device ends in the safe state within 10 ms.

mod common;

use common::daemon::{msmctl, Daemon};
use msmd::log::reader::LogReader;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

const SINE: &str = "sine:offset=200um,amplitude=150um,frequency=1Hz";

/// One daemon–emulator pair at a time: two pairs on a 2-core machine would compete
/// for the cores and turn the timing under test into the test machine's.
static ONE_PAIR_AT_A_TIME: Mutex<()> = Mutex::new(());

/// The emulator (tests/common/emulator.rs) holding this file's turn while it runs.
struct Emulator {
    _emu: common::emulator::Emulator,
    _turn: MutexGuard<'static, ()>,
}

fn emulator(link: &Path, extra: &[&str]) -> Emulator {
    let turn = ONE_PAIR_AT_A_TIME
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    Emulator {
        _emu: common::emulator::emulator(link, extra),
        _turn: turn,
    }
}

fn config(link: &Path) -> String {
    format!(
        "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"{}\"\n[control]\nmode = \"2dof\"\nreference = \"{SINE}\"\n",
        link.display()
    )
}

/// RMS of reference − position over seq in `range`.
fn rms(file: &Path, range: std::ops::Range<u64>) -> f64 {
    let (mut n, mut sum) = (0u64, 0.0);
    for s in LogReader::open(file).unwrap().samples() {
        let s = s.unwrap();
        if range.contains(&s.seq) {
            let e = s.reference as f64 - s.position as f64;
            sum += e * e;
            n += 1;
        }
    }
    assert_eq!(n, range.end - range.start, "{file:?} misses samples");
    (sum / n as f64).sqrt()
}

fn wait_cycles(d: &Daemon, cycles: u64, limit: Duration) -> serde_json::Value {
    let t = Instant::now();
    loop {
        let s = d.req(r#"{"cmd":"status"}"#);
        if s["loop"]["cycles"].as_u64().unwrap() >= cycles {
            return s;
        }
        assert!(
            t.elapsed() < limit,
            "only {} cycles: {s}",
            s["loop"]["cycles"]
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `msmd` on the serial backend against an emulator started with `fault`, run
/// until `cycles`; the emulator is kept alive with the daemon.
struct FaultyRun {
    d: Daemon,
    status: serde_json::Value,
    _emu: Emulator,
}

fn faulty_run(fault: &str, cycles: u64) -> FaultyRun {
    faulty_run_with(fault, cycles, "")
}

/// [`faulty_run`] with `extra` appended to the daemon's config.
fn faulty_run_with(fault: &str, cycles: u64, extra: &str) -> FaultyRun {
    let dir = tempfile::tempdir().unwrap();
    let link: PathBuf = dir.path().join("tty");
    let emu = emulator(&link, &["--fault", fault]);
    let d = Daemon::start_in(dir, &format!("{}{extra}", config(&link)));
    let status = wait_cycles(&d, cycles, Duration::from_secs(60));
    FaultyRun {
        d,
        status,
        _emu: emu,
    }
}

/// The samples of the daemon's log after SIGTERM (which must exit 0).
fn finish(run: &mut FaultyRun) -> Vec<msmd::sample::Sample> {
    let (code, err) = run.d.terminate();
    assert_eq!(code, Some(0), "{err}");
    LogReader::open(&run.d.logs()[0])
        .unwrap()
        .samples()
        .map(|s| s.unwrap())
        .collect()
}

/// The first sample in the safe state and the time since the last sample that
/// arrived before the run of failed cycles leading to it, s.
fn safe_state_delay(samples: &[msmd::sample::Sample]) -> (usize, f64) {
    let (fault, safe) = (
        msmd::control::flags::DAQ_FAULT,
        msmd::control::flags::SAFE_STATE,
    );
    let at = samples.iter().position(|s| s.flags & safe != 0).unwrap();
    let last_good = samples[..at]
        .iter()
        .rposition(|s| s.flags & fault == 0)
        .unwrap();
    let silent = (samples[at].log_time_ns - samples[last_good].log_time_ns) as f64 * 1e-9;
    (at, silent)
}

#[test]
fn lockstep_over_a_pty_matches_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let link: PathBuf = dir.path().join("tty");
    // Lockstep is exact only while every command beats the device's wait
    // (1.5 × timeout_ms): a generous timeout keeps a loaded machine from adding
    // late commands, which would change the closed loop.
    let slow = "[daq.serial]\ntimeout_ms = 50.0\n";
    let emu_cfg = dir.path().join("emulator.toml");
    std::fs::write(&emu_cfg, slow).unwrap();
    let _emu = emulator(&link, &["--config", emu_cfg.to_str().unwrap()]);
    let mut d = Daemon::start(&format!("{}{slow}", config(&link)));
    let t0 = Instant::now();
    let status = wait_cycles(&d, 24_000, Duration::from_secs(60));
    let wall = t0.elapsed().as_secs_f64();
    assert_eq!(status["realtime"]["fifo"], true, "{status}");
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let daemon_log = d.logs()[0].clone();
    let sim = dir.path().join("sim.mcap");
    let out = msmctl(&[
        "simulate",
        "--mode",
        "2dof",
        "-r",
        &format!("{SINE},for=12s"),
        "--out",
        sim.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let a = rms(&daemon_log, 2_000..24_000);
    let b = rms(&sim, 2_000..24_000);
    println!(
        "RMS error: daemon over serial {:.3} um, simulate {:.3} um (ratio {:.3}); {:.0} cycles/s in lockstep",
        a * 1e6,
        b * 1e6,
        a / b,
        status["loop"]["cycles"].as_f64().unwrap() / wall
    );
    assert!((a / b - 1.0).abs() < 0.05, "daemon {a} vs simulate {b}");
    assert_eq!(status["daq"]["faults"]["late"], 0, "{status}");
}

#[test]
fn a_stalled_device_ends_in_the_safe_state_within_10_ms_and_the_loop_runs_on() {
    let mut run = faulty_run("stall=2s+200ms", 8_000);
    let s = run.d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "off", "{s}");
    assert_eq!(s["safe_state"], true, "{s}");
    assert!(s["daq"]["faults"]["timeouts"].as_u64().unwrap() >= 3, "{s}");
    let samples = finish(&mut run);
    // Timeouts are timeout_ms (1.5 ms) each; the safe state follows the third.
    let (safe, silent) = safe_state_delay(&samples);
    println!("safe state {:.1} ms after the last sample", silent * 1e3);
    assert!(
        silent <= 0.010,
        "safe state {silent} s after the device fell silent"
    );
    assert_eq!(samples[safe].current, 0.0);
    // The device came back: samples flow again after the stall, in mode off.
    let fault = msmd::control::flags::DAQ_FAULT;
    assert!(
        samples[safe..]
            .iter()
            .filter(|s| s.flags & fault == 0)
            .count()
            > 1000
    );
}

#[test]
fn one_percent_corrupt_frames_are_counted_and_ridden_through() {
    // In lockstep a frame whose damage hides its delimiter takes the next one with
    // it, and the emulator then waits 1.5 × timeout_ms for a command the host cannot
    // send: now and then a timeout, and on this 2-core VM (the pty's flush work
    // shares the cores) sometimes three in a row, which is the stall rule's business,
    // tested above. Here the corruption itself must be ridden through, so the stall
    // rule is widened to 20 and the frame-loss rule must not trip.
    let mut run = faulty_run_with(
        "corrupt=0.01",
        12_000,
        "[daq.serial]\nsafe_after_timeouts = 20\n",
    );
    let s = run.status.clone();
    assert_eq!(s["mode"], "2dof", "{s}");
    assert_eq!(s["safe_state"], false, "{s}");
    let faults = &s["daq"]["faults"];
    let crc = faults["crc_errors"].as_u64().unwrap();
    assert!(crc > 30, "{crc} CRC errors counted: {s}");
    assert_eq!(faults["frame_loss"], 0, "{s}");
    finish(&mut run);
    let e = rms(&run.d.logs()[0], 4_000..12_000);
    println!("RMS error with 1 % corrupt frames: {:.2} um", e * 1e6);
    assert!(e < 10e-6, "RMS error {e} m with 1 % corrupt frames");
}

#[test]
fn thirty_percent_corrupt_frames_end_in_the_safe_state_within_10_ms() {
    // A link that loses 30 % of its frames still delivers most samples, but is unfit
    // to close a loop over: once daq.serial.max_frame_loss (25 %) of the last 64
    // frames are lost the loop goes to its safe state (mode off, 0 A) and runs on
    // there, counting.
    let mut run = faulty_run("corrupt=0.3", 12_000);
    let s = run.status.clone();
    assert_eq!(s["mode"], "off", "{s}");
    assert_eq!(s["safe_state"], true, "{s}");
    let faults = &s["daq"]["faults"];
    assert!(faults["crc_errors"].as_u64().unwrap() > 1000, "{s}");
    assert!(faults["frame_loss"].as_u64().unwrap() >= 1, "{s}");
    let samples = finish(&mut run);
    let (at, silent) = safe_state_delay(&samples);
    println!(
        "30 % corrupt: safe state at seq {} ({:.1} ms after the first sample), {:.1} ms after the last good one",
        samples[at].seq,
        (samples[at].log_time_ns - samples[0].log_time_ns) as f64 * 1e-6,
        silent * 1e3
    );
    let events = LogReader::open(&run.d.logs()[0]).unwrap().events().unwrap();
    assert!(
        events.iter().any(|(_, e)| e["reason"] == "frame_loss"),
        "no frame-loss safe state among {events:?}"
    );
    assert!(
        silent <= 0.010,
        "safe state {silent} s after the last good sample"
    );
    assert_eq!(samples[at].current, 0.0);
    assert!(samples[at..]
        .iter()
        .all(|s| s.current == 0.0 && s.mode == msmd::control::Mode::Off));
}

#[test]
fn status_says_the_device_drives_the_loop_in_lockstep_and_has_no_wake_latency() {
    let dir = tempfile::tempdir().unwrap();
    let link: PathBuf = dir.path().join("tty");
    let _emu = emulator(&link, &[]);
    let mut d = Daemon::start(&config(&link));
    // A whole second of cycles before the rate is measured.
    let t = Instant::now();
    let status = loop {
        let s = d.req(r#"{"cmd":"status"}"#);
        if s["loop"]["measured_rate_hz"].is_f64() {
            break s;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "{s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    let lp = &status["loop"];
    let measured = lp["measured_rate_hz"].as_f64().unwrap();
    assert!(measured > 2500.0, "lockstep runs faster than 2 kHz: {lp}");
    assert_eq!(lp["clock"], "lockstep", "{lp}");
    assert!(lp["wake_latency_us"].is_null(), "no wake latency: {lp}");
    assert_eq!(lp["rate_hz"], 2000.0, "the nominal rate stays: {lp}");
    let out = msmctl(&["--socket", d.socket.to_str().unwrap(), "status"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("lockstep") && text.contains("Hz measured"),
        "{text}"
    );
    assert!(text.contains("wake      n/a"), "{text}");
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
}
