//! The control path must not allocate: a counting global allocator around
//! `ControlLoop::cycle` — commands, DAQ read/write, `Controller::step`, the sample
//! and event queues (also when full), the published statistics, and the learning
//! feedforward (learning, holding on faults, the monitor, reset and off).

use msmd::config::Config;
use msmd::control::{Command, LearnCommand, Mode, Reference};
use msmd::daq::mock::MockDaq;
use msmd::rt::{CycleTiming, LoopHarness, PortSizes};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(|a| a.get()) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        if ARMED.with(|a| a.get()) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.realloc(ptr, layout, new) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn counted<T>(f: impl FnOnce() -> T) -> (T, u64) {
    COUNT.with(|c| c.set(0));
    ARMED.with(|a| a.set(true));
    let r = f();
    ARMED.with(|a| a.set(false));
    (r, COUNT.with(|c| c.get()))
}

#[test]
fn the_control_cycle_never_allocates() {
    let mut cfg = Config::default();
    cfg.daq.mock.dropout_rate = 0.2; // fault paths and safe-state events too
    cfg.learn.enabled = true;
    for model_ops in [3usize, 1000] {
        let mut cfg = cfg.clone();
        if model_ops > 3 {
            let n = model_ops;
            cfg.model.alpha = (0..n).map(|i| 1.0 + 3.0 * i as f64 / n as f64).collect();
            cfg.model.beta = cfg.model.alpha.iter().map(|a| a - 0.8).collect();
            cfg.model.gamma = vec![5.0 / (n as f64 * 1.44); n];
            cfg.model.m = vec![0.72; n];
        }
        // Tiny sample and event queues that nobody drains: the full-queue paths run
        // as well.
        let sizes = PortSizes {
            commands: 64,
            samples: 8,
            events: 8,
        };
        let LoopHarness {
            control: mut lp,
            ports,
        } = LoopHarness::new(&cfg, Box::new(MockDaq::new(&cfg)), sizes);
        let (mut tx, shared, models) = (ports.commands, ports.shared, ports.model);
        // Hysteresis models swapped in between cycles (docs/protocol.md `model`): built
        // and sent off the counted path, taken by the loop on it; one of another size.
        let start = msmd::model::HysteresisModel::from_config(&cfg.model);
        let mut other = start.clone();
        other.dc_gain *= 0.9;
        for g in &mut other.gamma {
            *g *= 1.1;
        }
        let small = msmd::model::HysteresisModel::from_config(&Default::default());
        let swaps = [(1, &other), (5, &small), (8, &start), (12, &other)];
        lp.begin();
        let commands = [
            Command::Mode(Mode::TwoDof),
            Command::Reference(Reference::Sine {
                offset: 2e-4,
                amplitude: 1e-4,
                frequency: 1.0,
                cycles: Some(2.0),
            }),
            // 10 Hz: a period is 200 cycles, so the learned table is read back, the
            // period RMS taken and the monitor run within the 300 cycles.
            Command::Reference(Reference::Sine {
                offset: 2e-4,
                amplitude: 5e-5,
                frequency: 10.0,
                cycles: None,
            }),
            Command::Learn(LearnCommand::Reset),
            Command::Gains { kp: 1e4, ki: 2e5 },
            Command::Learn(LearnCommand::Off),
            Command::Learn(LearnCommand::On),
            Command::Mode(Mode::Ff),
            Command::Reference(Reference::Step { value: 1e-4 }),
            Command::Mode(Mode::Current),
            Command::Reference(Reference::Ramp {
                value: 3.0,
                rate: 10.0,
            }),
            Command::Stop,
            Command::Reference(Reference::Hold), // dropped: mode off
            Command::Mode(Mode::Pi),
        ];
        let mut allocations = 0;
        for (k, c) in commands.iter().enumerate() {
            if let Some((_, m)) = swaps.iter().find(|(at, _)| *at == k) {
                models
                    .send(&cfg, m, msmd::model::ModelSource::Socket)
                    .unwrap();
            }
            let ((), n) = counted(|| {
                let _ = tx.push(*c);
                for j in 0..300u64 {
                    let timing = CycleTiming {
                        wake_latency_ns: 1000 + j,
                        cycle_ns: 0,
                        overrun: j % 97 == 0,
                    };
                    lp.cycle(timing, k as u64);
                }
            });
            allocations += n;
        }
        let ((), n) = counted(|| lp.shutdown());
        allocations += n;
        assert_eq!(
            models.in_force.get().0,
            swaps.len() as u64,
            "every model was swapped in"
        );
        assert!(
            shared
                .samples_lost
                .load(std::sync::atomic::Ordering::Relaxed)
                > 0
        );
        assert_eq!(
            allocations, 0,
            "N = {model_ops}: the control path allocated"
        );
    }
}

#[test]
fn the_counter_sees_allocations() {
    let (v, n) = counted(|| vec![1u8; 10]);
    assert_eq!(v.len(), 10);
    assert!(n >= 1);
}
