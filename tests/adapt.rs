//! The online weight estimator (docs/control.md §9) on the mock rig: a warming rig, a
//! constant input, hostile numbers.

use msmd::analysis::adapt::{AdaptOptions, Adaptation, Outcome};
use msmd::analysis::commission::ExcitationSpec;
use msmd::analysis::identify::{
    fit_grid, quasi_static, quasi_static_delay, synthetic_run, triangle_sequence,
    QuasiStaticOptions,
};
use msmd::config::{Config, MockConfig};
use msmd::model::{KpHysteresis, MockRig, PlantModel};

const RATE: f64 = 2000.0;

/// A 10-point grid identified on the cold default rig from the seed's nested triangles:
/// the model in force when the rig starts to warm up.
fn commissioned(cfg: &Config) -> KpHysteresis {
    let u = triangle_sequence(0.0, &[5.0, 4.0, 3.0, 2.0], 10.0, RATE);
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, RATE);
    let x: Vec<f64> = u
        .iter()
        .map(|&i| {
            let x = rig.read().unwrap();
            rig.apply(i);
            x
        })
        .collect();
    let plant = PlantModel::from_config(&cfg.model);
    let qs = quasi_static(
        &u,
        &x,
        RATE,
        &QuasiStaticOptions {
            dc_gain: cfg.model.dc_gain,
            delay_samples: quasi_static_delay(&plant, RATE),
            rows: 1000,
        },
    )
    .unwrap();
    fit_grid(&qs, 10, 0.0, 5.0, 5.0 / 9.0 / 2.0)
        .unwrap()
        .hysteresis()
}

/// Positions model `h` predicts for `current` from rest, noise-free, m.
fn predict(cfg: &Config, h: &KpHysteresis, current: &[f64]) -> Vec<f64> {
    let plant = PlantModel::from_config(&cfg.model);
    let ratio = cfg.model.dc_gain / plant.g.dc_gain();
    let mut h = h.clone();
    h.reset();
    synthetic_run(&mut h, &plant, current, RATE, 0.0, 0)
        .into_iter()
        .map(|x| ratio * x)
        .collect()
}

fn rms(a: &[f64], b: &[f64]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

#[test]
fn converges_on_a_warming_rig_and_every_accepted_update_predicts_its_held_out_rows_better() {
    let cfg = Config::default();
    let model = commissioned(&cfg);
    let warm = MockConfig {
        seed: 21,
        warmup_s: 60.0,
        warmup_gain_drop: 0.08,
        warmup_threshold_shift_a: 0.15,
        ..cfg.daq.mock.clone()
    };
    // Random reversals over the whole range at 2 A/s: what a tracking run asks for.
    let spec = ExcitationSpec {
        nested_peaks: 0,
        reversal_curves: 0,
        random_reversals: 400,
        seed: 5,
        offset: 0.5,
        ..ExcitationSpec::training(5.0, 2.0)
    };
    let mut current = spec.design().unwrap().samples(RATE);
    current.truncate((150.0 * RATE) as usize);
    let mut rig = MockRig::new(&cfg.model, &warm, RATE);
    let mut est = Adaptation::new(&model, &cfg.model, RATE, AdaptOptions::default()).unwrap();
    let mut truth = Vec::with_capacity(current.len());
    let mut accepted = Vec::new();
    for (k, &u) in current.iter().enumerate() {
        truth.push(rig.true_position());
        let x = rig.read().unwrap();
        rig.apply(u);
        est.push(u, x);
        if k % 2000 == 1999 {
            let old = est.weights().to_vec();
            if let Outcome::Accepted { before_m, after_m } = est.update() {
                accepted.push((k, before_m, after_m));
                // No weight moved by more than the step bound of AdaptOptions::default().
                let mean = est.initial_weights().iter().sum::<f64>() / old.len() as f64;
                for (g, new) in old.iter().zip(est.weights()) {
                    assert!(
                        (new - g).abs() <= 0.25 * g.max(mean) * (1.0 + 1e-12),
                        "{g} -> {new}"
                    );
                }
            }
        }
    }
    let c = est.counters();
    println!("{c:?}");
    for (k, b, a) in &accepted {
        println!(
            "t = {:6.1} s: held-out RMS {:.2} -> {:.2} um",
            *k as f64 / RATE,
            b * 1e6,
            a * 1e6
        );
    }
    assert!(c.accepted >= 5, "{c:?}");
    for (k, before, after) in &accepted {
        assert!(after < before, "at sample {k}: {after} ≥ {before}");
    }
    assert!(est.weights().iter().all(|g| g.is_finite() && *g >= 0.0));
    // Against the rig's truth over the warm last 60 s (the warm-up ended at 60 s of 150):
    // the adapted weights predict far better than the fixed model.
    let from = (90.0 * RATE) as usize;
    let fixed = predict(&cfg, &model, &current);
    let adapted = predict(&cfg, &est.hysteresis(), &current);
    let e_fixed = rms(&fixed[from..], &truth[from..]);
    let e_adapted = rms(&adapted[from..], &truth[from..]);
    println!(
        "warm rig, last 60 s against the truth: fixed model {:.2} um RMS, adapted {:.2} um RMS",
        e_fixed * 1e6,
        e_adapted * 1e6
    );
    assert!(e_adapted < 0.6 * e_fixed, "{e_adapted} vs {e_fixed}");
    // And a model that holds the adapted weights, swapped in without allocating, predicts
    // the same.
    let mut swapped = model.clone();
    est.write_weights_into(&mut swapped).unwrap();
    assert_eq!(
        predict(&cfg, &swapped, &current[..4000]),
        predict(&cfg, &est.hysteresis(), &current[..4000])
    );
}

#[test]
fn a_constant_input_changes_nothing() {
    let cfg = Config::default();
    let model = KpHysteresis::from_config(&cfg.model);
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, RATE);
    let mut est = Adaptation::new(&model, &cfg.model, RATE, AdaptOptions::default()).unwrap();
    let before = est.weights().to_vec();
    for k in 0..(30.0 * RATE) as usize {
        let x = rig.read().unwrap();
        rig.apply(2.5);
        est.push(2.5, x);
        if k % 2000 == 1999 {
            let o = est.update();
            assert!(
                matches!(
                    o,
                    Outcome::NotEnoughData | Outcome::NothingExcited | Outcome::AtNoiseFloor { .. }
                ),
                "{o:?}"
            );
        }
    }
    let c = est.counters();
    println!("{c:?}, recent RMS {:.2} um", est.recent_rms_m() * 1e6);
    assert_eq!(c.accepted, 0);
    assert!(c.nothing_excited > 0, "{c:?}");
    assert_eq!(est.weights(), &before[..]);
}

