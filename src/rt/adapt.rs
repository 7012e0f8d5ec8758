//! Online adaptation in the daemon (docs/control.md §9, "In the daemon"): the estimator
//! [`Adaptation`] runs on a thread of its own, below the control thread, fed from the
//! sample stream the recorder already forwards (so the control thread does no added work
//! for it), and hands each accepted weight set to the loop through a [`handoff`] port,
//! which the loop applies between two cycles with [`crate::control::Controller::set_model_weights`].
//!
//! The loop's side ([`WeightsIn`]) never allocates, frees, locks or waits: it swaps the
//! `Box<[f64]>` it holds for the new one and returns the old one through the handoff's
//! return ring. The estimator's side ([`WeightsOut`]) keeps at most one set in flight and
//! knows when the loop has taken it from [`WeightsShared`].

use super::handoff::{handoff, HandoffReceiver, HandoffSender};
use super::harness::ModelInForce;
use super::shared::LoopShared;
use crate::analysis::adapt::{AdaptError, AdaptOptions, Adaptation, Counters, Outcome};
use crate::config::{AdaptConfig, Config};
use crate::control::{flags, AdaptCommand, Mode};
use crate::ipc::status::{AdaptReasons, AdaptState, AdaptStatus, ModelChange};
use crate::log::RecorderControl;
use crate::model::hysteresis::{ModelBook, ModelSource};
use crate::model::kp::{CheckedWeights, WeightError};
use crate::model::KpHysteresis;
use crate::sample::Sample;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::*};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, oneshot};

/// What the loop publishes about the weight sets it took.
#[derive(Debug, Default)]
pub struct WeightsShared {
    /// Sets taken from the handoff (applied or refused).
    pub taken: AtomicU64,
    /// Of those, sets the model refused (wrong length, a weight negative or not finite);
    /// the weights in force stayed as they were.
    pub refused: AtomicU64,
    /// The cycle at which the last set took effect.
    pub applied_seq: AtomicU64,
    /// The model book's swap number of the set in flight (docs/mcap.md `/msm/model`), set
    /// by the sender before it sends; 0: not registered in a book.
    pub change: AtomicU64,
}

/// The loop's end of the weights port.
pub struct WeightsIn {
    rx: HandoffReceiver<[f64]>,
    /// The last set handed over (or the commissioned weights): the box the next set is
    /// swapped with.
    current: Box<[f64]>,
    shared: Arc<WeightsShared>,
}

/// The outside end: the estimator thread sends sets through it.
pub struct WeightsOut {
    tx: HandoffSender<[f64]>,
    /// Sets sent so far.
    sent: u64,
    pub shared: Arc<WeightsShared>,
}

/// Both ends of the weights port of a model whose weights are `initial`.
pub fn weights_port(initial: &[f64]) -> (WeightsIn, WeightsOut) {
    let (tx, rx) = handoff::<[f64]>(2);
    let shared = Arc::new(WeightsShared::default());
    (
        WeightsIn {
            rx,
            current: initial.into(),
            shared: shared.clone(),
        },
        WeightsOut {
            tx,
            sent: 0,
            shared,
        },
    )
}

impl WeightsIn {
    /// Between two cycles: apply the newest set sent, if any, with `apply` (the
    /// controller's weight swap). Wait-free; never allocates or frees. The set reaches
    /// `apply` as [`CheckedWeights`]: [`WeightsOut::send_as`] checked it before it sent
    /// the box, and only this end holds it since.
    /// Returns the set's swap number in the model book when one was applied (0: not
    /// registered), `None` when nothing was applied.
    #[inline]
    pub fn pick_up<E>(
        &mut self,
        seq: u64,
        apply: impl FnOnce(CheckedWeights) -> Result<(), E>,
    ) -> Option<u64> {
        if !self.rx.take(&mut self.current) {
            return None;
        }
        // Only this end writes `refused` and `taken`: a load and a store, no locked
        // read-modify-write on the control thread.
        let bump = |c: &AtomicU64, order| c.store(c.load(Relaxed) + 1, order);
        let applied = if apply(CheckedWeights::checked_at_the_source(&self.current)).is_err() {
            bump(&self.shared.refused, Relaxed);
            None
        } else {
            self.shared.applied_seq.store(seq, Relaxed);
            Some(self.shared.change.load(Acquire))
        };
        bump(&self.shared.taken, Release);
        applied
    }
}

