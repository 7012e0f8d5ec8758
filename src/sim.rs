//! The offline closed loop: the daemon's own [`ControlLoop::cycle`] with the mock
//! backend on virtual time, as fast as the CPU allows. Commands enter through the
//! same queue and take effect at the same cycle boundaries as in the daemon, so a
//! simulated log and a daemon log are the same kind of file.

use crate::analysis::adapt::{Adaptation, Outcome as AdaptOutcome};
use crate::analysis::metrics::{Metrics, SegmentMetrics};
use crate::config::Config;
use crate::control::reference_text::Segment;
use crate::control::{validate, AdaptCommand, Command, CommandError, Limits, Mode};
use crate::daq::mock::MockDaq;
use crate::log::schema::event_seq;
use crate::log::LogError;
use crate::model::{HysteresisModel, KpHysteresis, ModelRecord, ModelSource};
use crate::rt::{ControlLoop, CycleTiming, LoopHarness, LoopPorts, PortSizes};
use crate::sample::{LoopEvent, Sample};
use std::time::{Duration, Instant};

/// Default length of a segment without `for=` whose reference has no end of its own
/// (or ends at once, like a step), s.
pub const DEFAULT_SEGMENT_S: f64 = 2.0;

/// What a [`Sink`] may fail with: any error of the sink's own (the MCAP writer's
/// [`LogError`], a comparison's, …).
pub type SinkError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why a simulated run stopped or was refused.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("no --reference given")]
    NoReference,
    #[error("reference {index} ({reference}): {error}")]
    Reference {
        /// 1-based, as the command line counts them.
        index: usize,
        reference: String,
        error: CommandError,
    },
    #[error("more than {capacity} commands queued for one cycle")]
    CommandQueueFull { capacity: usize },
    #[error(transparent)]
    Sink(SinkError),
    #[error("[adapt]: {0}")]
    Adapt(String),
    #[error("model: {0}")]
    Model(String),
}

/// Where a run's samples and events go (the MCAP writer, or nothing).
pub trait Sink {
    fn sample(&mut self, s: &Sample) -> Result<(), SinkError>;
    fn event(&mut self, e: &LoopEvent, log_time_ns: u64) -> Result<(), SinkError>;
    /// The model in force from `record.seq` on (docs/mcap.md `/msm/model`); written by a
    /// run that changes it (adaptation, [`run_adapted`]). Ignored by default.
    fn model(&mut self, _record: &ModelRecord, _log_time_ns: u64) -> Result<(), SinkError> {
        Ok(())
    }
}

/// Discards everything (metrics only).
pub struct NullSink;

impl Sink for NullSink {
    fn sample(&mut self, _: &Sample) -> Result<(), SinkError> {
        Ok(())
    }
    fn event(&mut self, _: &LoopEvent, _: u64) -> Result<(), SinkError> {
        Ok(())
    }
}

/// The daemon's MCAP format, written as fast as the simulation runs.
pub struct McapSink {
    log: crate::log::writer::McapLog,
}

impl McapSink {
    /// Create `path` (never overwriting) with `cfg` in the metadata.
    pub fn create(path: &std::path::Path, cfg: &Config) -> Result<Self, LogError> {
        let log = crate::log::writer::McapLog::create(path, &crate::log::LogMeta::for_config(cfg))?;
        Ok(Self { log })
    }

    pub fn finish(self) -> Result<(), LogError> {
        self.log.finish()?;
        Ok(())
    }
}

impl Sink for McapSink {
    fn sample(&mut self, s: &Sample) -> Result<(), SinkError> {
        Ok(self.log.write_sample(s)?)
    }
    fn event(&mut self, e: &LoopEvent, log_time_ns: u64) -> Result<(), SinkError> {
        Ok(self.log.write_event(e, log_time_ns)?)
    }
    fn model(&mut self, record: &ModelRecord, log_time_ns: u64) -> Result<(), SinkError> {
        Ok(self.log.write_model(record, log_time_ns)?)
    }
}