#[test]
fn hostile_numbers_are_counted_and_never_reach_the_weights() {
    let cfg = Config::default();
    let model = KpHysteresis::from_config(&cfg.model);
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, RATE);
    let opts = AdaptOptions {
        window_rows: 400,
        min_new_rows: 100,
        ..Default::default()
    };
    let mut est = Adaptation::new(&model, &cfg.model, RATE, opts).unwrap();
    let mut bad = 0;
    for k in 0..(40.0 * RATE) as usize {
        let u = 2.5 + 2.4 * (k as f64 / RATE * 0.7).sin();
        let x = rig.read().unwrap();
        rig.apply(u);
        // Bad readings often; an unknown current (which makes the model settle again)
        // rarely.
        let (cu, cx) = match (k % 97, k % 1999) {
            (_, 13) => (f64::NAN, x),
            (_, 1013) => (f64::NEG_INFINITY, f64::NAN),
            (29, _) => (u, f64::INFINITY),
            (41, _) => (u, 1e300),
            (_, 1500) => (1e300, x),
            (79, _) => (u, -f64::MAX),
            _ => (u, x),
        };
        if !(cu.is_finite() && cu.abs() <= 5.0 && cx.is_finite() && cx.abs() <= 0.01) {
            bad += 1;
        }
        est.push(cu, cx);
        if k % 1000 == 999 {
            est.update();
            assert!(
                est.weights().iter().all(|g| g.is_finite() && *g >= 0.0),
                "{:?}",
                est.weights()
            );
        }
    }
    let c = est.counters();
    println!("{c:?}");
    assert_eq!(c.bad_samples, bad);
    assert_eq!(c.non_finite, 0);
    assert!(est.recent_rms_m().is_finite());
    assert!(est.noise_m().is_finite());
}

#[test]
fn errors_at_the_noise_floor_are_left_alone() {
    // The rig is the model itself with the default 8 µm sensor noise: the weights in
    // force are right, and the measured noise floor keeps the estimator from chasing noise.
    let cfg = Config::default();
    let model = KpHysteresis::from_config(&cfg.model);
    let plant = PlantModel::from_config(&cfg.model);
    let ratio = cfg.model.dc_gain / plant.g.dc_gain();
    let spec = ExcitationSpec {
        nested_peaks: 0,
        reversal_curves: 0,
        random_reversals: 100,
        seed: 9,
        offset: 0.5,
        ..ExcitationSpec::training(5.0, 2.0)
    };
    let current = spec.design().unwrap().samples(RATE);
    let x = synthetic_run(&mut model.clone(), &plant, &current, RATE, 8e-6, 3);
    let mut est = Adaptation::new(&model, &cfg.model, RATE, AdaptOptions::default()).unwrap();
    for (k, (&u, &x)) in current.iter().zip(&x).enumerate() {
        est.push(u, ratio * x);
        if k % 2000 == 1999 {
            est.update();
        }
    }
    let c = est.counters();
    println!("{c:?}, noise {:.2} um", est.noise_m() * 1e6);
    assert!(
        (est.noise_m() / 8e-6 - 1.0).abs() < 0.05,
        "{}",
        est.noise_m()
    );
    assert!(c.at_noise_floor > 10, "{c:?}");
    assert_eq!(c.accepted, 0, "{c:?}");
    assert_eq!(est.weights(), est.initial_weights());
}

