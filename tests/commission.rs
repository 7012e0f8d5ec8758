//! Commissioning on the default mock rig (docs/control.md §9): the rig's true hysteresis
//! is not the model's, the fits see only its noisy readings, the check uses its truth —
//! open loop on the validation run, and closed loop in `2dof` on the 1 Hz sine of the demo,
//! the rig of the default config driven by a controller that runs the model under test.

use msmd::analysis::commission::{
    commission, default_candidates, Candidate, Choice, ExcitationSpec, SelectOptions,
};
use msmd::analysis::commission_run::hysteresis_model;
use msmd::analysis::identify::{
    quasi_static, quasi_static_delay, triangle_sequence, QuasiStatic, QuasiStaticOptions,
};
use msmd::analysis::tune::{tune, TuneTarget};
use msmd::config::Config;
use msmd::control::{Command, Mode, Reference};
use msmd::daq::mock::MockDaq;
use msmd::model::mock_rig::rig_operators;
use msmd::model::{KpHysteresis, MockRig, PlantModel};
use msmd::rt::{CycleTiming, LoopHarness, PortSizes};

/// The excitation rate `msmctl commission` uses by default, A/s (docs/cli.md).
const RATE: f64 = 2.0;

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
    let valid_u = ExcitationSpec::validation(5.0, RATE)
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
    let training = ExcitationSpec::training(5.0, RATE).design().unwrap();
    let validation = ExcitationSpec::validation(5.0, RATE).design().unwrap();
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

    // Closed loop, judged on the truth: the winner in the feedforward tracks the demo's
    // sine better than the seed table, with the same (default) gains.
    let (kp, ki) = (r.cfg.control.kp, r.cfg.control.ki);
    let seed_2dof = track_truth(&r.cfg, &r.cfg, kp, ki, TRACK_S);
    let won_2dof = track_truth(&r.cfg, &with_fit(&r.cfg, w), kp, ki, TRACK_S);
    println!(
        "2dof, 1 Hz sine, RMS against the truth over {:.0} periods: winner {:.2} um, seed table {:.2} um",
        TRACK_S - TRACK_SKIP_S,
        won_2dof * 1e6,
        seed_2dof * 1e6
    );
    assert!(won_2dof < seed_2dof, "winner {won_2dof} seed {seed_2dof}");
}

/// Seconds of the closed-loop check, and the first seconds not scored (the step from
/// 0 to the sine's offset and the loop settling onto it).
const TRACK_S: f64 = 22.0;
const TRACK_SKIP_S: f64 = 2.0;

/// `cfg` with the candidate's fit as its `[model]` (the plant kept).
fn with_fit(cfg: &Config, c: &msmd::analysis::commission::CandidateScore) -> Config {
    let mut out = cfg.clone();
    hysteresis_model(&c.fit).apply_to(&mut out.model);
    out
}

/// The rig of `rig` (its `[model]` and `[daq.mock]`, docs/control.md §5) in the loop of
/// `ctrl` with gains `kp`, `ki`, in `2dof` on the 1 Hz sine 200 ± 150 µm for `seconds`
/// from rest: the RMS of reference − true position after [`TRACK_SKIP_S`], m.
fn track_truth(rig: &Config, ctrl: &Config, kp: f64, ki: f64, seconds: f64) -> f64 {
    let (truth, _) = track_errors(rig, ctrl, kp, ki, seconds);
    let skip = (TRACK_SKIP_S * rig.loop_.rate_hz) as usize;
    rms(&truth[skip..])
}

fn rms(e: &[f64]) -> f64 {
    (e.iter().map(|e| e * e).sum::<f64>() / e.len() as f64).sqrt()
}

#[test]
fn the_feedforward_lead_lowers_the_error_left_by_a_perfect_model() {
    // Without sensor noise and with the rig's own hysteresis, what is left of the 1 Hz
    // sine's error is the feedforward's lag behind the plant's delay (docs/control.md §3,
    // "The lead"); aiming 4 ms ahead removes much of it.
    let mut quiet = Config::default();
    quiet.daq.mock.noise_m = 0.0;
    let model = perfect(&quiet);
    let (kp, ki) = (quiet.control.kp, quiet.control.ki);
    let without = track_truth(&quiet, &model, kp, ki, 6.0);
    let mut led = model.clone();
    led.control.ff_lead_s = 0.004;
    let with = track_truth(&quiet, &led, kp, ki, 6.0);
    println!(
        "perfect model, noise-free: {:.2} um without the lead, {:.2} um with 4 ms",
        without * 1e6,
        with * 1e6
    );
    assert!(with < 0.85 * without, "{with} against {without}");
}

