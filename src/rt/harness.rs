//! The control loop and its ports, built in one place. The daemon, the simulator,
//! the re-simulation of a log and the tests all run the same [`ControlLoop`]; what
//! differs is only the DAQ backend and who holds the other ends of the queues.
//!
//! A port is a pair: the loop's end ([`LoopEnds`], owned by the control thread,
//! wait-free) and the outside end ([`LoopPorts`]). A new port is one field in each
//! struct and one line where both are made; a caller that has no use for it leaves
//! it alone.

use super::adapt::{weights_port, WeightsIn, WeightsOut};
use super::control_loop::ControlLoop;
use super::handoff::{handoff, HandoffReceiver, HandoffSender};
use super::shared::LoopShared;
use crate::config::Config;
use crate::control::trajectory::TrajectorySlot;
use crate::control::{Command, Controller, Feedforward};
use crate::daq::Daq;
use crate::model::hysteresis::{HysteresisModel, ModelBook, ModelSource};
use crate::sample::{LoopEvent, Sample};
use std::sync::atomic::{AtomicU64, Ordering::*};
use std::sync::{Arc, Mutex};

/// Capacities of the loop's queues.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortSizes {
    /// Commands waiting for a cycle boundary.
    pub commands: usize,
    /// Samples waiting for the recorder (or whoever drains them).
    pub samples: usize,
    /// Loop events waiting for the recorder.
    pub events: usize,
}

impl PortSizes {
    /// The daemon's: `loop.queue_samples` samples (docs/config.md `[loop]`), room for
    /// seconds of events and far more commands than a client can queue at once.
    pub fn daemon(cfg: &Config) -> Self {
        Self {
            commands: 256,
            samples: cfg.loop_.queue_samples,
            events: 4096,
        }
    }

    /// Offline (simulator, re-simulation): the queues are drained after every cycle,
    /// so a cycle's worth suffices.
    pub const OFFLINE: PortSizes = PortSizes {
        commands: 64,
        samples: 16,
        events: 256,
    };
}

/// The loop's ends of its ports.
pub(super) struct LoopEnds {
    pub(super) commands: rtrb::Consumer<Command>,
    pub(super) samples: rtrb::Producer<Sample>,
    pub(super) events: rtrb::Producer<LoopEvent>,
    pub(super) shared: Arc<LoopShared>,
    pub(super) trajectories: HandoffReceiver<TrajectorySlot>,
    /// Adapted weight sets, picked up between cycles (docs/control.md §9).
    pub(super) weights: WeightsIn,
    /// New feedforwards (hysteresis model and κ), swapped in at a cycle boundary.
    pub(super) model: HandoffReceiver<ModelSwap>,
    /// The loop's spare box: it receives the next model, and after the swap holds the
    /// replaced feedforward until the next swap hands it back.
    pub(super) model_slot: Box<ModelSwap>,
    pub(super) model_in_force: Arc<ModelInForce>,
}

/// A hysteresis model on its way to the control thread (docs/control.md §3): the
/// feedforward built from it off the control thread, which swap it is and where it
/// came from (for `/msm/event` and `/msm/model`, docs/mcap.md).
#[derive(Debug, Clone)]
pub struct ModelSwap {
    pub ff: Feedforward,
    /// Swaps since the start, this one included ([`ModelBook::register`]).
    pub change: u64,
    pub source: ModelSource,
}

impl ModelSwap {
    /// The feedforward of `model` with the rest of `cfg` (`control.ff_gain`, the period,
    /// `control.current_max`), exactly as [`Controller::new`] builds it. `model` must
    /// be validated.
    pub fn build(cfg: &Config, model: &HysteresisModel, change: u64, source: ModelSource) -> Self {
        Self {
            ff: Feedforward::new(
                model.kp(),
                cfg.control.ff_gain,
                cfg.period_s(),
                model.dc_gain,
                cfg.control.current_max,
            ),
            change,
            source,
        }
    }
}

/// Which model the loop runs: the swap number and the first cycle it ran, published by
/// the control thread (two wait-free stores) and read consistently by anyone.
#[derive(Debug, Default)]
pub struct ModelInForce {
    change: AtomicU64,
    since_seq: AtomicU64,
}

impl ModelInForce {
    /// The control thread: swap `change` runs from cycle `seq` on.
    pub(super) fn publish(&self, change: u64, seq: u64) {
        // `since_seq` first: a reader that sees the new `change` twice around its read of
        // `since_seq` has the matching pair.
        self.since_seq.store(seq, Release);
        self.change.store(change, Release);
    }

    /// (change, since_seq) of the model in force.
    pub fn get(&self) -> (u64, u64) {
        loop {
            let c = self.change.load(Acquire);
            let s = self.since_seq.load(Acquire);
            if self.change.load(Acquire) == c {
                return (c, s);
            }
        }
    }
}

/// The outside end of the model port: send a new model, see which one runs, and the
/// book of models sent (what the recorder writes to `/msm/model`).
pub struct ModelPort {
    pub sender: Mutex<HandoffSender<ModelSwap>>,
    pub in_force: Arc<ModelInForce>,
    pub book: Arc<ModelBook>,
}

