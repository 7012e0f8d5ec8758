//! What online adaptation costs (docs/control.md §9, "Cost"): on the control thread, the
//! weight pick-up between two cycles with nothing pending and with a set to swap in; on
//! the estimator's thread, one sample pushed and one update on a full window (`[adapt]`
//! defaults), for the seed's 3 operators and for a 13-point grid of 91 operators (about
//! the 95 nonzero operators of the model `msmctl commission` chose on the default mock
//! rig). `scripts/adapt-bench` runs this and prints the medians with the estimator's share
//! of one core at 2 kHz.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use msmd::analysis::adapt::{AdaptOptions, Adaptation};
use msmd::config::{Config, ModelConfig};
use msmd::control::{Controller, Mode};
use msmd::model::{KpHysteresis, MockRig};
use msmd::rt::adapt::{weights_port, WeightsIn, WeightsOut};
use std::time::{Duration, Instant};

/// The seed's model, or a Preisach grid of `points` thresholds on 0 .. 5 A (α ≥ β), with
/// weights of the seed's total.
fn model(points: usize) -> ModelConfig {
    let mut m = ModelConfig::default();
    if points == 0 {
        return m;
    }
    let step = 5.0 / points as f64;
    let (mut alpha, mut beta) = (Vec::new(), Vec::new());
    for i in 0..points {
        for j in 0..=i {
            alpha.push((i as f64 + 0.5) * step);
            beta.push((j as f64 + 0.5) * step);
        }
    }
    let n = alpha.len();
    let total: f64 = m.gamma.iter().sum();
    m.alpha = alpha;
    m.beta = beta;
    m.gamma = vec![total / n as f64; n];
    m.m = vec![step / 2.0; n];
    m
}

fn controller(m: &ModelConfig) -> Controller {
    let mut cfg = Config {
        model: m.clone(),
        ..Default::default()
    };
    cfg.control.mode = Mode::TwoDof;
    Controller::new(&cfg)
}

/// The control thread's pick-up (`rt::adapt::WeightsIn::pick_up` applying
/// `Controller::set_checked_model_weights`, as `ControlLoop::cycle` does), timed over `PORTS`
/// ports at once so the clock's own cost is spread over many pick-ups.
fn pick_up(c: &mut Criterion) {
    const PORTS: usize = 256;
    let mut g = c.benchmark_group("adapt_pick_up");
    for points in [0usize, 13] {
        let m = model(points);
        let n = m.gamma.len();
        let mut ctl = controller(&m);
        let mut ports: Vec<(WeightsIn, WeightsOut)> =
            (0..PORTS).map(|_| weights_port(&m.gamma)).collect();
        let other: Vec<f64> = m.gamma.iter().map(|g| g * 1.01).collect();
        g.bench_function(BenchmarkId::new("nothing_pending", n), |b| {
            b.iter_custom(|iters| timed(iters, PORTS, &mut ports, &mut ctl, None))
        });
        g.bench_function(BenchmarkId::new("swap", n), |b| {
            b.iter_custom(|iters| timed(iters, PORTS, &mut ports, &mut ctl, Some(&other)))
        });
    }
    g.finish();
}

/// `iters` pick-ups in batches of `ports.len()`, each port sent `send` first (untimed).
fn timed(
    iters: u64,
    batch: usize,
    ports: &mut [(WeightsIn, WeightsOut)],
    ctl: &mut Controller,
    send: Option<&[f64]>,
) -> Duration {
    let mut total = Duration::ZERO;
    let mut left = iters;
    let mut seq = 0u64;
    while left > 0 {
        let k = left.min(batch as u64) as usize;
        if let Some(gamma) = send {
            for (_, out) in ports[..k].iter_mut() {
                out.send(gamma).expect("the last set was taken");
            }
        }
        let t = Instant::now();
        for (inp, _) in ports[..k].iter_mut() {
            seq += 1;
            black_box(inp.pick_up(seq, |g| ctl.set_checked_model_weights(g)));
        }
        total += t.elapsed();
        left -= k as u64;
    }
    total
}

/// An estimator with a full window of a closed-loop-like run on the default rig: a
/// 1 Hz sine of current 2.5 ± 1.5 A, the rig's readings (`[adapt]` defaults at 2 kHz).
fn filled(m: &ModelConfig) -> (Adaptation, Vec<(f64, f64)>) {
    let cfg = Config::default();
    let opts = msmd::rt::adapt::options(&cfg.adapt, 2000.0);
    let mut a = Adaptation::new(&KpHysteresis::from_config(m), m, 2000.0, opts).unwrap();
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, 2000.0);
    let rows = opts.window_rows * opts.decimation + opts.settle_samples;
    let mut pairs = Vec::with_capacity(rows);
    for k in 0..rows {
        let u = 2.5 + 1.5 * (2.0 * std::f64::consts::PI * k as f64 / 2000.0).sin();
        let x = rig.read().unwrap();
        rig.apply(u);
        a.push(u, x);
        pairs.push((u, x));
    }
    (a, pairs)
}

fn estimator(c: &mut Criterion) {
    let mut g = c.benchmark_group("adapt_estimator");
    g.sample_size(20);
    for points in [0usize, 13] {
        let m = model(points);
        let n = m.gamma.len();
        let (mut a, pairs) = filled(&m);
        let mut k = 0;
        g.bench_function(BenchmarkId::new("push", n), |b| {
            b.iter(|| {
                k = (k + 1) % pairs.len();
                let (u, x) = pairs[k];
                a.push(black_box(u), black_box(x))
            })
        });
        let (a, _) = filled(&m);
        let opts: AdaptOptions = *a.options();
        g.bench_function(BenchmarkId::new("update", n), |b| {
            b.iter_batched(
                || {
                    let mut e = a.clone();
                    // As after `update_s` of new rows.
                    for &(u, x) in pairs.iter().take(opts.min_new_rows * opts.decimation) {
                        e.push(u, x);
                    }
                    e
                },
                |mut e| black_box(e.update()),
                criterion::BatchSize::LargeInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, pick_up, estimator);
criterion_main!(benches);
