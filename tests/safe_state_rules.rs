//! The loop's two safe-state rules, on a scripted DAQ through the real
//! `rt::ControlLoop::cycle`: `safe_after_faults` failed cycles in a row, and a
//! [`DaqFault::FrameLoss`] at once; a mode command during a run of faults is undone
//! by the next faulted cycle.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use msmd::config::Config;
use msmd::control::{flags, Command, Mode, Reference};
use msmd::daq::{Clocking, Daq, DaqCounters, DaqError, DaqFault};
use msmd::rt::{ControlLoop, CycleTiming, LoopHarness, LoopPorts, PortSizes};
use msmd::sample::{LoopEvent, SafeReason, Sample};

/// Reads from a script (then a fixed position); records every current written.
struct ScriptedDaq {
    script: VecDeque<Result<f64, DaqFault>>,
    written: Arc<Mutex<Vec<f64>>>,
}

impl Daq for ScriptedDaq {
    fn name(&self) -> &'static str {
        "mock"
    }
    fn clocking(&self) -> Clocking {
        Clocking::Host
    }
    fn safe_after_faults(&self) -> u32 {
        3
    }
    fn start(&mut self) -> Result<(), DaqError> {
        Ok(())
    }
    fn read(&mut self) -> Result<f64, DaqFault> {
        self.script.pop_front().unwrap_or(Ok(2e-4))
    }
    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        self.written.lock().unwrap().push(current);
        Ok(())
    }
    fn safe(&mut self) {}
    fn stop(&mut self) {}
    fn counters(&self) -> DaqCounters {
        DaqCounters::default()
    }
}

struct Rig {
    lp: ControlLoop,
    ports: LoopPorts,
    written: Arc<Mutex<Vec<f64>>>,
}

impl Rig {
    /// A loop in mode `current` at 1 A whose DAQ reads `script`, cycle by cycle.
    fn new(script: Vec<Result<f64, DaqFault>>) -> Rig {
        let cfg = Config::default();
        let written = Arc::new(Mutex::new(Vec::new()));
        let daq = ScriptedDaq {
            script: script.into(),
            written: written.clone(),
        };
        let sizes = PortSizes {
            commands: 16,
            samples: 1024,
            events: 1024,
        };
        let LoopHarness { control, mut ports } = LoopHarness::new(&cfg, Box::new(daq), sizes);
        let mut lp = control.with_virtual_time(0);
        lp.begin();
        ports.commands.push(Command::Mode(Mode::Current)).unwrap();
        ports
            .commands
            .push(Command::Reference(Reference::Step { value: 1.0 }))
            .unwrap();
        Rig { lp, ports, written }
    }

    fn run(&mut self, cycles: usize) -> Vec<Sample> {
        (0..cycles)
            .map(|_| {
                self.lp.cycle(CycleTiming::default(), 0);
                self.ports.samples.pop().unwrap()
            })
            .collect()
    }

    fn safe_reasons(&mut self) -> Vec<(u64, SafeReason)> {
        let mut out = Vec::new();
        while let Ok(e) = self.ports.events.pop() {
            if let LoopEvent::SafeState { seq, reason } = e {
                out.push((seq, reason));
            }
        }
        out
    }
}

fn in_safe_state(s: &Sample) -> bool {
    s.flags & flags::SAFE_STATE != 0 && s.current == 0.0 && s.mode == Mode::Off
}

#[test]
fn three_failed_cycles_in_a_row_end_in_the_safe_state_two_do_not() {
    let mut script = vec![Ok(2e-4); 10];
    script.extend([Err(DaqFault::Timeout); 2]);
    script.extend(vec![Ok(2e-4); 10]);
    script.extend([Err(DaqFault::Timeout); 3]);
    let mut rig = Rig::new(script);
    let s = rig.run(40);
    // The default slew limit (0.5 A per cycle) takes two cycles to 1 A.
    assert_eq!(s[0].current, 0.5);
    assert!(s[1..24].iter().all(|s| s.current == 1.0), "{:?}", &s[..24]);
    assert!(s[24].flags & flags::DAQ_FAULT != 0);
    assert!(in_safe_state(&s[24]), "{:?}", s[24]);
    assert!(s[24..].iter().all(in_safe_state));
    assert_eq!(
        rig.safe_reasons(),
        vec![(s[24].seq, SafeReason::DaqFaults(3))]
    );
}

#[test]
fn a_frame_loss_is_a_safe_state_at_once_and_the_sample_is_answered_with_0_a() {
    let mut script = vec![Ok(2e-4); 10];
    script.push(Err(DaqFault::FrameLoss));
    let mut rig = Rig::new(script);
    let s = rig.run(20);
    assert_eq!(s[9].current, 1.0);
    assert!(in_safe_state(&s[10]), "{:?}", s[10]);
    assert!(s[10..].iter().all(in_safe_state));
    assert_eq!(rig.written.lock().unwrap()[10], 0.0);
    assert_eq!(rig.safe_reasons(), vec![(s[10].seq, SafeReason::FrameLoss)]);
}

#[test]
fn a_mode_command_during_a_run_of_faults_is_undone_by_the_next_faulted_cycle() {
    let mut script = vec![Ok(2e-4); 5];
    script.extend([Err(DaqFault::Timeout); 20]);
    let mut rig = Rig::new(script);
    let s = rig.run(12);
    assert!(in_safe_state(&s[7]) && in_safe_state(&s[11]));
    rig.ports
        .commands
        .push(Command::Mode(Mode::Current))
        .unwrap();
    rig.ports
        .commands
        .push(Command::Reference(Reference::Step { value: 1.0 }))
        .unwrap();
    let s = rig.run(20);
    // The command takes effect, but the same cycle fails again: safe at once, 0 A.
    assert!(in_safe_state(&s[0]), "{:?}", s[0]);
    assert!(s.iter().all(|s| s.current == 0.0));
    let reasons = rig.safe_reasons();
    assert_eq!(reasons.len(), 2, "{reasons:?}");
    // Faults began at cycle 5: cycles 5–11 before the command, then its own.
    assert_eq!(reasons[1].1, SafeReason::DaqFaults(12 - 5 + 1));
}

#[test]
fn a_reading_that_is_not_finite_is_a_daq_fault_and_never_reaches_the_controller() {
    let mut script = vec![Ok(2e-4); 10];
    script.extend([Ok(f64::NAN), Ok(f64::INFINITY)]);
    script.extend(vec![Ok(2e-4); 10]);
    script.extend([Ok(f64::NAN), Ok(f64::NEG_INFINITY), Ok(f64::NAN)]);
    let mut rig = Rig::new(script);
    let s = rig.run(40);
    // Ridden through on the last good reading, flagged, never stored as the position.
    assert!(s[10].flags & flags::DAQ_FAULT != 0 && s[11].flags & flags::DAQ_FAULT != 0);
    assert!(s
        .iter()
        .all(|s| s.position.is_finite() && s.current.is_finite()));
    assert!(s[1..24].iter().all(|s| s.current == 1.0), "{:?}", &s[..24]);
    // Three in a row: the safe state, like any other fault.
    assert!(in_safe_state(&s[24]), "{:?}", s[24]);
    assert_eq!(
        rig.safe_reasons(),
        vec![(s[24].seq, SafeReason::DaqFaults(3))]
    );
    let published = rig.ports.shared.daq.load();
    assert_eq!(published.non_finite, 5);
    assert_eq!(published.faults, 5);
}