/// A set could not be handed over.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SendError {
    #[error("a weight set is still waiting for the control loop")]
    InFlight,
    #[error("weight γ[{index}] = {value} is not finite and ≥ 0: not sent")]
    Invalid { index: usize, value: f64 },
}

impl WeightsOut {
    /// Whether every set sent has been taken by the loop.
    pub fn settled(&self) -> bool {
        self.shared.taken.load(Acquire) >= self.sent
    }

    /// Hand `gamma` to the loop (one set in flight at most). The set is checked here, and
    /// only here: the loop takes it as checked ([`WeightsIn::pick_up`]) and checks its
    /// length alone.
    pub fn send(&mut self, gamma: &[f64]) -> Result<(), SendError> {
        self.send_as(gamma, 0)
    }

    /// [`Self::send`], the set registered as swap `change` in the model book.
    pub fn send_as(&mut self, gamma: &[f64], change: u64) -> Result<(), SendError> {
        if let Err(WeightError::Invalid { index, value }) = CheckedWeights::new(gamma) {
            return Err(SendError::Invalid { index, value });
        }
        if !self.settled() {
            return Err(SendError::InFlight);
        }
        self.tx.reclaim();
        self.shared.change.store(change, Release);
        self.tx
            .send(gamma.into())
            .map_err(|_| SendError::InFlight)?;
        self.sent += 1;
        Ok(())
    }
}

/// The estimator's rules from `[adapt]` (docs/config.md) at `rate_hz`.
pub fn options(a: &AdaptConfig, rate_hz: f64) -> AdaptOptions {
    let rows = |s: f64| ((s * rate_hz / a.decimation.max(1) as f64).round()).max(0.0) as usize;
    AdaptOptions {
        decimation: a.decimation,
        window_rows: rows(a.window_s),
        held_out_share: a.held_out_share,
        min_new_rows: rows(a.update_s),
        settle_samples: (a.settle_s * rate_hz).round().max(0.0) as usize,
        excitation_share: a.excitation_share,
        noise_floor_factor: a.noise_floor_factor,
        noise_m: a.noise_m,
        max_step: a.max_step,
        weight_max_factor: a.weight_max_factor,
        ridge: a.ridge,
        max_abs_position_m: a.max_abs_position_m,
        max_abs_current_a: crate::config::CURRENT_LIMIT_A,
    }
}

/// The estimator of `cfg` for the model of `cfg` at rest (the daemon starts at rest).
pub fn estimator(cfg: &Config) -> Result<Adaptation, AdaptError> {
    Adaptation::new(
        &KpHysteresis::from_config(&cfg.model),
        &cfg.model,
        cfg.loop_.rate_hz,
        options(&cfg.adapt, cfg.loop_.rate_hz),
    )
}

/// Why an `adapt` request was not carried out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdaptRefusal {
    #[error("the adaptation thread has stopped")]
    Stopped,
    #[error("the control loop did not take the commissioned weights within {0} ms")]
    NotApplied(u128),
}

type Reply = oneshot::Sender<Result<AdaptStatus, AdaptRefusal>>;

