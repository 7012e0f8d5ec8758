//! `msmctl commission` (docs/cli.md, docs/control.md §9) against a real `msmd` on the
//! default mock rig: the real binaries, the socket spoken to as a client, the runs read
//! back from the daemon's MCAP log. Short excitations (flags) keep each test well under
//! a minute in a debug build; the defaults are for users.

mod common;

use common::daemon::{commission, Daemon, SHORT_COMMISSION as SHORT};
use msmd::config::Config;
use serde_json::Value;
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn run(mut c: Command) -> (Output, String) {
    let out = c.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    (out, err)
}

fn status(d: &Daemon) -> Value {
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["ok"], true, "{s}");
    s
}

/// Mode off and 0 A, as every end of a commissioning run must leave the daemon.
fn assert_off_at_zero(d: &Daemon, what: &str) {
    let s = status(d);
    assert_eq!(s["mode"], "off", "{what}: {s}");
    assert_eq!(s["current"], 0.0, "{what}: {s}");
    assert_eq!(s["reference"], "off", "{what}: {s}");
}

#[test]
fn commissioning_writes_a_model_the_daemon_accepts_and_that_beats_the_seed_table() {
    let d = Daemon::start("");
    let out_file = d.dir.path().join("model.toml");
    let mut args = SHORT.to_vec();
    args.extend(["--no-trial", "--json", "--out", out_file.to_str().unwrap()]);
    let t = Instant::now();
    let (out, err) = run(commission(&d, &args));
    assert!(out.status.success(), "{err}");
    println!(
        "commission (no trial) took {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let j: Value = serde_json::from_slice(&out.stdout).unwrap();
    let cands = j["candidates"].as_array().unwrap();
    assert_eq!(cands.len(), 3, "{j}");
    let w = j["winner"].as_u64().unwrap() as usize;
    assert_eq!(w, j["validation_winner"].as_u64().unwrap() as usize);
    let win_valid = cands[w]["validation"]["rms_m"].as_f64().unwrap();
    let seed_valid = j["seed_validation"]["rms_m"].as_f64().unwrap();
    println!(
        "winner {} validation {:.2} um, seed table {:.2} um",
        cands[w]["label"],
        win_valid * 1e6,
        seed_valid * 1e6
    );
    assert!(win_valid < seed_valid, "{j}");
    assert_eq!(j["trials"].as_array().unwrap().len(), 0);
    assert_eq!(j["applied"], false);
    // Both runs were recorded and read back: two logs in the daemon's directory.
    for k in ["training_log", "validation_log"] {
        let f = j[k].as_str().unwrap();
        assert!(std::path::Path::new(f).starts_with(&d.log_dir), "{f}");
    }
    assert_off_at_zero(&d, "after commissioning");

    // The written file parses with the config loader and holds the winner's operators.
    let text = std::fs::read_to_string(&out_file).unwrap();
    let cfg = Config::from_toml(&text).unwrap();
    let alpha: Vec<f64> = j["model"]["alpha"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(cfg.model.alpha, alpha);
    assert_eq!(
        cfg.model.gamma.len(),
        cands[w]["operators"].as_u64().unwrap() as usize
    );
    assert!(text.contains("<- winner"), "{text}");
    // A daemon starts with it as its inline [model], and as its `[model] file`.
    let d2 = Daemon::start(&text);
    assert_off_at_zero(&d2, "a daemon on the written model");
    assert_eq!(model_show(&d2)["model"]["alpha"], j["model"]["alpha"]);
    let d3 = Daemon::start(&format!("[model]\nfile = \"{}\"\n", out_file.display()));
    let m = model_show(&d3);
    assert_eq!(m["model_status"]["source"], "file", "{m}");
    assert_eq!(m["model"]["gamma"], j["model"]["gamma"], "{m}");
}

#[test]
fn a_daemon_in_a_position_mode_is_refused_and_left_as_it_is() {
    let d = Daemon::start("");
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"2dof"}"#)["ok"], true);
    let logs = d.logs();
    let (out, err) = run(commission(&d, SHORT));
    assert!(!out.status.success());
    assert!(err.contains("mode `2dof`"), "{err}");
    let s = status(&d);
    assert_eq!(s["mode"], "2dof", "{s}");
    assert_eq!(d.logs(), logs, "no log was started or rotated");
}

#[test]
fn a_read_only_peer_is_refused_before_anything_moves() {
    if !nix::unistd::geteuid().is_root() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: this test needs root (to run msmctl as another user)"
        );
        eprintln!("skipped: needs root to run msmctl as a read-only peer");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let d = Daemon::start_in(
        dir,
        "[socket]\ngroup = \"daemon\"\nreadonly_group = \"daemon\"\n",
    );
    let daemon_gid = nix::unistd::Group::from_name("daemon")
        .unwrap()
        .expect("group daemon")
        .gid
        .as_raw();
    // The config msmctl reads must be readable by nobody.
    std::fs::set_permissions(&d.config, std::fs::Permissions::from_mode(0o644)).unwrap();
    let logs = d.logs();
    let mut c = commission(&d, SHORT);
    c.uid(65534).gid(daemon_gid);
    let (out, err) = run(c);
    assert!(!out.status.success());
    assert!(err.contains("read-only access"), "{err}");
    assert_off_at_zero(&d, "after the refusal");
    assert_eq!(d.logs(), logs, "no log was started or rotated");
}

