//! `msmctl`'s daemon verbs (docs/cli.md) against the in-process server.

mod common;

use common::ipc::Harness;
use serde_json::Value;
use std::process::{Command, Output};

fn msmctl(h: &Harness, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(args)
        .arg("--socket")
        .arg(&h.path)
        .env_remove("MSMD_SOCKET")
        .output()
        .unwrap()
}

fn ok(h: &Harness, args: &[&str]) -> String {
    let o = msmctl(h, args);
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "msmctl {args:?} failed: {}{out}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// Refused: non-zero exit, and stderr says why.
fn refused(h: &Harness, args: &[&str]) -> String {
    let o = msmctl(h, args);
    assert!(!o.status.success(), "msmctl {args:?} succeeded");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(err.starts_with("msmctl: "), "{err}");
    err
}

fn status(h: &Harness) -> Value {
    serde_json::from_str(&ok(h, &["status", "--json"])).unwrap()
}

#[test]
fn motion_verbs_in_lab_units() {
    let h = Harness::start();
    let out = ok(&h, &["status"]);
    assert!(out.contains("mode        off"), "{out}");
    assert!(out.contains("daq         mock"), "{out}");
    let err = refused(&h, &["step", "200um"]);
    assert!(
        err.contains("mode is off") && err.contains("not_allowed"),
        "{err}"
    );
    ok(&h, &["mode", "2dof"]);
    assert_eq!(status(&h)["mode"], "2dof");
    let out = ok(&h, &["step", "200um"]);
    assert!(out.contains("mode 2dof"), "{out}");
    assert!(out.contains("step value=200.0 um"), "lab units: {out}");
    assert_eq!(status(&h)["reference"], "step value=2e-4");
    ok(&h, &["step", "0.25mm"]);
    assert_eq!(status(&h)["reference"], "step value=2.5e-4");
    // A current in a position mode is refused before it is sent.
    let err = refused(&h, &["step", "1.5A"]);
    assert!(err.contains("is a current"), "{err}");
    // Out of the configured range: the daemon's message.
    let err = refused(&h, &["step", "2mm"]);
    assert!(err.contains("out_of_range"), "{err}");
    let err = refused(&h, &["step", "fast"]);
    assert!(err.contains("fast"), "{err}");
    ok(&h, &["ramp", "300um", "--rate", "1mm/s"]);
    assert_eq!(status(&h)["reference"], "ramp value=3e-4 rate=1e-3");
    let s = ok(
        &h,
        &[
            "sine",
            "--offset",
            "200um",
            "--amplitude",
            "150um",
            "--frequency",
            "1Hz",
            "--cycles",
            "2",
        ],
    );
    assert!(
        s.contains("sine offset=200.0 um amplitude=150.0 um frequency=1 Hz cycles=2"),
        "{s}"
    );
    let tri = [
        "triangle",
        "--offset",
        "200um",
        "--amplitude",
        "100um",
        "--frequency",
    ];
    let err = refused(&h, &[&tri[..], &["500mHz"]].concat());
    assert!(err.contains("500mHz"), "{err}");
    ok(&h, &[&tri[..], &["0.5Hz"]].concat());
    assert_eq!(
        status(&h)["reference"],
        "triangle offset=2e-4 amplitude=1e-4 frequency=0.5"
    );
    ok(
        &h,
        &[
            "chirp",
            "--offset",
            "200um",
            "--amplitude",
            "10um",
            "--f0",
            "1Hz",
            "--f1",
            "100Hz",
            "--duration",
            "10s",
        ],
    );
    assert_eq!(
        status(&h)["reference"],
        "chirp offset=2e-4 amplitude=1e-5 f0=1 f1=100 duration=10"
    );
    ok(&h, &["hold"]);
    assert_eq!(status(&h)["reference"], "hold");
    // Current mode takes currents; the unit decides.
    ok(&h, &["mode", "current"]);
    ok(&h, &["step", "1500mA"]);
    assert_eq!(status(&h)["reference"], "step value=1.5e0");
    let err = refused(&h, &["step", "200um"]);
    assert!(err.contains("is a position"), "{err}");
    let err = refused(&h, &["ramp", "2A", "--rate", "1mm/s"]);
    assert!(err.contains("is a position"), "{err}");
    ok(&h, &["stop"]);
    let s = status(&h);
    assert_eq!(s["mode"], "off");
    assert_eq!(s["reference"], "off");
    let err = refused(&h, &["mode", "fast"]);
    assert!(err.contains("unknown mode"), "{err}");
}

#[test]
fn gains_record_and_the_socket_override() {
    let h = Harness::start();
    ok(&h, &["gains", "--kp", "2e4", "--ki", "1e5"]);
    let s = status(&h);
    assert_eq!(s["gains"]["kp"], 2e4);
    assert_eq!(s["gains"]["ki"], 1e5);
    let err = refused(&h, &["gains", "--kp", "-1", "--ki", "1e5"]);
    assert!(err.contains("out_of_range") && err.contains("kp"), "{err}");
    assert_eq!(status(&h)["gains"]["kp"], 2e4);
    let out = ok(&h, &["record", "start"]);
    assert!(
        out.starts_with("recording to ") && out.contains("run-0.mcap"),
        "{out}"
    );
    let out = ok(&h, &["status"]);
    assert!(out.contains("(recording)"), "{out}");
    ok(&h, &["record", "stop"]);
    let err = refused(&h, &["record", "rotate"]);
    assert!(err.contains("nothing to rotate"), "{err}");
    // MSMD_SOCKET instead of --socket.
    let o = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["status", "--json"])
        .env("MSMD_SOCKET", &h.path)
        .output()
        .unwrap();
    assert!(o.status.success());
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["daq"]["backend"], "mock");
    // Nobody there: a clear error naming the path.
    let o = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["status", "--socket"])
        .arg(h.dir.path().join("none.sock"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("none.sock"), "{err}");
    // Said once, with what to do.
    assert_eq!(err.lines().count(), 1, "{err}");
    assert_eq!(err.matches("No such file").count(), 0, "{err}");
    assert!(
        err.contains("no msmd answers") && err.contains("start one"),
        "{err}"
    );
}

