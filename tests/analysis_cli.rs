//! `msmctl identify`, `margins` and `tune` end to end: a synthetic current-mode run
//! written as the MCAP of SPEC §5, identified through the binary.

use std::path::Path;
use std::process::Command;

use msmd::analysis::identify::{synthetic_run, triangle_sequence};
use msmd::cli::identify::current_run::read_current_run;
use msmd::config::ModelConfig;
use msmd::model::{KpHysteresis, PlantModel};

const RATE: f64 = 2000.0;

/// Write samples with the daemon's own MCAP writer (mode current = 1).
fn write_log(path: &Path, current: &[f64], position: &[f64], mode: u8) {
    let meta = msmd::log::LogMeta::for_config(&msmd::config::Config::default());
    let mut w = msmd::log::writer::McapLog::create(path, &meta).unwrap();
    for (k, (&u, &x)) in current.iter().zip(position).enumerate() {
        let s = msmd::sample::Sample {
            seq: k as u64,
            t: k as f64 / RATE,
            mode,
            position: x as f32,
            position_filtered: x as f32,
            current: u as f32,
            log_time_ns: k as u64 * 500_000,
            ..Default::default()
        };
        w.write_sample(&s).unwrap();
    }
    w.finish().unwrap();
}

fn msmctl(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(args)
        .env_remove("MSMD_SOCKET")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn identify_hysteresis_from_an_mcap_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tri.mcap");
    let cfg = ModelConfig::default();
    let u = triangle_sequence(0.0, &[5.0, 4.2, 3.4, 2.6], 10.0, RATE);
    let plant = PlantModel::from_config(&cfg);
    let x = synthetic_run(
        &mut KpHysteresis::from_config(&cfg),
        &plant,
        &u,
        RATE,
        8e-6,
        2,
    );
    write_log(&path, &u, &x, 1);
    let run = read_current_run(&path).unwrap();
    assert_eq!(run.current.len(), u.len());
    assert!((run.rate_hz - RATE).abs() < 1e-6);
    let p = path.to_str().unwrap();
    let (ok, out, err) = msmctl(&["identify", "hysteresis", p, "--config", "config/msmd.toml"]);
    assert!(ok, "{err}");
    println!("{out}");
    assert!(out.contains("[model]") && out.contains("alpha = [") && out.contains("dc_gain"));
    let (ok, out, err) = msmctl(&["identify", "hysteresis", p, "--grid", "20", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["error"]["max_pct"].as_f64().unwrap() < 2.0, "{v}");
}

#[test]
fn foreign_and_wrong_mode_logs_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap at all").unwrap();
    let e = read_current_run(&junk).unwrap_err().to_string();
    assert!(e.contains("not an MCAP"), "{e}");
    let pi = dir.path().join("pi.mcap");
    write_log(&pi, &[1.0; 100], &[1e-5; 100], 2);
    let e = read_current_run(&pi).unwrap_err().to_string();
    assert!(e.contains("current-mode"), "{e}");
    let (ok, _, err) = msmctl(&["identify", "frf", pi.to_str().unwrap()]);
    assert!(!ok && err.contains("current-mode"), "{err}");
}

#[test]
fn margins_and_tune_print_lab_units_and_toml() {
    let (ok, out, err) = msmctl(&["margins", "--config", "config/msmd.toml"]);
    assert!(ok, "{err}");
    assert!(out.contains("rad/s") && out.contains("Hz") && out.contains("dB"));
    assert!(out.contains("warning: phase margin"), "{out}");
    let (ok, out, _) = msmctl(&["margins", "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let pm = v["nominal"]["phase_margin_deg"].as_f64().unwrap();
    assert!((pm - 80.0).abs() < 0.5);
    let (ok, out, err) = msmctl(&["tune", "--phase-margin", "60", "--robust"]);
    assert!(ok, "{err}");
    assert!(
        out.contains("[control]\nkp = ") && out.contains("ki = "),
        "{out}"
    );
    let (ok, _, err) = msmctl(&["tune", "--phase-margin", "200"]);
    assert!(!ok && err.contains("phase margin"), "{err}");
}

#[test]
fn identify_frf_from_an_mcap_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sines.mcap");
    let cfg = ModelConfig::default();
    let plant = PlantModel::from_config(&cfg);
    let mut u = Vec::new();
    for f in [2.0f64, 5.0, 10.0, 20.0, 50.0, 100.0, 150.0, 200.0, 300.0] {
        let n = ((10.0f64).max((0.5 * f).ceil()) / f * RATE).round() as usize;
        u.extend(
            (0..n).map(|k| 2.6 + 1.2 * (2.0 * std::f64::consts::PI * f * k as f64 / RATE).sin()),
        );
    }
    let x = synthetic_run(
        &mut KpHysteresis::from_config(&cfg),
        &plant,
        &u,
        RATE,
        0.0,
        1,
    );
    write_log(&path, &u, &x, 1);
    let (ok, out, err) = msmctl(&["identify", "frf", path.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let f = &v["fit"];
    let wn = f["natural_frequency"].as_f64().unwrap();
    let delay = f["delay_s"].as_f64().unwrap();
    let dc = f["dc_gain"].as_f64().unwrap();
    assert!((wn / plant.g.natural_frequency() - 1.0).abs() < 0.03, "{f}");
    assert!((delay / plant.delay_s - 1.0).abs() < 0.03, "{f}");
    assert!((dc / plant.g.dc_gain() - 1.0).abs() < 0.03, "{f}");
    assert_eq!(v["points"].as_array().unwrap().len(), 9);
    let (ok, out, err) = msmctl(&["identify", "frf", path.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("[model]\nplant_b0 = "), "{out}");
}
