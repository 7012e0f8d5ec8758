//! The control path must not allocate: a counting global allocator around
//! `ControlLoop::cycle` — commands, DAQ read/write, `Controller::step`, the sample
//! and event queues (also when full), the published statistics, and the learning
//! feedforward (learning, holding on faults, the monitor, reset and off), and picking up
//! adapted weight sets between cycles (which must not free either).

use msmd::config::Config;
use msmd::control::trajectory::{
    PlayTable, Trajectory, TrajectoryBounds, TrajectoryPoints, TrajectoryUnit,
};
use msmd::control::{Command, LearnCommand, Limits, Mode, Reference};
use msmd::daq::mock::MockDaq;
use msmd::rt::{CycleTiming, LoopHarness, PortSizes};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(|a| a.get()) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if ARMED.with(|a| a.get()) {
            FREES.with(|c| c.set(c.get() + 1));
        }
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
    FREES.with(|c| c.set(0));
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

/// A played trajectory (docs/control.md §7): its tables swapped in at the cycle its
/// command takes effect, the replaced ones handed back, a command without its table
/// dropped — and the loop neither allocates nor frees.
#[test]
fn playing_trajectories_never_allocates_or_frees() {
    let mut cfg = Config::default();
    cfg.learn.enabled = true;
    let LoopHarness {
        control: mut lp,
        mut ports,
    } = LoopHarness::new(&cfg, Box::new(MockDaq::new(&cfg)), PortSizes::OFFLINE);
    let limits = Limits::from_config(&cfg);
    let table = |id: u64, unit: TrajectoryUnit, pts: Vec<(f64, f64)>| {
        let n = pts.len();
        let p = TrajectoryPoints {
            unit,
            points: pts,
            lines: (1..=n).collect(),
        };
        let b = TrajectoryBounds::for_rig(unit, &limits, cfg.control.slew_a_per_s, 10.0);
        let trajectory = Trajectory::new(&p, &b, true).unwrap();
        (PlayTable { id, trajectory }, p.points[n - 1].0)
    };
    let position = |id| {
        table(
            id,
            TrajectoryUnit::Position,
            vec![(0.0, 1e-4), (0.05, 1.5e-4), (0.1, 1e-4)],
        )
    };
    let play = |id: u64, duration: f64| {
        Command::Reference(Reference::Trajectory {
            table: id as f64,
            duration,
            repeat: 3.0,
        })
    };
    // Built and boxed outside the counted section, as the socket server does.
    let (t1, d1) = position(1);
    let (t2, d2) = position(2);
    let (t3, d3) = table(
        3,
        TrajectoryUnit::Current,
        vec![(0.0, 1.0), (0.05, 1.5), (0.1, 1.0)],
    );
    let mut steps: Vec<(Option<Box<Option<PlayTable>>>, Command)> = vec![
        (None, Command::Mode(Mode::TwoDof)),
        (Some(Box::new(Some(t1))), play(1, d1)),
        (Some(Box::new(Some(t2))), play(2, d2)),
        (None, play(9, d2)), // no such table: dropped, table 2 plays on
        (Some(Box::new(Some(t3))), play(3, d3)), // a current table in 2dof: dropped
        (None, Command::Mode(Mode::Current)),
        (None, play(3, d3)),
        (None, Command::Stop),
    ];
    lp.begin();
    let mut tables = Vec::new();
    for (t, _) in steps.iter_mut() {
        tables.push(t.take());
    }
    let (mut played, mut allocations, mut frees) = (Vec::new(), 0u64, 0u64);
    for (k, t) in tables.iter_mut().enumerate() {
        // The sender's side (it frees what the loop handed back), not counted.
        if let Some(b) = t.take() {
            assert!(ports.trajectories.send(b).is_ok(), "ring full");
        }
        let _ = ports.commands.push(steps[k].1);
        let (is_playing, n) = counted(|| {
            for j in 0..300u64 {
                lp.cycle(CycleTiming::default(), j);
                let _ = ports.samples.pop();
                while ports.events.pop().is_ok() {}
            }
            matches!(lp.controller.reference(), Reference::Trajectory { .. })
        });
        allocations += n;
        frees += FREES.with(|c| c.get());
        played.push(is_playing);
    }
    let ((), n) = counted(|| lp.shutdown());
    allocations += n;
    frees += FREES.with(|c| c.get());
    // Tables 1 and 2; 2 still in force after the refused 9 and the misfit current
    // table; the mode change ends it; then 3; stop.
    assert_eq!(
        played,
        [false, true, true, true, true, false, true, false],
        "whether a trajectory was in force after each step"
    );
    assert_eq!(allocations, 0, "the control path allocated");
    assert_eq!(frees, 0, "the control path freed");
    // The replaced tables came back to the sender, to be freed there (the empty
    // slot, tables 1 and 2; the sends above reclaimed some of them already).
    ports.trajectories.reclaim();
    assert_eq!(ports.trajectories.pending(), 0);
    assert_eq!(lp.controller.trajectory().map(|t| t.id), Some(3));
}

