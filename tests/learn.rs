//! The learning feedforward (docs/control.md §8) against the mock rig — the pure core
//! only: `Controller` and `MockRig` stepped together, no daemon. Errors are x* minus
//! the rig's *true* position (`MockRig::true_position`), RMS period by period.

use msmd::config::Config;
use msmd::control::{
    ActsOn, Command, Controller, LearnCommand, LearnReason, LearnState, Mode, Reference,
};
use msmd::model::MockRig;

struct Run {
    /// Per-period RMS of x* − x_true, m.
    rms: Vec<f64>,
    controller: Controller,
}

/// `periods` periods of `reference` in 2dof on the default rig (seed `seed`, sensor
/// noise `noise_m`), after two seconds on a step to its offset. `learn`: None = no
/// learning; `lead_s` overrides the derived lead.
fn run(
    learn: Option<ActsOn>,
    reference: Reference,
    periods: usize,
    seed: u64,
    noise_m: f64,
    lead_s: Option<f64>,
) -> Run {
    run_with(learn, reference, periods, seed, noise_m, lead_s, None)
}

/// [`run`] with `learn.quiet_gain` set (None: the default).
fn run_with(
    learn: Option<ActsOn>,
    reference: Reference,
    periods: usize,
    seed: u64,
    noise_m: f64,
    lead_s: Option<f64>,
    quiet_gain: Option<f64>,
) -> Run {
    let mut cfg = Config::default();
    if let Some(q) = quiet_gain {
        cfg.learn.quiet_gain = q;
    }
    cfg.control.mode = Mode::TwoDof;
    cfg.daq.mock.seed = seed;
    cfg.daq.mock.noise_m = noise_m;
    if let Some(a) = learn {
        cfg.learn.enabled = true;
        cfg.learn.acts_on = a;
        cfg.learn.lead_s = lead_s;
    }
    cfg.validate().unwrap();
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
    let mut c = Controller::new(&cfg);
    let offset = reference.span().map(|(lo, hi)| (lo + hi) / 2.0).unwrap();
    assert!(c.apply(Command::Reference(Reference::Step { value: offset })));
    for _ in 0..4000 {
        let o = c.step(rig.read().unwrap());
        rig.apply(o.current);
    }
    assert!(c.apply(Command::Reference(reference)));
    let per = reference.period().unwrap() * cfg.loop_.rate_hz;
    let mut rms = Vec::with_capacity(periods);
    let mut k = 0usize;
    for p in 0..periods {
        let (mut sq, mut n) = (0.0, 0);
        while (k as f64) < (p + 1) as f64 * per {
            let truth = rig.true_position();
            let o = c.step(rig.read().unwrap());
            assert!(o.u_learn.is_finite() && o.current.is_finite(), "{o:?}");
            sq += (o.reference - truth).powi(2);
            n += 1;
            rig.apply(o.current);
            k += 1;
        }
        rms.push((sq / n as f64).sqrt());
    }
    Run { rms, controller: c }
}

fn sine() -> Reference {
    Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 1.0,
        cycles: None,
    }
}