/// The daemon's [`ControlLoop`] with the mock backend on virtual time, and its
/// ports ([`LoopHarness`]): what `simulate`, `demo` and `replay --config` drive.
/// Each [`Self::cycle`] streams what the cycle produced into metrics and a sink.
pub struct VirtualLoop {
    lp: ControlLoop,
    ports: LoopPorts,
    epoch_ns: u64,
    period_ns: f64,
    /// Samples produced so far.
    pub produced: u64,
    /// Commands the loop dropped (they no longer fitted the mode).
    pub dropped: u64,
    /// The estimator beside the loop, when adapting ([`Self::adapting`]).
    adapt: Option<SimAdaptation>,
}

impl VirtualLoop {
    pub fn new(cfg: &Config) -> Self {
        let epoch_ns = crate::rt::clock::wall_ns();
        let LoopHarness { control, ports } =
            LoopHarness::new(cfg, Box::new(MockDaq::new(cfg)), PortSizes::OFFLINE);
        let mut lp = control.with_virtual_time(epoch_ns);
        lp.begin();
        Self {
            lp,
            ports,
            epoch_ns,
            period_ns: 1e9 / cfg.loop_.rate_hz,
            produced: 0,
            dropped: 0,
            adapt: None,
        }
    }

    /// Run the online estimator `est` beside the loop, as the daemon's adaptation
    /// thread does (docs/control.md §9, "In the daemon" and "Faster than real time"): it
    /// takes every sample, tries an update every `update_every` samples while `enabled`
    /// and the sample's mode uses the feedforward, registers an accepted set in the model
    /// book (source `adapt`) and hands it to the loop through the same weights port, so
    /// the loop puts it in force at the next cycle boundary. Deterministic.
    pub fn adapting(mut self, est: Adaptation, update_every: u64, enabled: bool) -> Self {
        self.adapt = Some(SimAdaptation {
            est,
            update_every: update_every.max(1),
            since_update: 0,
            enabled,
            updates: Vec::new(),
        });
        self
    }

    /// The estimator beside the loop, if any.
    pub fn adaptation(&self) -> Option<&SimAdaptation> {
        self.adapt.as_ref()
    }

    /// `msmctl adapt on | off | reset` (docs/control.md §9) to the estimator beside the
    /// loop; no effect without one. A reset puts the commissioned weights in force at
    /// the next cycle, as a set of source `adapt` in the model book, as the daemon does.
    pub fn adapt_command(&mut self, c: AdaptCommand) {
        let Some(a) = self.adapt.as_mut() else {
            return;
        };
        match c {
            AdaptCommand::On => a.enabled = true,
            AdaptCommand::Off => a.enabled = false,
            AdaptCommand::Reset => {
                a.est.reset_weights();
                a.since_update = 0;
                let gamma = a.est.weights().to_vec();
                a.send(&gamma, &mut self.ports);
            }
        }
    }

    /// The model the run starts with, as the daemon's recorder writes it first to
    /// `/msm/model`.
    pub fn start_model(&self) -> ModelRecord {
        self.ports.model.book.start()
    }

    /// Queue a command; it takes effect at the next cycle, as in the daemon.
    pub fn command(&mut self, c: Command) -> Result<(), SimError> {
        self.ports
            .commands
            .push(c)
            .map_err(|_| SimError::CommandQueueFull {
                capacity: PortSizes::OFFLINE.commands,
            })
    }

    /// Hand the loop a trajectory table; the `Reference::Trajectory` command naming it
    /// follows with [`Self::command`] (docs/control.md §7).
    pub fn trajectory(
        &mut self,
        table: crate::control::trajectory::PlayTable,
    ) -> Result<(), SimError> {
        self.ports
            .trajectories
            .send(Box::new(Some(table)))
            .map_err(|_| SimError::CommandQueueFull {
                capacity: PortSizes::OFFLINE.commands,
            })
    }