#[test]
fn the_divergence_monitor_switching_off_and_its_event_never_allocate() {
    // Half a period of wrong lead at 1 Hz (docs/control.md §8.5): the monitor
    // switches learning off, the loop publishes the status and queues `learning_off`.
    let mut cfg = Config::default();
    cfg.learn.enabled = true;
    cfg.learn.lead_s = Some(0.5);
    let sizes = PortSizes {
        commands: 8,
        samples: 8,
        events: 64,
    };
    let LoopHarness {
        control: mut lp,
        ports,
    } = LoopHarness::new(&cfg, Box::new(MockDaq::new(&cfg)), sizes);
    let (mut tx, mut events, shared) = (ports.commands, ports.events, ports.shared);
    lp.begin();
    let _ = tx.push(Command::Mode(Mode::TwoDof));
    let _ = tx.push(Command::Reference(Reference::Sine {
        offset: 2e-4,
        amplitude: 1.5e-4,
        frequency: 1.0,
        cycles: None,
    }));
    let ((), allocations) = counted(|| {
        for _ in 0..40 * 2000u64 {
            lp.cycle(CycleTiming::default(), 0);
            if shared.learn.load().state == msmd::control::LearnState::Off {
                break;
            }
        }
    });
    assert_eq!(allocations, 0, "the monitor's path allocated");
    let l = shared.learn.load();
    assert_eq!(l.state, msmd::control::LearnState::Off, "{l:?}");
    let mut off = 0;
    while let Ok(e) = events.pop() {
        off += usize::from(matches!(e, msmd::sample::LoopEvent::LearningOff { .. }));
    }
    assert_eq!(off, 1, "one learning_off event");
}

/// Allocations and frees on this thread during `f`.
fn counted_both<T>(f: impl FnOnce() -> T) -> (T, u64, u64) {
    FREES.with(|c| c.set(0));
    let (r, n) = counted(f);
    (r, n, FREES.with(|c| c.get()))
}

#[test]
fn picking_up_weight_sets_never_allocates_or_frees() {
    use std::sync::atomic::{AtomicBool, Ordering::*};
    use std::sync::Arc;
    let mut cfg = Config::default();
    cfg.daq.mock.dropout_rate = 0.05;
    let LoopHarness {
        control: mut lp,
        ports,
    } = LoopHarness::new(&cfg, Box::new(MockDaq::new(&cfg)), PortSizes::OFFLINE);
    let mut tx = ports.commands;
    let mut weights = ports.weights;
    let taken = weights.shared.clone();
    let n = cfg.model.gamma.len();
    // Another thread sends sets as fast as the loop takes them (its allocations and
    // frees are its own): scaled commissioned sets, and every fifth one a set of the
    // wrong length, which the loop must refuse without touching the model.
    let stop = Arc::new(AtomicBool::new(false));
    let sender_stop = stop.clone();
    let gamma = cfg.model.gamma.clone();
    let sender = std::thread::spawn(move || {
        let mut k = 0u32;
        let mut last_good = gamma.clone();
        while !sender_stop.load(Relaxed) {
            if weights.settled() {
                let set: Vec<f64> = if k % 5 == 4 {
                    vec![1.0; n + 1]
                } else {
                    let s = 0.5 + (k % 7) as f64 / 4.0;
                    let g: Vec<f64> = gamma.iter().map(|g| g * s).collect();
                    last_good = g.clone();
                    g
                };
                weights.send(&set).unwrap();
                k += 1;
            }
            std::thread::sleep(std::time::Duration::from_micros(200));
        }
        // The last set the loop may have taken: wait for it.
        while !weights.settled() {
            std::thread::sleep(std::time::Duration::from_micros(200));
        }
        last_good
    });
    lp.begin();
    tx.push(Command::Mode(Mode::TwoDof)).unwrap();
    tx.push(Command::Reference(Reference::Sine {
        offset: 2e-4,
        amplitude: 1e-4,
        frequency: 2.0,
        cycles: None,
    }))
    .unwrap();
    let mut currents = Vec::with_capacity(20_000);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let ((), allocations, frees) = counted_both(|| {
        // Until enough sets have been taken (the sender thread may be slow to run).
        while taken.taken.load(Acquire) < 40 && std::time::Instant::now() < deadline {
            for _ in 0..100 {
                let s = lp.cycle(CycleTiming::default(), 0);
                if currents.len() < currents.capacity() {
                    currents.push(s.current);
                }
            }
            std::thread::yield_now();
        }
    });
    stop.store(true, Relaxed);
    // The sender waits for the loop to take its last set: cycle until it has.
    while !sender.is_finished() {
        lp.cycle(CycleTiming::default(), 0);
        std::thread::sleep(std::time::Duration::from_micros(100));
    }
    let last_good = sender.join().unwrap();
    assert_eq!(allocations, 0, "picking up weight sets allocated");
    assert_eq!(
        frees, 0,
        "picking up weight sets freed on the control thread"
    );
    let (t, refused) = (taken.taken.load(Acquire), taken.refused.load(Acquire));
    assert!(t >= 40, "only {t} sets taken");
    assert!(refused >= 1 && refused < t, "{refused} of {t} refused");
    let mut in_force = vec![0.0; n];
    lp.controller
        .feedforward()
        .model()
        .weights_into(&mut in_force);
    assert_eq!(
        in_force, last_good,
        "the last valid set is the one in force"
    );
    let max = cfg.control.current_max as f32;
    assert!(
        currents
            .iter()
            .all(|c| c.is_finite() && (0.0..=max).contains(c)),
        "the command left its limits"
    );
}

#[test]
fn the_counter_sees_allocations() {
    let (v, n) = counted(|| vec![1u8; 10]);
    assert_eq!(v.len(), 10);
    assert!(n >= 1);
    let ((), _, frees) = counted_both(|| drop(Box::new(1u64)));
    assert!(frees >= 1);
}
