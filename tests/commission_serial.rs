//! `msmctl commission` (docs/cli.md, docs/control.md §9) once over the serial backend: a
//! real `msmd` talking protocol 1 to `msmctl emulate serial` over a real pseudo-terminal
//! (docs/daq.md), the whole chain of training, validation, fits and the closed-loop trial,
//! with short excitations so that it stays well under a minute in a debug build. In
//! lockstep the device clocks the loop, faster than real time, so the six runs follow one
//! another faster than the daemon's budget of `record` actions refills
//! (docs/protocol-limits.md): commissioning must wait for it, not fail.

mod common;

use common::daemon::{commission, Daemon, SHORT_COMMISSION};
use common::emulator::emulator;
use msmd::config::Config;
use serde_json::Value;

#[test]
fn commissioning_over_the_serial_emulator_writes_a_model_and_ends_off_at_zero_amperes() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    // A generous timeout: a loaded machine must not turn late answers into timeouts
    // and the safe state, which would end the run (docs/daq.md).
    let slow = "[daq.serial]\ntimeout_ms = 50.0\n";
    let emu_cfg = dir.path().join("emulator.toml");
    std::fs::write(&emu_cfg, slow).unwrap();
    let _emu = emulator(&link, &["--config", emu_cfg.to_str().unwrap()]);
    let d = Daemon::start(&format!(
        "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"{}\"\n{slow}",
        link.display()
    ));
    let out_file = d.dir.path().join("model.toml");
    let mut args = SHORT_COMMISSION.to_vec();
    args.extend([
        "--trial-periods",
        "2",
        "--trial-candidates",
        "2",
        "--apply",
        "--json",
        "--out",
        out_file.to_str().unwrap(),
    ]);
    let out = commission(&d, &args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let j: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["backend"], "serial", "{j}");
    // The seed, then the two best candidates; the serial backend knows no true
    // position, so the trial is scored on the filtered error alone.
    let trials = j["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 3, "{j}");
    for t in trials {
        let f = t["filtered"]["rms_m"].as_f64().unwrap();
        println!(
            "{:<16} filtered {:.2} um",
            t["label"].as_str().unwrap(),
            f * 1e6
        );
        assert!(f > 0.0 && f < 50e-6, "{t}");
        assert!(t["truth"].is_null(), "{t}");
    }
    let w = j["winner"].as_u64().unwrap() as usize;
    let cands = j["candidates"].as_array().unwrap();
    assert!(
        cands[w]["validation"]["rms_m"].as_f64().unwrap()
            < j["seed_validation"]["rms_m"].as_f64().unwrap(),
        "{j}"
    );

    // The written file is a valid `[model]` holding the winner, and it is in force.
    let text = std::fs::read_to_string(&out_file).unwrap();
    let cfg = Config::from_toml(&text).unwrap();
    assert_eq!(
        cfg.model.gamma.len(),
        cands[w]["operators"].as_u64().unwrap() as usize,
        "{text}"
    );
    assert_eq!(
        serde_json::to_value(&cfg.model.alpha).unwrap(),
        j["model"]["alpha"]
    );
    let m = d.req(r#"{"cmd":"model","action":"show"}"#);
    assert_eq!(m["model_status"]["source"], "socket", "{m}");
    assert_eq!(m["model"]["gamma"], j["model"]["gamma"], "{m}");

    // Mode off at 0 A, out of the safe state, over the serial link.
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "off", "{s}");
    assert_eq!(s["current"], 0.0, "{s}");
    assert_eq!(s["reference"], "off", "{s}");
    assert_eq!(s["safe_state"], false, "{s}");
    assert_eq!(s["daq"]["backend"], "serial", "{s}");
}