    /// One cycle, its events and sample streamed to `metrics` and `sink`.
    pub fn cycle(&mut self, metrics: &mut Metrics, sink: &mut dyn Sink) -> Result<(), SimError> {
        self.lp.cycle(CycleTiming::default(), 0);
        self.drain(metrics, sink)
    }

    /// The last cycle (mode off, 0 A), as at the daemon's shutdown.
    pub fn finish(self, metrics: &mut Metrics, sink: &mut dyn Sink) -> Result<u64, SimError> {
        Ok(self.finish_adapting(metrics, sink)?.0)
    }

    /// [`Self::finish`], and the estimator beside the loop, if any.
    pub fn finish_adapting(
        mut self,
        metrics: &mut Metrics,
        sink: &mut dyn Sink,
    ) -> Result<(u64, Option<SimAdaptation>), SimError> {
        self.lp.shutdown();
        self.drain(metrics, sink)?;
        Ok((self.produced, self.adapt.take()))
    }

    fn drain(&mut self, metrics: &mut Metrics, sink: &mut dyn Sink) -> Result<(), SimError> {
        while let Ok(e) = self.ports.events.pop() {
            match e {
                LoopEvent::Applied {
                    command: Command::Reference(r),
                    ..
                } => metrics.segment(r),
                LoopEvent::Dropped { .. } => self.dropped += 1,
                _ => {}
            }
            let at = self.epoch_ns + (event_seq(&e) as f64 * self.period_ns) as u64;
            sink.event(&e, at).map_err(SimError::Sink)?;
            if let LoopEvent::Model { seq, change, .. } = e {
                if let Some(r) = self.ports.model.book.ran(change, seq) {
                    sink.model(&r, at).map_err(SimError::Sink)?;
                }
                if let Some(a) = self.adapt.as_mut() {
                    if let Some(u) = a.updates.iter_mut().rev().find(|u| u.change == change) {
                        u.applied_seq = Some(seq);
                    }
                }
            }
        }
        while let Ok(s) = self.ports.samples.pop() {
            metrics.push(&s);
            sink.sample(&s).map_err(SimError::Sink)?;
            self.produced += 1;
            if let Some(a) = self.adapt.as_mut() {
                a.sample(&s, &mut self.ports);
            }
        }
        Ok(())
    }
}

/// One update the estimator beside a simulated run tried.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptUpdate {
    /// The cycle of the window's newest sample.
    pub seq: u64,
    pub outcome: AdaptOutcome,
    /// The model book's swap number of an accepted set (0: none).
    pub change: u64,
    /// The cycle from which the accepted set was in force.
    pub applied_seq: Option<u64>,
}

/// The daemon's adaptation thread on the simulator's sample stream
/// ([`VirtualLoop::adapting`]).
pub struct SimAdaptation {
    est: Adaptation,
    update_every: u64,
    since_update: u64,
    enabled: bool,
    /// Every update tried, in order.
    pub updates: Vec<AdaptUpdate>,
}

impl SimAdaptation {
    pub fn estimator(&self) -> &Adaptation {
        &self.est
    }

    /// What the daemon's thread does with one sample (`src/rt/adapt.rs`): a DAQ-fault
    /// sample's position is not a reading.
    fn sample(&mut self, s: &Sample, ports: &mut LoopPorts) {
        let position = if s.flags & crate::control::flags::DAQ_FAULT != 0 {
            f64::NAN
        } else {
            s.position as f64
        };
        self.est.push(s.current as f64, position);
        self.since_update += 1;
        if self.since_update < self.update_every {
            return;
        }
        self.since_update = 0;
        if !(self.enabled && s.mode.uses_ff() && ports.weights.settled()) {
            return;
        }
        let outcome = self.est.update();
        let change = match outcome {
            AdaptOutcome::Accepted { .. } => {
                let gamma = self.est.weights().to_vec();
                self.send(&gamma, ports)
            }
            _ => 0,
        };
        self.updates.push(AdaptUpdate {
            seq: s.seq,
            outcome,
            change,
            applied_seq: None,
        });
    }

