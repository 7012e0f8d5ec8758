//! Per-cycle costs: one `Controller::step` (filter + PI + feedforward) with the
//! seed's N = 3 model and with N = 1000 operators, without and with the learning
//! feedforward (docs/control.md §8), one live model swap (docs/control.md §3, the
//! bumpless take-over) at N = 3, 100 and 1024 operators with the longest input history
//! the memory keeps, and one sample pushed onto the control thread's queue.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use msmd::config::Config;
use msmd::control::{Command, Controller, Mode, Reference};
use msmd::model::{HysteresisModel, MockRig, ModelSource};
use msmd::rt::ModelSwap;
use msmd::sample::Sample;

fn config_with_operators(n: usize) -> Config {
    let mut cfg = Config::default();
    if n != 3 {
        cfg.model.alpha = (0..n).map(|i| 1.0 + 3.0 * i as f64 / n as f64).collect();
        cfg.model.beta = cfg.model.alpha.iter().map(|a| a - 0.8).collect();
        cfg.model.gamma = vec![5.0 / (n as f64 * 1.44); n];
        cfg.model.m = vec![0.72; n];
    }
    cfg.control.mode = Mode::TwoDof;
    cfg
}

fn controller_cycle(c: &mut Criterion) {
    let mut g = c.benchmark_group("controller_cycle");
    for (n, learn) in [(3usize, false), (1000, false), (3, true), (1000, true)] {
        let mut cfg = config_with_operators(n);
        cfg.learn.enabled = learn;
        // Measurements of a real closed-loop run, replayed so the feedforward moves
        // through flanks and play-slots as it does on the rig.
        let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
        let mut ctl = Controller::new(&cfg);
        let sine = Reference::Sine {
            offset: 2e-4,
            amplitude: 1.5e-4,
            frequency: 1.0,
            cycles: None,
        };
        ctl.apply(Command::Reference(sine));
        let xs: Vec<f64> = (0..4000)
            .map(|_| {
                let x = rig.read().unwrap();
                rig.apply(ctl.step(x).current);
                x
            })
            .collect();
        let mut k = 0;
        let name = if learn { "2dof_learn" } else { "2dof" };
        g.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
            b.iter(|| {
                k = (k + 1) % xs.len();
                black_box(ctl.step(black_box(xs[k])))
            })
        });
    }
    g.finish();
}

/// What a new periodic reference costs on the control thread with learning on: the
/// learner's restart, whose lead fit (docs/control.md §8.3) runs inside `apply`.
fn learn_restart(c: &mut Criterion) {
    let mut cfg = config_with_operators(3);
    cfg.learn.enabled = true;
    let mut ctl = Controller::new(&cfg);
    let sine = Reference::Sine {
        offset: 2e-4,
        amplitude: 1.5e-4,
        frequency: 1.0,
        cycles: None,
    };
    c.bench_function("learn_restart", |b| {
        b.iter(|| black_box(ctl.apply(black_box(Command::Reference(sine)))))
    });
}

fn queue_push(c: &mut Criterion) {
    let (mut tx, mut rx) = rtrb::RingBuffer::<Sample>::new(65536);
    let s = Sample {
        seq: 1,
        t: 0.5,
        position: 1e-4,
        ..Default::default()
    };
    c.bench_function("sample_queue_push", |b| {
        b.iter_custom(|iters| {
            let mut total = std::time::Duration::ZERO;
            let mut left = iters;
            while left > 0 {
                let batch = left.min(60_000);
                let t = std::time::Instant::now();
                for _ in 0..batch {
                    let _ = tx.push(black_box(s));
                }
                total += t.elapsed();
                while rx.pop().is_ok() {}
                left -= batch;
            }
            total
        })
    });
}

/// A model swap between two cycles: the new feedforward takes over from the old one,
/// replaying the old input history's turning points (docs/control.md §3). The old one is
/// driven through a decaying oscillation so that its history is as long as it gets.
fn model_swap(c: &mut Criterion) {
    let mut g = c.benchmark_group("model_swap");
    for n in [3usize, 100, 1024] {
        let cfg = config_with_operators(n);
        let model = HysteresisModel::from_config(&cfg.model);
        let mut old = ModelSwap::build(&cfg, &model, 0, ModelSource::Config).ff;
        let mut target = 2e-4;
        for k in 0..400 {
            let swing = 1.8e-4 * 0.99f64.powi(k);
            target = 2e-4 + if k % 2 == 0 { swing } else { -swing };
            for _ in 0..100 {
                old.step(target);
            }
        }
        let mut new = ModelSwap::build(&cfg, &model, 1, ModelSource::Socket).ff;
        g.bench_with_input(BenchmarkId::new("take_over", n), &n, |b, _| {
            b.iter(|| new.take_over(black_box(&old), black_box(target)))
        });
    }
    g.finish();
}

criterion_group!(
    benches,
    controller_cycle,
    learn_restart,
    model_swap,
    queue_push
);
criterion_main!(benches);