/// `msmctl simulate --adapt` (docs/control.md §9, "Faster than real time"): the daemon's
/// estimator on the simulated sample stream, on a rig warming over 10 s in mode 2dof,
/// updates every second on a 15 s window.
fn adapted_simulation(out: Option<&std::path::Path>) -> (Vec<msmd::sim::AdaptUpdate>, Config) {
    use msmd::control::reference_text::parse_reference;
    use msmd::control::Mode;
    use msmd::sim::{self, Plan};
    let mut cfg = Config::default();
    cfg.daq.mock.warmup_s = 10.0;
    cfg.daq.mock.warmup_gain_drop = 0.12;
    cfg.daq.mock.warmup_threshold_shift_a = 0.3;
    cfg.adapt.enabled = true;
    cfg.adapt.update_s = 1.0;
    cfg.adapt.window_s = 15.0;
    let plan = Plan {
        mode: Mode::TwoDof,
        segments: vec![
            parse_reference("sine:offset=200um,amplitude=150um,frequency=1Hz,for=20s").unwrap(),
        ],
    };
    let updates = match out {
        Some(path) => {
            let mut sink = sim::McapSink::create(path, &cfg).unwrap();
            let (_, a) = sim::run_adapted(&cfg, &plan, 1.0, &[], &mut sink).unwrap();
            sink.finish().unwrap();
            a.updates
        }
        None => {
            sim::run_adapted(&cfg, &plan, 1.0, &[], &mut sim::NullSink)
                .unwrap()
                .1
                .updates
        }
    };
    (updates, cfg)
}

#[test]
fn an_adapted_simulated_run_is_deterministic_and_resimulates_bit_for_bit() {
    use msmd::analysis::resim;
    use msmd::log::open::open_log;
    use msmd::log::reader::LogReader;
    use msmd::model::ModelSource;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("adapted.mcap");
    let (updates, cfg) = adapted_simulation(Some(&path));
    let accepted: Vec<_> = updates
        .iter()
        .filter(|u| matches!(u.outcome, Outcome::Accepted { .. }))
        .collect();
    assert!(accepted.len() >= 3, "{updates:?}");
    // The handoff: each accepted set is in force from the next cycle on (the last one
    // from the shutdown's cycle).
    for u in &accepted {
        assert_eq!(u.applied_seq, Some(u.seq + 1), "{u:?}");
    }
    let (again, _) = adapted_simulation(None);
    assert_eq!(again, updates, "the same run adapts the same way");

    let log = open_log(&path).unwrap();
    assert_eq!(log.config.adapt.window_s, cfg.adapt.window_s);
    let s: Vec<_> = LogReader::open(&path)
        .unwrap()
        .samples()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    // Every set in force is on /msm/model from the cycle the loop took it.
    let adapted: Vec<_> = log
        .models
        .iter()
        .filter(|m| m.source == ModelSource::Adapt)
        .collect();
    assert_eq!(adapted.len(), accepted.len(), "{:?}", log.models);
    for (m, u) in adapted.iter().zip(&accepted) {
        assert_eq!(Some(m.seq), u.applied_seq);
    }
    // Limits hold whatever the weights: 0 … current_max, the slew limit, finite.
    let (max, slew) = (cfg.control.current_max, cfg.control.slew_a_per_s / RATE);
    for w in s.windows(2) {
        let (c0, c1) = (w[0].current as f64, w[1].current as f64);
        assert!(c1.is_finite() && (0.0..=max).contains(&c1), "{:?}", w[1]);
        if w[1].mode != msmd::control::Mode::Off {
            assert!((c1 - c0).abs() <= slew + 1e-6, "{c0} -> {c1}");
        }
    }
    // The re-simulation hands each adapted set to the loop's weights port at its cycle,
    // as the estimator did: bit for bit. Without the sets it must differ.
    let r =
        resim::resimulate_with_models(s.iter().copied().map(Ok), &log.events, &log.models, &cfg)
            .unwrap();
    assert!(r.is_exact(), "{}", r.text());
    assert_eq!(r.cycles, s.len() as u64);
    let without = resim::resimulate(s.iter().copied().map(Ok), &log.events, &cfg).unwrap();
    let first = without.first_mismatch.expect("the adapted weights matter");
    assert!(first.seq >= accepted[0].applied_seq.unwrap(), "{first:?}");
}