    /// Register `gamma` in the model book (source `adapt`, the operators of the model in
    /// force) and hand it to the loop; the swap number, 0 if it could not be sent.
    fn send(&mut self, gamma: &[f64], ports: &mut LoopPorts) -> u64 {
        let book = &ports.model.book;
        let mut m = book
            .get(ports.model.in_force.get().0)
            .unwrap_or_else(|| book.start())
            .model;
        m.gamma = gamma.to_vec();
        let change = book.register(m, ModelSource::Adapt);
        match ports.weights.send_as(gamma, change) {
            Ok(()) => change,
            Err(e) => {
                book.forget(change);
                tracing::error!("simulate: weight set not handed to the loop: {e}");
                0
            }
        }
    }
}

/// A run: the mode, then the reference segments one after the other.
#[derive(Debug, Clone)]
pub struct Plan {
    pub mode: Mode,
    pub segments: Vec<Segment>,
}

impl Plan {
    /// Cycles of each segment at `rate_hz`: `for=`, else the reference's own finite
    /// duration, else [`DEFAULT_SEGMENT_S`]. The reference's own duration is measured
    /// from where the previous segment left the reference (the loop starts at 0), as
    /// the controller runs it: a `ramp` to 0 A after a ramp to 5 A lasts 5 s at 1 A/s,
    /// not the 0 s of a ramp from 0. Such a segment gets one cycle past its duration,
    /// so its last sample shows the reference's end value (a ramp reaches its target).
    pub fn segment_cycles(&self, rate_hz: f64) -> Vec<u64> {
        let ts = 1.0 / rate_hz;
        let mut from = 0.0;
        self.segments
            .iter()
            .map(|s| {
                let cycles = match (s.duration, s.reference.duration(from)) {
                    (Some(d), _) => (d * rate_hz).round() as u64,
                    (None, Some(d)) if d > 0.0 => (d * rate_hz - 1e-9).ceil() as u64 + 1,
                    _ => (DEFAULT_SEGMENT_S * rate_hz).round() as u64,
                };
                // The generator's last value of this segment starts the next one.
                if cycles > 0 {
                    from = s.reference.value_at((cycles - 1) as f64 * ts, from);
                }
                cycles
            })
            .collect()
    }

