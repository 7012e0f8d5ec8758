//! The `status` reply (docs/protocol.md, `status`) as one typed value: the server builds it,
//! the client reads it back, `msmctl status` and `watch` print it. Serialized, it is exactly
//! the object the protocol page documents (the reply adds `ok` and `id`).
//!
//! To extend it, add a field here (a sub-object as its own struct) and to the page's table;
//! a field a newer daemon adds and an older client does not know is ignored on reading, and
//! one an older daemon does not send should be an `Option` with `#[serde(default)]`.

use crate::control::learn::{ActsOn, LearnState, LearnStatus};
use crate::control::Mode;
use crate::daq::DaqCounters;
use crate::model::{HysteresisModel, ModelSource};
use crate::rt::shared::{LoopClock, RealtimeInfo};
use crate::rt::stats::Percentiles;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// The whole `status` object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// The mode the loop runs.
    pub mode: Mode,
    /// The reference as text ([`crate::control::Reference::describe`], SI), `off` in mode
    /// off and in the safe state.
    pub reference: String,
    /// Cycle index of the last sample.
    pub seq: u64,
    /// The reference value of that cycle, m (A in mode `current`).
    pub reference_value: f32,
    /// Measured position of that cycle, m.
    pub position: f32,
    /// F·x, m.
    pub position_filtered: f32,
    /// Commanded current after the limits, A.
    pub current: f32,
    /// The error the PI acts on, m.
    pub error: f32,
    /// Whether a DAQ fault rule put the loop in its safe state (docs/daq.md).
    pub safe_state: bool,
    pub gains: GainsStatus,
    pub limits: LimitsStatus,
    #[serde(rename = "loop")]
    pub loop_: LoopStatus,
    pub log: LogStatus,
    pub daq: DaqStatus,
    pub realtime: RealtimeInfo,
    /// Connections open right now.
    pub clients: usize,
    /// The learning feedforward (docs/control.md §8); absent from daemons before it.
    #[serde(default)]
    pub learn: Option<LearnView>,
    /// What a played trajectory may be (docs/protocol.md, `trajectory`); older
    /// daemons do not send it.
    #[serde(default)]
    pub trajectory: Option<TrajectoryLimits>,
    /// The hysteresis model in force (`None` from a daemon older than the `model`
    /// command).
    #[serde(default)]
    pub model: Option<ModelStatus>,
    /// Online adaptation of the model's weights (docs/control.md §9); absent from daemons
    /// without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapt: Option<AdaptStatus>,
}

/// What the learner does (`status.learn.state`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LearnStateName {
    Off,
    Waiting,
    Learning,
    Holding,
}

impl From<LearnState> for LearnStateName {
    fn from(s: LearnState) -> Self {
        match s {
            LearnState::Off => LearnStateName::Off,
            LearnState::Waiting => LearnStateName::Waiting,
            LearnState::Learning => LearnStateName::Learning,
            LearnState::Holding => LearnStateName::Holding,
        }
    }
}

impl LearnStateName {
    pub fn as_str(self) -> &'static str {
        match self {
            LearnStateName::Off => "off",
            LearnStateName::Waiting => "waiting",
            LearnStateName::Learning => "learning",
            LearnStateName::Holding => "holding",
        }
    }
}

/// `status.learn`: the learner's state (docs/protocol.md, docs/control.md §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnView {
    pub state: LearnStateName,
    /// Where the correction acts (`learn.acts_on`): the unit of `u_learn`.
    pub acts_on: ActsOn,
    /// Whole periods learned since the table was last cleared.
    pub periods: u32,
    /// RMS of the filtered error over the last completed period, µm (`None` before one).
    pub last_rms_um: Option<f64>,
    /// The phase lead in use, s.
    pub lead_s: f64,
    /// The worst phase the lead leaves over the learning band, degrees.
    pub worst_phase_deg: f64,
    /// Why the state is not `learning` (off, waiting, holding), as text; after the
    /// divergence monitor, its finding ("learning off: error grew from …").
    pub reason: Option<String>,
    /// The scale on the PI gains in force: `learn.quiet_gain` once learning has settled,
    /// else 1 (docs/control.md §8.6); 1 from daemons that predate it.
    #[serde(default = "unit_scale")]
    pub feedback_scale: f64,
}