fn um(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{:.2}", x * 1e6))
        .collect::<Vec<_>>()
        .join(" ")
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// The rig's noise-free error is all repeatable: learning on the target meets the
/// project's figure, a third of the run without learning after 20 periods, and from
/// the third period on no period is worse than the one before — with the configured
/// gains throughout (`quiet_gain = 1`). With the default quiet gains
/// (docs/control.md §8.6) it ends lower still; after the handover it settles to the
/// quiet loop's fixed point within a few per cent.
#[test]
fn learning_on_the_target_cuts_the_repeatable_error_to_a_third() {
    let none = run(None, sine(), 20, 1, 0.0, None).rms;
    let target = run_with(Some(ActsOn::Target), sine(), 20, 1, 0.0, None, Some(1.0));
    let current = run_with(Some(ActsOn::Current), sine(), 20, 1, 0.0, None, Some(1.0)).rms;
    let quiet = run(Some(ActsOn::Target), sine(), 20, 1, 0.0, None);
    println!("quiet   {}", um(&quiet.rms));
    assert!(quiet.controller.learning().feedback_scale < 1.0);
    assert!(quiet.rms[19] < 0.85 * target.rms[19], "{}", um(&quiet.rms));
    for w in quiet.rms[2..].windows(2) {
        assert!(w[1] <= w[0] * 1.05, "grew: {}", um(&quiet.rms));
    }
    println!("noise-free, truth RMS per period (um)");
    println!("none    {}", um(&none));
    println!("target  {}", um(&target.rms));
    println!("current {}", um(&current));
    let s = target.controller.learning();
    println!("{s:?}");
    assert_eq!(s.state, LearnState::Learning);
    assert_eq!(s.periods, 20);
    assert!(
        target.rms[19] <= none[19] / 3.0,
        "after 20 periods {} vs {} without learning",
        target.rms[19],
        none[19]
    );
    for w in target.rms[2..].windows(2) {
        assert!(w[1] <= w[0] * 1.01, "grew: {}", um(&target.rms));
    }
    // Acting on the current learns too, less well (docs/control.md §8.5).
    assert!(current[19] < 0.5 * none[19], "{}", um(&current));
    assert!(target.rms[19] < current[19]);
}

fn std_dev(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

/// The project's figure with the default rig's 8 µm sensor noise: after 20 periods at
/// most a third of the same run without learning (the mean of periods 16–20, so that
/// one noisy period does not decide), with a tenth in hand, for seeds 1–5; from the
/// third period no period is worse than the one before by more than the noise — three
/// standard deviations of the period RMS without learning, measured on the same seed.
/// Once learning has settled the PI runs at `learn.quiet_gain` (docs/control.md §8.6):
/// with the configured gains throughout (`quiet_gain = 1`) the noise the PI feeds back
/// keeps the error at 58–61 % and the figure is not met.
#[test]
fn with_sensor_noise_learning_reaches_a_third_for_every_seed() {
    let mut ratios = Vec::new();
    for seed in 1..=5 {
        let none = run(None, sine(), 20, seed, 8e-6, None).rms;
        let learned = run(Some(ActsOn::Target), sine(), 20, seed, 8e-6, None);
        let stiff = run_with(
            Some(ActsOn::Target),
            sine(),
            20,
            seed,
            8e-6,
            None,
            Some(1.0),
        );
        // The noise alone never trips the divergence monitor.
        let s = learned.controller.learning();
        assert_eq!(s.state, LearnState::Learning, "seed {seed}: {s:?}");
        assert!(s.feedback_scale < 1.0, "seed {seed}: {s:?}");
        let target = learned.rms;
        println!("seed {seed}, 8 um noise, truth RMS per period (um)");
        println!("none    {}", um(&none));
        println!("stiff   {}", um(&stiff.rms));
        println!("quiet   {}", um(&target));
        let (l, n) = (mean(&target[15..]), mean(&none[15..]));
        let k = mean(&stiff.rms[15..]);
        println!(
            "seed {seed}: periods 16-20 {:.2} / {:.2} um = {:.3} (stiff {:.3})",
            l * 1e6,
            n * 1e6,
            l / n,
            k / n
        );
        ratios.push(l / n);
        assert!(l <= n / 3.0, "seed {seed}: last five {l} vs {n}");
        let noise = 3.0 * std_dev(&none[2..]);
        for w in target[2..].windows(2) {
            assert!(w[1] <= w[0] + noise, "seed {seed}: {}", um(&target));
        }
        // The quiet gains are what reaches the figure.
        assert!(l < 0.75 * k, "seed {seed}: {l} vs stiff {k}");
    }
    println!("ratios {ratios:?}");
    // Over the seeds, a tenth in hand.
    assert!(mean(&ratios) <= 0.9 / 3.0, "{ratios:?}");
}

/// No harm from the quiet gains: an 8 Hz sine (40 periods) and the 0.1 Hz triangle (6
/// periods, 60 s, before the quiet gains) with the default noise end no worse than
/// without learning, by more than the noise of the period RMS.
#[test]
fn a_fast_sine_and_a_slow_triangle_come_to_no_harm_with_noise() {
    let fast = Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 8.0,
        cycles: None,
    };
    let slow = Reference::Triangle {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 0.1,
        cycles: None,
    };
    for (name, r, periods) in [("sine 8 Hz", fast, 40), ("triangle 0.1 Hz", slow, 6)] {
        let none = run(None, r, periods, 1, 8e-6, None).rms;
        let learned = run(Some(ActsOn::Target), r, periods, 1, 8e-6, None);
        let stiff = run_with(Some(ActsOn::Target), r, periods, 1, 8e-6, None, Some(1.0));
        let s = learned.controller.learning();
        println!("{name}, 8 um noise (um)");
        println!("none    {}", um(&none));
        println!("stiff   {}", um(&stiff.rms));
        println!("quiet   {}", um(&learned.rms));
        println!("{s:?}");
        let noise = 3.0 * std_dev(&none[2..]);
        let (l, n) = (learned.rms[periods - 1], none[periods - 1]);
        assert!(l <= n + noise, "{name}: {l} vs {n} (noise {noise})");
        let k = stiff.rms[periods - 1];
        assert!(l <= k + noise, "{name}: {l} vs stiff {k} (noise {noise})");
    }
}

/// Triangles: at 1 Hz the corners leave an error to learn; at 0.1 Hz — the longest
/// period of the default table, 10 s — the PI alone is already at 0.3 µm and
/// learning must not make it worse.
#[test]
fn triangles_are_learned() {
    let tri = |frequency| Reference::Triangle {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency,
        cycles: None,
    };
    let none = run(None, tri(1.0), 20, 1, 0.0, None).rms;
    let target = run(Some(ActsOn::Target), tri(1.0), 20, 1, 0.0, None).rms;
    println!("triangle 1 Hz, noise-free (um)");
    println!("none    {}", um(&none));
    println!("target  {}", um(&target));
    assert!(target[19] < 0.5 * none[19], "{}", um(&target));
    let none = run(None, tri(0.1), 6, 1, 0.0, None).rms;
    let slow = run(Some(ActsOn::Target), tri(0.1), 6, 1, 0.0, None);
    println!("triangle 0.1 Hz, noise-free (um)");
    println!("none    {}", um(&none));
    println!("target  {}", um(&slow.rms));
    let s = slow.controller.learning();
    assert_eq!((s.state, s.periods), (LearnState::Learning, 6), "{s:?}");
    assert!(slow.rms[5] < 1.5 * none[5], "{}", um(&slow.rms));
}

/// The 0.1 Hz triangle — the longest default period, 10 s — with the default 8 µm noise
/// learns too, on seeds 1–3: the Q window scaled with the period (docs/control.md
/// §8.2) keeps the learner stable, the quiet gains (§8.6) take the error down. The mean
/// of periods 16–20 against the true position is well below the run without learning
/// (measured 0.34 on each seed; asserted ≤ 0.45), and no period grows from the one
/// before by more than three standard deviations of the difference of two periods'
/// RMS without learning (3·√2·σ: at a 10 s period the RMS of one period is so steady
/// that the run without learning itself grows by more than 3σ once).
#[test]
fn a_slow_triangle_with_noise_learns() {
    let slow = Reference::Triangle {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 0.1,
        cycles: None,
    };
    for seed in 1..=3 {
        let none = run(None, slow, 20, seed, 8e-6, None).rms;
        let learned = run(Some(ActsOn::Target), slow, 20, seed, 8e-6, None);
        let s = learned.controller.learning();
        let l = learned.rms;
        println!("seed {seed}, triangle 0.1 Hz, 8 um noise, truth RMS per period (um)");
        println!("none    {}", um(&none));
        println!("learned {}", um(&l));
        println!("{s:?}");
        assert_eq!(s.state, LearnState::Learning, "seed {seed}: {s:?}");
        assert!(s.feedback_scale < 1.0, "seed {seed}: {s:?}");
        let (a, b) = (mean(&l[15..]), mean(&none[15..]));
        println!("seed {seed}: periods 16-20 {:.3} of no learning", a / b);
        assert!(a <= 0.45 * b, "seed {seed}: {a} vs {b}");
        let noise = 3.0 * 2f64.sqrt() * std_dev(&none[2..]);
        for w in l[1..].windows(2) {
            assert!(w[1] <= w[0] + noise, "seed {seed}: {}", um(&l));
        }
    }
}

/// A periodic reference after another one (docs/control.md §8.4): its first pass
/// carries the transient of the change (12 µm here, against 5 µm after a step),
/// learning on or off. That transient does not repeat, so it must not be learned: with
/// learning switched on after the first sine has ended, and with learning on through
/// both, the second pass of the second sine is no worse than without learning, by more
/// than the noise. (Learning the first pass made it 7.2 µm against 2.2.)
#[test]
fn a_second_periodic_reference_does_not_learn_its_start_transient() {
    let twelve = Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 1.0,
        cycles: Some(12.0),
    };
    // 0: learning off throughout; 1: on after the first sine ended; 2: on throughout.
    let second = |case: u32| {
        let mut cfg = Config::default();
        cfg.control.mode = Mode::TwoDof;
        cfg.validate().unwrap();
        let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
        let mut c = Controller::new(&cfg);
        let mut go = |c: &mut Controller, n: usize| {
            let mut sq = Vec::with_capacity(n);
            for _ in 0..n {
                let truth = rig.true_position();
                let o = c.step(rig.read().unwrap());
                sq.push((o.reference - truth).powi(2));
                rig.apply(o.current);
            }
            sq
        };
        assert!(c.apply(Command::Reference(Reference::Step { value: 200e-6 })));
        go(&mut c, 4000);
        if case == 2 {
            assert!(c.apply(Command::Learn(LearnCommand::On)));
        }
        assert!(c.apply(Command::Reference(twelve)));
        go(&mut c, 26_000);
        if case == 1 {
            assert!(c.apply(Command::Learn(LearnCommand::On)));
        }
        assert!(c.apply(Command::Reference(twelve)));
        let sq = go(&mut c, 24_000);
        sq.chunks(2000)
            .map(|p| (p.iter().sum::<f64>() / p.len() as f64).sqrt())
            .collect::<Vec<_>>()
    };
    let plain = second(0);
    println!("off     {}", um(&plain));
    let noise = 3.0 * std_dev(&plain[2..]);
    for case in [1, 2] {
        let learned = second(case);
        println!("case {case}  {}", um(&learned));
        assert!(
            learned[1] <= plain[1] + noise,
            "case {case}: second pass {} vs {} without learning",
            learned[1],
            plain[1]
        );
        // And it learns: the last passes are well below.
        assert!(
            mean(&learned[8..]) < 0.6 * mean(&plain[8..]),
            "{}",
            um(&learned)
        );
    }
}

