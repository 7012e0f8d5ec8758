//! `msmctl identify`, `margins` and `tune` end to end: a synthetic current-mode run
//! written as the MCAP of docs/mcap.md, identified through the binary.

use std::path::Path;
use std::process::Command;

use msmd::analysis::current_run::read_current_run;
use msmd::analysis::identify::{synthetic_run, triangle_sequence};
use msmd::config::ModelConfig;
use msmd::model::{KpHysteresis, PlantModel};

const RATE: f64 = 2000.0;

/// Write samples with the daemon's own MCAP writer, all in `mode`.
fn write_log(path: &Path, current: &[f64], position: &[f64], mode: msmd::control::Mode) {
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
    write_log(&path, &u, &x, msmd::control::Mode::Current);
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
    write_log(&pi, &[1.0; 100], &[1e-5; 100], msmd::control::Mode::Pi);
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

/// A current-mode sine sequence (2..300 Hz around 2.6 A) through the default KP
/// table and `plant`, written as a log at `path`.
fn sine_sequence_log(path: &Path, plant: &PlantModel) {
    let cfg = ModelConfig::default();
    let mut u = Vec::new();
    for f in [2.0f64, 5.0, 10.0, 20.0, 50.0, 100.0, 150.0, 200.0, 300.0] {
        let n = ((10.0f64).max((0.5 * f).ceil()) / f * RATE).round() as usize;
        u.extend(
            (0..n).map(|k| 2.6 + 1.2 * (2.0 * std::f64::consts::PI * f * k as f64 / RATE).sin()),
        );
    }
    let x = synthetic_run(
        &mut KpHysteresis::from_config(&cfg),
        plant,
        &u,
        RATE,
        0.0,
        1,
    );
    write_log(path, &u, &x, msmd::control::Mode::Current);
}

#[test]
fn identify_frf_from_an_mcap_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sines.mcap");
    let plant = PlantModel::from_config(&ModelConfig::default());
    sine_sequence_log(&path, &plant);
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
    assert!(
        out.contains("[model]\ndc_gain = ") && out.contains("\nplant_b0 = "),
        "{out}"
    );
}

/// A model with one very steep operator: its steepest slope g ≈ 2002 puts the gain
/// crossover of the seed's gains where the dead time and the filter have cost about
/// −489° of phase.
const STEEP_TABLE: &str = "[model]\nalpha = [1.8, 2.6, 3.4]\nbeta = [0.8, 1.4, 2.0]\n\
                           gamma = [1.0, 2000.0, 1.07]\nm = [0.72, 0.72, 0.72]\n";

/// arg L(jω) of the configured loop, unwrapped, from its factors (degrees): the PI's
/// −90° + atan(ω·kp/ki), the filter's −2·atan(ω/ωf), the plant's −atan2(a1·ω, a0 − ω²)
/// (in (−180°, 0°)) and the delay's −ω·T.
fn loop_phase_deg(cfg: &msmd::config::Config, w: f64) -> f64 {
    let (c, m) = (&cfg.control, &cfg.model);
    let wf = 2.0 * std::f64::consts::PI * c.filter_hz;
    let rad = -std::f64::consts::FRAC_PI_2 + (w * c.kp / c.ki).atan()
        - 2.0 * (w / wf).atan()
        - (m.plant_a1 * w).atan2(m.plant_a0 - w * w)
        - w * m.delay_s;
    rad.to_degrees()
}

