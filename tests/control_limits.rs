//! The bounds that keep the loop stable, against the real `msmd` process on its
//! socket: gains above `control.kp_max` / `control.ki_max` / `control.ki_over_kp_max`,
//! references above `control.max_reference_hz`, and config values that would be
//! unsafe or fail at start.

mod common;

use common::daemon::Daemon;
use serde_json::Value;
use std::time::{Duration, Instant};

fn ok(v: &Value) -> &Value {
    assert_eq!(v["ok"], true, "refused: {v}");
    v
}

/// The refusal's code and message.
fn refusal(v: &Value) -> (&str, &str) {
    assert_eq!(v["ok"], false, "accepted: {v}");
    (
        v["error"]["code"].as_str().unwrap(),
        v["error"]["message"].as_str().unwrap(),
    )
}

/// Wait until the loop has run `n` more cycles (generous: a loaded machine may
/// overrun, the mock rig advances per cycle, so the dynamics are in cycles).
fn run_cycles(d: &Daemon, n: u64) -> Value {
    let cycles = |v: &Value| v["loop"]["cycles"].as_u64().unwrap();
    let start = cycles(ok(&d.req(r#"{"cmd":"status"}"#)));
    let t = Instant::now();
    loop {
        let s = ok(&d.req(r#"{"cmd":"status"}"#)).clone();
        if cycles(&s) >= start + n {
            return s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "the loop ran {} of {n} cycles in 120 s",
            cycles(&s) - start
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn gains_beyond_the_bounds_are_refused_and_the_loop_returns_to_tracking() {
    let d = Daemon::start("");
    let mut c = d.client();
    ok(&c.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&c.req(r#"{"cmd":"step","value":2e-4}"#));
    run_cycles(&d, 6000);

    // The sequence that used to wind the integrator to ~1e303 A.
    for (line, key) in [
        (r#"{"cmd":"gains","kp":1e308,"ki":0}"#, "control.kp_max"),
        (r#"{"cmd":"gains","kp":20001,"ki":0}"#, "control.kp_max"),
        (r#"{"cmd":"gains","kp":11300,"ki":1e12}"#, "control.ki_max"),
        (
            r#"{"cmd":"gains","kp":1000,"ki":306000}"#,
            "control.ki_over_kp_max",
        ),
    ] {
        let r = c.req(line);
        let (code, message) = refusal(&r);
        assert_eq!(code, "out_of_range", "{line} → {r}");
        assert!(message.contains(key), "{line}: {message}");
    }
    let s = ok(&c.req(r#"{"cmd":"status"}"#)).clone();
    assert_eq!(s["gains"]["kp"], 11300.0);
    assert_eq!(s["gains"]["ki"], 306000.0);

    // In bound but aggressive, then back to nominal.
    ok(&c.req(r#"{"cmd":"gains","kp":20000,"ki":306000}"#));
    run_cycles(&d, 4000);
    ok(&c.req(r#"{"cmd":"gains","kp":11300,"ki":306000}"#));
    run_cycles(&d, 6000);
    // Tracking again: the filtered position at the reference over half a second.
    let mut worst: f64 = 0.0;
    for _ in 0..10 {
        let s = run_cycles(&d, 100);
        assert_eq!(s["safe_state"], false, "{s}");
        assert_eq!(s["mode"], "2dof");
        let xf = s["position_filtered"].as_f64().unwrap();
        let current = s["current"].as_f64().unwrap();
        assert!(current > 0.1 && current < 4.9, "current {current} A: {s}");
        assert!(xf < s["limits"]["position_max"].as_f64().unwrap());
        worst = worst.max((xf - 2e-4).abs());
    }
    // Sensor noise 8 µm σ through the 10 Hz filter: a few µm at most.
    assert!(worst < 15e-6, "filtered position off by {worst} m");
}

#[test]
fn references_faster_than_the_bound_are_refused_naming_it() {
    let d = Daemon::start("");
    let mut c = d.client();
    ok(&c.req(r#"{"cmd":"mode","mode":"current"}"#));
    for (line, needle) in [
        (
            r#"{"cmd":"sine","offset":2.5,"amplitude":2.5,"frequency":999.9}"#,
            "control.max_reference_hz",
        ),
        (
            r#"{"cmd":"triangle","offset":2.5,"amplitude":2.5,"frequency":101}"#,
            "control.max_reference_hz",
        ),
        (
            r#"{"cmd":"chirp","offset":2.5,"amplitude":1,"f0":1,"f1":300,"duration":5}"#,
            "f1",
        ),
        (r#"{"cmd":"ramp","value":5,"rate":1e6}"#, "steepest slope"),
    ] {
        let r = c.req(line);
        let (code, message) = refusal(&r);
        assert_eq!(code, "out_of_range", "{line} → {r}");
        assert!(message.contains(needle), "{line}: {message}");
    }
    // Nothing was applied: still holding at 0 A.
    let s = ok(&c.req(r#"{"cmd":"status"}"#)).clone();
    assert_eq!(s["reference"], "hold");
    assert_eq!(s["current"], 0.0);
    // At the bound: accepted.
    ok(&c.req(r#"{"cmd":"sine","offset":1,"amplitude":0.5,"frequency":100}"#));
}

/// `msmd` with `toml` (plus a test socket and log dir) and `args`: its exit and stderr.
fn run_msmd(toml: &str, args: &[&str]) -> (bool, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("msmd.toml");
    let text = format!(
        "{toml}\n[log]\ndir = \"{}\"\n",
        dir.path().join("logs").display()
    );
    // A config's [socket] / [log] come from `toml` when it has them.
    let text = if toml.contains("[log]") {
        toml.to_string()
    } else {
        text
    };
    let text = if toml.contains("[socket]") {
        text
    } else {
        format!(
            "{text}\n[socket]\npath = \"{}\"\n",
            dir.path().join("s.sock").display()
        )
    };
    std::fs::write(&path, text).unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_msmd"))
        .args(args)
        .arg("--config")
        .arg(&path)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("msmd {args:?} with {toml:?} did not exit within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn unsafe_config_values_are_refused_at_start_naming_the_key() {
    let long = format!("/tmp/{}.sock", "s".repeat(120));
    for (toml, needles) in [
        ("[daq]\nbackend = \"serial\"\n[daq.serial]\ntimeout_ms = 1e300\n", &["daq.serial.timeout_ms", "1000 ms"][..]),
        ("[loop]\nqueue_samples = 100000000000\n", &["loop.queue_samples", "16777216"]),
        ("[log]\ndir = \"\"\n", &["log.dir", "empty"]),
        ("[model]\ndelay_s = 1e300\n", &["model.delay_s", "1 s"]),
        (&format!("[socket]\npath = \"{long}\"\n"), &["socket.path", "130 bytes", "107"]),
        ("[socket]\nmode = \"0666\"\n", &["socket.mode", "allow_world_writable"]),
        ("[control]\nkp = 1e308\n", &["control.kp", "control.kp_max"]),
        ("[control]\nff_gain = 1e12\n", &["control.ff_gain", "K·Ts"]),
        (
            "[control]\nmode = \"current\"\nreference = \"sine:offset=2.5A,amplitude=2.5A,frequency=999.9Hz\"\n",
            &["control.reference", "control.max_reference_hz"],
        ),
    ] {
        // `--zero-output` (ExecStopPost) used to panic on the timeout. Now it reads
        // only the keys that locate the output and reports the rest of the config's
        // errors as a warning naming the key; it never panics.
        let (_, stderr) = run_msmd(toml, &["--zero-output"]);
        assert!(!stderr.contains("panicked"), "--zero-output {toml:?}: {stderr}");
        assert!(stderr.contains(needles[0]), "--zero-output {toml:?}: {stderr}");
        // The daemon itself and `--check-config` refuse it.
        for args in [&["--check-config"][..], &[]] {
            let (success, stderr) = run_msmd(toml, args);
            assert!(!success, "{args:?} accepted {toml:?}");
            assert!(!stderr.contains("panicked"), "{args:?} {toml:?}: {stderr}");
            for n in needles {
                assert!(stderr.contains(n), "{args:?} {toml:?}: {stderr} lacks {n:?}");
            }
        }
    }
    // The override makes a world-writable socket a deliberate choice.
    let (success, stderr) = run_msmd(
        "[socket]\nmode = \"0666\"\nallow_world_writable = true\n",
        &["--check-config"],
    );
    assert!(success, "{stderr}");
}