    /// Every segment checked against the mode and the config's limits.
    pub fn validate(&self, cfg: &Config) -> Result<(), SimError> {
        if self.segments.is_empty() {
            return Err(SimError::NoReference);
        }
        let limits = Limits::from_config(cfg);
        for (i, s) in self.segments.iter().enumerate() {
            validate(&Command::Reference(s.reference), self.mode, &limits).map_err(|error| {
                SimError::Reference {
                    index: i + 1,
                    reference: s.reference.describe(),
                    error,
                }
            })?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct Outcome {
    pub metrics: Vec<SegmentMetrics>,
    pub samples: u64,
    pub elapsed: Duration,
    pub simulated_s: f64,
}

impl Outcome {
    /// Simulated time over wall time.
    pub fn speedup(&self) -> f64 {
        self.simulated_s / self.elapsed.as_secs_f64()
    }
}

/// Run `plan` on the mock rig of `cfg` (its `[daq.mock]` seed and faults),
/// streaming to `sink`; metrics after `settle_s` into each segment.
pub fn run(
    cfg: &Config,
    plan: &Plan,
    settle_s: f64,
    sink: &mut dyn Sink,
) -> Result<Outcome, SimError> {
    run_with(cfg, plan, settle_s, &[], sink)
}

/// [`run`], with `commands` (cycle, command) sent during the run as an operator would,
/// each taking effect at the start of its cycle (e.g. `learn on` part-way through, to
/// show the learning curve against the periods before it; docs/control.md §8). Only
/// commands that do not move the reference or the mode (`learn`, `gains`) belong here.
pub fn run_with(
    cfg: &Config,
    plan: &Plan,
    settle_s: f64,
    commands: &[(u64, Command)],
    sink: &mut dyn Sink,
) -> Result<Outcome, SimError> {
    let vl = VirtualLoop::new(cfg);
    Ok(drive(cfg, vl, plan, settle_s, commands, sink)?.0)
}

/// [`run_with`] with the online estimator of `cfg` (`[adapt]`, its `enabled` deciding
/// whether adapting starts on) beside the loop ([`VirtualLoop::adapting`]): the model
/// in force is written to the sink at the start and at every accepted set. Returns the
/// updates tried with the run's outcome.
pub fn run_adapted(
    cfg: &Config,
    plan: &Plan,
    settle_s: f64,
    commands: &[(u64, Command)],
    sink: &mut dyn Sink,
) -> Result<(Outcome, SimAdaptation), SimError> {
    let (o, a) = run_on_model(cfg, plan, settle_s, commands, None, true, sink)?;
    Ok((o, a.expect("the loop was built adapting")))
}

/// [`run_with`], the feedforward running on `model` if given — loaded before the first
/// cycle through the loop's model port, as `msmctl model load` does, so the mock rig
/// stays the one of `cfg`'s `[model]` (docs/control.md §5) — and with the online
/// estimator beside the loop if `adapt` ([`run_adapted`]; it adapts `model`, or
/// `cfg`'s). With either, the models in force are written to the sink (`/msm/model`).
pub fn run_on_model(
    cfg: &Config,
    plan: &Plan,
    settle_s: f64,
    commands: &[(u64, Command)],
    model: Option<&HysteresisModel>,
    adapt: bool,
    sink: &mut dyn Sink,
) -> Result<(Outcome, Option<SimAdaptation>), SimError> {
    let mut vl = VirtualLoop::new(cfg);
    if model.is_some() || adapt {
        sink.model(&vl.start_model(), vl.epoch_ns)
            .map_err(SimError::Sink)?;
    }
    let mut model_cfg = cfg.model.clone();
    if let Some(m) = model {
        m.validate().map_err(|e| SimError::Model(e.to_string()))?;
        vl.ports
            .model
            .send(cfg, m, ModelSource::File)
            .map_err(|e| SimError::Model(e.to_string()))?;
        m.apply_to(&mut model_cfg);
    }
    if adapt {
        let rate = cfg.loop_.rate_hz;
        let est = Adaptation::new(
            &KpHysteresis::from_config(&model_cfg),
            &model_cfg,
            rate,
            crate::rt::adapt::options(&cfg.adapt, rate),
        )
        .map_err(|e| SimError::Adapt(e.to_string()))?;
        let every = (cfg.adapt.update_s * rate).round().max(1.0) as u64;
        vl = vl.adapting(est, every, cfg.adapt.enabled);
    }
    drive(cfg, vl, plan, settle_s, commands, sink)
}

fn drive(
    cfg: &Config,
    mut vl: VirtualLoop,
    plan: &Plan,
    settle_s: f64,
    commands: &[(u64, Command)],
    sink: &mut dyn Sink,
) -> Result<(Outcome, Option<SimAdaptation>), SimError> {
    plan.validate(cfg)?;
    let rate = cfg.loop_.rate_hz;
    let started = Instant::now();
    let mut metrics = Metrics::new(rate, settle_s);
    vl.command(Command::Mode(plan.mode))?;
    let mut cycle = 0u64;
    let mut pending = commands.iter().peekable();
    for (segment, cycles) in plan.segments.iter().zip(plan.segment_cycles(rate)) {
        vl.command(Command::Reference(segment.reference))?;
        for _ in 0..cycles {
            // Queued before the cycle `at`, applied at its start.
            while let Some(&&(at, c)) = pending.peek() {
                if at > cycle {
                    break;
                }
                match c {
                    Command::Adapt(a) => vl.adapt_command(a),
                    c => vl.command(c)?,
                }
                pending.next();
            }
            vl.cycle(&mut metrics, sink)?;
            cycle += 1;
        }
    }
    let (samples, adapt) = vl.finish_adapting(&mut metrics, sink)?;
    Ok((
        Outcome {
            metrics: metrics.finish(),
            samples,
            elapsed: started.elapsed(),
            simulated_s: samples as f64 / rate,
        },
        adapt,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::reference_text::parse_reference;

    struct Collect(Vec<Sample>, Vec<LoopEvent>);
    impl Sink for Collect {
        fn sample(&mut self, s: &Sample) -> Result<(), SinkError> {
            self.0.push(*s);
            Ok(())
        }
        fn event(&mut self, e: &LoopEvent, _: u64) -> Result<(), SinkError> {
            self.1.push(*e);
            Ok(())
        }
    }

    fn plan(mode: Mode, refs: &[&str]) -> Plan {
        Plan {
            mode,
            segments: refs.iter().map(|r| parse_reference(r).unwrap()).collect(),
        }
    }

    #[test]
    fn samples_are_gapless_and_end_at_zero_amps() {
        let cfg = Config::default();
        let p = plan(
            Mode::TwoDof,
            &[
                "step:value=200um,for=0.5s",
                "sine:offset=200um,amplitude=100um,frequency=2Hz,for=0.5s",
            ],
        );
        let mut c = Collect(Vec::new(), Vec::new());
        let out = run(&cfg, &p, 0.1, &mut c).unwrap();
        assert_eq!(out.samples, 2001);
        assert!(c.0.iter().enumerate().all(|(i, s)| s.seq == i as u64));
        assert_eq!(c.0.last().unwrap().current, 0.0);
        assert_eq!(out.metrics.len(), 2);
        assert!(matches!(c.1[0], LoopEvent::Started { seq: 0 }));
        assert!(matches!(c.1.last().unwrap(), LoopEvent::Stopped { .. }));
    }

    #[test]
    fn out_of_range_references_are_refused_before_running() {
        let cfg = Config::default();
        let e = run(
            &cfg,
            &plan(Mode::Pi, &["step:value=2mm"]),
            0.0,
            &mut NullSink,
        )
        .unwrap_err();
        assert!(e.to_string().contains("reference 1"), "{e}");
        let e = run(
            &cfg,
            &plan(Mode::Current, &["step:value=6A"]),
            0.0,
            &mut NullSink,
        )
        .unwrap_err();
        assert!(e.to_string().contains("outside the limits"), "{e}");
    }

    #[test]
    fn a_mode_change_from_current_to_a_position_mode_starts_a_position_segment() {
        // The daemon's way: mode current, a current step, then mode 2dof without a
        // new reference — the loop holds where the actuator is.
        let cfg = Config::default();
        let mut vl = VirtualLoop::new(&cfg);
        let mut m = Metrics::new(cfg.loop_.rate_hz, 0.5);
        vl.command(Command::Mode(Mode::Current)).unwrap();
        let step = parse_reference("step:value=2.5A").unwrap().reference;
        vl.command(Command::Reference(step)).unwrap();
        for _ in 0..4000 {
            vl.cycle(&mut m, &mut NullSink).unwrap();
        }
        vl.command(Command::Mode(Mode::TwoDof)).unwrap();
        for _ in 0..4000 {
            vl.cycle(&mut m, &mut NullSink).unwrap();
        }
        vl.finish(&mut m, &mut NullSink).unwrap();
        let segs = m.finish();
        assert_eq!(segs.len(), 2, "{segs:?}");
        let (c, p) = (&segs[0], &segs[1]);
        assert_eq!((c.mode.as_str(), c.unit), ("current", "A"));
        assert_eq!(
            c.rms,
            Some(0.0),
            "the command follows a current step exactly"
        );
        assert_eq!((p.mode.as_str(), p.unit), ("2dof", "m"));
        assert!((c.duration_s - 2.0).abs() < 1e-9 && (p.duration_s - 2.0).abs() < 1e-9);
        // Holding near where the actuator was: errors of the sensor noise's size
        // (σ = 8 µm), not of a current read as metres.
        let rms = p.rms.unwrap();
        assert!(rms > 1e-6 && rms < 3e-5, "{rms}");
    }
}