#[test]
fn margins_of_a_steep_table_are_unwrapped_and_the_loop_is_called_unstable() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("steep.toml");
    std::fs::write(&path, STEEP_TABLE).unwrap();
    let p = path.to_str().unwrap();
    let (ok, out, err) = msmctl(&["margins", "--config", p]);
    println!("{out}{err}");
    assert!(!ok, "an unstable loop must exit non-zero");
    assert!(err.contains("unstable"), "{err}");
    assert!(out.contains("UNSTABLE"), "{out}");
    // The wrapped value an earlier version printed (about 51°) must not appear as
    // the steepest slope's margin.
    let (ok, json, _) = msmctl(&["margins", "--config", p, "--json"]);
    assert!(!ok);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let s = &v["steepest"];
    let g = s["slope"].as_f64().unwrap();
    assert!(g > 2000.0, "{s}");
    let wc = s["crossover_rad_s"].as_f64().unwrap();
    let pm = s["phase_margin_deg"].as_f64().unwrap();
    let (cfg, _) = msmd::config::Config::resolve(Some(&path)).unwrap();
    let expect = 180.0 + loop_phase_deg(&cfg, wc);
    assert!(expect < -180.0, "the test's premise: {expect}");
    assert!((pm - expect).abs() < 0.1, "phase margin {pm}° vs {expect}°");
    assert_eq!(s["stable"], false, "{s}");
    assert!(s["unstable_poles"].as_u64().unwrap() >= 2, "{s}");
    assert!(s["gain_margin_db"].as_f64().unwrap() < 0.0, "{s}");
    // At g = 1 the seed's loop is as stable as ever.
    assert_eq!(v["nominal"]["stable"], true);
    assert_eq!(v["stable"], false);
    assert!(
        v["warnings"][0].as_str().unwrap().starts_with("UNSTABLE"),
        "{}",
        v["warnings"]
    );
}

/// Independent check of tuned gains: the margins at `n` slopes across the default
/// model's range 1..3.47, none of them the tuner's own.
fn worst_over_the_default_range(kp: f64, ki: f64, n: usize) -> (f64, f64, bool) {
    let cfg = msmd::config::Config::default();
    let grid = msmd::analysis::margins::LoopModel::from_config(&cfg)
        .with_gains(kp, ki)
        .sample();
    let (mut pm, mut gm, mut stable) = (f64::INFINITY, f64::INFINITY, true);
    for i in 0..n {
        let g = 3.47f64.powf((i as f64 + 0.37) / n as f64);
        let m = grid.margins(g);
        pm = pm.min(m.phase_margin_deg.unwrap_or(f64::INFINITY));
        gm = gm.min(m.gain_margin_db.unwrap_or(f64::INFINITY));
        stable &= m.stable;
    }
    (pm, gm, stable)
}

