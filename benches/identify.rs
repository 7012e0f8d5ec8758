//! Benchmark: identify the hysteresis of a 100 s log (200 000 samples at
//! 2 kHz) with a 50×50 Preisach grid in at most 10 s. A timed run, not criterion: one
//! identification takes seconds. `cargo bench --bench identify`. Under `cargo test`
//! (no `--bench` argument) it runs once on a 20 s log with a 20×20 grid, untimed, as a
//! smoke test, since a debug build says nothing about the budget.

use std::time::Instant;

use msmd::analysis::identify::{
    fit_grid, quasi_static, quasi_static_delay, synthetic_run, triangle_sequence,
    QuasiStaticOptions,
};
use msmd::config::{MockConfig, ModelConfig};
use msmd::model::mock_rig::rig_operators;
use msmd::model::{KpHysteresis, PlantModel};

const BUDGET_S: f64 = 10.0;

fn main() {
    let timed = std::env::args().any(|a| a == "--bench");
    let (triangles, n, runs) = if timed { (25, 50, 3) } else { (5, 20, 1) };
    let rate = 2000.0;
    let cfg = ModelConfig::default();
    let plant = PlantModel::from_config(&cfg);
    // First-order reversal curves: 25 triangles of 4 s from 0 A to 5 A .. 0.2 A.
    let peaks: Vec<f64> = (0..triangles)
        .map(|k| 5.0 * (1.0 - k as f64 / triangles as f64))
        .collect();
    let u = triangle_sequence(0.0, &peaks, 4.0, rate);
    assert_eq!(u.len(), triangles * 8000);
    // The mock rig's dense KP (docs/control.md §5) with σ = 8 µm noise.
    let mut truth = KpHysteresis::new(rig_operators(&cfg, &MockConfig::default()));
    let x = synthetic_run(&mut truth, &plant, &u, rate, 8e-6, 1);
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..runs {
        let t0 = Instant::now();
        let qs = quasi_static(
            &u,
            &x,
            rate,
            &QuasiStaticOptions {
                dc_gain: plant.g.dc_gain(),
                delay_samples: quasi_static_delay(&plant, rate),
                rows: 3000,
            },
        )
        .expect("rows");
        let fit = fit_grid(&qs, n, 0.0, 5.0, 5.0 / (n - 1) as f64 / 2.0).expect("fit");
        times.push(t0.elapsed().as_secs_f64());
        last = Some(fit);
    }
    let fit = last.expect("ran");
    if !timed {
        assert!(fit.error.max_pct < 3.0, "{:?}", fit.error);
        println!("identify smoke test: {:?}", fit.error);
        return;
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    println!(
        "identify hysteresis, {} samples, {n}x{n} grid ({} operators kept, {} rows): median {median:.2} s (min {:.2}, max {:.2}); fit RMS {:.2} % max {:.2} % of stroke; budget {BUDGET_S} s",
        u.len(),
        fit.alpha.len(),
        fit.rows,
        times[0],
        times[times.len() - 1],
        fit.error.rms_pct,
        fit.error.max_pct
    );
    if median > BUDGET_S {
        eprintln!("over budget: {median:.2} s > {BUDGET_S} s");
        std::process::exit(1);
    }
}