/// A lead half a period off: the monitor switches learning off, says why, and the
/// correction is gone.
#[test]
fn a_wrong_lead_trips_the_monitor_and_the_correction_fades() {
    let r = run(Some(ActsOn::Target), sine(), 20, 1, 8e-6, Some(0.5));
    let s = r.controller.learning();
    println!("lead 0.5 s: {} — {s:?}", um(&r.rms));
    assert_eq!(s.state, LearnState::Off);
    match s.reason {
        Some(LearnReason::Diverged { from, to, periods }) => {
            assert!(to > from && periods >= 3);
            assert!(s.reason.unwrap().to_string().contains("error grew from"));
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(r.controller.last().u_learn, 0.0);
}

#[test]
fn commands_switch_learning_and_a_new_reference_resets_it() {
    let mut cfg = Config::default();
    cfg.control.mode = Mode::TwoDof;
    cfg.daq.mock.noise_m = 0.0;
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
    let mut c = Controller::new(&cfg);
    assert_eq!(c.learning().state, LearnState::Off);
    assert_eq!(c.learning().reason, Some(LearnReason::Disabled));
    let mut go = |c: &mut Controller, n: usize| {
        for _ in 0..n {
            let o = c.step(rig.read().unwrap());
            rig.apply(o.current);
        }
    };
    assert!(c.apply(Command::Reference(sine())));
    go(&mut c, 4000);
    assert_eq!(c.last().u_learn, 0.0);
    assert!(c.apply(Command::Learn(LearnCommand::On)));
    assert_eq!(c.learning().state, LearnState::Learning);
    go(&mut c, 6000);
    assert_eq!(c.learning().periods, 3);
    assert!(c.last().u_learn != 0.0);
    // A step is not periodic: waiting, the correction fades out.
    assert!(c.apply(Command::Reference(Reference::Step { value: 2e-4 })));
    go(&mut c, 2000);
    assert_eq!(c.learning().state, LearnState::Waiting);
    assert_eq!(c.learning().reason, Some(LearnReason::NotPeriodic));
    assert!(c.last().u_learn.abs() < 1e-12);
    // Pi has no feedforward to take a target correction.
    assert!(c.apply(Command::Reference(sine())));
    assert!(c.apply(Command::Mode(Mode::Pi)));
    assert_eq!(c.learning().reason, Some(LearnReason::NoFeedforward));
    assert!(c.apply(Command::Mode(Mode::TwoDof)));
    assert_eq!(c.learning().state, LearnState::Learning);
    assert_eq!(c.learning().periods, 0);
    go(&mut c, 3000);
    // The safe state holds the table; a mode off is what the loop applies.
    assert!(c.apply(Command::Stop));
    go(&mut c, 10);
    assert_eq!(c.learning().state, LearnState::Holding);
    assert_eq!(c.learning().reason, Some(LearnReason::SafeState));
    assert_eq!(c.last().current, 0.0);
    assert!(c.apply(Command::Learn(LearnCommand::Off)));
    assert_eq!(c.learning().state, LearnState::Off);
    assert_eq!(c.learning().reason, Some(LearnReason::Command));
    // A reset does not switch learning on; on, it clears the table.
    assert!(c.apply(Command::Mode(Mode::TwoDof)));
    assert!(c.apply(Command::Reference(sine())));
    assert!(c.apply(Command::Learn(LearnCommand::Reset)));
    assert_eq!(c.learning().state, LearnState::Off);
    assert!(c.apply(Command::Learn(LearnCommand::On)));
    go(&mut c, 4000);
    assert_eq!(c.learning().periods, 2);
    assert!(c.apply(Command::Learn(LearnCommand::Reset)));
    assert_eq!(c.learning().state, LearnState::Learning);
    assert_eq!(c.learning().periods, 0);
}