#[test]
fn watch_prints_lines_when_not_a_terminal() {
    let h = Harness::start();
    ok(&h, &["mode", "current"]);
    ok(&h, &["step", "2A"]);
    let out = ok(&h, &["watch", "--rate", "50Hz", "--count", "10"]);
    let samples: Vec<&str> = out.lines().filter(|l| l.starts_with("t ")).collect();
    assert_eq!(samples.len(), 10, "{out}");
    for l in &samples {
        let words: Vec<&str> = l.split_whitespace().collect();
        let after = |w: &str| {
            let i = words.iter().position(|x| *x == w).unwrap();
            words[i + 1..(i + 3).min(words.len())].join(" ")
        };
        assert_eq!(words[3], "current", "{l}");
        assert_eq!(after("ref"), "2.000 A", "{l}");
        assert_eq!(after("cur"), "2.000 A", "{l}");
        assert!(after("err(filt)").starts_with("- "), "{l}");
        assert!(after("err(meas)").starts_with("- "), "{l}");
    }
    let times: Vec<f64> = samples
        .iter()
        .map(|l| l.split_whitespace().nth(1).unwrap().parse().unwrap())
        .collect();
    // Printed to the millisecond: t = seq / 2000 rounds either way.
    for w in times.windows(2) {
        assert!((w[1] - w[0] - 0.02).abs() < 1.1e-3, "{times:?}");
    }
    assert!(out.lines().next().unwrap().starts_with("loop "), "{out}");
    ok(&h, &["mode", "pi"]);
    let out = ok(&h, &["watch", "--count", "3"]);
    let l = out.lines().find(|l| l.starts_with("t ")).unwrap();
    let words: Vec<&str> = l.split_whitespace().collect();
    let e = words.iter().position(|x| *x == "err(filt)").unwrap();
    assert_eq!(words[e + 2], "um", "{l}");
    let err = refused(&h, &["watch", "--rate", "0Hz"]);
    assert!(err.contains("out_of_range"), "{err}");
}

/// `watch` on a terminal (a pty from util-linux `script`): it draws the live view
/// and quits on `q` and on Ctrl-C, restoring the terminal.
#[test]
fn watch_on_a_terminal_quits_on_q_and_ctrl_c() {
    let h = Harness::start();
    ok(&h, &["mode", "pi"]);
    ok(&h, &["step", "200um"]);
    watch_on_a_pty(&h, b"q");
    watch_on_a_pty(&h, b"\x03");
}

fn watch_on_a_pty(h: &Harness, key: &[u8]) {
    use std::io::Write;
    use std::time::{Duration, Instant};
    // `script`'s pty has no size of its own: give it a terminal's.
    let cmd = format!(
        "stty cols 120 rows 40; {} watch --socket {}",
        env!("CARGO_BIN_EXE_msmctl"),
        h.path.display()
    );
    let mut child = Command::new("script")
        .args(["-qfec", &cmd, "/dev/null"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("util-linux `script` runs msmctl on a pty");
    std::thread::sleep(Duration::from_millis(1500));
    child.stdin.as_mut().unwrap().write_all(key).unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("watch did not quit on {key:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(status.success(), "{text}");
    // The screen is drawn with cursor moves between words (tests/watch_tmux.rs reads
    // the rendered screen); here the words are there and the terminal is given back.
    for word in ["msmctl", "watch", "reference", "200.0", "um"] {
        assert!(text.contains(word), "{word}: {text}");
    }
    assert!(
        text.contains("\u{1b}[?1049h"),
        "enters the alternate screen"
    );
    assert!(
        text.contains("\u{1b}[?1049l"),
        "leaves the alternate screen"
    );
}

#[test]
fn hold_and_gains_say_what_is_in_force() {
    let h = Harness::start();
    ok(&h, &["mode", "current"]);
    ok(&h, &["step", "1.5A"]);
    let out = ok(&h, &["hold"]);
    assert!(out.contains("holding 1.500 A"), "{out}");
    ok(&h, &["mode", "pi"]);
    let out = ok(&h, &["gains", "--kp", "2e4", "--ki", "1e5"]);
    assert!(
        out.contains("kp 2e4 A/m") && out.contains("ki 1e5 A/(m s)"),
        "{out}"
    );
}
