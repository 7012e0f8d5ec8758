//! Replay and re-simulation of simulated runs: replay
//! metrics equal the simulator's for the same run; resim is bit-identical, across
//! modes, mode switches, gain changes, stops and DAQ faults.

use msmd::analysis::metrics::SegmentMetrics;
use msmd::analysis::{replay, resim};
use msmd::config::Config;
use msmd::control::reference_text::parse_reference;
use msmd::control::{flags, Command, Mode};
use msmd::daq::mock::MockDaq;
use msmd::rt::{CycleTiming, LoopHarness, PortSizes};
use msmd::sample::{LoopEvent, SafeReason, Sample};
use msmd::sim::{self, Plan, Sink, SinkError};

#[derive(Default)]
struct Collect {
    samples: Vec<Sample>,
    events: Vec<LoopEvent>,
}

impl Sink for Collect {
    fn sample(&mut self, s: &Sample) -> Result<(), SinkError> {
        self.samples.push(*s);
        Ok(())
    }
    fn event(&mut self, e: &LoopEvent, _: u64) -> Result<(), SinkError> {
        self.events.push(*e);
        Ok(())
    }
}

fn plan(mode: Mode, refs: &[&str]) -> Plan {
    Plan {
        mode,
        segments: refs.iter().map(|r| parse_reference(r).unwrap()).collect(),
    }
}

fn simulate(cfg: &Config, p: &Plan, settle_s: f64) -> (sim::Outcome, Collect) {
    let mut c = Collect::default();
    let out = sim::run(cfg, p, settle_s, &mut c).unwrap();
    (out, c)
}

/// Metrics compared as JSON: exact floats, NaN (empty statistics) equal to NaN.
fn json(m: &[SegmentMetrics]) -> String {
    serde_json::to_string(m).unwrap()
}

/// The first sample that differs (log times aside: they follow the wall clock at
/// the start of a run).
fn first_difference(a: &[Sample], b: &[Sample]) -> Option<usize> {
    if a.len() != b.len() {
        return Some(a.len().min(b.len()));
    }
    a.iter().zip(b).position(|(x, y)| {
        Sample {
            log_time_ns: 0,
            ..*x
        } != Sample {
            log_time_ns: 0,
            ..*y
        }
    })
}

const STEP_SINE: [&str; 3] = [
    "step:value=200um,for=1.5s",
    "sine:offset=200um,amplitude=150um,frequency=1Hz,for=2s",
    "triangle:offset=150um,amplitude=100um,frequency=2Hz,for=1s",
];

const CURRENT_REFS: [&str; 2] = [
    "step:value=2A,for=0.5s",
    "triangle:offset=2.5A,amplitude=2A,frequency=1Hz,for=1s",
];

#[test]
fn replay_metrics_equal_the_simulators() {
    let current: &[&str] = &CURRENT_REFS;
    for (mode, refs) in [
        (Mode::Current, current),
        (Mode::Pi, &STEP_SINE),
        (Mode::Ff, &STEP_SINE),
        (Mode::TwoDof, &STEP_SINE),
    ] {
        let cfg = Config::default();
        let (out, log) = simulate(&cfg, &plan(mode, refs), 0.5);
        let rep = replay::summarize(
            log.samples
                .iter()
                .copied()
                .map(Ok::<_, msmd::log::LogError>),
            &log.events,
            &cfg,
            0.5,
        )
        .unwrap();
        assert_eq!(rep.segments.len(), refs.len(), "{mode}");
        assert_eq!(json(&rep.segments), json(&out.metrics), "{mode}");
        let t = &rep.totals;
        assert_eq!(t.samples, out.samples);
        assert_eq!(t.seq_gaps, 0);
        assert_eq!(t.duration_s, out.samples as f64 / cfg.loop_.rate_hz);
        let sat = log
            .samples
            .iter()
            .filter(|s| s.flags & flags::SATURATED != 0)
            .count();
        assert_eq!(t.saturated_s, sat as f64 / cfg.loop_.rate_hz);
        // No DAQ faults: the loop never entered its fault safe state.
        assert_eq!(t.safe_state_s, 0.0);
        assert_eq!((t.daq_fault_cycles, t.safe_state_faults), (0, 0));
    }
}

