//! Online adaptation in the real daemon on the mock rig (docs/control.md §9, "In the
//! daemon"): a warming rig tracked better than with the fixed model, a constant reference
//! that is not adapted to, every accepted set better on its held-out rows, `adapt off` and
//! `adapt reset`, and a position stream the estimator cannot explain that never takes the
//! command out of its limits.

mod common;

use common::daemon::{msmctl, Daemon};
use msmd::analysis::identify::synthetic_run;
use msmd::config::Config;
use msmd::log::reader::LogReader;
use msmd::model::{KpHysteresis, PlantModel};
use msmd::rt::adapt::NOTE_PREFIX;
use msmd::sample::Sample;
use serde_json::Value;
use std::time::{Duration, Instant};

const RATE: f64 = 2000.0;

fn ok(v: &Value) -> &Value {
    assert_eq!(v["ok"], true, "refused: {v}");
    v
}

fn samples(d: &Daemon) -> Vec<Sample> {
    let logs = d.logs();
    assert_eq!(logs.len(), 1, "{logs:?}");
    LogReader::open(&logs[0])
        .unwrap()
        .samples()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

/// The weight sets put in force, from the log's `/msm/event` notes.
fn weight_notes(d: &Daemon) -> Vec<Value> {
    let logs = d.logs();
    LogReader::open(&logs[0])
        .unwrap()
        .events()
        .unwrap()
        .into_iter()
        .filter_map(|(_, e)| {
            let m = e["message"].as_str()?;
            serde_json::from_str(m.strip_prefix(NOTE_PREFIX)?).ok()
        })
        .collect()
}

fn adapt_status(d: &Daemon) -> Value {
    ok(&d.req(r#"{"cmd":"status"}"#))["adapt"].clone()
}

fn weights(v: &Value) -> Vec<f64> {
    v["weights"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g.as_f64().unwrap())
        .collect()
}

/// Wait until the daemon has run `seconds` of cycles (at most `limit` of wall time: a
/// debug build on a loaded 2-core VM keeps the 2 kHz pace, with margin).
fn run_until(d: &Daemon, seconds: f64, limit: Duration) {
    let t = Instant::now();
    loop {
        let seq = ok(&d.req(r#"{"cmd":"status"}"#))["seq"].as_u64().unwrap();
        if seq as f64 >= seconds * RATE {
            return;
        }
        assert!(t.elapsed() < limit, "only {seq} cycles after {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// RMS of reference − true position over samples with `from_s <= t < to_s`, m.
fn tracking_rms(s: &[Sample], from_s: f64, to_s: f64) -> f64 {
    let e: Vec<f64> = s
        .iter()
        .filter(|s| s.t >= from_s && s.t < to_s)
        .map(|s| (s.reference - s.position_true) as f64)
        .collect();
    assert!(
        e.len() as f64 > 0.9 * (to_s - from_s) * RATE,
        "{} samples",
        e.len()
    );
    (e.iter().map(|e| e * e).sum::<f64>() / e.len() as f64).sqrt()
}

/// RMS of the position `gamma` predicts from the logged currents (from rest, through the
/// plant, noise-free) against the true position, over `from_s <= t < to_s`, m.
fn prediction_rms(cfg: &Config, gamma: &[f64], s: &[Sample], from_s: f64, to_s: f64) -> f64 {
    let mut h = KpHysteresis::from_config(&cfg.model);
    h.set_weights(gamma).unwrap();
    let plant = PlantModel::from_config(&cfg.model);
    let ratio = cfg.model.dc_gain / plant.g.dc_gain();
    let current: Vec<f64> = s.iter().map(|s| s.current as f64).collect();
    let x = synthetic_run(&mut h, &plant, &current, RATE, 0.0, 0);
    let e: Vec<f64> = s
        .iter()
        .zip(&x)
        .filter(|(s, _)| s.t >= from_s && s.t < to_s)
        .map(|(s, x)| ratio * x - s.position_true as f64)
        .collect();
    (e.iter().map(|e| e * e).sum::<f64>() / e.len() as f64).sqrt()
}

/// A rig that warms up over 8 s (gain −8 %, thresholds +0.15 A, docs/control.md §5),
/// tracked by the feedforward alone (mode ff, where the model is all there is) on a 1 Hz
/// sine from the first cycle, so two daemons run the same samples until the first weight
/// swap; updates once a second on a 5 s window.
fn warming(adapt: bool) -> String {
    format!(
        "[control]\nmode = \"ff\"\nreference = \"sine:offset=200um,amplitude=150um,frequency=1Hz\"\n\
         [daq.mock]\nwarmup_s = 8.0\nwarmup_gain_drop = 0.08\nwarmup_threshold_shift_a = 0.15\n\
         [adapt]\nenabled = {adapt}\nupdate_s = 1.0\nwindow_s = 5.0\n"
    )
}

#[test]
fn on_a_warming_rig_adaptation_tracks_and_predicts_better_and_off_and_reset_do_what_they_say() {
    let cfg = Config::default();
    let commissioned = cfg.model.gamma.clone();
    let mut fixed = Daemon::start(&warming(false));
    let mut adapted = Daemon::start(&warming(true));
    let a0 = adapt_status(&adapted);
    assert_eq!(a0["enabled"], true, "{a0}");
    assert_eq!(a0["commissioned"], true, "{a0}");
    assert_eq!(adapt_status(&fixed)["state"], "off");

    // 24 s of cycles: warm-up over by 8 s, then 16 s on the warm rig.
    run_until(&adapted, 24.0, Duration::from_secs(150));
    run_until(&fixed, 24.0, Duration::from_secs(150));
    let before_off = adapt_status(&adapted);
    assert_eq!(before_off["state"], "adapting", "{before_off}");
    let accepted = before_off["accepted"].as_u64().unwrap();
    assert!(accepted >= 1, "no update accepted: {before_off}");
    let adapted_weights = weights(&before_off);
    assert_ne!(adapted_weights, commissioned);
    assert_eq!(before_off["commissioned"], false);
    assert_eq!(before_off["refused_by_loop"], 0);
    let model = ok(&adapted.req(r#"{"cmd":"status"}"#))["model"].clone();
    assert_eq!(
        model["source"], "adapt",
        "status.model shows the adapted set: {model}"
    );
    let fixed_status = adapt_status(&fixed);
    assert_eq!(fixed_status["accepted"], 0, "{fixed_status}");
    assert_eq!(weights(&fixed_status), commissioned);

    // `adapt off`: no more updates, the last accepted set stays in force.
    let off = ok(&adapted.req(r#"{"cmd":"adapt","action":"off"}"#))["adapt"].clone();
    assert_eq!(off["state"], "off", "{off}");
    let in_force = weights(&off);
    let seq_off = ok(&adapted.req(r#"{"cmd":"status"}"#))["seq"]
        .as_u64()
        .unwrap();
    run_until(
        &adapted,
        seq_off as f64 / RATE + 3.0,
        Duration::from_secs(30),
    );
    let later = adapt_status(&adapted);
    assert_eq!(weights(&later), in_force, "adapt off changed the weights");
    assert_eq!(later["accepted"], off["accepted"], "{later}");

    // `adapt reset` (through msmctl): back to the commissioned weights, in force when
    // the reply comes.
    let socket = adapted.socket.to_str().unwrap().to_string();
    let out = msmctl(&["adapt", "reset", "--json", "--socket", &socket]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reset: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(weights(&reset), commissioned, "{reset}");
    assert_eq!(reset["commissioned"], true);
    assert_eq!(reset["last_change"]["source"], "reset");
    assert_eq!(reset["state"], "off", "a reset does not switch adapting on");
    let out = msmctl(&["adapt", "on", "--socket", &socket]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.starts_with("ok: adapt adapting"), "{text}");

    let (code, err) = adapted.terminate();
    assert_eq!(code, Some(0), "{err}");
    let (code, err) = fixed.terminate();
    assert_eq!(code, Some(0), "{err}");
    let (sa, sf) = (samples(&adapted), samples(&fixed));

    // Tracking against the truth over the warm part before `adapt off`.
    let (from, to) = (12.0, 24.0);
    let (ta, tf) = (tracking_rms(&sa, from, to), tracking_rms(&sf, from, to));
    eprintln!(
        "tracking rms vs truth, {from}..{to} s: adapted {:.2} um, fixed {:.2} um ({accepted} updates)",
        ta * 1e6,
        tf * 1e6
    );
    assert!(ta < tf, "adapted {ta:e} m, fixed {tf:e} m");
    // Prediction of the true position by the adapted weights against the commissioned
    // ones, on the fixed run's currents (data the estimator never saw).
    let (pa, pc) = (
        prediction_rms(&cfg, &adapted_weights, &sf, from, to),
        prediction_rms(&cfg, &commissioned, &sf, from, to),
    );
    eprintln!(
        "prediction rms vs truth: adapted weights {:.2} um, commissioned {:.2} um",
        pa * 1e6,
        pc * 1e6
    );
    assert!(pa < pc, "adapted {pa:e} m, commissioned {pc:e} m");

    // Every set in force is in the log; each accepted one predicted its held-out rows
    // strictly better than the set it replaced.
    let notes = weight_notes(&adapted);
    let adapt_notes: Vec<&Value> = notes.iter().filter(|n| n["source"] == "adapt").collect();
    assert_eq!(adapt_notes.len() as u64, accepted, "{notes:?}");
    for n in &adapt_notes {
        let (b, a) = (
            n["held_out_before_m"].as_f64().unwrap(),
            n["held_out_after_m"].as_f64().unwrap(),
        );
        assert!(a < b, "an accepted set predicted worse: {n}");
    }
    assert_eq!(notes.last().unwrap()["source"], "reset");
    // And on `/msm/model`: the start's model, then every set in force (source `adapt`, the
    // reset included), each from the cycle the loop took it.
    let models = LogReader::open(&adapted.logs()[0])
        .unwrap()
        .models()
        .unwrap();
    let adapt_models: Vec<_> = models
        .iter()
        .filter(|m| m.source == msmd::model::ModelSource::Adapt)
        .collect();
    assert_eq!(adapt_models.len(), notes.len(), "{models:?}");
    for (m, n) in adapt_models.iter().zip(&notes) {
        assert_eq!(m.seq, n["cycle"].as_u64().unwrap());
        assert_eq!(serde_json::json!(m.model.gamma), n["gamma"]);
    }
    // The samples changed with the weights: the feedforward ran on them.
    let last_adapt = adapt_notes.last().unwrap()["cycle"].as_u64().unwrap();
    assert!(last_adapt > 0 && last_adapt < sa.len() as u64);
    // From the newest sample a set was fitted on to the cycle it ran from (docs/control.md
    // §9, "Cost"): printed, not asserted (a loaded machine's figure).
    let mut lags: Vec<f64> = adapt_notes
        .iter()
        .map(|n| {
            let end = n["window_end_cycle"].as_u64().unwrap();
            let cycle = n["cycle"].as_u64().unwrap();
            assert!(cycle > end, "{n}");
            (cycle - end) as f64 / RATE
        })
        .collect();
    lags.sort_by(f64::total_cmp);
    eprintln!(
        "window end to weights in force: median {:.1} ms, max {:.1} ms ({} sets)",
        lags[lags.len() / 2] * 1e3,
        lags[lags.len() - 1] * 1e3,
        lags.len()
    );
    // The re-simulation of the adapted run hands every set to the loop's weights port at
    // its logged cycle: bit for bit.
    let log = msmd::log::open::open_log(&adapted.logs()[0]).unwrap();
    let r = msmd::analysis::resim::resimulate_with_models(
        sa.iter().copied().map(Ok),
        &log.events,
        &log.models,
        &log.config,
    )
    .unwrap();
    assert!(r.is_exact(), "{}", r.text());
    assert_eq!(r.cycles, sa.len() as u64);
}

#[test]
fn a_constant_reference_is_not_adapted_to() {
    let cfg = Config::default();
    // Mode ff on a constant reference; adapting switched on once the start's transient
    // has left the 5 s window.
    let mut d = Daemon::start(
        "[control]\nmode = \"ff\"\nreference = \"step:value=200um\"\n\
         [adapt]\nupdate_s = 1.0\nwindow_s = 5.0\n",
    );
    run_until(&d, 6.0, Duration::from_secs(60));
    let on = ok(&d.req(r#"{"cmd":"adapt","action":"on"}"#))["adapt"].clone();
    assert_eq!(on["state"], "adapting", "{on}");
    let seq = ok(&d.req(r#"{"cmd":"status"}"#))["seq"].as_u64().unwrap();
    run_until(&d, seq as f64 / RATE + 6.0, Duration::from_secs(60));
    let a = adapt_status(&d);
    assert_eq!(a["accepted"], 0, "{a}");
    assert!(
        a["reasons"]["nothing_excited"].as_u64().unwrap() >= 3,
        "updates were tried and found nothing excited: {a}"
    );
    assert_eq!(weights(&a), cfg.model.gamma);
    assert_eq!(a["commissioned"], true);
    assert_eq!(a["last_change"], Value::Null);
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    assert!(weight_notes(&d).is_empty());
}

#[test]
fn a_position_stream_the_estimator_cannot_explain_never_takes_the_command_out_of_its_limits() {
    let cfg = Config::default();
    // The sensor freezes at 2 s for 6 s, then reads with 10× the noise for 6 s: nothing
    // the model and the plant can explain. Mode ff: the weights are all the command
    // depends on; updates every second on a 3 s window, large steps allowed.
    let mut d = Daemon::start(
        "[control]\nmode = \"ff\"\nreference = \"sine:offset=200um,amplitude=150um,frequency=2Hz\"\n\
         [daq.mock]\nstuck_at_s = 2.0\nstuck_for_s = 6.0\nburst_at_s = 8.0\nburst_for_s = 6.0\n\
         burst_noise_m = 80e-6\n\
         [adapt]\nenabled = true\nupdate_s = 1.0\nwindow_s = 3.0\nmax_step = 1.0\n",
    );
    let t = Instant::now();
    let mut seen = Vec::new();
    loop {
        let a = adapt_status(&d);
        seen.push(weights(&a));
        let seq = ok(&d.req(r#"{"cmd":"status"}"#))["seq"].as_u64().unwrap();
        if seq as f64 >= 15.0 * RATE {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(150), "{seq} cycles");
        std::thread::sleep(Duration::from_millis(200));
    }
    let a = adapt_status(&d);
    assert!(
        a["accepted"].as_u64().unwrap() >= 1,
        "the estimator must have tried sets on this stream: {a}"
    );
    let top = cfg.model.gamma.iter().cloned().fold(0.0, f64::max) * cfg.adapt.weight_max_factor;
    for w in &seen {
        assert!(
            w.iter().all(|g| g.is_finite() && (0.0..=top).contains(g)),
            "weights left [0, {top}]: {w:?}"
        );
    }
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let s = samples(&d);
    let (max, slew) = (cfg.control.current_max, cfg.control.slew_a_per_s / RATE);
    for w in s.windows(2) {
        let (c0, c1) = (w[0].current as f64, w[1].current as f64);
        assert!(c1.is_finite() && (0.0..=max).contains(&c1), "{:?}", w[1]);
        // Mode off (the shutdown's last cycle) is 0 A at once; every other move is slewed.
        if w[1].mode != msmd::control::Mode::Off {
            assert!((c1 - c0).abs() <= slew + 1e-6, "slew broken: {c0} -> {c1}");
        }
        assert!(w[1].u_ff.is_finite(), "{:?}", w[1]);
    }
    assert_eq!(s.last().unwrap().current, 0.0, "the daemon ends at 0 A");
    let notes = weight_notes(&d);
    assert!(notes.iter().any(|n| n["source"] == "adapt"), "{notes:?}");
}

#[test]
fn adapt_requests_are_checked() {
    let d = Daemon::start("");
    for (req, code) in [
        (r#"{"cmd":"adapt"}"#, "invalid_argument"),
        (
            r#"{"cmd":"adapt","action":"sometimes"}"#,
            "invalid_argument",
        ),
        (
            r#"{"cmd":"adapt","action":"on","rate":1}"#,
            "invalid_argument",
        ),
    ] {
        let r = d.req(req);
        assert_eq!(r["ok"], false, "{req}: {r}");
        assert_eq!(r["error"]["code"], code, "{req}: {r}");
    }
    // Mode off: on is accepted, adapting waits for ff or 2dof.
    let on = ok(&d.req(r#"{"cmd":"adapt","action":"on","id":5}"#)).clone();
    assert_eq!(on["id"], 5);
    assert_eq!(on["adapt"]["state"], "paused", "{on}");
    let out = msmctl(&["adapt", "sideways", "--socket", d.socket.to_str().unwrap()]);
    assert!(!out.status.success());
}

/// The figure of docs/control.md §9 ("In the daemon"): the warming rig of §9 (60 s, gain
/// −8 %, thresholds +0.15 A) on a 1 Hz sine for 120 s at the default `[adapt]`, with and
/// without adaptation, tracking RMS against the truth over the warm last 60 s. Slow on a
/// debug build: `cargo test --test adapt_daemon -- --ignored --nocapture`, mode from
/// `MSMD_ADAPT_MODE` (ff or 2dof, default 2dof); `MSMD_ADAPT_EXTRA` is TOML appended to both
/// configs (e.g. another `[model] gamma`, or `[adapt] max_step`).
#[test]
#[ignore]
fn measure_on_the_default_warming_rig() {
    let mode = std::env::var("MSMD_ADAPT_MODE").unwrap_or_else(|_| "2dof".into());
    let config = |adapt: bool| {
        format!(
            "[control]\nmode = \"{mode}\"\nreference = \"sine:offset=200um,amplitude=150um,frequency=1Hz\"\n\
             [daq.mock]\nwarmup_s = 60.0\nwarmup_gain_drop = 0.08\nwarmup_threshold_shift_a = 0.15\n\
             [adapt]\nenabled = {adapt}\n{}\n",
            std::env::var("MSMD_ADAPT_EXTRA").unwrap_or_default()
        )
    };
    let mut fixed = Daemon::start(&config(false));
    let mut adapted = Daemon::start(&config(true));
    run_until(&adapted, 120.0, Duration::from_secs(600));
    run_until(&fixed, 120.0, Duration::from_secs(600));
    let a = adapt_status(&adapted);
    adapted.terminate();
    fixed.terminate();
    let (sa, sf) = (samples(&adapted), samples(&fixed));
    for (from, to) in [(0.0, 60.0), (60.0, 120.0)] {
        eprintln!(
            "{mode} {from}..{to} s: tracking rms vs truth adapted {:.2} um, fixed {:.2} um",
            tracking_rms(&sa, from, to) * 1e6,
            tracking_rms(&sf, from, to) * 1e6
        );
    }
    eprintln!(
        "{mode}: {} accepted, {} rejected {}, last held-out rms {:?} m, weights {:?}",
        a["accepted"], a["rejected"], a["reasons"], a["held_out_rms_m"], a["weights"]
    );
}

#[test]
fn a_model_loaded_live_becomes_the_commissioned_set_the_estimator_adapts_and_resets_to() {
    let mut d = Daemon::start(&warming(true));
    run_until(&d, 2.0, Duration::from_secs(60));
    let dc_gain = ok(&d.req(r#"{"cmd":"status"}"#))["model"]["dc_gain"].clone();
    let gamma = [1.0, 1.4, 1.07, 0.3];
    let load = format!(
        r#"{{"cmd":"model","action":"load","model":{{"dc_gain":{dc_gain},"alpha":[1.8,2.6,3.4,4.0],"beta":[0.8,1.4,2.0,3.0],"gamma":[1.0,1.4,1.07,0.3],"m":[0.72,0.72,0.72,0.72]}}}}"#
    );
    ok(&d.req(&load));
    // The estimator follows the model in force within its polling period.
    let t = Instant::now();
    let a = loop {
        let a = adapt_status(&d);
        if weights(&a).len() == 4 {
            break a;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "{a}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(weights(&a), gamma, "{a}");
    assert_eq!(a["commissioned"], true);
    assert_eq!(a["last_change"]["source"], "socket", "{a}");
    let seq = ok(&d.req(r#"{"cmd":"status"}"#))["seq"].as_u64().unwrap();
    run_until(&d, seq as f64 / RATE + 8.0, Duration::from_secs(60));
    let a = adapt_status(&d);
    assert!(a["accepted"].as_u64().unwrap() >= 1, "{a}");
    assert_eq!(weights(&a).len(), 4);
    assert_eq!(
        a["refused_by_loop"], 0,
        "every set fitted the model in force: {a}"
    );
    let reset = ok(&d.req(r#"{"cmd":"adapt","action":"reset"}"#))["adapt"].clone();
    assert_eq!(
        weights(&reset),
        gamma,
        "reset returns to the model loaded live: {reset}"
    );
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
}
