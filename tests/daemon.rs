//! The real `msmd` binary with the mock backend on a temporary socket.

mod common;

use common::daemon::{msmctl, python_check, Daemon};
use msmd::log::reader::LogReader;
use serde_json::Value;
use std::time::{Duration, Instant};

fn ok(v: &Value) -> &Value {
    assert_eq!(v["ok"], true, "refused: {v}");
    v
}

fn code(v: &Value) -> &str {
    assert_eq!(v["ok"], false, "accepted: {v}");
    v["error"]["code"].as_str().unwrap()
}

fn samples(file: &std::path::Path) -> Vec<msmd::sample::Sample> {
    LogReader::open(file)
        .unwrap()
        .samples()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

#[test]
fn a_ten_second_run_logs_every_sample() {
    let mut d = Daemon::start("");
    // From READY: the loop has run at least as long as the test waits from here.
    let started = Instant::now();
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":1}"#));
    std::thread::sleep(Duration::from_secs(5).saturating_sub(started.elapsed()));
    ok(&d.req(r#"{"cmd":"step","value":2.5e-4}"#));
    std::thread::sleep(Duration::from_secs(10).saturating_sub(started.elapsed()));
    let status = ok(&d.req(r#"{"cmd":"status"}"#)).clone();
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let logs = d.logs();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let s = samples(&logs[0]);
    let n = s.len() as u64;
    // At least 10 s at 2 kHz, less what a hypervisor stall on a shared VM costs.
    assert!(n >= 19_000, "{n} samples in a run of at least 10 s");
    // Every sample of the run at 2 kHz, judged on the samples' own wall-clock stamps
    // (how long the start and the stop took under load does not matter).
    let span_s = (s[s.len() - 1].log_time_ns - s[0].log_time_ns) as f64 * 1e-9;
    let rate = (n - 1) as f64 / span_s;
    assert!(
        // 2 kHz; a hypervisor stall on this shared VM costs its missed periods.
        (rate - 2000.0).abs() < 100.0,
        "{n} samples in {span_s:.3} s: {rate:.1} Hz"
    );
    if let Some(py) = python_check(&logs[0]) {
        assert_eq!(py["samples"].as_u64(), Some(n), "{py}");
        assert_eq!(py["seq_gaps"].as_u64(), Some(0), "{py}");
        assert_eq!(py["has_summary"], true, "{py}");
    }
    assert_eq!(status["log"]["dropped"].as_u64(), Some(0), "{status}");
    assert!(s.iter().enumerate().all(|(i, s)| s.seq == i as u64));
    // The sine, then the step, show up in the reference.
    let during_sine: Vec<f32> = s
        .iter()
        .filter(|x| x.t > 1.0 && x.t < 4.0)
        .map(|x| x.reference)
        .collect();
    let (lo, hi) = during_sine
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(
        (lo - 1e-4).abs() < 2e-6 && (hi - 3e-4).abs() < 2e-6,
        "sine {lo}..{hi}"
    );
    assert!(s
        .iter()
        .rev()
        .skip(5)
        .take(1000)
        .all(|x| x.reference == 2.5e-4_f32));
    assert_eq!(s.last().unwrap().current, 0.0);
    // The daemon's log re-simulates bit for bit (docs/cli.md, `replay --resim`).
    let out = msmctl(&["replay", "--resim", "--json", logs[0].to_str().unwrap()]);
    assert!(out.status.success(), "{out:?}");
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let resim = &report[0]["resim"];
    assert_eq!(resim["cycles"].as_u64(), Some(n), "{resim}");
    assert_eq!(resim["mismatches"], 0, "{resim}");
    assert_eq!(
        (&resim["gap_cycles"], &resim["refused_commands"]),
        (&Value::from(0), &Value::from(0)),
        "{resim}"
    );
}

#[test]
fn every_refusal_gets_its_code_and_changes_nothing() {
    let d = Daemon::start("");
    let mut c = d.client();
    ok(&c.req(r#"{"cmd":"mode","mode":"pi"}"#));
    ok(&c.req(r#"{"cmd":"step","value":1e-4}"#));
    let before = ok(&c.req(r#"{"cmd":"status"}"#)).clone();
    let t0 = Instant::now();
    let cases = [
        ("{not json", "parse_error"),
        (r#"[1,2,3]"#, "parse_error"),
        (r#"{"cmd":"fly"}"#, "unknown_command"),
        (r#"{"nocmd":1}"#, "invalid_argument"),
        (r#"{"cmd":"step","value":NaN}"#, "parse_error"),
        (r#"{"cmd":"step","value":"NaN"}"#, "invalid_argument"),
        (r#"{"cmd":"step","value":1e999}"#, "parse_error"),
        (r#"{"cmd":"step","value":0.01}"#, "out_of_range"),
        (r#"{"cmd":"step","value":-1e-4}"#, "out_of_range"),
        (r#"{"cmd":"step","value":"200um"}"#, "invalid_argument"),
        (r#"{"cmd":"step"}"#, "invalid_argument"),
        (r#"{"cmd":"mode","mode":"turbo"}"#, "invalid_argument"),
        (r#"{"cmd":"mode","mode":3}"#, "invalid_argument"),
        (
            r#"{"cmd":"sine","offset":2e-4,"amplitude":3e-4,"frequency":1}"#,
            "out_of_range",
        ),
        (
            r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":5000}"#,
            "out_of_range",
        ),
        (r#"{"cmd":"gains","kp":-1,"ki":1}"#, "out_of_range"),
        (r#"{"cmd":"gains","kp":true,"ki":1}"#, "invalid_argument"),
        (r#"{"cmd":"record","action":"pause"}"#, "invalid_argument"),
        (r#"{"cmd":"subscribe","rate_hz":-5}"#, "out_of_range"),
    ];
    for (line, expect) in cases {
        let r = c.req(line);
        let got = r["error"]["code"].as_str().unwrap_or("accepted");
        assert_eq!(got, expect, "{line} → {r}");
        assert!(r["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()));
    }
    let r = c.req(r#"{"cmd":"fly","id":42}"#);
    assert_eq!(r["id"], 42);
    assert_eq!(code(&r), "unknown_command");
    // A window long enough that the two status round trips do not matter.
    std::thread::sleep(Duration::from_secs(1));
    let after = ok(&c.req(r#"{"cmd":"status"}"#)).clone();
    let elapsed = t0.elapsed().as_secs_f64();
    assert_eq!(before["mode"], after["mode"]);
    assert_eq!(before["reference"], after["reference"]);
    let cycles = |v: &Value| v["loop"]["cycles"].as_u64().unwrap() as f64;
    let rate = (cycles(&after) - cycles(&before)) / elapsed;
    assert!(
        (1900.0..2100.0).contains(&rate),
        "loop rate {rate} Hz during the refusals"
    );
    // An over-long line: invalid_argument, then the connection closes.
    let mut c2 = d.client();
    let long = format!(
        "{{\"cmd\":\"status\",\"pad\":\"{}\"}}\n",
        "x".repeat(70 * 1024)
    );
    c2.send_raw(long.as_bytes());
    assert_eq!(code(&c2.read_line().unwrap()), "invalid_argument");
    assert!(
        c2.read_line().is_none(),
        "the connection stays open after an over-long line"
    );
}

#[test]
fn sigterm_finishes_the_log_and_leaves_zero_amps() {
    let mut d = Daemon::start("");
    ok(&d.req(r#"{"cmd":"mode","mode":"current"}"#));
    ok(&d.req(r#"{"cmd":"step","value":2.0}"#));
    std::thread::sleep(Duration::from_millis(1500));
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let file = &d.logs()[0];
    assert!(LogReader::open(file).unwrap().is_complete());
    if let Some(py) = python_check(file) {
        assert_eq!(py["has_summary"], true, "{py}");
    }
    let s = samples(file);
    assert!(s.iter().any(|x| x.current == 2.0));
    assert_eq!(s.last().unwrap().current, 0.0);
    assert_eq!(s.last().unwrap().mode, msmd::control::Mode::Off);
}

#[test]
fn kill_9_loses_at_most_the_unflushed_window() {
    let mut d = Daemon::start("[log]\nflush_ms = 500\n");
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":2}"#));
    std::thread::sleep(Duration::from_millis(2600));
    let cycles = d.req(r#"{"cmd":"status"}"#)["loop"]["cycles"]
        .as_u64()
        .unwrap();
    d.signal(libc::SIGKILL);
    d.wait();
    let file = d.logs()[0].clone();
    let out = file.with_extension("recovered.mcap");
    let r = msmctl(&[
        "log",
        "recover",
        file.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let s = samples(&out);
    assert!(s.iter().enumerate().all(|(i, s)| s.seq == i as u64));
    // Everything up to the last flush: at most flush_ms (+ one flush period of slack).
    let lost = cycles.saturating_sub(s.len() as u64);
    assert!(lost <= 2 * 1000, "lost {lost} of {cycles} samples");
    assert!(LogReader::open(&out).unwrap().is_complete());
    if let Some(py) = python_check(&out) {
        assert_eq!(py["has_summary"], true, "{py}");
    }
}

#[test]
fn bad_config_is_refused_with_the_key_named() {
    for (toml, key) in [
        ("[control]\ncurrent_max = 7.5\n", "control.current_max"),
        ("[loop]\nrate_hz = 0\n", "loop.rate_hz"),
        ("[control]\nkp = nan\n", "control.kp"),
        ("[control]\nturbo = true\n", "turbo"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, toml).unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_msmd"))
            .args(["--check-config", "--config", path.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(key), "{key}: {err}");
    }
}

#[test]
fn status_says_the_own_timer_drives_the_loop_and_measures_its_rate() {
    let d = Daemon::start("");
    let t = Instant::now();
    let lp = loop {
        let s = d.req(r#"{"cmd":"status"}"#);
        if s["loop"]["measured_rate_hz"].is_f64() {
            break s["loop"].clone();
        }
        assert!(t.elapsed() < Duration::from_secs(20), "{s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(lp["clock"], "timer", "{lp}");
    let r = lp["measured_rate_hz"].as_f64().unwrap();
    // Overruns skip periods; a loaded machine loses a few, never gains.
    // About 2000 Hz: a stall on a shared VM lowers one second's count, a late first
    // wake raises it a little; a lockstep-like rate would be far above.
    assert!(r > 1000.0 && r < 2300.0, "{lp}");
    assert!(lp["wake_latency_us"]["p99"].is_f64(), "{lp}");
}
