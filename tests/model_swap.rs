//! The hysteresis model swapped live (docs/protocol.md `model`, docs/mcap.md `/msm/model`):
//! the real `msmd` on the mock rig, spoken to over its socket, its MCAP read back by
//! msmd's reader, the re-simulation and the independent Python reader.

mod common;

use common::daemon::{msmctl, python_check, Daemon};
use common::ipc::{code, Harness};
use msmd::analysis::resim;
use msmd::ipc::client::Client;
use msmd::ipc::status::ModelStatus;
use msmd::log::open::open_log;
use msmd::log::reader::LogReader;
use msmd::model::{HysteresisModel, ModelSource};
use msmd::sample::{LoopEvent, Sample};
use serde_json::{json, Value};
use std::time::Duration;

fn ok(v: &Value) -> &Value {
    assert_eq!(v["ok"], true, "refused: {v}");
    v
}

/// The default model with κ 5 % lower and the last γ 5 % higher, as a commissioning
/// candidate might be: its feedforward commands a clearly different current for the same
/// reference (far more than a cycle's change of the command).
fn other_model() -> HysteresisModel {
    let mut m = HysteresisModel::from_config(&msmd::config::ModelConfig::default());
    m.dc_gain *= 0.95;
    m.gamma[2] *= 1.05;
    m
}

fn samples(file: &std::path::Path) -> Vec<Sample> {
    LogReader::open(file)
        .unwrap()
        .samples()
        .collect::<Result<Vec<_>, _>>()
        .unwrap()
}

/// Largest |Δ field| between consecutive samples with seq in `from..to` (the change into
/// `from` included).
fn max_step(s: &[Sample], from: u64, to: u64, f: impl Fn(&Sample) -> f32) -> f32 {
    s.windows(2)
        .filter(|w| w[1].seq >= from && w[1].seq < to)
        .map(|w| (f(&w[1]) - f(&w[0])).abs())
        .fold(0.0, f32::max)
}

const NO_NOISE: &str = "[daq.mock]\nnoise_m = 0.0\n";

