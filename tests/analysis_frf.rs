//! FRF identification on synthetic data: a sine sequence through the known
//! G (and through a known KP before it) returns ωn, ζ, gain and delay within 3 %.

use msmd::analysis::frf::{detect_segments, estimate, fit, identify};
use msmd::config::ModelConfig;
use msmd::model::{KpHysteresis, PlantModel};
use msmd::rng::Rng;
use std::f64::consts::PI;

const RATE: f64 = 2000.0;
const FREQS: [f64; 12] = [
    1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 80.0, 100.0, 150.0, 200.0, 250.0, 300.0,
];

/// The seed's sine sequence: each frequency for at least 10 periods and 0.6 s,
/// starting at phase 0 (docs/protocol.md).
fn sine_sequence(offset: f64, amplitude: f64) -> (Vec<f64>, Vec<usize>) {
    let mut u = Vec::new();
    let mut starts = Vec::new();
    for &f in &FREQS {
        let cycles = (10.0f64).max((0.6 * f).ceil());
        let n = (cycles / f * RATE).round() as usize;
        starts.push(u.len());
        u.extend((0..n).map(|k| offset + amplitude * (2.0 * PI * f * k as f64 / RATE).sin()));
    }
    (u, starts)
}

fn run(plant: &PlantModel, input: &[f64], noise: f64, seed: u64) -> Vec<f64> {
    let mut p = plant.discretize(1.0 / RATE);
    let mut rng = Rng::new(seed);
    input
        .iter()
        .map(|&u| {
            let x = p.output() + noise * rng.gaussian();
            p.advance(u);
            x
        })
        .collect()
}

fn check(fit: &msmd::analysis::frf::FrfFit, plant: &PlantModel, tol: f64) {
    let g = plant.g;
    for (name, got, want) in [
        ("ωn", fit.natural_frequency, g.natural_frequency()),
        ("ζ", fit.damping, g.damping()),
        ("gain", fit.dc_gain, g.dc_gain()),
        ("delay", fit.delay_s, plant.delay_s),
    ] {
        let rel = (got / want - 1.0).abs();
        assert!(
            rel < tol,
            "{name} = {got}, truth {want} ({:.2} %)",
            rel * 100.0
        );
    }
}

#[test]
fn segments_are_found_at_their_frequencies() {
    let (u, starts) = sine_sequence(2.5, 1.0);
    let segs = detect_segments(&u, RATE).unwrap();
    assert_eq!(segs.len(), FREQS.len(), "{segs:?}");
    for (s, (&f, &start)) in segs.iter().zip(FREQS.iter().zip(&starts)) {
        assert!((s.freq_hz / f - 1.0).abs() < 1e-3, "{s:?} vs {f}");
        assert!(
            s.start.abs_diff(start) as f64 <= RATE / f + 1.0,
            "{s:?} vs {start}"
        );
    }
}

#[test]
fn linear_plant_noise_free() {
    let plant = PlantModel::from_config(&ModelConfig::default());
    let (u, _) = sine_sequence(2.5, 1.0);
    let x = run(&plant, &u, 0.0, 1);
    let (pts, fit) = identify(&u, &x, RATE, 0.05, 0.01).unwrap();
    println!("{fit}");
    assert_eq!(pts.len(), FREQS.len());
    check(&fit, &plant, 0.03);
    assert!(fit.max_error_pct < 3.0);
}

#[test]
fn through_a_known_kp_with_sensor_noise() {
    // The measured input is the current; G sees H(current). With the KP known (the
    // seed's table), H(current) is the FRF's input and G comes out.
    let cfg = ModelConfig {
        plant_a1: 900.0,
        plant_a0: 4.0e5,
        plant_b0: 40.0,
        delay_s: 0.0015,
        ..ModelConfig::default()
    };
    let plant = PlantModel::from_config(&cfg);
    let (u, _) = sine_sequence(2.6, 1.2);
    let mut h = KpHysteresis::from_config(&cfg);
    let eq: Vec<f64> = u.iter().map(|&v| h.update(v)).collect();
    let x = run(&plant, &eq, 8e-6, 5);
    let segs = detect_segments(&u, RATE).unwrap();
    let pts = estimate(&eq, &x, RATE, &segs, 0.05).unwrap();
    let fit = fit(&pts, 0.01).unwrap();
    println!("{fit}");
    check(&fit, &plant, 0.03);
}

#[test]
fn mismatched_input_is_refused() {
    let e = identify(&[0.0; 10], &[0.0; 9], RATE, 0.0, 0.01).unwrap_err();
    assert!(e.to_string().contains("outputs"), "{e}");
    let mut x = vec![0.0; 100];
    x[3] = f64::INFINITY;
    let e = identify(&[0.0; 100], &x, RATE, 0.0, 0.01).unwrap_err();
    assert!(
        e.to_string().contains("output") && e.to_string().contains("3"),
        "{e}"
    );
}

#[test]
fn the_mock_rig_through_the_configured_model() {
    // The rig (docs/control.md §5) has its own KP and +6 % gain; G's input is estimated with the
    // controller's KP. Dynamics (ωn, ζ, delay) come out; the gain carries the mismatch.
    use msmd::config::MockConfig;
    use msmd::model::MockRig;
    let cfg = ModelConfig::default();
    let mut rig = MockRig::new(&cfg, &MockConfig::default(), RATE);
    let (u, _) = sine_sequence(2.6, 1.2);
    let x: Vec<f64> = u
        .iter()
        .map(|&i| {
            let y = rig.read().unwrap();
            rig.apply(i);
            y
        })
        .collect();
    let mut h = KpHysteresis::from_config(&cfg);
    let eq: Vec<f64> = u.iter().map(|&v| h.update(v)).collect();
    let segs = detect_segments(&u, RATE).unwrap();
    let pts = estimate(&eq, &x, RATE, &segs, 0.05).unwrap();
    let f = fit(&pts, 0.01).unwrap();
    println!("{f}");
    let plant = PlantModel::from_config(&cfg);
    assert!((f.natural_frequency / plant.g.natural_frequency() - 1.0).abs() < 0.05);
    assert!((f.delay_s / plant.delay_s - 1.0).abs() < 0.05);
}
