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
use super::shared::LoopShared;
use crate::config::Config;
use crate::control::{Command, Controller};
use crate::daq::Daq;
use crate::sample::{LoopEvent, Sample};
use std::sync::Arc;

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
    /// Adapted weight sets, picked up between cycles (docs/control.md §9).
    pub(super) weights: WeightsIn,
}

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
    /// Into the loop: weight sets γ for the feedforward's model, applied between two
    /// cycles (the adaptation thread's, [`super::adapt`]).
    pub weights: WeightsOut,
}

/// Both ends of every port, `shared` naming the loop's backend and start mode.
fn ports(sizes: PortSizes, shared: Arc<LoopShared>, gamma: &[f64]) -> (LoopEnds, LoopPorts) {
    let (cmd_tx, cmd_rx) = rtrb::RingBuffer::new(sizes.commands);
    let (sample_tx, sample_rx) = rtrb::RingBuffer::new(sizes.samples);
    let (event_tx, event_rx) = rtrb::RingBuffer::new(sizes.events);
    let (weights_in, weights_out) = weights_port(gamma);
    let ends = LoopEnds {
        commands: cmd_rx,
        samples: sample_tx,
        events: event_tx,
        shared: shared.clone(),
        weights: weights_in,
    };
    let outside = LoopPorts {
        commands: cmd_tx,
        samples: sample_rx,
        events: event_rx,
        shared,
        weights: weights_out,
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
        let (ends, ports) = ports(sizes, shared, &gamma);
        let control = ControlLoop::new(controller, daq, ends, rate);
        Self { control, ports }
    }
}