impl ModelPort {
    /// Register `model` in the book and queue it for the loop; `Err` (nothing sent,
    /// nothing registered) when the port is full. Returns the swap's number: the loop
    /// runs it once [`ModelInForce::get`] reports it.
    pub fn send(
        &self,
        cfg: &Config,
        model: &HysteresisModel,
        source: ModelSource,
    ) -> Result<u64, ModelPortFull> {
        let mut tx = self.sender.lock().unwrap_or_else(|e| e.into_inner());
        let change = self.book.register(model.clone(), source);
        let swap = Box::new(ModelSwap::build(cfg, model, change, source));
        match tx.send(swap) {
            Ok(()) => Ok(change),
            Err(_) => {
                self.book.forget(change);
                Err(ModelPortFull)
            }
        }
    }

    /// Drop the feedforwards the loop has replaced.
    pub fn reclaim(&self) {
        self.sender
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .reclaim();
    }
}

/// A model was sent while earlier ones are still waiting for the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the control loop has not yet taken the models sent before; try again")]
pub struct ModelPortFull;

/// Models in flight to the loop at once.
const MODEL_PORT_CAPACITY: usize = 2;

/// The outside ends: what the socket server, the recorder, the simulator, the
/// re-simulation or a test holds.
pub struct LoopPorts {
    /// Into the loop: applied at the next cycle boundary (docs/protocol.md, "when a
    /// motion command counts as applied").
    pub commands: rtrb::Producer<Command>,
    /// Out of the loop: one sample per cycle.
    pub samples: rtrb::Consumer<Sample>,
    /// Out of the loop: what it did (docs/mcap.md, `/msm/event`).
    pub events: rtrb::Consumer<LoopEvent>,
    /// What the loop publishes for `status` and the watchdog.
    pub shared: Arc<LoopShared>,
    /// Into the loop: trajectory tables, each sent just before the
    /// `Reference::Trajectory` command that names it; the loop swaps it in when it
    /// applies that command and hands the old one back (docs/control.md §7).
    pub trajectories: HandoffSender<TrajectorySlot>,
    /// Into the loop: weight sets γ for the feedforward's model, applied between two
    /// cycles (the adaptation thread's, [`super::adapt`]).
    pub weights: WeightsOut,
    /// Into the loop: a new hysteresis model (docs/protocol.md, `model`).
    pub model: ModelPort,
}

/// Trajectory tables in flight each way (one is sent per play command, under the
/// server's one-motion-command-at-a-time lock).
const TRAJECTORIES_IN_FLIGHT: usize = 4;

/// Both ends of every port, `shared` naming the loop's backend and start mode, `cfg`
/// the model the loop starts with and `ff` its feedforward.
fn ports(
    sizes: PortSizes,
    shared: Arc<LoopShared>,
    cfg: &Config,
    ff: &Feedforward,
    gamma: &[f64],
) -> (LoopEnds, LoopPorts) {
    let (cmd_tx, cmd_rx) = rtrb::RingBuffer::new(sizes.commands);
    let (sample_tx, sample_rx) = rtrb::RingBuffer::new(sizes.samples);
    let (event_tx, event_rx) = rtrb::RingBuffer::new(sizes.events);
    let (model_tx, model_rx) = handoff(MODEL_PORT_CAPACITY);
    let (traj_tx, traj_rx) = handoff(TRAJECTORIES_IN_FLIGHT);
    let source = if cfg.model.loaded_from.is_some() {
        ModelSource::File
    } else {
        ModelSource::Config
    };
    let in_force = Arc::new(ModelInForce::default());
    let (weights_in, weights_out) = weights_port(gamma);
    let ends = LoopEnds {
        commands: cmd_rx,
        samples: sample_tx,
        events: event_tx,
        shared: shared.clone(),
        trajectories: traj_rx,
        weights: weights_in,
        model: model_rx,
        model_slot: Box::new(ModelSwap {
            ff: ff.clone(),
            change: 0,
            source,
        }),
        model_in_force: in_force.clone(),
    };
    let outside = LoopPorts {
        commands: cmd_tx,
        samples: sample_rx,
        events: event_rx,
        shared,
        trajectories: traj_tx,
        weights: weights_out,
        model: ModelPort {
            sender: Mutex::new(model_tx),
            in_force,
            book: Arc::new(ModelBook::new(
                HysteresisModel::from_config(&cfg.model),
                source,
            )),
        },
    };
    (ends, outside)
}

/// A [`ControlLoop`] on `daq` with a fresh [`Controller`] of `cfg`, and its ports.
pub struct LoopHarness {
    pub control: ControlLoop,
    pub ports: LoopPorts,
}

impl LoopHarness {
    /// The loop of `cfg` (`[control]`, `[model]`, `loop.rate_hz`) on `daq`, not yet
    /// begun: the daemon's thread calls [`ControlLoop::run`], an offline driver
    /// [`ControlLoop::begin`] and then [`ControlLoop::cycle`] per cycle.
    pub fn new(cfg: &Config, daq: Box<dyn Daq>, sizes: PortSizes) -> Self {
        let rate = cfg.loop_.rate_hz;
        let shared = Arc::new(LoopShared::new(rate, daq.name(), cfg.control.mode));
        let controller = Controller::new(cfg);
        let mut gamma = vec![0.0; controller.feedforward().model().len()];
        controller.feedforward().model().weights_into(&mut gamma);
        let (ends, ports) = ports(sizes, shared, cfg, controller.feedforward(), &gamma);
        let control = ControlLoop::new(controller, daq, ends, rate);
        Self { control, ports }
    }
}