/// The rig's own hysteresis and gain as a `[model]`: a perfect model, the floor of what
/// any commissioned one can reach.
fn perfect(cfg: &Config) -> Config {
    let ops = rig_operators(&cfg.model, &cfg.daq.mock);
    let mut p = cfg.clone();
    p.model.alpha = ops.iter().map(|o| o.alpha()).collect();
    p.model.beta = ops.iter().map(|o| o.beta()).collect();
    p.model.gamma = ops.iter().map(|o| o.gamma).collect();
    p.model.m = ops.iter().map(|o| o.m).collect();
    p.model.dc_gain = cfg.model.dc_gain * (1.0 + cfg.daq.mock.gain_error);
    p
}

/// The default commissioning on simulated runs of the default training excitation
/// (validation on its own run): the rig and the report.
fn commissioned() -> (Rig, msmd::analysis::commission::CommissionReport) {
    let training = ExcitationSpec::training(5.0, RATE).design().unwrap();
    let r = rig_runs(&training.samples(2000.0));
    let seed = KpHysteresis::from_config(&r.cfg.model);
    let report = commission(
        &r.train,
        &r.valid_measured,
        &default_candidates(),
        &seed,
        &options(),
    )
    .unwrap();
    (r, report)
}

/// The quality figure of docs/control.md §9: the 1 Hz sine 200 ± 150 µm in `2dof`, 20
/// periods after 2 s, RMS against the truth, for the seed table, the commissioned model
/// (the validation's shortlist of three, as the trial sees it) and a perfect model, each
/// with the default gains and with the gains tuned for its margins, with the default
/// sensor noise and without; then the lowest error of the seed table and of the perfect
/// model over a sweep of the gains; all of it without and with the feedforward's lead of
/// 4 ms. Prints the tables; run with
/// `cargo test --release --test commission measure -- --ignored --nocapture`.
#[test]
#[ignore = "a measurement (a few seconds in a release build): the table of docs/control.md §9"]
fn measure_the_quality_figure() {
    let (r, report) = commissioned();
    let mut models = vec![("seed table".to_string(), r.cfg.clone())];
    for c in report.shortlist(3) {
        models.push((c.candidate.label(), with_fit(&r.cfg, c)));
    }
    models.push(("perfect (the rig's own)".to_string(), perfect(&r.cfg)));
    let quiet = Config {
        daq: msmd::config::DaqConfig {
            mock: msmd::config::MockConfig {
                noise_m: 0.0,
                ..r.cfg.daq.mock.clone()
            },
            ..r.cfg.daq.clone()
        },
        ..r.cfg.clone()
    };
    let (kp, ki) = (r.cfg.control.kp, r.cfg.control.ki);
    let target = TuneTarget {
        phase_margin_deg: 60.0,
        gain_margin_db: 6.0,
        integral_ratio: None,
        robust: true,
    };
    let seed_rms = track_truth(&r.cfg, &r.cfg, kp, ki, TRACK_S);
    // The seed table as it is (no lead) is the reference of every ratio.
    for lead in [0.0, 0.004] {
        println!("control.ff_lead_s = {lead} s (docs/control.md §3)");
        let led = |m: &Config| {
            let mut c = m.clone();
            c.control.ff_lead_s = lead;
            c
        };
        println!(
            "{:<24} {:>10} {:>10} {:>18} {:>10} {:>10}",
            "model", "default", "noise-free", "tuned kp / ki", "tuned", "noise-free"
        );
        for (name, m) in &models {
            let t = tune(m, &target).unwrap();
            let m = &led(m);
            let d = track_truth(&r.cfg, m, kp, ki, TRACK_S);
            let d0 = track_truth(&quiet, m, kp, ki, TRACK_S);
            let g = track_truth(&r.cfg, m, t.kp, t.ki, TRACK_S);
            let g0 = track_truth(&quiet, m, t.kp, t.ki, TRACK_S);
            println!(
                "{name:<24} {:>7.2} um {:>7.2} um {:>8.0} / {:<8.0} {:>7.2} um {:>7.2} um   ({:.2} / {:.2} of the seed table)",
                d * 1e6,
                d0 * 1e6,
                t.kp,
                t.ki,
                g * 1e6,
                g0 * 1e6,
                d / seed_rms,
                g / seed_rms
            );
        }
        // How low the gains may go: the seed table, the winner and the perfect model over a
        // grid of kp and ki/kp, with the sensor noise; the best of each.
        for (name, m) in [&models[0], &models[1], models.last().unwrap()] {
            let m = &led(m);
            let mut best = (f64::INFINITY, 0.0, 0.0);
            for kp in [2500.0, 4000.0, 6000.0, 8000.0, 11300.0] {
                for ratio in [5.0, 10.0, 18.0, 27.0, 40.0] {
                    let e = track_truth(&r.cfg, m, kp, kp * ratio, TRACK_S);
                    if e < best.0 {
                        best = (e, kp, kp * ratio);
                    }
                }
            }
            println!(
                "{name}: lowest over the gain sweep {:.2} um at kp {:.0}, ki {:.0}",
                best.0 * 1e6,
                best.1,
                best.2
            );
        }
    }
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
        .flat_map(|points| [0.0, 1e-4].map(|smoothness| Candidate::grid(points, smoothness)))
        .collect();
    let report = commission(&r.train, &r.valid_measured, &candidates, &seed, &options()).unwrap();
    println!("{report}");
    let fine = report
        .candidates
        .iter()
        .find(|c| c.candidate == Candidate::grid(30, 0.0))
        .unwrap();
    let w = report.winner();
    assert!(
        fine.validation.rms_m > 2.0 * fine.training.rms_m,
        "{fine:?}"
    );
    assert_ne!(fine.candidate, w.candidate);
    assert!(w.validation.rms_m < fine.validation.rms_m);
}