/// The server's end of the adaptation thread.
pub struct AdaptHandle {
    requests: Mutex<mpsc::Sender<(AdaptCommand, Reply)>>,
    status: Arc<Mutex<AdaptStatus>>,
    stop: Arc<AtomicBool>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

/// The `/msm/event` note of a weight set in force starts with this; a JSON object
/// follows (`source`, `cycle`, `gamma`, `held_out_before_m`, `held_out_after_m`,
/// `window_end_cycle`: the newest sample the set was fitted on; docs/mcap.md).
pub const NOTE_PREFIX: &str = "model weights in force: ";

/// How often the thread drains the sample stream (the stream holds seconds of samples).
const POLL: Duration = Duration::from_millis(10);

/// How long a reset may wait for the loop to take the commissioned weights.
const RESET_TIMEOUT: Duration = Duration::from_secs(5);

impl AdaptHandle {
    /// The adaptation's status as last published.
    pub fn status(&self) -> AdaptStatus {
        self.status
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Carry out `action`; the reply is the status once it is done (for `reset`: once
    /// the loop runs on the commissioned weights).
    pub async fn request(&self, action: AdaptCommand) -> Result<AdaptStatus, AdaptRefusal> {
        let (tx, rx) = oneshot::channel();
        self.requests
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .send((action, tx))
            .map_err(|_| AdaptRefusal::Stopped)?;
        rx.await.map_err(|_| AdaptRefusal::Stopped)?
    }

    /// Stop the thread and wait for it.
    pub fn stop(&self) {
        self.stop.store(true, Relaxed);
        if let Some(t) = self.thread.lock().unwrap_or_else(|e| e.into_inner()).take() {
            let _ = t.join();
        }
    }
}

impl Drop for AdaptHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Start the adaptation thread for `cfg`: `samples` must be subscribed before the loop's
/// first cycle (the estimator's copy of the actuator's memory starts at rest and follows
/// every applied current). `recorder` gets one `/msm/event` note per weight set in force.
///
/// `models` is the model port's view of the model in force and its book (the `model`
/// command, docs/protocol.md): when another model is loaded live, the estimator starts over
/// on it — its operators, its weights as the commissioned set, an empty window, its memory
/// moved from rest to the last applied current (as the loop's bumpless swap moves the
/// feedforward's).
pub fn spawn(
    cfg: &Config,
    samples: broadcast::Receiver<Sample>,
    weights: WeightsOut,
    loop_shared: Arc<LoopShared>,
    recorder: Arc<dyn RecorderControl>,
    models: Option<(Arc<ModelInForce>, Arc<ModelBook>)>,
) -> Result<AdaptHandle, SpawnAdaptError> {
    let est = estimator(cfg).map_err(SpawnAdaptError::Estimator)?;
    let status = Arc::new(Mutex::new(AdaptStatus::default()));
    let stop = Arc::new(AtomicBool::new(false));
    let (req_tx, req_rx) = mpsc::channel();
    let model_change = models.as_ref().map_or(0, |(f, _)| f.get().0);
    let mut worker = Worker {
        cfg: cfg.clone(),
        models,
        model_change,
        own_changes: Vec::new(),
        last_current: 0.0,
        commissioned: est.weights().to_vec(),
        est,
        enabled: cfg.adapt.enabled,
        samples,
        weights,
        loop_shared,
        recorder,
        status: status.clone(),
        update_every: (cfg.adapt.update_s * cfg.loop_.rate_hz).round().max(1.0) as u64,
        since_update: 0,
        last_seq: None,
        mode: Mode::Off,
        gaps: 0,
        pending: None,
        window_end: None,
        accepted_rms: None,
        resets: Vec::new(),
        last_change: None,
        held_out_rms_m: None,
        weights_in_force: Vec::new(),
    };
    worker.weights_in_force = worker.commissioned.clone();
    worker.publish();
    let thread_stop = stop.clone();
    let thread = std::thread::Builder::new()
        .name("msmd-adapt".into())
        .spawn(move || worker.run(req_rx, &thread_stop))
        .map_err(SpawnAdaptError::Thread)?;
    Ok(AdaptHandle {
        requests: Mutex::new(req_tx),
        status,
        stop,
        thread: Mutex::new(Some(thread)),
    })
}

#[derive(Debug, thiserror::Error)]
pub enum SpawnAdaptError {
    #[error("[adapt]: {0}")]
    Estimator(AdaptError),
    #[error("cannot spawn the adaptation thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// What a set in flight is for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Source {
    Adapt,
    Reset,
}

impl Source {
    fn as_str(self) -> &'static str {
        match self {
            Source::Adapt => "adapt",
            Source::Reset => "reset",
        }
    }
}

struct Worker {
    cfg: Config,
    models: Option<(Arc<ModelInForce>, Arc<ModelBook>)>,
    /// The model swap the estimator runs on (0: the model the daemon started with).
    model_change: u64,
    /// Swap numbers of the sets this thread registered and sent.
    own_changes: Vec<u64>,
    last_current: f64,
    est: Adaptation,
    commissioned: Vec<f64>,
    enabled: bool,
    samples: broadcast::Receiver<Sample>,
    weights: WeightsOut,
    loop_shared: Arc<LoopShared>,
    recorder: Arc<dyn RecorderControl>,
    status: Arc<Mutex<AdaptStatus>>,
    update_every: u64,
    since_update: u64,
    last_seq: Option<u64>,
    mode: Mode,
    gaps: u64,
    /// The set sent and not yet taken by the loop.
    pending: Option<(Source, Vec<f64>)>,
    /// The cycle of the newest sample of the window the last accepted set was fitted on.
    window_end: Option<u64>,
    /// Held-out RMS of the set replaced and of the set accepted at the last accepted update, m.
    accepted_rms: Option<(f64, f64)>,
    /// `reset` requests waiting for the commissioned weights to be in force.
    resets: Vec<(Reply, Instant)>,
    last_change: Option<ModelChange>,
    held_out_rms_m: Option<f64>,
    weights_in_force: Vec<f64>,
}

impl Worker {
    fn run(&mut self, requests: mpsc::Receiver<(AdaptCommand, Reply)>, stop: &AtomicBool) {
        while !stop.load(Relaxed) {
            while let Ok((action, reply)) = requests.try_recv() {
                self.request(action, reply);
            }
            self.drain();
            self.follow_model();
            self.settle_pending();
            self.publish();
            std::thread::sleep(POLL);
        }
        for (reply, _) in self.resets.drain(..) {
            let _ = reply.send(Err(AdaptRefusal::Stopped));
        }
    }