#[test]
fn resim_is_bit_identical_in_every_mode() {
    for mode in [Mode::Current, Mode::Pi, Mode::Ff, Mode::TwoDof] {
        let mut cfg = Config::default();
        cfg.control.filter_reference = mode != Mode::Pi;
        let refs: &[&str] = if mode == Mode::Current {
            &CURRENT_REFS
        } else {
            &STEP_SINE
        };
        let (out, log) = simulate(&cfg, &plan(mode, refs), 0.0);
        let r = resim::resimulate(log.samples.iter().copied().map(Ok), &log.events, &cfg).unwrap();
        assert!(r.is_exact(), "{mode}: {}", r.text());
        assert_eq!(r.cycles, out.samples);
    }
}

#[test]
fn resim_is_bit_identical_with_the_feedforward_lead_and_needs_it() {
    let mut cfg = Config::default();
    cfg.control.ff_lead_s = 0.004;
    for mode in [Mode::Ff, Mode::TwoDof] {
        let (out, log) = simulate(&cfg, &plan(mode, &STEP_SINE), 0.0);
        let r = resim::resimulate(log.samples.iter().copied().map(Ok), &log.events, &cfg).unwrap();
        assert!(r.is_exact(), "{mode}: {}", r.text());
        assert_eq!(r.cycles, out.samples);
        let without = Config::default();
        let r =
            resim::resimulate(log.samples.iter().copied().map(Ok), &log.events, &without).unwrap();
        assert!(!r.is_exact(), "{mode}: the lead changed nothing");
    }
}

/// A run on the daemon's own loop and the mock rig, commands pushed at chosen
/// cycles as the socket would (independent of `resim::rerun`).
fn drive(cfg: &Config, timeline: &[(u64, Command)], cycles: u64) -> Collect {
    let LoopHarness { control, ports } =
        LoopHarness::new(cfg, Box::new(MockDaq::new(cfg)), PortSizes::OFFLINE);
    let mut lp = control.with_virtual_time(0);
    let mut log = Collect::default();
    let (mut cmd_tx, mut sample_rx, mut event_rx) = (ports.commands, ports.samples, ports.events);
    let mut drain = |log: &mut Collect| {
        while let Ok(e) = event_rx.pop() {
            log.events.push(e);
        }
        while let Ok(s) = sample_rx.pop() {
            log.samples.push(s);
        }
    };
    lp.begin();
    for seq in 0..cycles - 1 {
        for (_, c) in timeline.iter().filter(|(at, _)| *at == seq) {
            cmd_tx.push(*c).unwrap();
        }
        lp.cycle(CycleTiming::default(), 0);
        drain(&mut log);
    }
    lp.shutdown();
    drain(&mut log);
    log
}

/// Mode switches, gain changes and a stop mid-run.
#[test]
fn resim_is_bit_identical_across_mode_switches_gains_and_stops() {
    let cfg = Config::default();
    let r = |s: &str| Command::Reference(parse_reference(s).unwrap().reference);
    let timeline = vec![
        (0, Command::Mode(Mode::Current)),
        (0, r("step:value=2.5A")),
        (1000, Command::Mode(Mode::TwoDof)),
        (1000, r("sine:offset=200um,amplitude=120um,frequency=1Hz")),
        (3000, Command::Mode(Mode::Pi)),
        (
            3500,
            Command::Gains {
                kp: 2.0e4,
                ki: 2.0e5,
            },
        ),
        (4000, Command::Mode(Mode::Ff)),
        (4000, r("ramp:value=300um,rate=1mm/s")),
        (5000, Command::Mode(Mode::TwoDof)),
        (6000, Command::Stop),
        (6500, Command::Mode(Mode::Pi)),
        (6500, r("step:value=100um")),
    ];
    let log = drive(&cfg, &timeline, 8000);
    assert_eq!(log.samples.len(), 8000);
    assert!(!log
        .events
        .iter()
        .any(|e| matches!(e, LoopEvent::Dropped { .. })));
    let modes: Vec<Mode> = [500, 2000, 3200, 4500, 5500, 6200, 7000]
        .iter()
        .map(|&k| log.samples[k].mode)
        .collect();
    let want = [
        Mode::Current,
        Mode::TwoDof,
        Mode::Pi,
        Mode::Ff,
        Mode::TwoDof,
        Mode::Off,
        Mode::Pi,
    ];
    assert_eq!(modes, want);
    assert!(log.events.iter().any(|e| matches!(
        e,
        LoopEvent::SafeState {
            seq: 6000,
            reason: SafeReason::Stop
        }
    )));
    let r = resim::resimulate(log.samples.iter().copied().map(Ok), &log.events, &cfg).unwrap();
    assert!(r.is_exact(), "{}", r.text());
    assert_eq!(r.cycles, 8000);
    // The gains command took part: without it the currents differ from then on.
    let no_gains: Vec<LoopEvent> = log
        .events
        .iter()
        .copied()
        .filter(|e| {
            !matches!(
                e,
                LoopEvent::Applied {
                    command: Command::Gains { .. },
                    ..
                }
            )
        })
        .collect();
    let r = resim::resimulate(log.samples.iter().copied().map(Ok), &no_gains, &cfg).unwrap();
    assert_eq!(r.first_mismatch.map(|m| m.seq), Some(3500), "{}", r.text());
}