fn unit_scale() -> f64 {
    1.0
}

impl LearnView {
    pub fn new(l: &LearnStatus, acts_on: ActsOn) -> Self {
        Self {
            state: l.state.into(),
            acts_on,
            periods: l.periods,
            last_rms_um: l.last_rms.map(|r| r * 1e6),
            lead_s: l.lead_s,
            worst_phase_deg: l.worst_phase_deg,
            reason: l.reason.map(|r| r.to_string()),
            feedback_scale: l.feedback_scale,
        }
    }

    /// One line: `learning, 12 periods, last 1.52 µm, lead 23.9 ms (13.0°)`, and the
    /// reason when there is one.
    pub fn line(&self) -> String {
        let rms = self.last_rms_um.map_or("no period yet".to_string(), |r| {
            format!("last period {r:.2} µm")
        });
        let mut s = format!(
            "{} on the {}, {} periods, {rms}",
            self.state.as_str(),
            self.acts_on.as_str(),
            self.periods,
        );
        // No lead before the learner first started on a periodic reference.
        if self.lead_s != 0.0 || self.worst_phase_deg != 0.0 {
            s += &format!(
                ", lead {:.1} ms (worst phase {:.1}°)",
                self.lead_s * 1e3,
                self.worst_phase_deg
            );
        }
        if self.feedback_scale > 0.0 && self.feedback_scale < 1.0 {
            s += &format!(", quiet feedback ×{:.2}", self.feedback_scale);
        }
        if let Some(r) = &self.reason {
            s += &format!(" — {r}");
        }
        s
    }
}

/// `status.trajectory`: the bounds of an upload besides `limits` (docs/config.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryLimits {
    /// `control.max_trajectory_points`.
    pub max_points: usize,
    /// Longest pass, s (`learn.max_period_s`).
    pub max_duration_s: f64,
}

/// `status.model`, and the `model_status` of every `model` reply: the hysteresis model in
/// force (docs/protocol.md, `model`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelStatus {
    /// Where it came from.
    pub source: ModelSource,
    /// KP operators in it.
    pub operators: usize,
    /// The first cycle it ran.
    pub since_seq: u64,
    /// Swaps since the daemon started (0: still the model it started with).
    pub changes: u64,
    /// Its κ, m/A.
    pub dc_gain: f64,
}

/// A `model` reply: the model in force after the request, and its status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelReply {
    pub model_status: ModelStatus,
    pub model: HysteresisModel,
}

impl ModelReply {
    /// A `model` reply (with or without `ok` and `id`).
    pub fn from_reply(v: &Value) -> Result<ModelReply, StatusError> {
        Ok(ModelReply::deserialize(v)?)
    }

    /// The reply's fields (the server adds `ok` and `id`).
    pub fn to_map(&self) -> Map<String, Value> {
        match serde_json::to_value(self) {
            Ok(Value::Object(m)) => m,
            other => unreachable!("a model reply serializes to an object, got {other:?}"),
        }
    }
}

/// `status.adapt.state`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AdaptState {
    /// Switched off (`[adapt] enabled = false`, or `adapt off`).
    #[default]
    Off,
    /// On, in a mode that uses the feedforward (ff, 2dof): updates run.
    Adapting,
    /// On, but the mode does not use the feedforward: data is taken, no update runs.
    Paused,
}

impl AdaptState {
    pub fn as_str(self) -> &'static str {
        match self {
            AdaptState::Off => "off",
            AdaptState::Adapting => "adapting",
            AdaptState::Paused => "paused",
        }
    }
}

/// `status.adapt.reasons`: updates that changed nothing, by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct AdaptReasons {
    /// The candidate did not predict the held-out rows better.
    pub not_better: u64,
    /// Too few rows in the window, or too few new ones.
    pub not_enough_data: u64,
    /// The weights in force predict the window at the noise floor.
    pub at_noise_floor: u64,
    /// No operator moved enough (e.g. a constant reference).
    pub nothing_excited: u64,
    /// The solve gave a number that is not finite.
    pub non_finite: u64,
}

