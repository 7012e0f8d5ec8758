//! `msmctl emulate serial` as a user runs it: prints the pty path (one line), keeps
//! the link, serves protocol 1, refuses bad fault specs, exits on SIGTERM.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use msmd::config::{Backend, Config};
use msmd::daq::serial::SerialDaq;
use msmd::daq::Daq;

#[test]
fn emulate_serial_prints_its_pty_and_serves_a_host() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("msm-tty");
    let mut child = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["emulate", "serial", "--lockstep", "--seed", "3", "--link"])
        .arg(&link)
        .args(["--fault", "drop=0.01"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let tty = line.trim();
    assert!(tty.starts_with("/dev/pts/"), "{line:?}");
    assert_eq!(std::fs::read_link(&link).unwrap().to_str().unwrap(), tty);

    let mut cfg = Config::default();
    cfg.daq.backend = Backend::Serial;
    cfg.daq.serial.port = link.clone();
    cfg.daq.serial.timeout_ms = 50.0;
    let mut d = SerialDaq::new(&cfg);
    d.start().unwrap();
    assert_eq!(d.device().unwrap().rate_hz, 2000);
    let mut ok = 0;
    for _ in 0..1000 {
        if d.read().is_ok() {
            ok += 1;
        }
        d.write(1.0).unwrap();
    }
    let c = d.counters();
    d.stop();
    assert_eq!(ok, 1000, "{c:?}");
    assert!(c.seq_gaps > 0, "the drop fault reaches the host: {c:?}");

    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("samples"), "{err}");
    assert!(!link.exists(), "the link is removed at exit");
}

#[test]
fn bad_fault_specs_are_refused_with_the_reason() {
    for (spec, want) in [
        ("corrupt=2", "probability"),
        ("stall=1s", "AT+FOR"),
        ("melt=1", "unknown fault `melt`"),
        ("drop", "KIND=VALUE"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_msmctl"))
            .args(["emulate", "serial", "--fault", spec])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{spec}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{spec}: {err}");
    }
}
