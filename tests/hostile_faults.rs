//! Hostile conditions against the real daemon: `kill -9` at random instants, a full
//! disk under the log directory, and DAQ faults on the mock and IIO backends.

mod common;

use common::daemon::{dac, iio_tree, msmctl, Daemon};
use msmd::log::reader::LogReader;
use msmd::rng::Rng;
use std::path::Path;
use std::time::{Duration, Instant};

fn iio_config(dev: &Path) -> String {
    format!(
        "[daq]\nbackend = \"iio\"\n[daq.iio]\ndevice = \"{}\"\nname = \"msm-test\"\n",
        dev.display()
    )
}

#[test]
fn kill_9_twenty_times_loses_only_the_unflushed_window_and_restarts_at_zero_amps() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    let mut rng = Rng::new(99);
    let mut files_seen = Vec::new();
    let log_dir = root.path().join("logs");
    for round in 0..20 {
        let dir = tempfile::tempdir().unwrap();
        let extra = format!(
            "{}[log]\ndir = \"{}\"\nflush_ms = 200\n",
            iio_config(&dev),
            log_dir.display()
        );
        let mut d = Daemon::start_in(dir, &extra);
        // The previous round left the DAC at 2 A (it died mid-run); this start sets 0 A.
        if round > 0 {
            assert_eq!(dac(&dev), 0, "round {round}: the restart did not leave 0 A");
        }
        assert_eq!(d.req(r#"{"cmd":"mode","mode":"current"}"#)["ok"], true);
        assert_eq!(d.req(r#"{"cmd":"step","value":2.0}"#)["ok"], true);
        let alive = 300 + rng.next_u64() % 700;
        std::thread::sleep(Duration::from_millis(alive));
        assert_eq!(
            dac(&dev),
            4000,
            "2 A at 5e-4 A/mV and scale 1 mV is code 4000"
        );
        d.signal(libc::SIGKILL);
        d.wait();
        let logs = mcaps(&log_dir);
        assert_eq!(
            logs.len(),
            round + 1,
            "a start overwrote or lost an earlier log"
        );
        for f in &files_seen {
            assert!(logs.contains(f), "{f:?} vanished");
        }
        files_seen = logs.clone();
    }
    for f in &files_seen {
        let out = f.with_extension("recovered.mcap");
        let r = msmctl(&[
            "log",
            "recover",
            f.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let n = LogReader::open(&out).unwrap().samples().count();
        // Alive ≥ 300 ms with flush_ms = 200: at least one flush made it to disk.
        assert!(n >= 100, "{f:?}: only {n} samples recovered");
    }
}

fn mcaps(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    v
}

fn mount_tmpfs(dir: &Path, size: &str) -> bool {
    std::fs::create_dir_all(dir).unwrap();
    std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
        .arg(dir)
        .status()
        .is_ok_and(|s| s.success())
}

struct Unmount<'a>(&'a Path);
impl Drop for Unmount<'_> {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(self.0)
            .status();
    }
}

#[test]
fn a_full_disk_stops_the_recorder_not_the_loop() {
    let root = tempfile::tempdir().unwrap();
    let logs = root.path().join("logs");
    if !mount_tmpfs(&logs, "4m") {
        // Mounting needs root: CI runs as root and must not skip this.
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: cannot mount a tmpfs (needs root)"
        );
        eprintln!("skipped: mounting a small tmpfs for the full-disk case needs root");
        return;
    }
    let _guard = Unmount(&logs);
    // Leave about 150 KiB free: a few seconds of samples.
    let filler = logs.join("filler");
    let free = nix::sys::statvfs::statvfs(&logs).unwrap();
    let avail = free.blocks_available() as u64 * free.fragment_size() as u64;
    std::fs::write(&filler, vec![1u8; (avail - 150 * 1024) as usize]).unwrap();
    let extra = format!("[log]\ndir = \"{}\"\nflush_ms = 100\n", logs.display());
    let d = Daemon::start(&extra);
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"2dof"}"#)["ok"], true);
    assert_eq!(
        d.req(r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":3}"#)["ok"],
        true
    );
    let t = Instant::now();
    let status = loop {
        let s = d.req(r#"{"cmd":"status"}"#);
        if !s["log"]["error"].is_null() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the disk never filled: {s}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(status["log"]["recording"], false, "{status}");
    let c0 = status["loop"]["cycles"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let s = d.req(r#"{"cmd":"status"}"#);
    assert!(
        s["loop"]["cycles"].as_u64().unwrap() >= c0 + 900,
        "the loop stalled with the disk full"
    );
    assert_eq!(s["mode"], "2dof");
    // Space returns; recording resumes on `record start`.
    std::fs::remove_file(&filler).unwrap();
    let r = d.req(r#"{"cmd":"record","action":"start"}"#);
    assert_eq!(r["ok"], true, "{r}");
    std::thread::sleep(Duration::from_millis(600));
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["log"]["recording"], true, "{s}");
    assert!(s["log"]["samples"].as_u64().unwrap() > 500, "{s}");
    drop(d);
}

#[test]
fn mock_dropouts_are_ridden_through_and_counted() {
    let d = Daemon::start("[daq.mock]\ndropout_rate = 0.01\n");
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"2dof"}"#)["ok"], true);
    assert_eq!(d.req(r#"{"cmd":"step","value":2e-4}"#)["ok"], true);
    std::thread::sleep(Duration::from_millis(1500));
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(
        s["mode"], "2dof",
        "single dropouts must not stop the loop: {s}"
    );
    let faults = s["daq"]["faults"]["faults"].as_u64().unwrap();
    assert!(
        (10..100).contains(&faults),
        "{faults} dropouts counted in ~3000 cycles at 1 %"
    );
}

#[test]
fn an_iio_file_that_vanishes_ends_in_the_safe_state_within_10_ms() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    let mut d = Daemon::start(&iio_config(&dev));
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"current"}"#)["ok"], true);
    assert_eq!(d.req(r#"{"cmd":"step","value":1.0}"#)["ok"], true);
    std::thread::sleep(Duration::from_millis(300));
    // Garbage in the ADC file: counted faults, ridden through while short (the safe
    // state comes after 20 failed cycles; a loaded machine may stretch the 3 ms).
    std::fs::write(dev.join("in_voltage0_raw"), "garbage\n").unwrap();
    std::thread::sleep(Duration::from_millis(3));
    std::fs::write(dev.join("in_voltage0_raw"), "1000\n").unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let s = d.req(r#"{"cmd":"status"}"#);
    let garbage_cycles = s["daq"]["faults"]["parse_errors"].as_u64().unwrap();
    assert!(garbage_cycles > 0, "{s}");
    if garbage_cycles < 20 {
        assert_eq!(s["mode"], "current", "ridden through: {s}");
    } else {
        assert_eq!(s["safe_state"], true, "{garbage_cycles} failed cycles: {s}");
        assert_eq!(d.req(r#"{"cmd":"mode","mode":"current"}"#)["ok"], true);
        assert_eq!(d.req(r#"{"cmd":"step","value":1.0}"#)["ok"], true);
    }
    // The ADC file vanishes for good: safe state (mode off, 0 A).
    std::fs::write(dev.join("in_voltage0_raw"), "").unwrap();
    std::fs::remove_file(dev.join("in_voltage0_raw")).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "off", "{s}");
    assert_eq!(dac(&dev), 0);
    let (code, _) = d.terminate();
    assert_eq!(code, Some(0));
    // In the log: from the first failed cycle to the safe state ≤ 10 ms (20 cycles).
    let file = &d.logs()[0];
    let s: Vec<_> = LogReader::open(file)
        .unwrap()
        .samples()
        .map(|s| s.unwrap())
        .collect();
    let last_ok = s
        .iter()
        .rposition(|x| {
            x.flags & msmd::control::flags::DAQ_FAULT == 0 && x.mode == msmd::control::Mode::Current
        })
        .unwrap();
    let safe = s
        .iter()
        .position(|x| x.seq > s[last_ok].seq && x.flags & msmd::control::flags::SAFE_STATE != 0)
        .unwrap();
    let dt = (s[safe].seq - s[last_ok].seq) as f64 / 2000.0;
    assert!(dt <= 0.0105, "safe state {dt} s after the DAQ fell silent");
    assert_eq!(s[safe].current, 0.0);
}