#[test]
fn resim_is_bit_identical_with_daq_faults_and_the_safe_state() {
    for rate in [0.01, 0.9] {
        let mut cfg = Config::default();
        cfg.daq.mock.dropout_rate = rate;
        cfg.daq.mock.seed = 7;
        let (_, log) = simulate(&cfg, &plan(Mode::TwoDof, &STEP_SINE), 0.0);
        let faults = log
            .samples
            .iter()
            .filter(|s| s.flags & flags::DAQ_FAULT != 0)
            .count();
        assert!(faults > 0, "dropout {rate}: no faults drawn");
        if rate > 0.1 {
            // 90 % dropouts: some run of 20 faults sends the loop to its safe state.
            assert!(log.events.iter().any(|e| matches!(
                e,
                LoopEvent::SafeState {
                    reason: SafeReason::DaqFaults(_),
                    ..
                }
            )));
        }
        let r = resim::resimulate(log.samples.iter().copied().map(Ok), &log.events, &cfg).unwrap();
        assert!(r.is_exact(), "dropout {rate}: {}", r.text());
        let rep = replay::summarize(
            log.samples
                .iter()
                .copied()
                .map(Ok::<_, msmd::log::LogError>),
            &log.events,
            &cfg,
            0.0,
        )
        .unwrap();
        let t = &rep.totals;
        assert_eq!(t.daq_fault_cycles, faults as u64);
        let episodes = log
            .events
            .iter()
            .filter(|e| matches!(e, LoopEvent::DaqFault { .. }))
            .count();
        assert_eq!(t.daq_fault_events, episodes as u64);
        let safe = log
            .samples
            .iter()
            .filter(|s| s.flags & flags::SAFE_STATE != 0)
            .count();
        assert_eq!(t.safe_state_s, safe as f64 / cfg.loop_.rate_hz);
        assert_eq!(t.safe_state_faults > 0, rate > 0.1);
        if rate > 0.1 {
            // Off after the safe state: the later references no longer fit the mode.
            assert!(t.commands_dropped > 0);
        }
        // The loop enters the safe state itself, from the logged faults: without
        // the fault events (each flagged cycle then reads as a failed write) the
        // safe state is missed and the currents differ; without the logged
        // safe-state events nothing changes.
        let no_faults: Vec<LoopEvent> = log
            .events
            .iter()
            .copied()
            .filter(|e| {
                !matches!(
                    e,
                    LoopEvent::DaqFault { .. } | LoopEvent::DaqRecovered { .. }
                )
            })
            .collect();
        let r = resim::resimulate(log.samples.iter().copied().map(Ok), &no_faults, &cfg).unwrap();
        assert_eq!(r.mismatches > 0, rate > 0.1, "dropout {rate}: {}", r.text());
        let no_safe: Vec<LoopEvent> = log
            .events
            .iter()
            .copied()
            .filter(|e| {
                !matches!(
                    e,
                    LoopEvent::SafeState {
                        reason: SafeReason::DaqFaults(_),
                        ..
                    }
                )
            })
            .collect();
        let r = resim::resimulate(log.samples.iter().copied().map(Ok), &no_safe, &cfg).unwrap();
        assert!(r.is_exact(), "dropout {rate}: {}", r.text());
    }
}

