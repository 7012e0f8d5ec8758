//! `msmctl play` (docs/cli.md, `play`; docs/protocol.md, `trajectory`; docs/control.md
//! §7): the real `msmd` on the mock backend and the real `msmctl`. A played CSV is
//! tracked pass after pass (judged on the mock rig's true position in the MCAP) and
//! re-simulates bit for bit; malformed files are refused naming the line with nothing
//! moved; an upload abandoned half-way changes nothing; read-only peers are refused;
//! the learning feedforward learns a repeated trajectory.

mod common;

use common::daemon::{msmctl, python_check, Daemon};
use msmd::config::Config;
use msmd::control::trajectory::{parse_csv, Trajectory, TrajectoryBounds};
use msmd::control::Limits;
use msmd::control::Mode;
use msmd::log::reader::LogReader;
use msmd::log::schema::parse_event;
use msmd::sample::{LoopEvent, Sample};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Duration;

fn ok(v: &Value) -> &Value {
    assert_eq!(v["ok"], true, "{v}");
    v
}

fn play(d: &Daemon, args: &[&str]) -> std::process::Output {
    let mut a = vec!["play", "--socket", d.socket.to_str().unwrap()];
    a.extend_from_slice(args);
    msmctl(&a)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A smooth trajectory of period `period` s, from and back to `base` µm: two harmonics,
/// so it is no sine the daemon could generate itself. One point per 10 ms.
fn smooth_csv(dir: &Path, name: &str, period: f64, base_um: f64, amp_um: f64) -> PathBuf {
    let mut s = String::from("# t, position\ntime_s,position_um\n");
    let n = (period / 0.01).round() as usize;
    for k in 0..=n {
        let t = period * k as f64 / n as f64;
        let ph = 2.0 * std::f64::consts::PI * t / period;
        let x = base_um + amp_um * (0.5 * (1.0 - ph.cos()) + 0.25 * (2.0 * ph).sin());
        s.push_str(&format!("{t:.6},{x:.6}\n"));
    }
    let p = dir.join(name);
    std::fs::write(&p, s).unwrap();
    p
}

/// 200 − 150·cos(2πt) µm over 1 s, sampled every 10 ms: the shape of the 1 Hz sine the
/// learning tests use (tests/learn.rs), from and back to its lowest point.
fn cosine_csv(dir: &Path) -> PathBuf {
    let mut s = String::from("time_s,position_um\n");
    for k in 0..=100 {
        let t = k as f64 / 100.0;
        let x = 200.0 - 150.0 * (2.0 * std::f64::consts::PI * t).cos();
        s.push_str(&format!("{t:.2},{x:.6}\n"));
    }
    let p = dir.join("cosine.csv");
    std::fs::write(&p, s).unwrap();
    p
}

fn samples(file: &Path) -> Vec<Sample> {
    LogReader::open(file)
        .unwrap()
        .samples()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

fn events(file: &Path) -> Vec<(Value, Option<LoopEvent>)> {
    LogReader::open(file)
        .unwrap()
        .events()
        .unwrap()
        .into_iter()
        .map(|(_, v)| {
            let e = parse_event(&v);
            (v, e)
        })
        .collect()
}

/// The cycle the logged trajectory reference was applied at.
fn played_at(evs: &[(Value, Option<LoopEvent>)]) -> Vec<(u64, f64, f64)> {
    evs.iter()
        .filter_map(|(_, e)| match e {
            Some(LoopEvent::Applied {
                seq,
                command:
                    msmd::control::Command::Reference(msmd::control::Reference::Trajectory {
                        duration,
                        repeat,
                        ..
                    }),
            }) => Some((*seq, *duration, *repeat)),
            _ => None,
        })
        .collect()
}

/// RMS of x* − x_true over each pass of `duration` s from cycle `at`, m.
fn pass_rms(s: &[Sample], at: u64, duration: f64, passes: usize, rate: f64) -> Vec<f64> {
    (0..passes)
        .map(|p| {
            let from = at + (p as f64 * duration * rate).ceil() as u64;
            let to = at + ((p + 1) as f64 * duration * rate).floor() as u64;
            let sel: Vec<&Sample> = s.iter().filter(|x| x.seq >= from && x.seq < to).collect();
            assert!(!sel.is_empty(), "pass {p} in the log");
            let sq: f64 = sel
                .iter()
                .map(|x| (x.reference as f64 - x.position_true as f64).powi(2))
                .sum();
            (sq / sel.len() as f64).sqrt()
        })
        .collect()
}

fn status(d: &Daemon) -> Value {
    ok(&d.req(r#"{"cmd":"status"}"#)).clone()
}

#[test]
fn a_played_trajectory_is_tracked_repeated_held_and_resimulated_bit_identically() {
    let mut d = Daemon::start("");
    let dir = d.dir.path().to_path_buf();
    let csv = smooth_csv(&dir, "traj.csv", 2.0, 150.0, 120.0);
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"step","value":1.5e-4}"#));
    std::thread::sleep(Duration::from_secs(2));
    let out = play(&d, &[csv.to_str().unwrap(), "--repeat", "3"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let said = text(&out.stdout);
    assert!(
        said.contains("201 points") && said.contains("3 time(s)"),
        "{said}"
    );
    assert!(
        said.contains("ok: mode 2dof, reference trajectory"),
        "{said}"
    );
    let s = status(&d);
    assert!(
        s["reference"]
            .as_str()
            .unwrap()
            .starts_with("trajectory table=1 duration=2 repeat=3"),
        "{s}"
    );
    // Three passes and a second of holding, with margin for a loaded VM.
    std::thread::sleep(Duration::from_secs(8));
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let logs = d.logs();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let s = samples(&logs[0]);
    let evs = events(&logs[0]);
    let played = played_at(&evs);
    assert_eq!(played.len(), 1, "one trajectory applied");
    let (at, duration, repeat) = played[0];
    assert_eq!((duration, repeat), (2.0, 3.0));
    // The reference is the file's trajectory, as the client read it, pass after pass.
    let cfg = Config::default();
    let rate = cfg.loop_.rate_hz;
    let points = parse_csv(&std::fs::read_to_string(&csv).unwrap(), None).unwrap();
    let b = TrajectoryBounds::for_rig(
        points.unit,
        &Limits::from_config(&cfg),
        cfg.control.slew_a_per_s,
        cfg.learn.max_period_s,
    );
    let tr = Trajectory::new(&points, &b, true).unwrap();
    let end = at + (3.0 * duration * rate) as u64;
    let mut checked = 0;
    // (The loop's last cycle, its shutdown, is in mode off at 0.)
    for x in s.iter().filter(|x| x.seq >= at && x.mode != Mode::Off) {
        let t = (x.seq - at) as f64 / rate;
        let want = if t >= 3.0 * duration {
            tr.value_at(duration)
        } else {
            tr.value_at(t % duration)
        };
        assert_eq!(x.reference, want as f32, "seq {}: t = {t}", x.seq);
        checked += 1;
    }
    assert!(
        checked as u64 > end - at + 1000,
        "the passes and the hold are in the log"
    );
    // Tracked: the error against the true position is small against the amplitude.
    let amplitude = 120e-6;
    let rms = pass_rms(&s, at, duration, 3, rate);
    println!(
        "per-pass RMS x* - x_true: {:?} um",
        rms.iter().map(|r| r * 1e6).collect::<Vec<_>>()
    );
    for r in &rms {
        assert!(
            *r < 0.1 * amplitude,
            "RMS {r} m against an amplitude of {amplitude} m"
        );
    }
    // Held at the last value after the third pass.
    let held: Vec<&Sample> = s
        .iter()
        .filter(|x| x.seq > end + 1000 && x.mode != Mode::Off)
        .collect();
    assert!(!held.is_empty());
    assert!(
        held.iter().all(|x| x.reference == 150e-6_f32),
        "holds the end value"
    );
    // Ending the daemon leaves 0 A.
    assert_eq!(s.last().unwrap().current, 0.0);
    // The table is in the log, for the independent reader too.
    let tables: Vec<&Value> = evs
        .iter()
        .map(|(v, _)| v)
        .filter(|v| v["event"] == "trajectory")
        .collect();
    assert_eq!(tables.len(), 1);
    assert_eq!(tables[0]["t"].as_array().unwrap().len(), 201);
    assert_eq!(tables[0]["unit"], "m");
    if let Some(py) = python_check(&logs[0]) {
        assert_eq!(py["event_kinds"]["trajectory"], 1, "{py}");
        assert_eq!(py["samples"].as_u64(), Some(s.len() as u64), "{py}");
    }
    // Re-simulated bit for bit, the table loaded from the log.
    let out = msmctl(&["replay", "--resim", "--json", logs[0].to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let resim = &report[0]["resim"];
    assert_eq!(resim["cycles"].as_u64(), Some(s.len() as u64), "{resim}");
    assert_eq!(resim["mismatches"], 0, "{resim}");
    assert_eq!(resim["refused_commands"], 0, "{resim}");
}

/// The reference and its value, to compare before and after a refusal.
fn reference_of(d: &Daemon) -> (Value, Value) {
    let s = status(d);
    (s["reference"].clone(), s["mode"].clone())
}

#[test]
fn malformed_files_are_refused_naming_the_line_and_nothing_moves() {
    let d = Daemon::start("[control]\nmax_trajectory_points = 50\n");
    let dir = d.dir.path().to_path_buf();
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"step","value":1e-4}"#));
    let before = reference_of(&d);
    let many: String = (0..60)
        .map(|k| format!("{},100\n", k as f64 * 0.01))
        .collect();
    let cases: Vec<(&str, String, Vec<&str>, &str)> = vec![
        (
            "not increasing",
            "t_s,position_um\n0,100\n0.5,120\n0.4,130\n".into(),
            vec![],
            "line 4: time 0.4 s does not come after 0.5 s",
        ),
        (
            "out of range",
            "t_s,position_um\n0,100\n0.5,900\n".into(),
            vec![],
            "line 3: 0.0009 m is outside",
        ),
        (
            "too steep",
            "t_s,position_um\n0,100\n0.5,100\n0.5001,440\n".into(),
            vec![],
            "line 4: slope",
        ),
        (
            "wrap step",
            "t_s,position_um\n0,100\n1,300\n".into(),
            vec!["--repeat", "2"],
            "jumps from its last value",
        ),
        (
            "too many points",
            format!("t_s,position_um\n{many}"),
            vec![],
            "60 points, the daemon takes at most 50 (control.max_trajectory_points)",
        ),
        (
            "unknown unit",
            "0,100\n1,100\n".into(),
            vec!["--unit", "kg"],
            "unknown unit `kg`",
        ),
        (
            "no unit",
            "0,100\n1,100\n".into(),
            vec![],
            "no unit for the values",
        ),
        (
            "current in a position mode",
            "t_s,current_a\n0,1\n1,1\n".into(),
            vec![],
            "does not fit mode 2dof",
        ),
        ("empty", "".into(), vec!["--unit", "um"], "0 point(s)"),
        (
            "not a number",
            "t_s,position_um\n0,100\n0.5,abc\n".into(),
            vec![],
            "line 3: value `abc` is not a number",
        ),
    ];
    for (what, body, args, expect) in cases {
        let f = dir.join(format!("{}.csv", what.replace(' ', "_")));
        std::fs::write(&f, body).unwrap();
        let mut a = vec![f.to_str().unwrap()];
        a.extend(args);
        let out = play(&d, &a);
        let err = text(&out.stderr);
        assert!(!out.status.success(), "{what}: accepted");
        assert!(err.contains(expect), "{what}: {err}");
        assert!(
            err.contains(f.to_str().unwrap()),
            "{what}: names the file: {err}"
        );
        assert_eq!(reference_of(&d), before, "{what}: nothing changed");
    }
    // The daemon checks the whole upload itself too: a client that skips the
    // checks is refused at `play`, with the point named.
    let mut c = d.client();
    ok(&c.req(r#"{"cmd":"trajectory","action":"begin","unit":"m","points":3}"#));
    ok(&c.req(r#"{"cmd":"trajectory","action":"data","t":[0,0.5,0.4],"v":[1e-4,1e-4,1e-4]}"#));
    let r = c.req(r#"{"cmd":"trajectory","action":"play","repeat":1}"#);
    assert_eq!(r["error"]["code"], "out_of_range", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("trajectory refused: point 3: time 0.4 s"),
        "{r}"
    );
    let r = c.req(r#"{"cmd":"trajectory","action":"begin","unit":"m","points":51}"#);
    assert_eq!(r["error"]["code"], "out_of_range", "{r}");
    let r = c.req(r#"{"cmd":"trajectory","action":"begin","unit":"um","points":3}"#);
    assert_eq!(r["error"]["code"], "invalid_argument", "{r}");
    // A trajectory reference cannot be sent without its upload.
    let r = c.req(r#"{"cmd":"trajectory","table":1,"duration":1,"repeat":1}"#);
    assert_eq!(r["ok"], false, "{r}");
    assert_eq!(reference_of(&d), before, "nothing changed");
}

#[test]
fn an_abandoned_upload_changes_nothing() {
    let d = Daemon::start("");
    ok(&d.req(r#"{"cmd":"mode","mode":"pi"}"#));
    ok(&d.req(r#"{"cmd":"step","value":1e-4}"#));
    let before = reference_of(&d);
    let begin = r#"{"cmd":"trajectory","action":"begin","unit":"m","points":4}"#;
    let half = r#"{"cmd":"trajectory","action":"data","t":[0,0.5],"v":[1e-4,2e-4]}"#;
    let rest = r#"{"cmd":"trajectory","action":"data","t":[1,1.5],"v":[2e-4,1e-4]}"#;
    let play1 = r#"{"cmd":"trajectory","action":"play","repeat":1}"#;
    {
        // Closed half-way: the upload goes with the connection.
        let mut c = d.client();
        ok(&c.req(begin));
        assert_eq!(ok(&c.req(half))["received"], 2);
    }
    let mut c = d.client();
    let r = c.req(play1);
    assert_eq!(r["error"]["code"], "not_allowed", "{r}");
    assert_eq!(reference_of(&d), before);
    // Played before all points arrived: refused, and the upload is gone.
    ok(&c.req(begin));
    ok(&c.req(half));
    let r = c.req(play1);
    assert_eq!(r["error"]["code"], "invalid_argument", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("2 of the 4"),
        "{r}"
    );
    assert_eq!(c.req(play1)["error"]["code"], "not_allowed");
    // A bad chunk discards what came before it.
    for bad in [
        r#"{"cmd":"trajectory","action":"data","t":[1,1.5],"v":[2e-4]}"#,
        r#"{"cmd":"trajectory","action":"data","t":[1,"x"],"v":[2e-4,1e-4]}"#,
        r#"{"cmd":"trajectory","action":"data","t":[1,1.5,2,3],"v":[1e-4,1e-4,1e-4,1e-4]}"#,
        r#"{"cmd":"trajectory","action":"data","t":[1,1.5],"v":[2e-4,1e-4],"x":1}"#,
    ] {
        ok(&c.req(begin));
        ok(&c.req(half));
        let r = c.req(bad);
        assert_eq!(r["ok"], false, "{bad}: {r}");
        assert!(
            r["error"]["message"]
                .as_str()
                .unwrap()
                .contains("discarded")
                || r["error"]["message"]
                    .as_str()
                    .unwrap()
                    .contains("takes no argument"),
            "{r}"
        );
        let r = c.req(rest);
        assert_eq!(r["error"]["code"], "not_allowed", "{bad}: then {r}");
        assert_eq!(c.req(play1)["error"]["code"], "not_allowed", "{bad}");
    }
    // Cancelled: gone too.
    ok(&c.req(begin));
    ok(&c.req(half));
    assert_eq!(
        ok(&c.req(r#"{"cmd":"trajectory","action":"cancel"}"#))["discarded"],
        true
    );
    assert_eq!(c.req(play1)["error"]["code"], "not_allowed");
    assert_eq!(reference_of(&d), before, "nothing moved");
    // Whole, it plays; a current table does not fit mode pi.
    ok(&c.req(begin));
    ok(&c.req(half));
    ok(&c.req(rest));
    let r = ok(&c.req(play1)).clone();
    assert_eq!(r["table"], 1, "{r}");
    assert_eq!(r["duration"], 1.5, "{r}");
    ok(&c.req(r#"{"cmd":"trajectory","action":"begin","unit":"A","points":2}"#));
    ok(&c.req(r#"{"cmd":"trajectory","action":"data","t":[0,1],"v":[1,1]}"#));
    let r = c.req(play1);
    assert_eq!(r["error"]["code"], "not_allowed", "{r}");
    let s = status(&d);
    assert!(
        s["reference"]
            .as_str()
            .unwrap()
            .starts_with("trajectory table=1"),
        "{s}"
    );
    // `stop` ends a trajectory like any reference: mode off, 0 A.
    ok(&c.req(r#"{"cmd":"stop"}"#));
    let s = status(&d);
    assert_eq!(
        (&s["mode"], &s["reference"]),
        (&json!("off"), &json!("off")),
        "{s}"
    );
    assert_eq!(s["current"], 0.0, "{s}");
}

#[test]
fn the_learning_feedforward_learns_a_played_trajectory() {
    let mut d = Daemon::start("[learn]\nenabled = true\n");
    let dir = d.dir.path().to_path_buf();
    let csv = cosine_csv(&dir);
    let passes = 12;
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"step","value":5e-5}"#));
    // The same trajectory twice: without learning, then with it.
    ok(&d.req(r#"{"cmd":"learn","action":"off"}"#));
    std::thread::sleep(Duration::from_secs(2));
    let repeat = passes.to_string();
    let out = play(&d, &[csv.to_str().unwrap(), "--repeat", &repeat]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::thread::sleep(Duration::from_secs(passes as u64 + 2));
    ok(&d.req(r#"{"cmd":"learn","action":"on"}"#));
    let out = play(&d, &[csv.to_str().unwrap(), "--repeat", &repeat]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::thread::sleep(Duration::from_secs(passes as u64 + 2));
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let logs = d.logs();
    let s = samples(&logs[0]);
    let played = played_at(&events(&logs[0]));
    assert_eq!(played.len(), 2);
    let rate = Config::default().loop_.rate_hz;
    let plain = pass_rms(&s, played[0].0, 1.0, passes, rate);
    let learned = pass_rms(&s, played[1].0, 1.0, passes, rate);
    let um = |v: &[f64]| {
        v.iter()
            .map(|r| format!("{:.2}", r * 1e6))
            .collect::<Vec<_>>()
    };
    println!("per-pass RMS without learning: {:?} um", um(&plain));
    println!("per-pass RMS with learning:    {:?} um", um(&learned));
    // The last four passes: learning removes the repeatable part of the error (the
    // 8 µm sensor noise leaves the rest), and the error falls from the first passes.
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // The restart (docs/control.md §8.4): the second play's first pass starts where the
    // first play ended, approached from above, and carries a larger transient than the
    // first play's, which started from a step — with learning on or off (tests/learn.rs
    // measures both on the same history). That transient does not repeat and is not
    // learned: the second pass, the first with a correction, is no worse than the
    // second pass without learning, by more than the noise of a pass.
    let spread = {
        let m = mean(&plain[2..]);
        let v = plain[2..].iter().map(|x| (x - m).powi(2)).sum::<f64>() / (passes - 2) as f64;
        v.sqrt()
    };
    assert!(
        learned[1] <= plain[1] + (3.0 * spread).max(0.5e-6),
        "second pass {} m with learning against {} m without",
        learned[1],
        plain[1]
    );
    let (p, l) = (mean(&plain[passes - 4..]), mean(&learned[passes - 4..]));
    assert!(l < 0.8 * p, "learned {l} m against {p} m without learning");
    assert!(
        l < learned[0] && l < learned[1],
        "decreasing: {:?}",
        um(&learned)
    );
}

/// Whether this process is root, as running a peer as another user needs.
fn root_for(what: &str) -> bool {
    if nix::unistd::geteuid().is_root() {
        return true;
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI: this test needs root {what}"
    );
    eprintln!("skipped: needs root {what}");
    false
}

/// A read-only peer (user `nobody`, group `daemon`, named `socket.readonly_group`)
/// running the real `msmctl play` is refused, and nothing moves.
#[test]
fn read_only_peers_cannot_play() {
    if !root_for("to run msmctl as another user") {
        return;
    }
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let d = Daemon::start_in(
        dir,
        "[socket]\ngroup = \"daemon\"\nreadonly_group = \"daemon\"\n",
    );
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"step","value":5e-5}"#));
    let before = reference_of(&d);
    let csv = cosine_csv(d.dir.path());
    std::fs::set_permissions(&csv, std::fs::Permissions::from_mode(0o644)).unwrap();
    let daemon_gid = nix::unistd::Group::from_name("daemon")
        .unwrap()
        .expect("group daemon")
        .gid
        .as_raw();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args([
            "play",
            csv.to_str().unwrap(),
            "--socket",
            d.socket.to_str().unwrap(),
        ])
        .uid(65534)
        .gid(daemon_gid)
        .output()
        .unwrap();
    let err = text(&out.stderr);
    assert!(
        !out.status.success(),
        "a read-only peer played: {}",
        text(&out.stdout)
    );
    assert!(
        err.contains("read-only access") && err.contains("not_allowed"),
        "{err}"
    );
    assert_eq!(reference_of(&d), before, "nothing moved");
    // Each step of an upload is refused to it, also on a raw connection.
    let me = std::env::current_exe().unwrap();
    let out = std::process::Command::new(me)
        .args([
            "--exact",
            "child_readonly_upload",
            "--nocapture",
            "--ignored",
        ])
        .env("PLAY_SOCKET", &d.socket)
        .uid(65534)
        .gid(daemon_gid)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    assert!(
        text(&out.stdout).contains("1 passed"),
        "{}",
        text(&out.stdout)
    );
    assert_eq!(reference_of(&d), before, "nothing moved");
}

/// Run by [`read_only_peers_cannot_play`] as the read-only peer.
#[test]
#[ignore = "run as a read-only peer by read_only_peers_cannot_play"]
fn child_readonly_upload() {
    let socket = PathBuf::from(std::env::var_os("PLAY_SOCKET").expect("PLAY_SOCKET"));
    let mut c = common::daemon::Client::connect(&socket);
    for req in [
        r#"{"cmd":"trajectory","action":"begin","unit":"m","points":2}"#,
        r#"{"cmd":"trajectory","action":"data","t":[0,1],"v":[1e-4,1e-4]}"#,
        r#"{"cmd":"trajectory","action":"play","repeat":1}"#,
    ] {
        let r = c.req(req);
        assert_eq!(r["error"]["code"], "not_allowed", "{req}: {r}");
    }
}
