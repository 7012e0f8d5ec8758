//! Learning control (docs/control.md §8) in the real `msmd` with the mock backend: the
//! daemon as a process, `msmctl` and the socket as clients, the MCAP read back (and by
//! the independent Python reader). The rig's truth is `position_true` of each sample.

mod common;

use common::daemon::{msmctl, python_check, Daemon};
use msmd::control::{Command, LearnCommand, Reference};
use msmd::log::reader::LogReader;
use msmd::sample::{LoopEvent, Sample};
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};

/// The 1 Hz sine of docs/control.md §8.5, 200 ± 150 µm.
const SINE: &str = r#"{"cmd":"sine","offset":2e-4,"amplitude":1.5e-4,"frequency":1}"#;

fn ok(v: &Value) -> &Value {
    assert_eq!(v["ok"], true, "refused: {v}");
    v
}

fn samples(file: &Path) -> Vec<Sample> {
    LogReader::open(file)
        .unwrap()
        .samples()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

fn events(file: &Path) -> Vec<LoopEvent> {
    msmd::log::open::open_log(file).unwrap().events
}

fn learn_status(d: &Daemon) -> Value {
    ok(&d.req(r#"{"cmd":"status"}"#))["learn"].clone()
}

/// Poll `status.learn` until `done` holds, at most `limit`; the last one seen.
fn wait_learn(d: &Daemon, limit: Duration, done: impl Fn(&Value) -> bool) -> Value {
    let t = Instant::now();
    loop {
        let l = learn_status(d);
        if done(&l) || t.elapsed() > limit {
            return l;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn socket(d: &Daemon) -> String {
    d.socket.to_str().unwrap().to_string()
}

/// `msmctl learn ACTION` against the daemon; its stdout.
fn msmctl_learn(d: &Daemon, action: &str) -> String {
    let out = msmctl(&["learn", action, "--socket", &socket(d)]);
    assert!(out.status.success(), "msmctl learn {action}: {out:?}");
    String::from_utf8(out.stdout).unwrap()
}

/// The cycle at which the periodic reference took effect (its `applied` event).
fn sine_start(ev: &[LoopEvent]) -> u64 {
    ev.iter()
        .find_map(|e| match e {
            LoopEvent::Applied {
                seq,
                command: Command::Reference(Reference::Sine { .. }),
            } => Some(*seq),
            _ => None,
        })
        .expect("an applied sine")
}

fn learn_applied(ev: &[LoopEvent], action: LearnCommand) -> u64 {
    ev.iter()
        .find_map(|e| match e {
            LoopEvent::Applied {
                seq,
                command: Command::Learn(a),
            } if *a == action => Some(*seq),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no applied learn {}", action.as_str()))
}

/// RMS of x* − position_true over each whole period of `per` samples from `start`,
/// computed here from the samples (independently of `replay`).
fn truth_rms_per_period(s: &[Sample], start: u64, per: u64) -> Vec<f64> {
    let first = s.iter().position(|x| x.seq == start).unwrap();
    s[first..]
        .chunks_exact(per as usize)
        .map(|c| {
            assert_eq!(c[c.len() - 1].seq - c[0].seq, per - 1, "a gap in the log");
            let sq: f64 = c
                .iter()
                .map(|x| {
                    assert!(x.position_true.is_finite(), "the mock logs its truth");
                    let e = x.reference as f64 - x.position_true as f64;
                    e * e
                })
                .sum();
            (sq / per as f64).sqrt()
        })
        .collect()
}

/// The learning curve on stderr, µm to 0.1.
fn print_curve(curve: &[f64]) {
    eprintln!(
        "truth rms per period (um): {:?}",
        curve
            .iter()
            .map(|r| (r * 1e7).round() / 10.0)
            .collect::<Vec<_>>()
    );
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// `replay --json` of one log: its first report.
fn replay_json(file: &Path, extra: &[&str]) -> Value {
    let mut args = vec!["replay", "--json"];
    args.extend_from_slice(extra);
    args.push(file.to_str().unwrap());
    let out = msmctl(&args);
    assert!(out.status.success(), "{out:?}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v[0].clone()
}

/// Every sample inside the limits the status reports: current in [0, current_max],
/// the rig's true position in [position_min, position_max].
fn assert_safe(s: &[Sample], limits: &Value) {
    let imax = limits["current_max"].as_f64().unwrap();
    let (lo, hi) = (
        limits["position_min"].as_f64().unwrap(),
        limits["position_max"].as_f64().unwrap(),
    );
    for x in s {
        let (i, p) = (x.current as f64, x.position_true as f64);
        assert!((0.0..=imax).contains(&i), "seq {}: {i} A", x.seq);
        assert!((lo..=hi).contains(&p), "seq {}: true position {p} m", x.seq);
    }
    assert_eq!(s.last().unwrap().current, 0.0, "the run ends at 0 A");
}

#[test]
fn learning_on_the_mock_falls_well_below_the_same_run_without_it() {
    // Any seed: the margin below is not tuned to one.
    let seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
        % 1_000_000;
    eprintln!("mock seed {seed}");
    let mut d = Daemon::start(&format!("[daq.mock]\nseed = {seed}\n"));
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(SINE));
    let off = learn_status(&d);
    assert_eq!(off["state"], "off", "{off}");
    assert_eq!(
        off["reason"], "learning off: learn.enabled is false",
        "{off}"
    );
    // 21 periods without learning, then 22 with it (counted below from the log).
    std::thread::sleep(Duration::from_secs(21));
    let said = msmctl_learn(&d, "on");
    assert!(
        said.starts_with("ok: learning on the target, 0 periods"),
        "{said}"
    );
    // The state is that of the last cycle: one held by a saturated command reads
    // "holding", so wait for one that learned.
    let l = wait_learn(&d, Duration::from_secs(60), |l| {
        l["periods"].as_u64() >= Some(21) && l["state"] == "learning"
    });
    assert_eq!(l["state"], "learning", "{l}");
    assert!(l["periods"].as_u64() >= Some(21), "{l}");
    assert!(l["last_rms_um"].as_f64().unwrap() > 0.0, "{l}");
    let text = String::from_utf8(msmctl(&["status", "--socket", &socket(&d)]).stdout).unwrap();
    assert!(
        text.contains("learn       learning on the target, "),
        "{text}"
    );
    let said = msmctl_learn(&d, "off");
    assert!(said.contains("off on the target"), "{said}");
    assert!(said.contains("switched off by command"), "{said}");
    std::thread::sleep(Duration::from_millis(500));
    let limits = ok(&d.req(r#"{"cmd":"status"}"#))["limits"].clone();
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("learning on: starting afresh on the reference in force"),
        "the journal says why: {err}"
    );
    assert!(
        err.contains("learning off: the correction fades out"),
        "{err}"
    );

    let log = &d.logs()[0];
    let s = samples(log);
    let ev = events(log);
    let start = sine_start(&ev);
    let (on, off) = (
        learn_applied(&ev, LearnCommand::On),
        learn_applied(&ev, LearnCommand::Off),
    );
    assert_safe(&s, &limits);
    // No correction before `learn on`; one after it.
    assert!(s.iter().filter(|x| x.seq < on).all(|x| x.u_learn == 0.0));
    assert!(s
        .iter()
        .any(|x| x.seq > on && x.seq < off && x.u_learn != 0.0));
    let per = 2000; // 1 Hz at the default 2 kHz
    let curve = truth_rms_per_period(&s, start, per);
    let before = ((on - start) / per) as usize;
    let after_off = ((off - start) / per) as usize;
    // Without learning: periods 6.. up to `learn on` (past the start transient).
    let none = mean(&curve[5..before]);
    // With learning: the last 5 whole periods before `learn off`.
    let learned = mean(&curve[after_off - 5..after_off]);
    print_curve(&curve);
    eprintln!(
        "no learning {:.2} um, learning {:.2} um ({:.0} %)",
        none * 1e6,
        learned * 1e6,
        100.0 * learned / none
    );
    // docs/control.md §8.5 measured 58–61 % (seeds 1–3); 80 % holds for any seed.
    assert!(learned < 0.8 * none, "{learned} vs {none}");

    // replay's learning curve is the same, against the truth; resim is bit-exact.
    let r = replay_json(log, &["--resim"]);
    let seg = r["replay"]["segments"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["periods"].is_object())
        .expect("a periodic segment")
        .clone();
    assert_eq!(seg["periods"]["basis"], "truth", "{seg}");
    let rms: Vec<f64> = seg["periods"]["rms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(rms.len() >= after_off, "{} periods", rms.len());
    for (k, (a, b)) in rms.iter().zip(&curve).enumerate() {
        assert!((a - b).abs() <= 1e-9 * b, "period {}: {a} vs {b}", k + 1);
    }
    assert!(seg["rms_truth"].as_f64().unwrap() < seg["rms"].as_f64().unwrap());
    let resim = &r["resim"];
    assert_eq!(resim["cycles"].as_u64(), Some(s.len() as u64), "{resim}");
    assert_eq!(resim["mismatches"], 0, "{resim}");
    if let Some(py) = python_check(log) {
        assert_eq!(py["samples"].as_u64(), Some(s.len() as u64), "{py}");
        // The field is in the schema the independent reader decodes.
        assert_eq!(py["last"]["u_learn"].as_f64(), Some(0.0), "{py}");
        assert!(py["first"]["u_learn"].is_number(), "{py}");
    }
}

#[test]
fn a_wrong_lead_is_caught_by_the_monitor_which_says_why_and_fades_out() {
    // Half a period off at 1 Hz (docs/control.md §8.5).
    let mut d = Daemon::start("[learn]\nenabled = true\nlead_s = 0.5\n");
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(SINE));
    let l = wait_learn(&d, Duration::from_secs(120), |l| l["state"] == "off");
    assert_eq!(l["state"], "off", "the monitor did not switch off: {l}");
    let reason = l["reason"].as_str().unwrap().to_string();
    assert!(
        reason.starts_with("learning off: error grew from ") && reason.ends_with(" periods"),
        "{reason}"
    );
    let text = String::from_utf8(msmctl(&["status", "--socket", &socket(&d)]).stdout).unwrap();
    assert!(text.contains(&reason), "{text}");
    // Two more periods on the rig after the switch-off.
    std::thread::sleep(Duration::from_secs(2));
    let limits = ok(&d.req(r#"{"cmd":"status"}"#))["limits"].clone();
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains(&reason), "the journal says why: {err}");

    let log = &d.logs()[0];
    let s = samples(log);
    let ev = events(log);
    let offs: Vec<&LoopEvent> = ev
        .iter()
        .filter(|e| matches!(e, LoopEvent::LearningOff { .. }))
        .collect();
    assert_eq!(offs.len(), 1, "{offs:?}");
    let LoopEvent::LearningOff {
        seq,
        from,
        to,
        periods,
    } = *offs[0]
    else {
        unreachable!()
    };
    assert!(to > from, "{from} → {to}");
    let said = format!(
        "learning off: error grew from {:.1} to {:.1} µm over {periods} periods",
        from * 1e6,
        to * 1e6
    );
    assert_eq!(said, reason);
    assert_safe(&s, &limits);
    // The correction fades with 20 ms: after 0.5 s (25 time constants) it is gone.
    let peak = s
        .iter()
        .filter(|x| x.seq <= seq)
        .fold(0.0f32, |m, x| m.max(x.u_learn.abs()));
    assert!(peak > 0.0, "it had learned something");
    let left = s
        .iter()
        .filter(|x| x.seq >= seq + 1000)
        .fold(0.0f32, |m, x| m.max(x.u_learn.abs()));
    assert!(left <= 1e-6 * peak, "{left} left of {peak}");
    assert!(s.iter().filter(|x| x.seq >= seq + 1000).count() > 1000);
    if let Some(py) = python_check(log) {
        assert_eq!(py["event_kinds"]["learning_off"], 1, "{py}");
    }
}

#[test]
fn a_new_reference_and_reset_start_the_table_afresh_and_commands_switch_it() {
    let mut d = Daemon::start("[learn]\nenabled = true\n");
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(SINE));
    let l = wait_learn(&d, Duration::from_secs(60), |l| {
        l["periods"].as_u64() >= Some(3)
    });
    assert_eq!(l["state"], "learning", "{l}");
    assert!(l["periods"].as_u64() >= Some(3), "{l}");
    assert!(l["lead_s"].as_f64().unwrap() > 0.0, "{l}");
    let out = msmctl(&["watch", "--count", "1", "--socket", &socket(&d)]);
    let watch = String::from_utf8(out.stdout).unwrap();
    assert!(
        watch.contains("\nlearn       learning on the target, "),
        "watch shows the learn line: {watch}"
    );
    let said = msmctl_learn(&d, "reset");
    assert!(said.contains(", 0 periods, no period yet"), "{said}");
    let l = wait_learn(&d, Duration::from_secs(60), |l| {
        l["periods"].as_u64() >= Some(2)
    });
    assert!(l["periods"].as_u64() >= Some(2), "{l}");
    // A new reference: 0.2 Hz, so no period can complete before the status below.
    ok(&d.req(r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":0.2}"#));
    // The table starts afresh; the move to the new sine may saturate the command for a
    // few cycles (the slew limit), which holds the learner without learning.
    let l = learn_status(&d);
    assert_eq!(l["periods"], 0, "{l}");
    assert!(l["state"] == "learning" || l["state"] == "holding", "{l}");
    // Not periodic: waiting, and why.
    ok(&d.req(r#"{"cmd":"step","value":2e-4}"#));
    let l = learn_status(&d);
    assert_eq!(l["state"], "waiting", "{l}");
    assert_eq!(l["reason"], "waiting: the reference is not periodic", "{l}");
    assert!(msmctl_learn(&d, "off").contains("switched off by command"));
    assert_eq!(learn_status(&d)["state"], "off");
    assert!(msmctl_learn(&d, "on").starts_with("ok: waiting on the target"));
    // The socket names what it does not know.
    let r = d.req(r#"{"cmd":"learn","action":"faster"}"#);
    assert_eq!(r["ok"], false, "{r}");
    assert!(
        r["error"]["message"].as_str().unwrap().contains("faster"),
        "{r}"
    );
    assert_eq!(learn_status(&d)["state"], "waiting", "nothing half-applied");
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("learning reset: the table is cleared"),
        "{err}"
    );
    let log = &d.logs()[0];
    assert_eq!(samples(log).last().unwrap().current, 0.0);
}

#[test]
fn a_daq_fault_holds_the_table_and_learning_goes_on_between_faults() {
    // Single dropouts on 30 % of the readings (20 in a row would be the safe state).
    let mut d = Daemon::start("[daq.mock]\ndropout_rate = 0.3\n[learn]\nenabled = true\n");
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(SINE));
    // (The start, from 0 m to the sine, also holds: the command saturates there.)
    let l = wait_learn(&d, Duration::from_secs(60), |l| {
        l["state"] == "holding" && l["reason"] == "holding: DAQ fault"
    });
    assert_eq!(l["state"], "holding", "{l}");
    assert_eq!(l["reason"], "holding: DAQ fault", "{l}");
    let l = wait_learn(&d, Duration::from_secs(90), |l| {
        l["periods"].as_u64() >= Some(20)
    });
    assert!(l["periods"].as_u64() >= Some(20), "learning went on: {l}");
    let st = ok(&d.req(r#"{"cmd":"status"}"#)).clone();
    assert_eq!(st["safe_state"], false, "{st}");
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let log = &d.logs()[0];
    let s = samples(log);
    let start = sine_start(&events(log));
    assert_safe(&s, &st["limits"]);
    // After the first learned period the table is held *and applied* in faulted
    // cycles (docs/control.md §8.4), not dropped.
    let (mut held, mut applied) = (0usize, 0usize);
    for x in s.iter().filter(|x| x.seq >= start + 2 * 2000) {
        if x.flags & msmd::control::flags::DAQ_FAULT != 0 {
            held += 1;
            applied += usize::from(x.u_learn != 0.0);
        }
    }
    assert!(held > 1000, "{held} faulted cycles");
    assert!(applied * 10 > held * 9, "{applied} of {held} applied");
    // And what it learned between the faults still helps: the last three whole periods
    // track the truth better than periods 2–5, after the start's transient and before
    // learning had time to act (the first period after the start teaches nothing, so
    // period 2 has no correction and period 3 the first; docs/control.md §8.4).
    let curve = truth_rms_per_period(&s, start, 2000);
    print_curve(&curve);
    let n = curve.len();
    assert!(n >= 20, "{n} periods");
    assert!(mean(&curve[n - 3..]) < mean(&curve[1..5]), "{curve:?}");
}