#[test]
fn tune_meets_the_margins_at_every_slope_by_default() {
    let (ok, out, err) = msmctl(&["tune", "--phase-margin", "60", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (kp, ki) = (v["kp"].as_f64().unwrap(), v["ki"].as_f64().unwrap());
    assert_eq!(v["robust"], true, "{v}");
    let (pm, gm, stable) = worst_over_the_default_range(kp, ki, 301);
    println!("default tune: kp {kp:.1}, ki {ki:.1}: worst {pm:.3}°, {gm:.3} dB");
    assert!(stable && pm >= 60.0 - 0.02 && gm >= 6.0 - 0.02, "{pm} {gm}");
    // The text form: a paste-ready block, no warning.
    let (ok, text, _) = msmctl(&["tune", "--phase-margin", "60"]);
    assert!(ok);
    assert!(text.contains("at every slope") && text.contains("[control]\nkp = "));
    assert!(!text.contains("warning"), "{text}");

    // --nominal keeps the unit-slope tuning and says what it gives away.
    let (ok, out, err) = msmctl(&["tune", "--phase-margin", "60", "--nominal", "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (nkp, nki) = (v["kp"].as_f64().unwrap(), v["ki"].as_f64().unwrap());
    assert!(nkp > 1.5 * kp, "nominal {nkp} vs robust {kp}");
    let (pm, gm, _) = worst_over_the_default_range(nkp, nki, 301);
    assert!(pm < 30.0 && gm < 6.0, "{pm} {gm}");
    let (ok, text, _) = msmctl(&["tune", "--phase-margin", "60", "--nominal"]);
    assert!(ok);
    assert!(
        text.contains("g = 1 only") && text.contains("warning:"),
        "{text}"
    );
}

#[test]
fn tune_that_cannot_meet_the_margins_prints_no_control_block() {
    let (ok, out, err) = msmctl(&["tune", "--phase-margin", "170"]);
    assert!(!ok, "{out}");
    assert!(!out.contains("[control]"), "{out}");
    assert!(err.contains("meets a phase margin of 170"), "{err}");
}

/// Run msmctl with its stdout on a pipe whose read end is already closed: every
/// write it makes fails with EPIPE.
fn msmctl_into_a_closed_pipe(args: &[&str]) -> (std::process::ExitStatus, String) {
    use std::os::fd::OwnedFd;
    let (read, write): (OwnedFd, OwnedFd) = nix::unistd::pipe().unwrap();
    drop(read);
    let out = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(args)
        .env_remove("MSMD_SOCKET")
        .stdout(std::process::Stdio::from(write))
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    (
        out.status,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn offline_verbs_end_quietly_when_the_reader_goes_away() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("run.mcap");
    let (ok, _, err) = msmctl(&[
        "simulate",
        "-r",
        "step:value=100um,for=0.5s",
        "--out",
        log.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let cases: Vec<Vec<&str>> = vec![
        vec!["tune", "--phase-margin", "60"],
        vec!["margins"],
        vec!["simulate", "-r", "step:value=100um,for=0.2s"],
        vec!["replay", log.to_str().unwrap()],
        vec!["log", "info", log.to_str().unwrap()],
    ];
    for args in cases {
        let (status, err) = msmctl_into_a_closed_pipe(&args);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(!err.contains("Broken pipe"), "{args:?}: {err}");
        // Ended by SIGPIPE, as `cat` into a closed pipe.
        assert_eq!(
            status.signal(),
            Some(libc::SIGPIPE),
            "{args:?}: {status:?} {err}"
        );
    }
}

#[test]
fn a_ramp_after_a_ramp_runs_from_where_the_first_one_left_off() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("ramps.mcap");
    let (ok, out, err) = msmctl(&[
        "simulate",
        "--mode",
        "current",
        "-r",
        "ramp:value=5A,rate=1A/s",
        "-r",
        "ramp:value=0A,rate=1A/s",
        "--json",
        "--out",
        log.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let segs = v["segments"].as_array().unwrap();
    assert_eq!(segs.len(), 2, "{v}");
    for s in segs {
        let d = s["duration_s"].as_f64().unwrap();
        assert!((d - 5.0).abs() < 0.01, "each ramp takes 5 s: {s}");
    }
    // The reference of the log: up to 5 A, then all the way down to 0 A.
    let reader = msmd::log::reader::LogReader::open(&log).unwrap();
    let refs: Vec<(f64, f64)> = reader
        .samples()
        .map(|s| s.unwrap())
        .filter(|s| s.mode == msmd::control::Mode::Current)
        .map(|s| (s.t, s.reference as f64))
        .collect();
    let peak = refs.iter().map(|r| r.1).fold(0.0, f64::max);
    assert!((peak - 5.0).abs() < 1e-6, "{peak}");
    let (t_end, last) = *refs.last().unwrap();
    assert!(
        last.abs() < 1e-6,
        "the second ramp ends at {last} A, not 0 A"
    );
    assert!((t_end - 10.0).abs() < 0.01, "{t_end}");
}

#[test]
fn identify_frf_prints_the_feedforward_dc_gain_with_the_plant() {
    // The rig's plant has 6 % more gain than the config's: the pasted [model] must
    // move the feedforward's κ with it, κ = b0/a0 for the equivalent current H(i).
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sines.mcap");
    let mut plant = PlantModel::from_config(&ModelConfig::default());
    plant.g.b0 *= 1.06;
    sine_sequence_log(&path, &plant);
    let (ok, out, err) = msmctl(&["identify", "frf", path.to_str().unwrap()]);
    assert!(ok, "{err}");
    println!("{out}");
    let toml_path = dir.path().join("pasted.toml");
    std::fs::write(&toml_path, &out).unwrap();
    let (cfg, _) = msmd::config::Config::resolve(Some(&toml_path)).expect("paste-ready TOML");
    let m = &cfg.model;
    assert!(
        (m.dc_gain / (m.plant_b0 / m.plant_a0) - 1.0).abs() < 1e-5,
        "dc_gain {} vs b0/a0 {}",
        m.dc_gain,
        m.plant_b0 / m.plant_a0
    );
    let truth = 1.06 * ModelConfig::default().dc_gain;
    assert!(
        (m.dc_gain / truth - 1.0).abs() < 0.03,
        "{} vs {truth}",
        m.dc_gain
    );
    assert_ne!(m.dc_gain, ModelConfig::default().dc_gain);
}

#[test]
fn fits_that_explain_nothing_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sines.mcap");
    sine_sequence_log(&path, &PlantModel::from_config(&ModelConfig::default()));
    let p = path.to_str().unwrap();
    // The commanded current as G's input: the hysteresis' lag is no second-order plant.
    let (ok, out, err) = msmctl(&["identify", "frf", p, "--raw-current"]);
    println!("{err}");
    assert!(!ok, "{out}");
    assert!(out.is_empty(), "nothing printed on a refusal: {out}");
    assert!(
        err.contains("explains too little") && err.contains("RMS relative error"),
        "{err}"
    );
    let (ok, out, err) = msmctl(&["identify", "frf", p, "--raw-current", "--accept-poor-fit"]);
    assert!(ok, "{err}");
    assert!(err.contains("warning"), "{err}");
    assert!(out.contains("# warning: a poor fit"), "{out}");
    // Never paste-ready: every line is a comment.
    assert!(out.lines().all(|l| l.starts_with('#')), "{out}");

    // A position that does not follow the current at all.
    let noise = dir.path().join("noise.mcap");
    let u = triangle_sequence(0.0, &[5.0, 4.2, 3.4, 2.6], 10.0, RATE);
    let mut rng = msmd::rng::Rng::new(9);
    let x: Vec<f64> = u.iter().map(|_| 2e-4 + 5e-5 * rng.gaussian()).collect();
    write_log(&noise, &u, &x, msmd::control::Mode::Current);
    let (ok, out, err) = msmctl(&["identify", "hysteresis", noise.to_str().unwrap()]);
    println!("{err}");
    assert!(!ok, "{out}");
    assert!(!out.contains("[model]"), "{out}");
    assert!(
        err.contains("explains too little") && err.contains("R²"),
        "{err}"
    );
}

#[test]
fn metric_tables_show_no_nan_and_say_never_settled() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("ff.mcap");
    // The feedforward alone keeps the model's bias (about −11 µm, outside the 5 µm
    // band): its step never settles. The 0.5 s hold ends inside the 1 s settle window.
    let refs = [
        "simulate",
        "--mode",
        "ff",
        "-r",
        "step:value=200um,for=3s",
        "-r",
        "hold:for=0.5s",
    ];
    let mut args = refs.to_vec();
    args.extend(["--out", log.to_str().unwrap()]);
    let (ok, out, err) = msmctl(&args);
    assert!(ok, "{err}");
    println!("{out}");
    for text in [&out, &msmctl(&["replay", log.to_str().unwrap()]).1] {
        assert!(!text.contains("NaN"), "{text}");
        assert!(text.contains("measured position"), "{text}");
        let step = text.lines().find(|l| l.starts_with("1 ")).unwrap();
        assert!(step.contains("never"), "{step}");
        let hold = text.lines().find(|l| l.starts_with("2 ")).unwrap();
        assert!(hold.contains('—'), "{hold}");
        assert!(
            text.contains("1: never settled: outside the ±5.0 um band"),
            "{text}"
        );
        assert!(
            text.contains("2: —: no sample after the 1.00 s settle window"),
            "{text}"
        );
    }
    let mut args = refs.to_vec();
    args.push("--json");
    let (ok, out, _) = msmctl(&args);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let segs = &v["segments"];
    assert_eq!(segs[0]["settling"], "never", "{segs}");
    assert!(
        segs[1]["rms"].is_null() && segs[1]["steady_state"].is_null(),
        "{segs}"
    );
    assert_eq!(segs[0]["tracks"], "position");
    // Mode current tracks the current, in A.
    let (ok, out, err) = msmctl(&[
        "simulate",
        "--mode",
        "current",
        "-r",
        "step:value=2A,for=2s",
    ]);
    assert!(ok, "{err}");
    let row = out.lines().find(|l| l.starts_with("1 ")).unwrap();
    assert!(row.contains("0.0000 A"), "{out}");
}