    fn request(&mut self, action: AdaptCommand, reply: Reply) {
        match action {
            AdaptCommand::On => self.enabled = true,
            AdaptCommand::Off => self.enabled = false,
            AdaptCommand::Reset => {
                self.est.reset_weights();
                self.since_update = 0;
                let commissioned = self.commissioned.clone();
                self.send_when_free(Source::Reset, commissioned);
                self.resets.push((reply, Instant::now()));
                return;
            }
        }
        self.publish();
        let _ = reply.send(Ok(self.snapshot()));
    }

    /// Send `gamma` now, or once the set in flight has been taken. With a model book, the
    /// set is registered there first (source `adapt`), so the recorder writes it to
    /// `/msm/model` when the loop reports it in force.
    fn send_when_free(&mut self, source: Source, gamma: Vec<f64>) {
        let deadline = Instant::now() + RESET_TIMEOUT;
        while !self.weights.settled() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
            self.settle_pending();
        }
        self.settle_pending();
        let change = match &self.models {
            Some((_, book)) => {
                let mut m = match book.get(self.model_change) {
                    Some(r) => r.model,
                    None => book.start().model,
                };
                m.gamma = gamma.clone();
                let c = book.register(m, ModelSource::Adapt);
                self.own_changes.push(c);
                c
            }
            None => 0,
        };
        match self.weights.send_as(&gamma, change) {
            Ok(()) => self.pending = Some((source, gamma)),
            Err(e) => {
                if let Some((_, book)) = &self.models {
                    book.forget(change);
                }
                tracing::error!("adapt: weight set not handed to the loop: {e}")
            }
        }
    }