impl AdaptReasons {
    pub fn total(&self) -> u64 {
        self.not_better
            + self.not_enough_data
            + self.at_noise_floor
            + self.nothing_excited
            + self.non_finite
    }
}

/// When and why the model's weights last changed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelChange {
    /// `adapt` (an accepted update), `reset` (`adapt reset`), or where a model loaded live
    /// came from (`socket`, `revert`: the estimator started over on it).
    pub source: String,
    /// The cycle from which the loop ran on them.
    pub cycle: u64,
    /// Wall-clock time the estimator saw them in force, ns since the Unix epoch.
    pub unix_ns: u64,
}

/// `status.adapt`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct AdaptStatus {
    /// Switched on.
    pub enabled: bool,
    pub state: AdaptState,
    /// Updates accepted (each handed to the loop).
    pub accepted: u64,
    /// Updates that changed nothing; `reasons` splits them.
    pub rejected: u64,
    pub reasons: AdaptReasons,
    /// RMS error on the held-out rows of the weights in force at the last update that
    /// judged a candidate, m; `None` before it (and after a reset).
    pub held_out_rms_m: Option<f64>,
    /// RMS error of the weights in force on the whole window at the last update, m.
    pub window_rms_m: Option<f64>,
    /// The weights γ the loop's feedforward runs on, one per operator of `[model]`.
    pub weights: Vec<f64>,
    /// Whether those are the commissioned weights (the model the daemon started with).
    pub commissioned: bool,
    /// The last change of the weights in force; `None`: never changed.
    pub last_change: Option<ModelChange>,
    /// Samples taken into rows.
    pub samples: u64,
    /// Samples refused (a failed reading, a value not finite or out of range).
    pub bad_samples: u64,
    /// Breaks in the sample stream (samples lost before they reached the estimator).
    pub gaps: u64,
    /// Weight sets the loop refused (none should ever be).
    pub refused_by_loop: u64,
}

/// `status.gains`: the gains last applied, A/m and A/(m·s), and the feedforward's lead
/// from the config (`control.ff_lead_s`, s; 0 from daemons that predate it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GainsStatus {
    pub kp: f64,
    pub ki: f64,
    #[serde(default)]
    pub ff_lead_s: f64,
}

/// `status.limits`: what commands are checked against (docs/config.md, `[control]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LimitsStatus {
    pub current_max: f64,
    pub position_min: f64,
    pub position_max: f64,
    pub kp_max: f64,
    pub ki_max: f64,
    pub ki_over_kp_max: f64,
    pub max_reference_hz: f64,
    pub slew_a_per_s: f64,
}

/// `status.loop`: the control thread's pace and timing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LoopStatus {
    /// The nominal rate, Hz.
    pub rate_hz: f64,
    pub clock: LoopClock,
    /// Cycles per second over the last whole second; `None` before the first.
    pub measured_rate_hz: Option<f64>,
    pub cycles: u64,
    pub overruns: u64,
    pub missed_periods: u64,
    /// Wake latency percentiles, µs; `None` when the device paces the loop (it waits for
    /// a sample, not for a timer).
    pub wake_latency_us: Option<Percentiles>,
    /// Cycle time percentiles, µs.
    pub cycle_time_us: Percentiles,
    pub running: bool,
}

/// `status.log`: the recorder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogStatus {
    /// The file being written, if recording.
    pub file: Option<String>,
    pub samples: u64,
    pub dropped: u64,
    pub recording: bool,
    /// Why recording stopped by itself, if it did.
    pub error: Option<String>,
    pub total_samples: u64,
    /// Samples the control thread could not queue.
    pub samples_lost: u64,
}

/// `status.daq`: the backend and its counters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DaqStatus {
    /// `mock`, `iio` or `serial`.
    pub backend: String,
    pub faults: DaqCounters,
    /// Failed cycles in a row right now.
    pub consecutive_faults: u32,
}