#[test]
fn a_model_swapped_on_a_running_loop_does_not_step_the_command_and_the_log_keeps_it() {
    // No sensor noise: the ordinary cycle-to-cycle change of the command is then the
    // sine's own, a few mA, and a step at the swap could not hide in it.
    let mut d = Daemon::start(NO_NOISE);
    let mut c = Client::connect(&d.socket).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let start = c.show_model().unwrap();
    assert_eq!(start.model_status.source, ModelSource::Config);
    assert_eq!(start.model_status.changes, 0);
    assert_eq!(start.model_status.since_seq, 0);
    assert_eq!(
        start.model,
        HysteresisModel::from_config(&Default::default())
    );
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":1}"#));
    std::thread::sleep(Duration::from_millis(2500));

    let loaded = c.load_model(&other_model()).unwrap();
    assert_eq!(loaded.source, ModelSource::Socket);
    assert_eq!((loaded.changes, loaded.operators), (1, 3));
    assert_eq!(loaded.dc_gain, other_model().dc_gain);
    let shown = c.show_model().unwrap();
    assert_eq!(
        shown.model,
        other_model(),
        "show returns the model in force"
    );
    assert_eq!(shown.model_status, loaded);
    assert_eq!(c.status().unwrap().model, Some(loaded));
    std::thread::sleep(Duration::from_millis(2000));

    let reverted = c.revert_model().unwrap();
    assert_eq!(reverted.source, ModelSource::Revert);
    assert_eq!(reverted.changes, 2);
    assert!(reverted.since_seq > loaded.since_seq);
    assert_eq!(c.show_model().unwrap().model, start.model);
    std::thread::sleep(Duration::from_millis(1000));
    let status_text = msmctl(&["status", "--socket", d.socket.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&status_text.stdout);
    assert!(
        text.contains("from revert since seq") && text.contains("2 changes"),
        "{text}"
    );
    drop(c);
    let (exit, err) = d.terminate();
    assert_eq!(exit, Some(0), "{err}");

    let logs = d.logs();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let s = samples(&logs[0]);
    let reader = LogReader::open(&logs[0]).unwrap();
    let models = reader.models().unwrap();
    let seen: Vec<(u64, u64, ModelSource)> =
        models.iter().map(|r| (r.seq, r.change, r.source)).collect();
    assert_eq!(
        seen,
        [
            (0, 0, ModelSource::Config),
            (loaded.since_seq, 1, ModelSource::Socket),
            (reverted.since_seq, 2, ModelSource::Revert)
        ]
    );
    assert_eq!(models[1].model, other_model());
    assert_eq!(models[2].model, start.model);
    let events: Vec<(u64, u64, ModelSource, u32)> = open_log(&logs[0])
        .unwrap()
        .events
        .iter()
        .filter_map(|e| match *e {
            LoopEvent::Model {
                seq,
                change,
                source,
                operators,
            } => Some((seq, change, source, operators)),
            _ => None,
        })
        .collect();
    assert_eq!(
        events,
        [
            (loaded.since_seq, 1, ModelSource::Socket, 3),
            (reverted.since_seq, 2, ModelSource::Revert, 3)
        ]
    );

    // Bumpless: across each swap (its first cycle and the 20 after, where a step would
    // be) neither the command nor the feedforward moves more per cycle than in the whole
    // second before.
    let rate = 2000;
    for swap in [loaded.since_seq, reverted.since_seq] {
        let current = |x: &Sample| x.current;
        let u_ff = |x: &Sample| x.u_ff;
        let before = max_step(&s, swap - rate, swap, current);
        let across = max_step(&s, swap, swap + 21, current);
        let ff_before = max_step(&s, swap - rate, swap, u_ff);
        let ff_across = max_step(&s, swap, swap + 21, u_ff);
        println!(
            "swap at {swap}: max |Δcurrent| before {before:.5} A, across {across:.5} A; \
             max |Δu_ff| before {ff_before:.5} A, across {ff_across:.5} A"
        );
        assert!(before > 0.0, "the sine moves the command");
        assert!(
            across <= before,
            "a step at the swap: {across} A > ordinary {before} A"
        );
        assert!(ff_across <= ff_before, "{ff_across} A > {ff_before} A");
    }
    // The new model took over: a second after the load the feedforward differs from
    // what the start's model commands on the same positions (the re-simulation without
    // the swaps, below, runs the start's model throughout).

    // The re-simulation swaps at the logged cycles and matches bit for bit; without
    // the models it must not.
    let log = open_log(&logs[0]).unwrap();
    let cfg = log.config.clone();
    let r =
        resim::resimulate_with_models(s.iter().copied().map(Ok), &log.events, &log.models, &cfg)
            .unwrap();
    assert!(r.is_exact(), "{}", r.text());
    assert_eq!(r.cycles, s.len() as u64);
    let without = resim::resimulate(s.iter().copied().map(Ok), &log.events, &cfg).unwrap();
    let first = without.first_mismatch.expect("the models matter");
    assert!(first.seq >= loaded.since_seq, "{first:?}");
    assert!(
        without.mismatches > (reverted.since_seq - loaded.since_seq) / 2,
        "the swapped model commanded other currents for most of its time: {}",
        without.text()
    );
    let out = msmctl(&["replay", "--resim", logs[0].to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for (change, seq, source) in [
        (0, 0, "config"),
        (1, loaded.since_seq, "socket"),
        (2, reverted.since_seq, "revert"),
    ] {
        let line = format!("model {change} from seq {seq} ");
        assert!(
            text.lines()
                .any(|l| l.starts_with(&line) && l.contains(source)),
            "no `{line}… {source}` in\n{text}"
        );
    }

    if let Some(py) = python_check(&logs[0]) {
        let m = py["models"].as_array().unwrap();
        assert_eq!(m.len(), 3, "{py}");
        for (got, want) in m.iter().zip(&models) {
            assert_eq!(got["seq"], want.seq);
            assert_eq!(got["source"], want.source.as_str());
            assert_eq!(got["operators"], 3);
            let back: HysteresisModel = serde_json::from_value(got["model"].clone()).unwrap();
            assert_eq!(back, want.model);
        }
        assert_eq!(py["event_kinds"]["model"], 2, "{py}");
    }
}

#[test]
fn a_bad_model_is_refused_whole_and_changes_nothing() {
    let mut d = Daemon::start(NO_NOISE);
    ok(&d.req(r#"{"cmd":"mode","mode":"2dof"}"#));
    ok(&d.req(r#"{"cmd":"step","value":2e-4}"#));
    std::thread::sleep(Duration::from_millis(500));
    let before = ok(&d.req(r#"{"cmd":"model","action":"show"}"#)).clone();
    let good = serde_json::to_value(other_model()).unwrap();
    let with = |key: &str, v: Value| {
        let mut m = good.clone();
        m[key] = v;
        json!({"cmd": "model", "action": "load", "model": m}).to_string()
    };
    let mut without_m = good.clone();
    without_m.as_object_mut().unwrap().remove("m");
    let cases = [
        (
            with("gamma", json!([1.0, -0.5, 1.0])),
            "out_of_range",
            "model.gamma[1]",
        ),
        (
            with("beta", json!([0.8, 1.4])),
            "invalid_argument",
            "model.beta",
        ),
        (
            with("alpha", json!([1.8, 1.0, 3.4])),
            "out_of_range",
            "model.alpha[1]",
        ),
        (
            with("dc_gain", json!(-1e-4)),
            "out_of_range",
            "model.dc_gain",
        ),
        (
            with("m", json!([0.7, 0.0, 0.7])),
            "out_of_range",
            "model.m[1]",
        ),
        (
            with("plant_b0", json!(45.0)),
            "invalid_argument",
            "not swapped live",
        ),
        (
            with("delay_s", json!(0.001)),
            "invalid_argument",
            "model.delay_s",
        ),
        (
            json!({"cmd":"model","action":"load","model":without_m}).to_string(),
            "invalid_argument",
            "model.m",
        ),
        (
            json!({"cmd":"model","action":"load"}).to_string(),
            "invalid_argument",
            "needs `model`",
        ),
        (
            json!({"cmd":"model","action":"load","model":good,"source":"config"}).to_string(),
            "invalid_argument",
            "source",
        ),
        (
            json!({"cmd":"model","action":"swap"}).to_string(),
            "invalid_argument",
            "load, show, revert",
        ),
    ];
    for (req, want_code, names) in &cases {
        let r = d.req(req);
        assert_eq!(code(&r), *want_code, "{req} → {r}");
        let msg = r["error"]["message"].as_str().unwrap();
        assert!(msg.contains(names), "{req}: {msg}");
    }
    let after = ok(&d.req(r#"{"cmd":"model","action":"show"}"#)).clone();
    assert_eq!(after["model"], before["model"]);
    assert_eq!(after["model_status"], before["model_status"]);
    let status = ok(&d.req(r#"{"cmd":"status"}"#)).clone();
    assert_eq!(status["model"], before["model_status"]);
    let refused_at = status["seq"].as_u64().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let (exit, err) = d.terminate();
    assert_eq!(exit, Some(0), "{err}");
    let logs = d.logs();
    let log = open_log(&logs[0]).unwrap();
    assert_eq!(
        log.models.len(),
        1,
        "only the start's model: {:?}",
        log.models
    );
    assert!(!log
        .events
        .iter()
        .any(|e| matches!(e, LoopEvent::Model { .. })));
    // The command did not move: after the step settled, the current changes by no more
    // than it did before the refusals.
    let s = samples(&logs[0]);
    let quiet_before = max_step(&s, refused_at - 400, refused_at - 200, |x| x.current);
    let around = max_step(&s, refused_at - 200, refused_at + 400, |x| x.current);
    assert!(
        around <= quiet_before.max(1e-3),
        "{around} A vs {quiet_before} A"
    );
}

#[test]
fn read_only_peers_may_show_the_model_but_not_swap_it() {
    let h = Harness::read_only(|_| {});
    let mut c = h.conn();
    let model = serde_json::to_value(other_model()).unwrap();
    for req in [
        json!({"cmd": "model", "action": "load", "model": model}),
        json!({"cmd": "model", "action": "revert"}),
        // A bad model from a read-only peer is refused for the peer, not the model.
        json!({"cmd": "model", "action": "load", "model": {"dc_gain": -1}}),
    ] {
        let r = c.req(req.clone());
        assert_eq!(code(&r), "not_allowed", "{req} → {r}");
        assert!(r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("read-only"));
    }
    let shown = c.ok(json!({"cmd": "model", "action": "show"}));
    let status: ModelStatus = serde_json::from_value(shown["model_status"].clone()).unwrap();
    assert_eq!((status.changes, status.source), (0, ModelSource::Config));
}

#[test]
fn a_full_access_peer_swaps_on_the_in_process_loop_and_the_port_frees_off_the_loop() {
    // Many swaps in a row: each answered once the loop runs it, the replaced
    // feedforwards freed by the server (the port never fills up).
    let h = Harness::start();
    let mut c = Client::connect(&h.path).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut last = 0;
    for i in 0..20 {
        let mut m = other_model();
        m.dc_gain *= 1.0 + 0.01 * i as f64;
        let s = if i % 2 == 0 {
            c.load_model(&m).unwrap()
        } else {
            c.load_model_from(&m, ModelSource::Adapt).unwrap()
        };
        assert_eq!(s.changes, i + 1);
        assert!(s.since_seq >= last);
        last = s.since_seq;
        assert_eq!(
            s.source,
            if i % 2 == 0 {
                ModelSource::Socket
            } else {
                ModelSource::Adapt
            }
        );
        assert_eq!(s.dc_gain, m.dc_gain);
    }
}

#[test]
fn a_daemon_starts_with_the_model_of_its_model_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("fitted.toml");
    std::fs::write(&file, other_model().to_toml_table()).unwrap();
    let extra = format!("{NO_NOISE}[model]\nfile = \"{}\"\n", file.display());
    let mut d = Daemon::start_in(dir, &extra);
    let mut c = Client::connect(&d.socket).unwrap();
    let r = c.show_model().unwrap();
    assert_eq!(r.model, other_model());
    assert_eq!(r.model_status.source, ModelSource::File);
    assert_eq!(r.model_status.changes, 0);
    // `show --toml` writes what a `[model] file` holds.
    let out = msmctl(&[
        "model",
        "show",
        "--toml",
        "--socket",
        d.socket.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(HysteresisModel::from_toml(&text).unwrap(), other_model());
    // `model load FILE` swaps it in; `revert` returns to the file's model.
    let seed = dir_file(
        &d,
        "seed.toml",
        &HysteresisModel::from_config(&Default::default()),
    );
    let out = msmctl(&[
        "model",
        "load",
        seed.to_str().unwrap(),
        "--socket",
        d.socket.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("from socket"));
    assert_eq!(c.show_model().unwrap().model.dc_gain, 8.378e-5);
    let out = msmctl(&["model", "revert", "--socket", d.socket.to_str().unwrap()]);
    assert!(out.status.success());
    assert_eq!(c.show_model().unwrap().model, other_model());
    drop(c);
    let (exit, err) = d.terminate();
    assert_eq!(exit, Some(0), "{err}");
    let log = open_log(&d.logs()[0]).unwrap();
    assert_eq!(log.models[0].source, ModelSource::File);
    assert_eq!(log.models[0].model, other_model());
    // The log's config holds the model itself, so a replay needs no file.
    assert_eq!(
        HysteresisModel::from_config(&log.config.model),
        other_model()
    );
}

fn dir_file(d: &Daemon, name: &str, m: &HysteresisModel) -> std::path::PathBuf {
    let p = d.dir.path().join(name);
    std::fs::write(&p, m.to_toml_table()).unwrap();
    p
}

/// Start `msmd` with `extra` and expect it to refuse, naming every one of `names`.
fn refused_start(extra: &str, names: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let config = common::daemon::write_config(dir.path(), extra);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_msmd"))
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started with {extra}");
    for n in names {
        assert!(err.contains(n), "no `{n}` in:\n{err}");
    }
    assert!(
        !dir.path().join("msmd.sock").exists(),
        "a refused start leaves no socket"
    );
}

#[test]
fn a_missing_or_bad_model_file_or_one_with_inline_keys_refuses_the_start() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nothing.toml");
    refused_start(
        &format!("[model]\nfile = \"{}\"\n", missing.display()),
        &["model.file", "nothing.toml"],
    );
    let bad = dir.path().join("bad.toml");
    let mut m = other_model();
    m.beta[2] = 9.0;
    std::fs::write(&bad, m.to_toml_table()).unwrap();
    refused_start(
        &format!("[model]\nfile = \"{}\"\n", bad.display()),
        &["model.file", "bad.toml", "model.alpha[2]"],
    );
    let plant = dir.path().join("plant.toml");
    std::fs::write(
        &plant,
        format!("{}delay_s = 0.001\n", other_model().to_toml_table()),
    )
    .unwrap();
    refused_start(
        &format!("[model]\nfile = \"{}\"\n", plant.display()),
        &["plant.toml", "model.delay_s", "not swapped live"],
    );
    let good = dir.path().join("good.toml");
    std::fs::write(&good, other_model().to_toml_table()).unwrap();
    refused_start(
        &format!("[model]\nfile = \"{}\"\nalpha = [1.0]\n", good.display()),
        &["model.file", "model.alpha"],
    );
}