    /// Another model loaded live (the `model` command): start over on it (see [`spawn`]).
    fn follow_model(&mut self) {
        let Some((in_force, book)) = &self.models else {
            return;
        };
        let (change, since_seq) = in_force.get();
        if change == self.model_change {
            return;
        }
        if self.own_changes.contains(&change) {
            // One of ours in force: the model the estimator adapts is unchanged.
            self.own_changes.retain(|&c| c > change);
            self.model_change = change;
            return;
        }
        self.model_change = change;
        let Some(record) = book.get(change) else {
            return;
        };
        let mut model = self.cfg.model.clone();
        record.model.apply_to(&mut model);
        let mut h = record.model.kp();
        h.update(self.last_current);
        let rate = self.cfg.loop_.rate_hz;
        match Adaptation::new(&h, &model, rate, options(&self.cfg.adapt, rate)) {
            Ok(est) => {
                self.commissioned = est.weights().to_vec();
                self.weights_in_force = self.commissioned.clone();
                self.est = est;
            }
            Err(e) => {
                // A model the loop accepted always fits the estimator; if not, stop.
                tracing::error!("adapt: cannot follow the model loaded live: {e}; adapting off");
                self.enabled = false;
            }
        }
        // A set in flight was for the old model: the loop refuses it if its length differs.
        self.pending = None;
        self.since_update = 0;
        self.held_out_rms_m = None;
        self.accepted_rms = None;
        self.last_change = Some(ModelChange {
            source: record.source.as_str().into(),
            cycle: since_seq,
            unix_ns: unix_ns(),
        });
    }

    /// Feed every sample that arrived to the estimator; try an update when due.
    fn drain(&mut self) {
        loop {
            match self.samples.try_recv() {
                Ok(s) => self.sample(&s),
                Err(broadcast::error::TryRecvError::Lagged(_)) => self.gap(),
                Err(_) => break,
            }
        }
    }

    /// Samples were lost: the estimator's plant copies settle again (its operators miss
    /// the currents of the gap; docs/control.md §9).
    fn gap(&mut self) {
        self.gaps += 1;
        self.est.push(f64::NAN, f64::NAN);
        self.last_seq = None;
    }

    fn sample(&mut self, s: &Sample) {
        if let Some(last) = self.last_seq {
            if s.seq != last + 1 {
                self.gap();
            }
        }
        self.last_seq = Some(s.seq);
        self.mode = s.mode;
        // A failed reading leaves the last good one in the sample: not a measurement.
        let position = if s.flags & flags::DAQ_FAULT != 0 {
            f64::NAN
        } else {
            s.position as f64
        };
        self.last_current = s.current as f64;
        self.est.push(s.current as f64, position);
        self.since_update += 1;
        if self.since_update >= self.update_every {
            self.since_update = 0;
            if self.active() && self.pending.is_none() {
                self.update();
            }
        }
    }

    /// Adapting right now: switched on, in a mode that uses the feedforward.
    fn active(&self) -> bool {
        self.enabled && self.mode.uses_ff()
    }

    fn update(&mut self) {
        match self.est.update() {
            Outcome::Accepted { before_m, after_m } => {
                self.window_end = self.last_seq;
                self.held_out_rms_m = Some(after_m);
                self.accepted_rms = Some((before_m, after_m));
                let gamma = self.est.weights().to_vec();
                self.send_when_free(Source::Adapt, gamma);
            }
            Outcome::NotBetter { before_m, .. } => self.held_out_rms_m = Some(before_m),
            _ => {}
        }
    }

    /// A set in flight that the loop has taken is now the one in force.
    fn settle_pending(&mut self) {
        if self.weights.settled() {
            if let Some((source, gamma)) = self.pending.take() {
                let cycle = self.weights.shared.applied_seq.load(Relaxed);
                self.weights_in_force = gamma;
                self.last_change = Some(ModelChange {
                    source: source.as_str().into(),
                    cycle,
                    unix_ns: unix_ns(),
                });
                let (before, after, window_end) = match source {
                    Source::Adapt => {
                        let (b, a) = self.accepted_rms.unzip();
                        (b, a, self.window_end)
                    }
                    Source::Reset => (None, None, None),
                };
                self.recorder.note(&format!(
                    "{NOTE_PREFIX}{}",
                    serde_json::json!({
                        "source": source.as_str(),
                        "cycle": cycle,
                        "gamma": self.weights_in_force,
                        "held_out_before_m": before,
                        "held_out_after_m": after,
                        "window_end_cycle": window_end,
                    })
                ));
                if source == Source::Reset {
                    self.held_out_rms_m = None;
                    self.publish();
                    let s = self.snapshot();
                    for (reply, _) in self.resets.drain(..) {
                        let _ = reply.send(Ok(s.clone()));
                    }
                }
            }
        }
        let now = Instant::now();
        let (late, waiting): (Vec<_>, Vec<_>) = self
            .resets
            .drain(..)
            .partition(|(_, t)| now.duration_since(*t) > RESET_TIMEOUT);
        self.resets = waiting;
        for (reply, _) in late {
            let _ = reply.send(Err(AdaptRefusal::NotApplied(RESET_TIMEOUT.as_millis())));
        }
    }

