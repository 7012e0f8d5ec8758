//! docs/control.md §6: the seed's loop margins, and `tune` against them.

use msmd::analysis::margins::{report, slope_sweep, LoopModel, WorstCase};
use msmd::analysis::tune::{tune, TuneTarget};
use msmd::config::Config;

#[test]
fn seed_gains_give_the_seed_margins() {
    let r = report(&Config::default());
    let m = r.nominal;
    let wc = m.crossover_rad_s.unwrap();
    let pm = m.phase_margin_deg.unwrap();
    let w180 = m.phase_crossover_rad_s.unwrap();
    let gm = m.gain_margin_db.unwrap();
    println!("seed: wc {wc:.3} rad/s, PM {pm:.2}°, w180 {w180:.2} rad/s, GM {gm:.2} dB");
    assert!((wc / 31.4 - 1.0).abs() < 0.01, "{wc}");
    assert!((pm - 80.0).abs() < 0.5, "{pm}");
    assert!((gm - 18.2).abs() < 0.2, "{gm}");
    assert!((w180 / 165.5 - 1.0).abs() < 0.01, "{w180}");
    assert!((m.crossover_hz.unwrap() - 5.0).abs() < 0.05);
    // The steepest slope of the default table (3.47) scales the loop: the gain margin
    // drops by exactly 20·log10(3.47) dB at the same phase crossover.
    let s = r.steepest;
    assert!((s.slope - 3.47).abs() < 1e-12);
    assert!((gm - s.gain_margin_db.unwrap() - 20.0 * 3.47f64.log10()).abs() < 1e-6);
    assert!((s.phase_crossover_rad_s.unwrap() - w180).abs() < 1e-6 * w180);
    assert!(s.crossover_rad_s.unwrap() > wc);
    // A warning exactly for each case under 45°.
    println!("{r}");
    let low = [r.nominal, r.steepest, r.flattest]
        .iter()
        .filter(|m| m.phase_margin_deg.unwrap() < 45.0)
        .count();
    assert_eq!(r.warnings.len(), low, "{:?}", r.warnings);
    let text = r.to_string();
    assert!(text.contains("rad/s") && text.contains("Hz") && text.contains("dB"));
}

#[test]
fn several_crossings_report_the_worst() {
    // High gain: the delay and filter give phase crossovers at −180°, −540°, ...;
    // the gain margin reported is the smallest over all of them.
    let lm = LoopModel::from_config(&Config::default());
    let grid = lm.sample();
    let all = grid.phase_crossovers(1.0);
    assert!(all.len() >= 2, "{all:?}");
    let worst = all.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
    assert_eq!(grid.margins(1.0).gain_margin_db, Some(worst));
}

#[test]
fn low_margin_configs_warn() {
    let mut cfg = Config::default();
    cfg.control.kp *= 4.0;
    cfg.control.ki *= 4.0;
    let r = report(&cfg);
    assert!(
        r.warnings.iter().any(|w| w.contains("under 45")),
        "{:?} {:?}",
        r.warnings,
        r.nominal
    );
}

#[test]
fn tune_is_at_least_as_fast_as_the_seed_at_its_margin() {
    let cfg = Config::default();
    let seed = report(&cfg).nominal;
    let t = tune(
        &cfg,
        &TuneTarget {
            phase_margin_deg: seed.phase_margin_deg.unwrap(),
            gain_margin_db: 6.0,
            integral_ratio: None,
            robust: false,
        },
    )
    .unwrap();
    let wc = t.nominal.crossover_rad_s.unwrap();
    println!("{t}");
    assert!(wc >= seed.crossover_rad_s.unwrap() * 0.999, "{wc}");
    assert!(t.nominal.phase_margin_deg.unwrap() >= seed.phase_margin_deg.unwrap() - 1e-6);
    // At the seed's shape the seed's gains are (nearly) the answer.
    assert!((t.kp / cfg.control.kp - 1.0).abs() < 0.01, "{}", t.kp);
    // A 60° target buys a faster loop.
    let fast = tune(
        &cfg,
        &TuneTarget {
            phase_margin_deg: 60.0,
            gain_margin_db: 6.0,
            integral_ratio: None,
            robust: false,
        },
    )
    .unwrap();
    let fwc = fast.nominal.crossover_rad_s.unwrap();
    println!("60° target: {fast}");
    assert!(fwc > 1.3 * wc, "{fwc}");
    assert!(fast.nominal.meets(60.0 - 1e-6, 6.0));
}

#[test]
fn robust_tuning_meets_the_margins_at_every_slope() {
    let cfg = Config::default();
    let target = TuneTarget {
        phase_margin_deg: 60.0,
        gain_margin_db: 6.0,
        integral_ratio: None,
        robust: true,
    };
    let t = tune(&cfg, &target).unwrap();
    let nominal = tune(
        &cfg,
        &TuneTarget {
            robust: false,
            ..target
        },
    )
    .unwrap();
    assert!(t.kp < nominal.kp, "robust must be more careful");
    let lm = LoopModel::from_config(&cfg).with_gains(t.kp, t.ki);
    let grid = lm.sample();
    // Check slopes between the ones the search used, not only those.
    for i in 0..=50 {
        let g = 1.0 * (3.47f64 / 1.0).powf(i as f64 / 50.0);
        let m = grid.margins(g);
        assert!(m.meets(60.0 - 0.05, 6.0 - 0.05), "g {g}: {m:?}");
    }
    let cfg2 = Config {
        control: msmd::config::ControlConfig {
            kp: t.kp,
            ki: t.ki,
            ..cfg.control.clone()
        },
        ..cfg.clone()
    };
    assert!(report(&cfg2).warnings.is_empty());
}

#[test]
fn the_nyquist_count_turns_unstable_exactly_past_the_gain_margin() {
    // Scaling the loop by its gain margin puts L on −1 at the phase crossover: just
    // below it the loop is stable, just above it two poles cross into the right
    // half-plane.
    let grid = LoopModel::from_config(&Config::default()).sample();
    let gm = grid.margins(1.0).gain_margin_db.unwrap();
    let edge = 10f64.powf(gm / 20.0);
    let below = grid.margins(0.99 * edge);
    let above = grid.margins(1.01 * edge);
    assert!(below.stable && below.unstable_poles == 0, "{below:?}");
    assert!(!above.stable && above.unstable_poles == 2, "{above:?}");
    // Unstable, the phase margin is negative (unwrapped), and `meets` refuses it.
    assert!(above.phase_margin_deg.unwrap() < 0.0, "{above:?}");
    assert!(!above.meets(-1000.0, -1000.0));
    // Far past it, the crossover sits where the phase is below −360°: the margin is
    // below −180° and still called unstable.
    let far = grid.margins(3000.0);
    assert!(far.phase_margin_deg.unwrap() < -180.0, "{far:?}");
    assert!(!far.stable, "{far:?}");
    // A sweep over the slopes finds that edge, not merely its nearest sweep point.
    let w = WorstCase::over(&grid, &slope_sweep(1.0, 20.0, 40));
    let from = w.unstable_from.unwrap();
    assert!((from / edge - 1.0).abs() < 1e-6, "{from} vs {edge}");
    assert_eq!(w.unstable_to, Some(20.0));
    assert!(!w.stable() && !w.meets(-1000.0, -1000.0));
}
