//! Identification on synthetic data: a run simulated from
//! a known KP model (N = 3, and a 50×50 grid) and the known G.

use msmd::analysis::identify::{
    fit_grid, fit_operators, quasi_static, quasi_static_delay, synthetic_run, triangle_sequence,
    QuasiStaticOptions,
};
use msmd::config::ModelConfig;
use msmd::model::kp::grid_operators;
use msmd::model::{KpHysteresis, KpOperator, PlantModel};

const RATE: f64 = 2000.0;

fn seed_plant() -> PlantModel {
    PlantModel::from_config(&ModelConfig::default())
}

fn options(plant: &PlantModel, rows: usize) -> QuasiStaticOptions {
    QuasiStaticOptions {
        dc_gain: plant.g.dc_gain(),
        delay_samples: quasi_static_delay(plant, RATE),
        rows,
    }
}

/// The seed's 0.1 Hz, 5 A triangle and smaller ones after it.
fn seed_excitation() -> Vec<f64> {
    triangle_sequence(0.0, &[5.0, 4.2, 3.4, 2.6], 10.0, RATE)
}

#[test]
fn three_operators_are_recovered_noise_free() {
    let cfg = ModelConfig::default();
    let plant = seed_plant();
    let mut truth = KpHysteresis::from_config(&cfg);
    let u = seed_excitation();
    let x = synthetic_run(&mut truth, &plant, &u, RATE, 0.0, 1);
    let qs = quasi_static(&u, &x, RATE, &options(&plant, 2000)).unwrap();
    let fit = fit_operators(&qs, 3, 0.72, false, &[]).unwrap();
    println!("{fit}");
    for i in 0..3 {
        for (name, got, want) in [
            ("alpha", fit.alpha[i], cfg.alpha[i]),
            ("beta", fit.beta[i], cfg.beta[i]),
            ("gamma", fit.gamma[i], cfg.gamma[i]),
        ] {
            let rel = (got / want - 1.0).abs();
            assert!(
                rel < 0.02,
                "{name}[{i}] = {got}, truth {want} ({:.2} %)",
                rel * 100.0
            );
        }
    }
    assert!(fit.error.max_pct < 0.5, "{:?}", fit.error);
}

#[test]
fn three_operators_fit_under_two_percent_with_sensor_noise() {
    let cfg = ModelConfig::default();
    let plant = seed_plant();
    let mut truth = KpHysteresis::from_config(&cfg);
    let u = seed_excitation();
    let x = synthetic_run(&mut truth, &plant, &u, RATE, 8e-6, 7);
    let qs = quasi_static(&u, &x, RATE, &options(&plant, 2000)).unwrap();
    let fit = fit_operators(&qs, 3, 0.72, false, &[]).unwrap();
    println!("{fit}");
    assert!(
        fit.error.rms_pct < 2.0 && fit.error.max_pct < 2.0,
        "{:?}",
        fit.error
    );
    // And the model is the truth, not only a good fit: its noise-free output on the
    // same input is within 2 % of the stroke.
    let clean = synthetic_run(
        &mut KpHysteresis::from_config(&cfg),
        &plant,
        &u,
        RATE,
        0.0,
        1,
    );
    let clean_qs = quasi_static(&u, &clean, RATE, &options(&plant, 2000)).unwrap();
    let e = clean_qs.error(&fit.hysteresis());
    assert!(e.max_pct < 2.0, "{e:?}");
}

/// A 50×50 Preisach grid whose weights follow smooth bumps around the seed's table.
fn grid_truth(lo: f64, hi: f64, n: usize, m: f64) -> KpHysteresis {
    let cfg = ModelConfig::default();
    let ops: Vec<KpOperator> = grid_operators(lo, hi, n, 1.0, m)
        .into_iter()
        .map(|o| {
            let (a, b) = (o.alpha(), o.beta());
            let w: f64 = (0..3)
                .map(|k| {
                    let (da, db) = (a - cfg.alpha[k], b - cfg.beta[k]);
                    cfg.gamma[k] * (-(da * da + db * db) / (2.0 * 0.35 * 0.35)).exp()
                })
                .sum();
            KpOperator { gamma: w, ..o }
        })
        .collect();
    let total: f64 = ops.iter().map(|o| 2.0 * o.gamma * o.m).sum();
    KpHysteresis::new(
        ops.into_iter()
            .map(|o| KpOperator {
                gamma: o.gamma * 5.0 / total,
                ..o
            })
            .collect(),
    )
}

/// First-order reversal curves: triangles from 0 to decreasing peaks.
fn forc_excitation(peaks: usize, period_s: f64) -> Vec<f64> {
    let p: Vec<f64> = (0..peaks)
        .map(|k| 5.0 * (1.0 - k as f64 / peaks as f64))
        .collect();
    triangle_sequence(0.0, &p, period_s, RATE)
}