    fn snapshot(&self) -> AdaptStatus {
        let c: Counters = self.est.counters();
        let state = if !self.enabled {
            AdaptState::Off
        } else if self.mode.uses_ff() && self.loop_shared.running.load(Relaxed) {
            AdaptState::Adapting
        } else {
            AdaptState::Paused
        };
        let rejected = AdaptReasons {
            not_better: c.not_better,
            not_enough_data: c.not_enough_data,
            at_noise_floor: c.at_noise_floor,
            nothing_excited: c.nothing_excited,
            non_finite: c.non_finite,
        };
        let recent = self.est.recent_rms_m();
        AdaptStatus {
            enabled: self.enabled,
            state,
            accepted: c.accepted,
            rejected: rejected.total(),
            reasons: rejected,
            held_out_rms_m: self.held_out_rms_m,
            window_rms_m: recent.is_finite().then_some(recent),
            weights: self.weights_in_force.clone(),
            commissioned: self.weights_in_force == self.commissioned,
            last_change: self.last_change.clone(),
            samples: c.samples,
            bad_samples: c.bad_samples,
            gaps: self.gaps,
            refused_by_loop: self.weights.shared.refused.load(Relaxed),
        }
    }

    fn publish(&self) {
        let s = self.snapshot();
        *self.status.lock().unwrap_or_else(|e| e.into_inner()) = s;
    }
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loop_end_applies_the_newest_set_and_returns_the_old_box() {
        let (mut inp, mut out) = weights_port(&[1.0, 2.0]);
        let mut applied = Vec::new();
        inp.pick_up::<()>(5, |g| {
            applied.push(g.as_slice().to_vec());
            Ok(())
        });
        assert!(applied.is_empty(), "nothing sent: nothing applied");
        out.send(&[3.0, 4.0]).unwrap();
        assert_eq!(out.send(&[5.0, 6.0]), Err(SendError::InFlight));
        assert!(!out.settled());
        inp.pick_up::<()>(7, |g| {
            applied.push(g.as_slice().to_vec());
            Ok(())
        });
        assert_eq!(applied, vec![vec![3.0, 4.0]]);
        assert!(out.settled());
        assert_eq!(out.shared.applied_seq.load(Relaxed), 7);
        assert_eq!(out.tx.reclaim(), 1, "the commissioned box came back");
        out.send(&[5.0, 6.0]).unwrap();
        inp.pick_up(9, |_| Err(()));
        assert_eq!(out.shared.refused.load(Relaxed), 1);
        assert_eq!(
            out.shared.applied_seq.load(Relaxed),
            7,
            "a refused set is not in force"
        );
    }

    #[test]
    fn a_set_that_is_not_finite_and_non_negative_is_never_sent() {
        let (_inp, mut out) = weights_port(&[1.0, 2.0]);
        for bad in [[f64::NAN, 1.0], [1.0, -1e-9], [f64::INFINITY, 0.0]] {
            assert!(matches!(out.send(&bad), Err(SendError::Invalid { .. })));
        }
        assert!(out.settled(), "nothing went out");
    }

    #[test]
    fn options_follow_the_config_in_seconds() {
        let cfg = Config::default();
        let o = options(&cfg.adapt, 2000.0);
        assert_eq!(o.decimation, cfg.adapt.decimation);
        assert_eq!(
            o.window_rows as f64,
            (cfg.adapt.window_s * 2000.0 / cfg.adapt.decimation as f64).round()
        );
        assert_eq!(
            o.min_new_rows as f64,
            (cfg.adapt.update_s * 2000.0 / cfg.adapt.decimation as f64).round()
        );
        assert!(estimator(&cfg).is_ok());
    }
}