/// The errors of a 1 Hz sine 200 ± 150 µm in `2dof` of `seconds` from rest on `rig`
/// (the mock) with `ctrl`'s model and the gains `kp`, `ki`: (x* − the truth, x* − the
/// sensor), one per cycle.
fn track_errors(
    rig: &Config,
    ctrl: &Config,
    kp: f64,
    ki: f64,
    seconds: f64,
) -> (Vec<f64>, Vec<f64>) {
    let mut c = ctrl.clone();
    c.control.kp = kp;
    c.control.ki = ki;
    let harness = LoopHarness::new(&c, Box::new(MockDaq::new(rig)), PortSizes::OFFLINE);
    let mut ports = harness.ports;
    let mut lp = harness.control.with_virtual_time(0);
    lp.begin();
    ports.commands.push(Command::Mode(Mode::TwoDof)).unwrap();
    let sine = Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 1.0,
        cycles: None,
    };
    ports.commands.push(Command::Reference(sine)).unwrap();
    let total = (seconds * rig.loop_.rate_hz) as u64;
    let (mut truth, mut sensor) = (Vec::new(), Vec::new());
    for k in 0..total {
        let s = lp.cycle(CycleTiming::default(), 0);
        while ports.samples.pop().is_ok() {}
        while ports.events.pop().is_ok() {}
        assert_eq!(s.mode, Mode::TwoDof, "cycle {k}: {s:?}");
        truth.push(f64::from(s.reference) - f64::from(s.position_true));
        sensor.push(f64::from(s.reference) - f64::from(s.position));
    }
    (truth, sensor)
}

/// The true-position error estimated from the sensor (docs/control.md §9, "Gains from
/// the rig") against the truth, on the commissioned model's closed loop at gains from
/// the default ones down to kp 2500, with and without the lead, over 4 and
/// 8 s, three noise seeds each, in the bands 20, 30 and 50 Hz (50 Hz: 5 × the 10 Hz
/// filter, the one `commission --tune` uses).
#[test]
#[ignore = "a measurement: cargo test --release --test commission estimate -- --ignored --nocapture"]
fn estimate_against_the_truth() {
    use msmd::analysis::true_error::estimate;
    let (r, report) = commissioned();
    let c = report.shortlist(1)[0];
    for lead in [0.0, 0.004] {
        let mut m = with_fit(&r.cfg, c);
        m.control.ff_lead_s = lead;
        for (kp, ki) in [
            (11300.0, 306000.0),
            (7212.0, 134206.0),
            (6000.0, 108000.0),
            (4000.0, 20000.0),
            (4000.0, 60000.0),
            (2500.0, 25000.0),
        ] {
            for seconds in [4.0, 8.0] {
                let mut line = format!("lead {lead} kp {kp:>6} ki {ki:>7} {seconds} s:");
                for noise_seed in [1u64, 2, 3] {
                    let mut rig = r.cfg.clone();
                    rig.daq.mock.seed = noise_seed;
                    let (truth, sensor) = track_errors(&rig, &m, kp, ki, seconds + 2.0);
                    let (from, to) = (2000, truth.len() - 2000);
                    let t = (truth[from..to].iter().map(|e| e * e).sum::<f64>()
                        / (to - from) as f64)
                        .sqrt();
                    line += &format!(" truth {:.2}", t * 1e6);
                    for band in [20.0, 30.0, 50.0] {
                        let e = estimate(&sensor, from..to, 2000.0, band).unwrap();
                        line += &format!(" B{band}:{:.2}", e.rms_m * 1e6);
                    }
                    line += " |";
                }
                println!("{line}");
            }
        }
    }
}