#[test]
fn resim_with_another_config_fails_and_says_where() {
    let cfg = Config::default();
    let (_, log) = simulate(&cfg, &plan(Mode::TwoDof, &STEP_SINE), 0.0);
    let mut other = cfg.clone();
    other.control.kp *= 1.5;
    let r = resim::resimulate(log.samples.iter().copied().map(Ok), &log.events, &other).unwrap();
    assert!(!r.is_exact());
    let first = r.first_mismatch.unwrap();
    assert_eq!(first.logged, log.samples[first.seq as usize].current);
    assert_ne!(first.logged.to_bits(), first.resimulated.to_bits());
}

#[test]
fn a_gap_in_the_log_is_reported_not_hidden() {
    let cfg = Config::default();
    let (_, log) = simulate(&cfg, &plan(Mode::TwoDof, &STEP_SINE), 0.0);
    let cut = log
        .samples
        .iter()
        .copied()
        .filter(|s| !(2000..2010).contains(&s.seq));
    let r = resim::resimulate(cut.map(Ok), &log.events, &cfg).unwrap();
    assert_eq!(r.gap_cycles, 10);
    assert!(!r.is_exact());
    let rep = replay::summarize(
        log.samples
            .iter()
            .copied()
            .filter(|s| !(2000..2010).contains(&s.seq))
            .map(Ok::<_, msmd::log::LogError>),
        &log.events,
        &cfg,
        0.0,
    )
    .unwrap();
    assert_eq!((rep.totals.seq_gaps, rep.totals.missing_samples), (1, 10));
}

/// `--config OTHER` with the logged config itself reproduces the logged run
/// exactly (the mock rig is deterministic); with other gains the metrics move.
#[test]
fn rerun_reproduces_the_run_and_compares_other_settings() {
    let cfg = Config::default();
    let (out, log) = simulate(&cfg, &plan(Mode::TwoDof, &STEP_SINE), 0.5);
    let n = log.samples.len() as u64;
    let mut again = Collect::default();
    let same = resim::rerun(&log.events, cfg.loop_.rate_hz, n, &cfg, 0.5, &mut again).unwrap();
    assert_eq!(json(&same.metrics), json(&out.metrics));
    assert_eq!(first_difference(&again.samples, &log.samples), None);
    let mut slow = cfg.clone();
    slow.control.kp /= 4.0;
    slow.control.ki /= 4.0;
    let other = resim::rerun(
        &log.events,
        cfg.loop_.rate_hz,
        n,
        &slow,
        0.5,
        &mut sim::NullSink,
    )
    .unwrap();
    assert_eq!(other.samples, n);
    assert_eq!(other.metrics.len(), out.metrics.len());
    assert_ne!(json(&other.metrics), json(&out.metrics));
    // Logged gains commands are left out: the other settings' gains hold.
    let mut ordered: Vec<LoopEvent> = log
        .events
        .iter()
        .copied()
        .chain([LoopEvent::Applied {
            seq: 100,
            command: Command::Gains { kp: 1.0, ki: 1.0 },
        }])
        .collect();
    ordered.sort_by_key(msmd::log::schema::event_seq);
    let g = resim::rerun(
        &ordered,
        cfg.loop_.rate_hz,
        n,
        &slow,
        0.5,
        &mut sim::NullSink,
    )
    .unwrap();
    assert_eq!(g.gains_skipped, 1);
    assert_eq!(json(&g.metrics), json(&other.metrics));
    let table = replay::comparison_table(&[("logged", &out.metrics), ("other", &other.metrics)]);
    assert_eq!(table.lines().count(), 2 + 2 * out.metrics.len());
    // At another rate the timeline is rescaled: same duration, same segments.
    let mut fast = cfg.clone();
    fast.loop_.rate_hz = 4000.0;
    let f = resim::rerun(
        &log.events,
        cfg.loop_.rate_hz,
        n,
        &fast,
        0.5,
        &mut sim::NullSink,
    )
    .unwrap();
    assert_eq!(f.samples, 2 * n);
    for (a, b) in f.metrics.iter().zip(&out.metrics) {
        assert!((a.duration_s - b.duration_s).abs() < 1e-3, "{a:?} {b:?}");
    }
}