#[test]
fn ctrl_c_mid_run_leaves_the_daemon_off_at_zero_amperes() {
    let d = Daemon::start("");
    // The default excitation: minutes long, so SIGINT surely lands mid-run.
    let child = spawn_until(&d, &["--no-trial"], "the excitation", 30, |s| {
        s["mode"] == "current" && s["current"].as_f64().unwrap() > 0.2
    });
    let err = interrupt(child);
    assert!(err.contains("mode off, 0 A"), "{err}");
    assert_off_at_zero(&d, "after Ctrl-C");
}

/// `msmctl commission ARGS` started on `d`, returned once `reached` holds for the
/// daemon's status (checked every 50 ms, at most `seconds`; `what` names the stage).
fn spawn_until(
    d: &Daemon,
    args: &[&str],
    what: &str,
    seconds: u64,
    mut reached: impl FnMut(&Value) -> bool,
) -> std::process::Child {
    let mut child = commission(d, args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    loop {
        let s = status(d);
        if reached(&s) {
            return child;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "msmctl ended before {what}"
        );
        assert!(
            t.elapsed() < Duration::from_secs(seconds),
            "{what} never started: {s}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Ctrl-C to a running `msmctl commission`: it must end within 30 s, fail and say it
/// was interrupted; its stderr.
fn interrupt(mut child: std::process::Child) -> String {
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let t = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "msmctl did not end after SIGINT"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("interrupted by SIGINT"), "{err}");
    err
}

fn model_show(d: &Daemon) -> Value {
    let r = d.req(r#"{"cmd":"model","action":"show"}"#);
    assert_eq!(r["ok"], true, "{r}");
    r
}

#[test]
fn the_trial_loads_each_shortlisted_model_and_apply_leaves_the_best_tracker() {
    let d = Daemon::start("");
    let mut args = SHORT.to_vec();
    args.extend(["--trial-periods", "3", "--apply", "--json", "--tune"]);
    let t = Instant::now();
    let (out, err) = run(commission(&d, &args));
    assert!(out.status.success(), "{err}");
    println!(
        "commission with the trial took {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let j: Value = serde_json::from_slice(&out.stdout).unwrap();
    let trials = j["trials"].as_array().unwrap();
    // The daemon's own model as the baseline, then the shortlist of three.
    assert_eq!(trials.len(), 4, "{j}");
    assert!(trials[0]["candidate"].is_null(), "{j}");
    let mut best = (f64::INFINITY, usize::MAX);
    for tr in trials {
        let f = tr["filtered"]["rms_m"].as_f64().unwrap();
        // The mock rig knows its true position: the score against it is there too.
        let truth = tr["truth"]["rms_m"].as_f64().unwrap();
        println!(
            "{:<16} filtered {:.2} um, truth {:.2} um",
            tr["label"].as_str().unwrap(),
            f * 1e6,
            truth * 1e6
        );
        assert!(f > 0.0 && f < 50e-6 && truth > 0.0 && truth < 50e-6, "{tr}");
        assert!(tr["samples"].as_u64().unwrap() >= 3900, "{tr}");
        if let Some(c) = tr["candidate"].as_u64() {
            if f < best.0 {
                best = (f, c as usize);
            }
        }
    }
    // The one that tracks best wins, whatever the validation said.
    assert_eq!(j["winner"].as_u64().unwrap() as usize, best.1, "{j}");
    let shortlisted: Vec<u64> = trials[1..]
        .iter()
        .map(|t| t["candidate"].as_u64().unwrap())
        .collect();
    assert_eq!(shortlisted[0], j["validation_winner"].as_u64().unwrap());
    assert_eq!(j["applied"], true);
    // The winner is in force, the daemon off at 0 A.
    assert_off_at_zero(&d, "after the trial");
    let m = model_show(&d);
    assert_eq!(m["model_status"]["source"], "socket", "{m}");
    assert_eq!(m["model"]["alpha"], j["model"]["alpha"], "{m}");
    assert_eq!(m["model"]["gamma"], j["model"]["gamma"], "{m}");
    // `--tune --apply`: the gains the gain trial proposes are in force too.
    let (kp, ki) = gain_trials(&j);
    let g = &status(&d)["gains"];
    assert_eq!(
        (g["kp"].as_f64(), g["ki"].as_f64()),
        (Some(kp), Some(ki)),
        "{g}"
    );
}

/// The gain trial of a `--tune` report, checked: the daemon's gains first (the winner's
/// model-trial run), then margin-checked sets; each run scored against the truth and by
/// the estimate from the sensor, which must be near it; the proposal the lowest
/// estimate; the lead the plant's. Returns the proposed (kp, ki).
fn gain_trials(j: &Value) -> (f64, f64) {
    let cfg = Config::default();
    let trials = j["gain_trials"].as_array().unwrap();
    assert!(trials.len() >= 3, "{j}");
    assert_eq!(trials[0]["gains"]["kp"].as_f64(), Some(cfg.control.kp));
    let winner_trial = j["trials"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["candidate"] == j["winner"])
        .unwrap();
    assert_eq!(trials[0]["score"], *winner_trial, "{j}");
    let mut best = (f64::INFINITY, usize::MAX);
    for (i, t) in trials.iter().enumerate() {
        let est = t["score"]["estimated"]["rms_m"].as_f64().unwrap();
        let truth = t["score"]["truth"]["rms_m"].as_f64().unwrap();
        println!(
            "{:<16} kp {:>8.1} ki {:>9.1}: estimated {:.2} um, truth {:.2} um",
            t["gains"]["label"].as_str().unwrap(),
            t["gains"]["kp"].as_f64().unwrap(),
            t["gains"]["ki"].as_f64().unwrap(),
            est * 1e6,
            truth * 1e6
        );
        // 3 s scored against 8 µm of noise: the estimate's spread is about 0.1 µm.
        assert!((est - truth).abs() < 0.5e-6 + 0.3 * truth, "{t}");
        if i > 0 {
            assert!(
                t["gains"]["phase_margin_deg"].as_f64().unwrap() >= 45.0,
                "{t}"
            );
            assert!(t["gains"]["gain_margin_db"].as_f64().unwrap() >= 6.0, "{t}");
            assert!(
                t["gains"]["kp"].as_f64().unwrap() <= cfg.control.kp_max,
                "{t}"
            );
        }
        if est < best.0 {
            best = (est, i);
        }
    }
    assert_eq!(j["gain_winner"].as_u64(), Some(best.1 as u64), "{j}");
    assert_eq!(
        j["lead_s"].as_f64(),
        Some(msmd::analysis::commission_run::proposed_lead_s(&cfg))
    );
    let g = &trials[best.1]["gains"];
    (g["kp"].as_f64().unwrap(), g["ki"].as_f64().unwrap())
}

#[test]
fn tune_runs_gain_sets_on_the_rig_and_gives_the_daemon_its_gains_back() {
    let d = Daemon::start("");
    let own = status(&d)["gains"].clone();
    let mut args = SHORT.to_vec();
    args.extend([
        "--trial-periods",
        "3",
        "--trial-candidates",
        "1",
        "--tune",
        "--json",
    ]);
    let (out, err) = run(commission(&d, &args));
    assert!(out.status.success(), "{err}");
    let j: Value = serde_json::from_slice(&out.stdout).unwrap();
    gain_trials(&j);
    assert_eq!(
        status(&d)["gains"],
        own,
        "without --apply the daemon keeps its gains"
    );
    assert_eq!(model_show(&d)["model_status"]["source"], "revert");
    assert_off_at_zero(&d, "after the gain trial");
}

#[test]
fn ctrl_c_during_the_gain_trial_gives_the_daemon_its_gains_and_model_back() {
    let d = Daemon::start("");
    let own = status(&d)["gains"].clone();
    let own_model = model_show(&d)["model"].clone();
    let mut args = SHORT.to_vec();
    args.extend(["--trial-periods", "6", "--trial-candidates", "1", "--tune"]);
    // The model trial runs in 2dof with the daemon's gains: wait for a gain set of its
    // own (6 s of sine each, polled every 50 ms).
    let child = spawn_until(&d, &args, "the gain trial", 180, |s| {
        s["mode"] == "2dof" && s["gains"] != own
    });
    let err = interrupt(child);
    assert!(err.contains("own gains and model are back"), "{err}");
    assert_off_at_zero(&d, "after Ctrl-C in the gain trial");
    assert_eq!(status(&d)["gains"], own);
    let m = model_show(&d);
    assert_eq!(m["model_status"]["source"], "revert", "{m}");
    assert_eq!(m["model"], own_model, "{m}");
}

#[test]
fn ctrl_c_during_the_trial_stops_the_daemon_and_reverts_its_model() {
    let d = Daemon::start("");
    let own = model_show(&d)["model"].clone();
    let mut args = SHORT.to_vec();
    args.extend(["--trial-periods", "20"]);
    // Wait for a candidate's trial: 2dof with a model loaded over the socket.
    let child = spawn_until(&d, &args, "the trial", 120, |s| {
        s["mode"] == "2dof" && model_show(&d)["model_status"]["source"] == "socket"
    });
    let err = interrupt(child);
    assert!(err.contains("own model is back"), "{err}");
    assert_off_at_zero(&d, "after Ctrl-C in the trial");
    let m = model_show(&d);
    assert_eq!(m["model_status"]["source"], "revert", "{m}");
    assert_eq!(m["model"], own, "{m}");
}
