//! The real `msmd` binary with the serial backend, in lockstep with the device
//! emulator over a pseudo-terminal (issue 4): the same closed-loop result as
//! `msmctl simulate`, and a stalled device ends in the safe state within 10 ms.

mod common;

use common::{msmctl, Daemon};
use msmd::log::reader::LogReader;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SINE: &str = "sine:offset=200um,amplitude=150um,frequency=1Hz";

struct Emulator(Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `msmctl emulate serial --lockstep` with the default rig, linked at `link`.
fn emulator(link: &Path, extra: &[&str]) -> Emulator {
    let mut child = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["emulate", "serial", "--lockstep", "--link"])
        .arg(link)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(
        line.trim().starts_with("/dev/pts/"),
        "emulator printed {line:?}"
    );
    Emulator(child)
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

#[test]
fn lockstep_over_a_pty_matches_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let link: PathBuf = dir.path().join("tty");
    let _emu = emulator(&link, &[]);
    let mut d = Daemon::start(&config(&link));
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
}

#[test]
fn a_stalled_device_ends_in_the_safe_state_within_10_ms_and_the_loop_runs_on() {
    let dir = tempfile::tempdir().unwrap();
    let link: PathBuf = dir.path().join("tty");
    let _emu = emulator(&link, &["--fault", "stall=2s+200ms"]);
    let mut d = Daemon::start(&config(&link));
    wait_cycles(&d, 8_000, Duration::from_secs(60));
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "off", "{s}");
    assert_eq!(s["safe_state"], true, "{s}");
    assert!(s["daq"]["faults"]["timeouts"].as_u64().unwrap() >= 3, "{s}");
    let (code, _) = d.terminate();
    assert_eq!(code, Some(0));
    let samples: Vec<_> = LogReader::open(&d.logs()[0])
        .unwrap()
        .samples()
        .map(|s| s.unwrap())
        .collect();
    let flags = msmd::control::flags::DAQ_FAULT;
    let first_fault = samples.iter().position(|s| s.flags & flags != 0).unwrap();
    let safe = samples
        .iter()
        .position(|s| s.flags & msmd::control::flags::SAFE_STATE != 0)
        .unwrap();
    // Timeouts are timeout_ms (2 ms) each; the safe state follows the third.
    let silent = (samples[safe].log_time_ns - samples[first_fault - 1].log_time_ns) as f64 * 1e-9;
    println!("safe state {:.1} ms after the last sample", silent * 1e3);

    assert!(
        silent <= 0.010,
        "safe state {silent} s after the device fell silent"
    );
    assert_eq!(samples[safe].current, 0.0);
    // The device came back: samples flow again after the stall, in mode off.
    assert!(
        samples[safe..]
            .iter()
            .filter(|s| s.flags & flags == 0)
            .count()
            > 1000
    );
}