/// Why a reply could not be read as a [`Status`].
#[derive(Debug, thiserror::Error)]
#[error("the daemon's status does not read: {0}")]
pub struct StatusError(#[from] serde_json::Error);

impl Status {
    /// The reply's fields (the server adds `ok` and `id`).
    pub fn to_map(&self) -> Map<String, Value> {
        match serde_json::to_value(self) {
            Ok(Value::Object(m)) => m,
            // A struct of numbers, strings and options serializes to an object.
            other => unreachable!("status serializes to an object, got {other:?}"),
        }
    }

    /// A `status` reply (with or without `ok` and `id`).
    pub fn from_reply(v: &Value) -> Result<Status, StatusError> {
        Ok(Status::deserialize(v)?)
    }

    /// Whether the mode takes references in amperes.
    pub fn current_mode(&self) -> bool {
        self.mode == Mode::Current
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> Status {
        let p = Percentiles {
            p50: 24.7035,
            p99: 48.8955,
            p999: 205.8235,
            max: 2196.075,
        };
        Status {
            mode: Mode::TwoDof,
            reference: "sine offset=2e-4 amplitude=1e-4 frequency=1".into(),
            seq: 5258,
            reference_value: 2e-4,
            position: 6.162_783_4e-6,
            position_filtered: -9.218_219e-7,
            current: 1.25,
            error: 9.218_219e-7,
            safe_state: false,
            gains: GainsStatus {
                kp: 11300.0,
                ki: 306000.0,
                ff_lead_s: 0.0,
            },
            limits: LimitsStatus {
                current_max: 5.0,
                position_min: 0.0,
                position_max: 4.5e-4,
                kp_max: 1e5,
                ki_max: 1e7,
                ki_over_kp_max: 100.0,
                max_reference_hz: 50.0,
                slew_a_per_s: 1000.0,
            },
            loop_: LoopStatus {
                rate_hz: 2000.0,
                clock: LoopClock::Timer,
                measured_rate_hz: None,
                cycles: 5259,
                overruns: 2,
                missed_periods: 5,
                wake_latency_us: Some(p),
                cycle_time_us: p,
                running: true,
            },
            log: LogStatus {
                file: Some("/tmp/logs/msmd-20261215-061053.mcap".into()),
                samples: 5258,
                dropped: 0,
                recording: true,
                error: None,
                total_samples: 5258,
                samples_lost: 0,
            },
            daq: DaqStatus {
                backend: "mock".into(),
                faults: DaqCounters {
                    timeouts: 3,
                    ..DaqCounters::default()
                },
                consecutive_faults: 0,
            },
            realtime: RealtimeInfo {
                cpu: Some(1),
                ..RealtimeInfo::default()
            },
            clients: 2,
            learn: Some(LearnView {
                state: LearnStateName::Off,
                acts_on: ActsOn::Target,
                periods: 7,
                last_rms_um: Some(6.0),
                lead_s: 0.5,
                worst_phase_deg: 13.0,
                reason: Some("learning off: error grew from 1.8 to 6.0 µm over 5 periods".into()),
                feedback_scale: 1.0,
            }),
            trajectory: Some(TrajectoryLimits {
                max_points: 100_000,
                max_duration_s: 10.0,
            }),
            model: Some(ModelStatus {
                source: ModelSource::Socket,
                operators: 3,
                since_seq: 4000,
                changes: 1,
                dc_gain: 8.378e-5,
            }),
            adapt: Some(AdaptStatus {
                enabled: true,
                state: AdaptState::Adapting,
                accepted: 3,
                rejected: 2,
                reasons: AdaptReasons {
                    not_better: 1,
                    nothing_excited: 1,
                    ..AdaptReasons::default()
                },
                held_out_rms_m: Some(4.1e-6),
                window_rms_m: Some(5.2e-6),
                weights: vec![1.0, 0.5, 0.25],
                commissioned: false,
                last_change: Some(ModelChange {
                    source: "adapt".into(),
                    cycle: 4000,
                    unix_ns: 1_700_000_000_000_000_000,
                }),
                samples: 5000,
                bad_samples: 0,
                gaps: 0,
                refused_by_loop: 0,
            }),
        }
    }

    #[test]
    fn status_round_trips_through_the_reply() {
        let s = example();
        let mut reply = s.to_map();
        reply.insert("ok".into(), Value::Bool(true));
        reply.insert("id".into(), Value::from(1));
        let back = Status::from_reply(&Value::Object(reply)).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn the_wire_form_has_the_documented_keys() {
        let m = example().to_map();
        let keys: Vec<&str> = m.keys().map(String::as_str).collect();
        let documented = [
            "mode",
            "reference",
            "seq",
            "reference_value",
            "position",
            "position_filtered",
            "current",
            "error",
            "safe_state",
            "gains",
            "limits",
            "loop",
            "log",
            "daq",
            "realtime",
            "clients",
            "learn",
            "trajectory",
            "model",
            "adapt",
        ];
        for k in documented {
            assert!(keys.contains(&k), "no `{k}` in {keys:?}");
        }
        assert_eq!(keys.len(), documented.len(), "{keys:?}");
        assert_eq!(m["learn"]["state"], "off");
        assert_eq!(m["learn"]["acts_on"], "target");
        assert_eq!(m["learn"]["last_rms_um"], 6.0);
        assert_eq!(m["trajectory"]["max_points"], 100_000);
        // A daemon older than `trajectory` does not send it.
        let mut old = m.clone();
        old.remove("trajectory");
        let back = Status::from_reply(&Value::Object(old)).unwrap();
        assert_eq!(back.trajectory, None);
        assert_eq!(m["model"]["source"], "socket");
        assert_eq!(m["model"]["since_seq"], 4000);
        assert_eq!(m["adapt"]["state"], "adapting");
        assert_eq!(m["adapt"]["reasons"]["not_better"], 1);
        assert_eq!(m["adapt"]["last_change"]["source"], "adapt");
        assert_eq!(m["mode"], "2dof");
        assert_eq!(m["loop"]["clock"], "timer");
        assert_eq!(m["loop"]["measured_rate_hz"], Value::Null);
        assert_eq!(m["loop"]["wake_latency_us"]["p99"], 48.8955);
        assert_eq!(m["log"]["error"], Value::Null);
        assert_eq!(m["daq"]["faults"]["timeouts"], 3);
        assert_eq!(m["realtime"]["cpu"], 1);
        assert_eq!(m["realtime"]["dma_latency_held"], false);
    }

    #[test]
    fn a_status_without_learn_reads_as_an_older_daemon() {
        let mut m = example().to_map();
        m.remove("learn");
        let s = Status::from_reply(&Value::Object(m)).unwrap();
        assert_eq!(s.learn, None);
    }

    #[test]
    fn a_status_of_a_daemon_without_the_model_command_still_reads() {
        let mut m = example().to_map();
        m.remove("model");
        let back = Status::from_reply(&Value::Object(m)).unwrap();
        assert_eq!(back.model, None);
    }

    #[test]
    fn a_model_reply_round_trips() {
        let r = ModelReply {
            model_status: example().model.unwrap(),
            model: HysteresisModel::from_config(&crate::config::ModelConfig::default()),
        };
        let mut m = r.to_map();
        m.insert("ok".into(), Value::Bool(true));
        assert_eq!(ModelReply::from_reply(&Value::Object(m)).unwrap(), r);
    }

    #[test]
    fn a_status_without_adapt_reads_as_none() {
        let mut m = example().to_map();
        m.remove("adapt");
        let back = Status::from_reply(&Value::Object(m)).unwrap();
        assert_eq!(back.adapt, None);
    }

    #[test]
    fn a_reply_that_is_not_a_status_is_refused_with_the_reason() {
        let mut m = example().to_map();
        m.remove("loop");
        let e = Status::from_reply(&Value::Object(m)).unwrap_err();
        assert!(e.to_string().contains("loop"), "{e}");
    }
}