#[test]
fn a_preisach_grid_is_recovered() {
    let (lo, hi, n) = (0.0, 5.0, 50);
    let m = (hi - lo) / (n - 1) as f64 / 2.0;
    let plant = seed_plant();
    let u = forc_excitation(25, 4.0);
    let mut truth = grid_truth(lo, hi, n, m);
    let x = synthetic_run(&mut truth, &plant, &u, RATE, 0.0, 1);
    let qs = quasi_static(&u, &x, RATE, &options(&plant, 1500)).unwrap();
    let fit = fit_grid(&qs, n, lo, hi, m).unwrap();
    println!(
        "{:?} on {} rows, {} operators kept",
        fit.error,
        fit.rows,
        fit.alpha.len()
    );
    assert!(fit.error.max_pct < 1.0, "{:?}", fit.error);
    let model = fit.hysteresis();
    // Parameters: the total weight (full-stroke output) within 2 %; and the weights
    // integrated over the cells between the excitation's reversal points.
    let (t, f) = (truth.max_output(), model.max_output());
    assert!((f / t - 1.0).abs() < 0.02, "max output {f} vs {t}");
    let cell = |h: &KpHysteresis, a0: f64, a1: f64, b0: f64, b1: f64| -> f64 {
        h.operators()
            .iter()
            .filter(|o| (a0..a1).contains(&o.alpha()) && (b0..b1).contains(&o.beta()))
            .map(|o| o.gamma)
            .sum()
    };
    let edges = [0.0, 1.0, 2.0, 3.0, 4.0, 5.01];
    let big = cell(&truth, 0.0, 5.01, 0.0, 5.01);
    for i in 0..5 {
        for j in 0..=i {
            let (a0, a1, b0, b1) = (edges[i], edges[i + 1], edges[j], edges[j + 1]);
            let (wt, wf) = (cell(&truth, a0, a1, b0, b1), cell(&model, a0, a1, b0, b1));
            assert!(
                (wf - wt).abs() < 0.02 * wt.max(0.05 * big),
                "cell α {a0}..{a1}, β {b0}..{b1}: {wf} vs {wt}"
            );
        }
    }
    // Prediction on an input it was not fitted on: the seed's decreasing triangles.
    let v = seed_excitation();
    let xv = synthetic_run(&mut grid_truth(lo, hi, n, m), &plant, &v, RATE, 0.0, 1);
    let qv = quasi_static(&v, &xv, RATE, &options(&plant, 1500)).unwrap();
    let e = qv.error(&model);
    assert!(e.max_pct < 2.0, "validation {e:?}");
}

#[test]
fn a_grid_fits_the_seed_model_under_two_percent_with_noise() {
    let cfg = ModelConfig::default();
    let plant = seed_plant();
    let u = forc_excitation(20, 4.0);
    let x = synthetic_run(
        &mut KpHysteresis::from_config(&cfg),
        &plant,
        &u,
        RATE,
        8e-6,
        3,
    );
    let qs = quasi_static(&u, &x, RATE, &options(&plant, 1200)).unwrap();
    let n = 30;
    let fit = fit_grid(&qs, n, 0.0, 5.0, 5.0 / (n - 1) as f64 / 2.0).unwrap();
    println!("{:?}", fit.error);
    assert!(
        fit.error.rms_pct < 2.0 && fit.error.max_pct < 2.0,
        "{:?}",
        fit.error
    );
}

#[test]
fn the_mock_rig_is_identified_by_a_grid_under_two_percent() {
    // The mock rig of docs/control.md §5: its own dense KP (36 operators), +6 % gain error and
    // σ = 8 µm noise; the identification knows only the nominal κ and delay.
    use msmd::config::MockConfig;
    use msmd::model::MockRig;
    let cfg = ModelConfig::default();
    let mut rig = MockRig::new(&cfg, &MockConfig::default(), RATE);
    let u = forc_excitation(20, 4.0);
    let x: Vec<f64> = u
        .iter()
        .map(|&i| {
            let y = rig.read().unwrap();
            rig.apply(i);
            y
        })
        .collect();
    let plant = seed_plant();
    let qs = quasi_static(&u, &x, RATE, &options(&plant, 1200)).unwrap();
    let n = 30;
    let grid = fit_grid(&qs, n, 0.0, 5.0, 5.0 / (n - 1) as f64 / 2.0).unwrap();
    let three = fit_operators(&qs, 3, 0.72, false, &[]).unwrap();
    println!(
        "rig, grid {n}: {:?}\nrig, N = 3: {:?}",
        grid.error, three.error
    );
    assert!(grid.error.max_pct < 2.0, "{:?}", grid.error);
    // Three operators cannot be the rig's 36, but they come close.
    assert!(three.error.rms_pct < 3.0, "{:?}", three.error);
    // The gain error shows up in the weights: the fitted full stroke is the rig's.
    let full = grid.hysteresis().max_output() * grid.dc_gain;
    let rig_full = rig.hysteresis().max_output() * plant.g.dc_gain() * 1.06;
    assert!((full / rig_full - 1.0).abs() < 0.03, "{full} vs {rig_full}");
}

#[test]
fn three_operators_and_their_saturation_are_recovered() {
    let cfg = ModelConfig {
        m: vec![0.6, 0.6, 0.6],
        ..ModelConfig::default()
    };
    let plant = seed_plant();
    let mut truth = KpHysteresis::from_config(&cfg);
    let u = seed_excitation();
    let x = synthetic_run(&mut truth, &plant, &u, RATE, 0.0, 1);
    let qs = quasi_static(&u, &x, RATE, &options(&plant, 1500)).unwrap();
    // Started from the seed's m = 0.72: the search finds 0.6.
    let fit = fit_operators(&qs, 3, 0.72, true, &[]).unwrap();
    println!("{fit}");
    assert!((fit.m[0] / 0.6 - 1.0).abs() < 0.02, "{:?}", fit.m);
    for i in 0..3 {
        assert!(
            (fit.alpha[i] / cfg.alpha[i] - 1.0).abs() < 0.02,
            "{:?}",
            fit.alpha
        );
        assert!(
            (fit.beta[i] / cfg.beta[i] - 1.0).abs() < 0.02,
            "{:?}",
            fit.beta
        );
        assert!(
            (fit.gamma[i] / cfg.gamma[i] - 1.0).abs() < 0.02,
            "{:?}",
            fit.gamma
        );
    }
}
