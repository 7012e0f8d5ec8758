//! `msmctl experiment hysteresis|frf` against the in-process
//! server: a recording proxy between msmctl and the socket shows every request the
//! daemon received, in order; a subscription shows the reference the loop ran.

mod common;

use common::ipc::Harness;
use msmd::control::{Command, Mode, Reference};
use msmd::ipc::client::Client;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::sync::atomic::{AtomicBool, Ordering::SeqCst};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Forwards connections to the daemon's socket and keeps every request line.
struct Proxy {
    path: PathBuf,
    requests: Arc<Mutex<Vec<Value>>>,
}

impl Proxy {
    fn start(h: &Harness) -> Proxy {
        let path = h.dir.path().join("proxy.sock");
        let listener = UnixListener::bind(&path).unwrap();
        let requests = Arc::new(Mutex::new(Vec::new()));
        let upstream = h.path.clone();
        let log = requests.clone();
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { return };
                let up = UnixStream::connect(&upstream).unwrap();
                let (mut up_read, mut client_write) =
                    (up.try_clone().unwrap(), client.try_clone().unwrap());
                std::thread::spawn(move || {
                    let _ = std::io::copy(&mut up_read, &mut client_write);
                    let _ = client_write.shutdown(std::net::Shutdown::Write);
                });
                let log = log.clone();
                std::thread::spawn(move || {
                    let mut up_write = up;
                    for line in BufReader::new(client).lines() {
                        let Ok(line) = line else { break };
                        let v: Value = serde_json::from_str(&line).unwrap_or(json!(line));
                        log.lock().unwrap().push(v);
                        if up_write.write_all(format!("{line}\n").as_bytes()).is_err() {
                            break;
                        }
                    }
                    let _ = up_write.shutdown(std::net::Shutdown::Write);
                });
            }
        });
        Proxy { path, requests }
    }

    /// What the daemon was asked, `status` polls left out.
    fn received(&self) -> Vec<Received> {
        self.requests
            .lock()
            .unwrap()
            .iter()
            .filter(|v| v["cmd"] != "status")
            .map(|v| {
                let obj = v.as_object().expect("requests are objects");
                if v["cmd"] == "record" {
                    return Received::Record(v["action"].as_str().unwrap().to_string());
                }
                match Command::from_request(obj, &["id"]) {
                    Some(Ok(c)) => Received::Command(c),
                    other => panic!("not a command: {v} ({other:?})"),
                }
            })
            .collect()
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Received {
    Command(Command),
    Record(String),
}

fn mode(m: Mode) -> Received {
    Received::Command(Command::Mode(m))
}

fn record(a: &str) -> Received {
    Received::Record(a.into())
}

fn reference(r: Reference) -> Received {
    Received::Command(Command::Reference(r))
}

fn ramp(value: f64, rate: f64) -> Received {
    reference(Reference::Ramp { value, rate })
}

fn spawn(socket: &Path, args: &[&str]) -> Child {
    std::process::Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .arg("experiment")
        .args(args)
        .arg("--socket")
        .arg(socket)
        .env_remove("MSMD_SOCKET")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(mut child: Child, timeout: Duration) -> Output {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > timeout {
            let _ = child.kill();
            let o = child.wait_with_output().unwrap();
            panic!(
                "msmctl experiment still running after {timeout:?}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

fn experiment(socket: &Path, args: &[&str]) -> Output {
    finish(spawn(socket, args), Duration::from_secs(60))
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn succeeded(o: &Output) -> String {
    assert!(o.status.success(), "failed: {}{}", stderr(o), stdout(o));
    stdout(o)
}

/// Failed with a message: non-zero exit, stderr `msmctl: ...`.
fn failed(o: &Output) -> String {
    assert!(!o.status.success(), "succeeded: {}{}", stderr(o), stdout(o));
    let err = stderr(o);
    let last = err.lines().last().unwrap_or_default().to_string();
    assert!(last.starts_with("msmctl: "), "{err}");
    last
}

/// The reference of every current-mode sample while running, from a subscription at
/// the loop rate.
struct Recording {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Vec<(u64, f64)>>,
}

impl Recording {
    fn start(h: &Harness) -> Recording {
        let sub = Client::connect(&h.path)
            .unwrap()
            .subscribe(h.config.loop_.rate_hz)
            .unwrap();
        sub.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut out = Vec::new();
            for s in sub {
                let s = s.unwrap();
                if s.mode == Mode::Current {
                    out.push((s.seq, s.reference as f64));
                }
                if flag.load(SeqCst) {
                    break;
                }
            }
            out
        });
        Recording { stop, thread }
    }

    fn finish(self) -> Vec<(u64, f64)> {
        self.stop.store(true, SeqCst);
        self.thread.join().unwrap()
    }
}

/// The extremes where the reference turns, with a dead band of `band`.
fn turning_points(values: &[f64], band: f64) -> Vec<f64> {
    let mut out = Vec::new();
    let mut dir = 0i8;
    let mut ext = values[0];
    for &v in values {
        match dir {
            0 if v > ext + band => (dir, ext) = (1, v),
            0 if v < ext - band => (dir, ext) = (-1, v),
            1 if v > ext => ext = v,
            1 if v < ext - band => {
                out.push(ext);
                (dir, ext) = (-1, v);
            }
            -1 if v < ext => ext = v,
            -1 if v > ext + band => {
                out.push(ext);
                (dir, ext) = (1, v);
            }
            _ => {}
        }
    }
    if dir != 0 {
        out.push(ext);
    }
    out
}

/// The largest change between two received samples: how far off a peak the
/// subscription can have seen it (samples lost to a slow reader widen it).
fn largest_step(samples: &[(u64, f64)]) -> f64 {
    samples
        .windows(2)
        .map(|w| (w[1].1 - w[0].1).abs())
        .fold(0.0, f64::max)
}

#[test]
fn hysteresis_runs_each_triangle_from_zero_to_its_amplitude() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let rec = Recording::start(&h);
    let o = experiment(
        &proxy.path,
        &[
            "hysteresis",
            "--amplitudes",
            "1A,500mA",
            "--frequency",
            "2Hz",
        ],
    );
    let samples = rec.finish();
    let out = succeeded(&o);
    // The daemon was not recording: the experiment started the recording and
    // stopped it after; the one file is printed.
    let file = h.dir.path().join("run-0.mcap");
    assert_eq!(out, format!("{}\n", file.display()), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("next: msmctl identify hysteresis"),
        "{}",
        stderr(&o)
    );
    let tri = |a: f64| {
        reference(Reference::Triangle {
            offset: a / 2.0,
            amplitude: a / 2.0,
            frequency: 2.0,
            cycles: Some(1.0),
        })
    };
    // Ramps at the slope of the triangle they lead into (2·A·f), the return at the last's.
    assert_eq!(
        proxy.received(),
        vec![
            mode(Mode::Current),
            record("start"),
            ramp(0.5, 4.0),
            tri(1.0),
            ramp(0.25, 2.0),
            tri(0.5),
            record("stop"),
            ramp(0.0, 2.0),
            mode(Mode::Off),
        ]
    );
    // What the loop ran: up to 1 A, down to 0, back up to the offset 0.5 where the
    // triangle ends, the ramp down to 0.25, the 0.5 A triangle, the return to 0 A.
    let values: Vec<f64> = samples.iter().map(|s| s.1).collect();
    let step = largest_step(&samples);
    assert!(
        step < 0.1,
        "the reference jumped, or the subscription lost samples: step {step} A"
    );
    let tp = turning_points(&values, 0.1);
    let expected = [1.0, 0.0, 0.5, 0.25, 0.5, 0.0, 0.25, 0.0];
    assert_eq!(tp.len(), expected.len(), "{tp:?}");
    for (got, want) in tp.iter().zip(expected) {
        assert!((got - want).abs() <= step + 1e-6, "{tp:?} vs {expected:?}");
    }
    let s = h.conn().status();
    assert_eq!(s["mode"], "off");
    assert_eq!(s["current"], 0.0);
    assert_eq!(s["log"]["recording"], false);
}

#[test]
fn a_recording_daemon_gets_the_excitation_in_a_rotated_file_of_its_own() {
    let h = Harness::start();
    h.conn().ok(json!({"cmd": "record", "action": "start"}));
    let proxy = Proxy::start(&h);
    let o = experiment(
        &proxy.path,
        &[
            "hysteresis",
            "--amplitudes",
            "2A",
            "--frequency",
            "5Hz",
            "--cycles",
            "2",
            "--ramp-rate",
            "20A/s",
        ],
    );
    let out = succeeded(&o);
    assert_eq!(
        out,
        format!("{}\n", h.dir.path().join("run-1.mcap").display())
    );
    assert_eq!(
        proxy.received(),
        vec![
            mode(Mode::Current),
            record("rotate"),
            ramp(1.0, 20.0),
            reference(Reference::Triangle {
                offset: 1.0,
                amplitude: 1.0,
                frequency: 5.0,
                cycles: Some(2.0),
            }),
            record("rotate"),
            ramp(0.0, 20.0),
            mode(Mode::Off),
        ]
    );
    // Recording goes on in the next file.
    let s = h.conn().status();
    assert_eq!(s["log"]["recording"], true);
    assert_eq!(
        s["log"]["file"],
        h.dir.path().join("run-2.mcap").display().to_string()
    );
}

#[test]
fn frf_runs_whole_sines_at_log_spaced_frequencies_around_the_bias() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let rec = Recording::start(&h);
    let o = experiment(
        &proxy.path,
        &[
            "frf",
            "--bias",
            "1A",
            "--amplitude",
            "0.5A",
            "--from",
            "20Hz",
            "--to",
            "80Hz",
            "--points",
            "3",
            "--periods",
            "4",
            "--settle-periods",
            "1",
            "--ramp-rate",
            "10A/s",
        ],
    );
    let samples = rec.finish();
    succeeded(&o);
    assert!(
        stderr(&o).contains("next: msmctl identify frf"),
        "{}",
        stderr(&o)
    );
    let got = proxy.received();
    assert_eq!(got.len(), 9, "{got:?}");
    assert_eq!(
        got[..3],
        [mode(Mode::Current), record("start"), ramp(1.0, 10.0)]
    );
    assert_eq!(got[6..], [record("stop"), ramp(0.0, 10.0), mode(Mode::Off)]);
    for (g, f) in got[3..6].iter().zip([20.0, 40.0, 80.0]) {
        let Received::Command(Command::Reference(Reference::Sine {
            offset,
            amplitude,
            frequency,
            cycles,
        })) = *g
        else {
            panic!("{g:?}");
        };
        assert_eq!((offset, amplitude, cycles), (1.0, 0.5, Some(5.0)));
        assert!((frequency - f).abs() < 1e-9 * f, "{frequency} vs {f}");
    }
    // The loop ran the span 0.5 .. 1.5 A and never left 0 .. 1.5 A.
    let step = largest_step(&samples);
    let hi = samples.iter().map(|s| s.1).fold(f64::MIN, f64::max);
    assert!((hi - 1.5).abs() <= step, "peak {hi} A, step {step}");
    let first_bias = samples.iter().position(|s| s.1 >= 1.0 - 1e-6).unwrap();
    let last_bias = samples.iter().rposition(|s| s.1 >= 1.0 - 1e-6).unwrap();
    let lo = samples[first_bias..=last_bias]
        .iter()
        .map(|s| s.1)
        .fold(f64::MAX, f64::min);
    assert!((lo - 0.5).abs() <= step, "trough {lo} A, step {step}");
    assert!(samples.iter().all(|s| (-1e-6..=1.5 + 1e-6).contains(&s.1)));
    assert_eq!(h.conn().status()["mode"], "off");
}

#[test]
fn the_daemons_current_limit_is_respected_before_anything_moves() {
    // The daemon allows 0.8 A and says so in its status: a 0..1 A triangle is
    // refused by msmctl itself, naming the daemon's limit, and nothing is sent.
    let h = Harness::with(|c| c.control.current_max = 0.8, |_| {}, Default::default());
    let proxy = Proxy::start(&h);
    let o = experiment(
        &proxy.path,
        &["hysteresis", "--amplitudes", "1A", "--frequency", "5Hz"],
    );
    let err = failed(&o);
    assert!(
        err.contains("above 0.8 A") && err.contains("control.current_max"),
        "{err}"
    );
    assert_eq!(stdout(&o), "");
    let got = proxy.received();
    assert!(
        got.iter().all(|r| !matches!(r, Received::Command(_))),
        "a command reached the daemon: {got:?}"
    );
    assert_eq!(h.conn().status()["mode"], "off");
}

#[test]
fn bad_arguments_are_refused_before_anything_moves() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let cases: &[(&[&str], &str)] = &[
        (&["hysteresis", "--amplitudes", "5V"], "--amplitudes"),
        (
            &["hysteresis", "--amplitudes", "6A"],
            "amplifier limit of 5 A",
        ),
        (&["hysteresis", "--amplitudes", "2A,,1A"], "empty entry"),
        (&["hysteresis", "--frequency", "0Hz"], "--frequency"),
        (&["hysteresis", "--frequency", "1500Hz"], "Nyquist"),
        (&["hysteresis", "--cycles", "-1"], "--cycles"),
        (&["hysteresis", "--ramp-rate", "1um/s"], "position rate"),
        (&["frf", "--bias", "4.8A"], "amplifier limit of 5 A"),
        (&["frf", "--bias", "0.2A"], "below 0 A"),
        (&["frf", "--to", "1500Hz"], "Nyquist"),
        (&["frf", "--from", "10Hz", "--to", "5Hz"], "--to"),
        (&["frf", "--points", "0"], "--points"),
        (&["frf", "--periods", "0"], "--periods"),
        (&["frf", "--settle-periods", "x"], "--settle-periods"),
    ];
    for (args, needle) in cases {
        let err = failed(&experiment(&proxy.path, args));
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    // At most a `status` reached the daemon (for its limits); nothing moved.
    assert_eq!(proxy.received(), vec![]);
    assert!(!proxy.requests.lock().unwrap().is_empty());
    assert_eq!(h.conn().status()["mode"], "off");
    assert_eq!(h.popped(), 0);
}

/// A running msmctl, killed and reaped if a test fails before it ends.
struct Running(Option<Child>);

impl Running {
    fn id(&self) -> u32 {
        self.0.as_ref().expect("running").id()
    }

    fn finish(mut self, timeout: Duration) -> Output {
        finish(self.0.take().expect("running"), timeout)
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Start a slow excitation and wait until the daemon runs its first ramp.
fn start_slow(h: &Harness, proxy: &Proxy) -> Running {
    let child = Running(Some(spawn(
        &proxy.path,
        &["hysteresis", "--amplitudes", "2A", "--frequency", "0.1Hz"],
    )));
    let t0 = Instant::now();
    loop {
        let s = h.conn().status();
        if s["mode"] == "current" && s["reference"].as_str().unwrap().starts_with("ramp") {
            return child;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the experiment never started its ramp: {s}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn ctrl_c_stops_the_daemon_then_exits_non_zero() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let child = start_slow(&h, &proxy);
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let o = child.finish(Duration::from_secs(10));
    let err = failed(&o);
    assert!(
        err.contains("interrupted by SIGINT") && err.contains("msmd stopped"),
        "{err}"
    );
    let got = proxy.received();
    assert_eq!(
        got.last(),
        Some(&Received::Command(Command::Stop)),
        "{got:?}"
    );
    h.wait_cycles(5);
    let s = h.conn().status();
    assert_eq!(s["mode"], "off");
    assert_eq!(s["current"], 0.0);
}

#[test]
fn the_safe_state_mid_run_ends_the_experiment_with_an_error() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let child = start_slow(&h, &proxy);
    h.control.fault.store(true, SeqCst);
    let err = failed(&child.finish(Duration::from_secs(10)));
    assert!(err.contains("safe state"), "{err}");
    assert_eq!(h.conn().status()["mode"], "off");
}

#[test]
fn another_client_taking_over_is_reported_and_left_alone() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let child = start_slow(&h, &proxy);
    h.conn().ok(json!({"cmd": "step", "value": 0.3}));
    let err = failed(&child.finish(Duration::from_secs(10)));
    assert!(
        err.contains("reference changed to `step value=3e-1`") && err.contains("another client"),
        "{err}"
    );
    assert!(err.contains("left as the other client set it"), "{err}");
    // No `stop` from the experiment: the other client's step stays in force.
    assert!(!proxy.received().contains(&Received::Command(Command::Stop)));
    let s = h.conn().status();
    assert_eq!(
        (s["mode"].as_str(), s["reference"].as_str()),
        (Some("current"), Some("step value=3e-1"))
    );
}

#[test]
fn no_daemon_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.sock");
    let err = failed(&experiment(&missing, &["hysteresis"]));
    assert!(err.contains("none.sock"), "{err}");
}

/// msmctl on a pty (util-linux `script`), its input from `keys` once `ready` holds.
fn on_a_pty(socket: &Path, args: &str, ready: impl Fn() -> bool, keys: &[u8]) -> (bool, String) {
    let cmd = format!(
        "{} experiment {args} --socket {}",
        env!("CARGO_BIN_EXE_msmctl"),
        socket.display()
    );
    let mut child = Running(Some(
        std::process::Command::new("script")
            .args(["-qfec", &cmd, "/dev/null"])
            .env_remove("MSMD_SOCKET")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("util-linux `script` runs msmctl on a pty"),
    ));
    let t0 = Instant::now();
    while !ready() {
        assert!(t0.elapsed() < Duration::from_secs(20), "not ready");
        std::thread::sleep(Duration::from_millis(10));
    }
    let c = child.0.as_mut().unwrap();
    c.stdin.as_mut().unwrap().write_all(keys).unwrap();
    let o = child.finish(Duration::from_secs(30));
    (o.status.success(), stdout(&o))
}

#[test]
fn on_a_terminal_a_progress_bar_and_ctrl_c_from_the_keyboard() {
    let h = Harness::start();
    let (ok, text) = on_a_pty(
        &h.path,
        "hysteresis --amplitudes 1A --frequency 2Hz",
        || true,
        b"",
    );
    assert!(ok, "{text}");
    assert!(text.contains("2/2 triangle 0.000 A .. 1.000 A"), "{text}");
    assert!(text.contains('%') && text.contains("eta"), "{text}");
    assert!(text.contains("run-0.mcap"), "{text}");
    // Step lines are for logs, not for a terminal.
    assert!(!text.contains("experiment: "), "{text}");
    // ^C typed on the terminal: SIGINT from the line discipline.
    let (ok, text) = on_a_pty(
        &h.path,
        "hysteresis --amplitudes 2A --frequency 0.1Hz",
        || {
            let s = h.conn().status();
            s["mode"] == "current" && s["reference"].as_str().unwrap().starts_with("ramp")
        },
        b"\x03",
    );
    assert!(!ok, "{text}");
    assert!(
        text.contains("interrupted") && text.contains("msmd stopped"),
        "{text}"
    );
    assert_eq!(h.conn().status()["mode"], "off");
}

#[test]
fn without_a_terminal_steps_are_lines_and_no_bar_is_drawn() {
    let h = Harness::start();
    let o = experiment(
        &h.path,
        &["hysteresis", "--amplitudes", "1A", "--frequency", "2Hz"],
    );
    succeeded(&o);
    let err = stderr(&o);
    let steps: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("experiment: "))
        .collect();
    assert_eq!(steps.len(), 4, "{err}");
    assert!(steps[1].contains("1/2 ramp to 0.500 A at 4 A/s"), "{err}");
    assert!(steps[3].contains("back: ramp to 0.000 A at 4 A/s"), "{err}");
    assert!(
        !err.contains('\u{1b}'),
        "escape codes without a terminal: {err:?}"
    );
}

#[test]
fn the_first_ramp_starts_from_the_present_current() {
    let h = Harness::start();
    let mut c = h.conn();
    c.ok(json!({"cmd": "mode", "mode": "current"}));
    c.ok(json!({"cmd": "step", "value": 3.0}));
    h.wait_cycles(5);
    let rec = Recording::start(&h);
    let o = experiment(
        &h.path,
        &["hysteresis", "--amplitudes", "2A", "--frequency", "2Hz"],
    );
    let samples = rec.finish();
    succeeded(&o);
    // From 3 A down to the offset 1 A, up to 2 A, down to 0, up to 1 A, back to 0.
    let values: Vec<f64> = samples.iter().map(|s| s.1).collect();
    assert!((values[0] - 3.0).abs() < 1e-6, "{:?}", &values[..5]);
    let step = largest_step(&samples);
    assert!(step < 0.1, "step {step} A");
    let tp = turning_points(&values, 0.1);
    let expected = [1.0, 2.0, 0.0, 1.0, 0.0];
    assert_eq!(tp.len(), expected.len(), "{tp:?}");
    for (got, want) in tp.iter().zip(expected) {
        assert!((got - want).abs() <= step + 1e-6, "{tp:?} vs {expected:?}");
    }
}

#[test]
fn sigterm_stops_the_daemon_too() {
    let h = Harness::start();
    let proxy = Proxy::start(&h);
    let child = start_slow(&h, &proxy);
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let err = failed(&child.finish(Duration::from_secs(10)));
    assert!(
        err.contains("interrupted by SIGTERM") && err.contains("msmd stopped"),
        "{err}"
    );
    assert_eq!(h.conn().status()["mode"], "off");
}

#[test]
fn samples_lost_during_the_excitation_are_reported() {
    let h = Harness::start();
    let child = Running(Some(spawn(
        &h.path,
        &["hysteresis", "--amplitudes", "1A", "--frequency", "2Hz"],
    )));
    let t0 = Instant::now();
    while !h.conn().status()["reference"]
        .as_str()
        .unwrap()
        .starts_with("triangle")
    {
        assert!(t0.elapsed() < Duration::from_secs(20), "no triangle");
        std::thread::sleep(Duration::from_millis(5));
    }
    h.shared.samples_lost.fetch_add(7, SeqCst);
    let o = child.finish(Duration::from_secs(30));
    succeeded(&o);
    assert!(
        stderr(&o).contains("warning: 7 samples were dropped from the log"),
        "{}",
        stderr(&o)
    );
}
