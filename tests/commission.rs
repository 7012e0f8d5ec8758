//! Commissioning on the default mock rig (docs/control.md §9): the rig's true hysteresis
//! is not the model's, the fits see only its noisy readings, the check uses its truth.

use msmd::analysis::commission::{
    commission, default_candidates, Candidate, Choice, ExcitationSpec, SelectOptions,
};
use msmd::analysis::identify::{
    quasi_static, quasi_static_delay, triangle_sequence, QuasiStatic, QuasiStaticOptions,
};
use msmd::config::Config;
use msmd::model::{KpHysteresis, MockRig, PlantModel};

/// One current-mode run on a fresh default rig (noise seed `seed`): (measured, true).
fn run(cfg: &Config, current: &[f64], seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mock = msmd::config::MockConfig {
        seed,
        ..cfg.daq.mock.clone()
    };
    let mut rig = MockRig::new(&cfg.model, &mock, cfg.loop_.rate_hz);
    let mut measured = Vec::with_capacity(current.len());
    let mut truth = Vec::with_capacity(current.len());
    for &u in current {
        truth.push(rig.true_position());
        measured.push(rig.read().expect("no dropouts by default"));
        rig.apply(u);
    }
    (measured, truth)
}

fn rows(cfg: &Config, current: &[f64], position: &[f64]) -> QuasiStatic {
    let rate = cfg.loop_.rate_hz;
    let plant = PlantModel::from_config(&cfg.model);
    quasi_static(
        current,
        position,
        rate,
        &QuasiStaticOptions {
            dc_gain: cfg.model.dc_gain,
            delay_samples: quasi_static_delay(&plant, rate),
            rows: 3000,
        },
    )
    .unwrap()
}

struct Rig {
    cfg: Config,
    train: QuasiStatic,
    valid_measured: QuasiStatic,
    valid_truth: QuasiStatic,
}

fn rig_runs(training: &[f64]) -> Rig {
    let cfg = Config::default();
    let rate = cfg.loop_.rate_hz;
    let valid_u = ExcitationSpec::validation(5.0, 1.0)
        .design()
        .unwrap()
        .samples(rate);
    let (x, _) = run(&cfg, training, 11);
    let (vx, vt) = run(&cfg, &valid_u, 12);
    Rig {
        train: rows(&cfg, training, &x),
        valid_measured: rows(&cfg, &valid_u, &vx),
        valid_truth: rows(&cfg, &valid_u, &vt),
        cfg,
    }
}

fn options() -> SelectOptions {
    SelectOptions::over(0.0, 5.0)
}

#[test]
fn the_chosen_model_beats_the_seed_table_on_the_rig() {
    let training = ExcitationSpec::training(5.0, 1.0).design().unwrap();
    let validation = ExcitationSpec::validation(5.0, 1.0).design().unwrap();
    println!(
        "training excitation {:.1} s, {} reversal points; validation {:.1} s, {}",
        training.duration_s(),
        training.waypoints.len(),
        validation.duration_s(),
        validation.waypoints.len()
    );
    let train_u = training.samples(2000.0);
    let r = rig_runs(&train_u);
    let seed = KpHysteresis::from_config(&r.cfg.model);
    let candidates = default_candidates();
    let report = commission(&r.train, &r.valid_measured, &candidates, &seed, &options()).unwrap();
    println!("{report}");
    let w = report.winner();
    let w_truth = r.valid_truth.error(&w.fit.hysteresis());
    let seed_truth = r.valid_truth.error(&seed);
    println!(
        "against the rig's truth on the validation run: winner {:.2} um RMS ({:.2} max), seed table {:.2} um RMS ({:.2} max)",
        w_truth.rms_m * 1e6,
        w_truth.max_m * 1e6,
        seed_truth.rms_m * 1e6,
        seed_truth.max_m * 1e6
    );
    // The winner predicts the unseen run far better than the seed's table.
    assert!(
        w_truth.rms_m < 0.5 * seed_truth.rms_m,
        "winner {:?} seed {:?}",
        w_truth,
        seed_truth
    );
    // The rule held: nothing beats the winner by more than the tolerance, and a tie was
    // broken toward fewer operators.
    let best = report
        .candidates
        .iter()
        .map(|c| c.validation.rms_m)
        .fold(f64::INFINITY, f64::min);
    assert!(w.validation.rms_m <= best * 1.05);
    if let Choice::FewerOperatorsWithinTolerance { lowest } = report.choice {
        assert!(w.operators < report.candidates[lowest].operators);
    }
    // A candidate that overfits (validation error over twice its training error) is
    // not chosen, however well it fits the training rows.
    for c in &report.candidates {
        if c.validation.rms_m > 2.0 * c.training.rms_m {
            assert_ne!(c.candidate, w.candidate, "{c:?}");
        }
    }
    let shortlist = report.shortlist(3);
    assert_eq!(shortlist.len(), 3);
    assert_eq!(shortlist[0].candidate, w.candidate);
    assert!(shortlist[1].validation.rms_m <= shortlist[2].validation.rms_m);
}

#[test]
fn on_nested_triangles_alone_the_fine_plain_grid_overfits_and_loses() {
    // The seed's excitation cannot identify the interior of the Preisach plane: a fine
    // unregularised grid fits it closely and misses the validation run.
    let train_u = triangle_sequence(0.0, &[5.0, 4.0, 3.0, 2.0], 10.0, 2000.0);
    let r = rig_runs(&train_u);
    let seed = KpHysteresis::from_config(&r.cfg.model);
    let candidates: Vec<Candidate> = [10, 20, 30, 40]
        .into_iter()
        .flat_map(|points| [0.0, 1e-4].map(|smoothness| Candidate { points, smoothness }))
        .collect();
    let report = commission(&r.train, &r.valid_measured, &candidates, &seed, &options()).unwrap();
    println!("{report}");
    let fine = report
        .candidates
        .iter()
        .find(|c| {
            c.candidate
                == Candidate {
                    points: 30,
                    smoothness: 0.0,
                }
        })
        .unwrap();
    let w = report.winner();
    assert!(
        fine.validation.rms_m > 2.0 * fine.training.rms_m,
        "{fine:?}"
    );
    assert_ne!(fine.candidate, w.candidate);
    assert!(w.validation.rms_m < fine.validation.rms_m);
}
