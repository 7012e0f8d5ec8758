//! Commissioning on a running daemon (docs/control.md §9, docs/cli.md `commission`): what
//! `msmctl commission` needs besides the socket — the daemon checked before anything
//! moves, the excitations as [`ExcitationPlan`]s, the recorded runs read back into
//! quasi-static rows, the closed-loop trial of the shortlisted candidates and its score,
//! the report as data (printed as a table or JSON) and the `[model]` TOML it writes.
//!
//! The trial scores a candidate on the *filtered* tracking error: the reference passed
//! through the loop's own measurement filter F (docs/control.md §4) against the filtered
//! position F·x, so that the sensor noise, which F removes, does not decide and the
//! filter's lag, common to both, cancels. Where the backend knows the true position (the
//! mock rig's `position_true`), the raw reference against it is reported too.
//!
//! Every trial also carries the error against the true position *estimated from the
//! sensor* ([`super::true_error`]), which needs no truth: `--tune` chooses the gains by
//! it, running the chosen model at a few margin-checked gain sets ([`gain_candidates`],
//! docs/control.md §9 "Gains from the rig").

use std::path::Path;

use serde::Serialize;

use super::commission::{CandidateScore, CommissionReport, Excitation};
use super::current_run::{read_current_run, CurrentRunError};
use super::excitation::{DaemonLimits, ExcitationError, ExcitationPlan};
use super::identify::{
    quasi_static, quasi_static_delay, FitError, HysteresisFit, IdentifyError, QuasiStatic,
    QuasiStaticOptions,
};
use super::margins::MarginsReport;
use super::true_error::{self, TrueErrorEstimate};
use super::tune::Tuning;
use crate::config::{Config, ModelConfig, CURRENT_LIMIT_A, FF_LEAD_MAX_S};
use crate::control::{LowPass, Mode, Reference, ReferenceBounds};
use crate::ipc::client::{Client, ClientError};
use crate::ipc::protocol::ErrorCode;
use crate::ipc::Status;
use crate::log::reader::LogReader;
use crate::log::LogError;
use crate::model::{HysteresisModel, PlantModel};

/// Periods at the start of a trial that are not scored: the loop settles from the
/// approach ramp onto the periodic reference.
pub const TRIAL_SKIP_PERIODS: f64 = 1.0;

/// Rate of the approach ramp to the trial reference's start and of the ramp back, m/s
/// (200 µm in 0.4 s).
pub const TRIAL_APPROACH_M_PER_S: f64 = 5e-4;

/// The band of the true-error estimate, in multiples of the loop's filter corner: the
/// loop's complementary sensitivity has died out there (docs/control.md §9, "Gains from
/// the rig"; 50 Hz for the default 10 Hz filter).
pub const ESTIMATE_BAND_PER_FILTER_HZ: f64 = 5.0;

/// The gain sets `--tune` runs on the rig: the margin-tuned gains scaled by these.
pub const GAIN_SCALES: [f64; 4] = [1.0, 0.75, 0.55, 0.4];

/// Why commissioning on a daemon cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum CommissionRunError {
    #[error(
        "the daemon is in mode `{0}`: commissioning drives it in `current` and `2dof` from mode \
         `off` or `current` (msmctl stop first, if nothing else is using it)"
    )]
    WrongMode(Mode),
    #[error("the daemon is in its safe state (a DAQ fault): clear it first (msmctl stop, then check the DAQ)")]
    SafeState,
    #[error("the daemon's control loop is not running")]
    NotRunning,
    #[error(
        "this connection has read-only access to the daemon ({0}); commissioning needs full access"
    )]
    ReadOnly(String),
    #[error(
        "this daemon cannot load a model over its socket ({0}); run without the trial \
         (--no-trial), or upgrade msmd"
    )]
    NoModelCommand(String),
    #[error("the {what} excitation: {error}")]
    Excitation {
        what: &'static str,
        error: super::commission::CommissionError,
    },
    #[error(transparent)]
    Limits(#[from] ExcitationError),
    #[error("the trial reference {reference}: {why}")]
    BadTrial { reference: String, why: String },
    #[error("the {what} run spans {files} log files (the log rotated by size); raise log.max_file_mb on the daemon")]
    Rotated { what: &'static str, files: usize },
    #[error("the {what} run: {error}")]
    Run {
        what: &'static str,
        error: CurrentRunError,
    },
    #[error("the {what} run: {error}")]
    Rows {
        what: &'static str,
        error: IdentifyError,
    },
    #[error("the trial log {path}: {why}")]
    TrialLog { path: String, why: String },
    #[error(transparent)]
    Log(#[from] LogError),
    #[error(transparent)]
    Client(#[from] ClientError),
}

/// The daemon's state, checked before anything moves: mode `off` or `current`, not in
/// its safe state, its loop running; returns its limits.
pub fn check_daemon(status: &Status) -> Result<DaemonLimits, CommissionRunError> {
    if status.safe_state {
        return Err(CommissionRunError::SafeState);
    }
    if !matches!(status.mode, Mode::Off | Mode::Current) {
        return Err(CommissionRunError::WrongMode(status.mode));
    }
    if !status.loop_.running {
        return Err(CommissionRunError::NotRunning);
    }
    Ok(DaemonLimits::from_status(status)?)
}

/// Whether this connection may command the daemon: the gains it runs, sent back
/// unchanged (a member of the read-only group is refused with `not_allowed`).
pub fn check_access(client: &mut Client, status: &Status) -> Result<(), CommissionRunError> {
    match client.set_gains(status.gains.kp, status.gains.ki) {
        Ok(_) => Ok(()),
        Err(e) if e.code() == Some(ErrorCode::NotAllowed) => {
            Err(CommissionRunError::ReadOnly(e.to_string()))
        }
        Err(e) => Err(e.into()),
    }
}

/// The model the daemon runs (`model show`, docs/protocol.md), which also tells that it
/// has the `model` command the trial needs.
pub fn daemon_model(client: &mut Client) -> Result<HysteresisModel, CommissionRunError> {
    match client.show_model() {
        Ok(r) => Ok(r.model),
        Err(e) if e.code() == Some(ErrorCode::UnknownCommand) => {
            Err(CommissionRunError::NoModelCommand(e.to_string()))
        }
        Err(e) => Err(e.into()),
    }
}

/// The bounds a current-mode excitation is checked against: 0 .. current_max, the
/// loop rate and the daemon's `max_reference_hz`.
pub fn current_bounds(lim: &DaemonLimits) -> ReferenceBounds {
    ReferenceBounds::new(
        0.0,
        excitation_top(lim),
        "A",
        lim.rate_hz,
        lim.max_reference_hz.unwrap_or(f64::INFINITY),
    )
}

/// The bounds a position reference is checked against: the daemon's position limits,
/// its loop rate and `max_reference_hz`.
pub fn position_bounds(status: &Status) -> ReferenceBounds {
    let l = &status.limits;
    ReferenceBounds::new(
        l.position_min,
        l.position_max,
        "m",
        status.loop_.rate_hz,
        l.max_reference_hz,
    )
}

/// A commissioning excitation as a plan `run_plan` runs in mode `current`: its ramps,
/// then back to 0 A at the same rate.
pub fn excitation_plan(e: &Excitation) -> ExcitationPlan {
    ExcitationPlan {
        kind: "hysteresis",
        steps: e.references(),
        return_rate: e.rate_a_per_s,
    }
}

/// The current-mode run recorded in `files` (one file) reduced to quasi-static rows
/// with the plant of `model` (κ and the lag, docs/control.md §9).
pub fn rows_from_log(
    what: &'static str,
    files: &[String],
    model: &ModelConfig,
    rows: usize,
) -> Result<(QuasiStatic, Option<String>), CommissionRunError> {
    let [file] = files else {
        return Err(CommissionRunError::Rotated {
            what,
            files: files.len(),
        });
    };
    let run = read_current_run(Path::new(file))
        .map_err(|error| CommissionRunError::Run { what, error })?;
    let plant = PlantModel::from_config(model);
    let qs = quasi_static(
        &run.current,
        &run.position,
        run.rate_hz,
        &QuasiStaticOptions {
            dc_gain: model.dc_gain,
            delay_samples: quasi_static_delay(&plant, run.rate_hz),
            rows,
        },
    )
    .map_err(|error| CommissionRunError::Rows { what, error })?;
    Ok((qs, run.warning))
}

/// The closed-loop trial: a periodic position reference of whole periods, run in
/// `2dof` after a ramp to its start, scored after [`TRIAL_SKIP_PERIODS`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    /// The periodic reference with its `cycles` set.
    pub reference: Reference,
    pub period_s: f64,
    pub periods: f64,
}

impl Trial {
    /// `reference` (a `sine` or `triangle` in metres) for `periods` periods, checked
    /// against the daemon's position bounds ([`position_bounds`]).
    pub fn new(
        reference: Reference,
        periods: u32,
        bounds: &ReferenceBounds,
    ) -> Result<Trial, CommissionRunError> {
        let bad = |why: String| CommissionRunError::BadTrial {
            reference: reference.describe(),
            why,
        };
        let periods = f64::from(periods);
        if periods < TRIAL_SKIP_PERIODS + 1.0 {
            return Err(bad(format!(
                "{periods} periods: at least {} are needed (the first is not scored)",
                TRIAL_SKIP_PERIODS + 1.0
            )));
        }
        let reference = match reference {
            Reference::Sine {
                offset,
                amplitude,
                frequency,
                ..
            } => Reference::Sine {
                offset,
                amplitude,
                frequency,
                cycles: Some(periods),
            },
            Reference::Triangle {
                offset,
                amplitude,
                frequency,
                ..
            } => Reference::Triangle {
                offset,
                amplitude,
                frequency,
                cycles: Some(periods),
            },
            _ => return Err(bad("must be a sine or a triangle".into())),
        };
        let period_s = reference
            .period()
            .ok_or_else(|| bad("has no period".into()))?;
        let trial = Trial {
            reference,
            period_s,
            periods,
        };
        for r in trial
            .plan()
            .steps
            .iter()
            .chain([&trial.plan().return_ramp()])
        {
            r.check(bounds).map_err(|v| bad(v.to_string()))?;
        }
        Ok(trial)
    }

    /// A ramp to the reference's start, the reference; the plan's return ramp goes to
    /// 0 m before mode `off`.
    pub fn plan(&self) -> ExcitationPlan {
        let start = self.reference.value_at(0.0, 0.0);
        ExcitationPlan {
            kind: "trial",
            steps: vec![
                Reference::Ramp {
                    value: start,
                    rate: TRIAL_APPROACH_M_PER_S,
                },
                self.reference,
            ],
            return_rate: TRIAL_APPROACH_M_PER_S,
        }
    }
}

/// RMS and largest absolute error, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackingError {
    pub rms_m: f64,
    pub max_m: f64,
}

impl TrackingError {
    fn of(errors: impl Iterator<Item = f64>) -> Option<TrackingError> {
        let (mut n, mut sq, mut max) = (0usize, 0.0, 0.0_f64);
        for e in errors {
            if !e.is_finite() {
                return None;
            }
            n += 1;
            sq += e * e;
            max = max.max(e.abs());
        }
        (n > 0).then(|| TrackingError {
            rms_m: (sq / n as f64).sqrt(),
            max_m: max,
        })
    }
}

/// How one candidate tracked the trial reference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrialScore {
    /// Index into the report's candidates; `None`: the daemon's own model, the baseline.
    pub candidate: Option<usize>,
    pub label: String,
    /// F·x* − F·x over the scored periods.
    pub filtered: TrackingError,
    /// x* − x_true, where the backend knows the true position (the mock rig).
    pub truth: Option<TrackingError>,
    /// x* − x_true estimated from the sensor alone ([`super::true_error`]) over the
    /// scored span less the estimate's filter reach at its end (0.1 s for a 10 Hz
    /// filter); `None` when the span is too short for the filter.
    pub estimated: Option<TrueErrorEstimate>,
    /// Samples scored.
    pub samples: usize,
    /// The trial's log file.
    pub file: String,
}

/// Score the trial recorded in `file`: the samples from the cycle the trial reference
/// took effect (its `applied` event) for its duration, the first
/// [`TRIAL_SKIP_PERIODS`] skipped; the reference filtered by F at `filter_hz` from the
/// first recorded sample on, as the loop filters the position.
pub fn score_trial(
    file: &str,
    trial: &Trial,
    filter_hz: f64,
    candidate: Option<usize>,
    label: String,
) -> Result<TrialScore, CommissionRunError> {
    let bad = |why: String| CommissionRunError::TrialLog {
        path: file.to_string(),
        why,
    };
    let log = LogReader::open(Path::new(file))?;
    let rate = log.meta().rate_hz;
    if !(rate.is_finite() && rate > 0.0) {
        return Err(bad("the metadata holds no rate".into()));
    }
    let kind = trial.reference.kind();
    let start = log
        .events()?
        .into_iter()
        .filter(|(_, e)| e["event"] == "applied" && e["command"]["cmd"] == kind)
        .filter_map(|(_, e)| e["seq"].as_u64())
        .next_back()
        .ok_or_else(|| bad(format!("no `applied` event of the `{kind}` reference")))?;
    let from = start + (TRIAL_SKIP_PERIODS * trial.period_s * rate).round() as u64;
    let to = start + (trial.periods * trial.period_s * rate).floor() as u64;
    let mut f = LowPass::new(filter_hz, 1.0 / rate);
    let mut first = true;
    let (mut filtered, mut truth) = (Vec::new(), Vec::new());
    let band = estimate_band_hz(filter_hz, rate);
    let reach = true_error::fir_reach(rate, band) as u64;
    // x* − y from the reference's first cycle to the end of the scored span.
    let mut measured = Vec::new();
    let mut last_seq = None;
    for s in log.samples() {
        let s = s?;
        if s.mode != Mode::TwoDof {
            continue;
        }
        if let Some(l) = last_seq {
            if s.seq != l + 1 && s.seq > from && s.seq <= to {
                return Err(bad(format!(
                    "samples {} .. {} are missing (the log has a gap)",
                    l + 1,
                    s.seq - 1
                )));
            }
        }
        last_seq = Some(s.seq);
        let r = f64::from(s.reference);
        if first {
            f.settle_at(r);
            first = false;
        }
        let fr = f.filter(r);
        if s.seq >= from && s.seq < to {
            filtered.push(fr - f64::from(s.position_filtered));
            truth.push(r - f64::from(s.position_true));
        }
        if s.seq >= start && s.seq < to && s.seq == start + measured.len() as u64 {
            measured.push(r - f64::from(s.position));
        }
    }
    let expected = (to - from) as usize;
    if filtered.len() < expected {
        return Err(bad(format!(
            "{} of the trial's {expected} scored samples are in the log",
            filtered.len()
        )));
    }
    let filtered_err =
        TrackingError::of(filtered.iter().copied()).ok_or_else(|| bad("a NaN position".into()))?;
    // The filter reads `reach` samples past each scored one: the estimate's span ends
    // that much before the trial's (the log may end with it).
    let scored = (from - start) as usize..(to - start).saturating_sub(reach) as usize;
    let estimated = true_error::estimate(&measured, scored, rate, band).ok();
    Ok(TrialScore {
        candidate,
        label,
        filtered: filtered_err,
        truth: TrackingError::of(truth.iter().copied()),
        estimated,
        samples: filtered.len(),
        file: file.to_string(),
    })
}

/// The trial's winner among the candidates (the baseline does not compete): the lowest
/// filtered RMS (index into `trials`) and why.
pub fn trial_winner(trials: &[TrialScore]) -> Option<(usize, String)> {
    let mut order: Vec<usize> = (0..trials.len())
        .filter(|&i| trials[i].candidate.is_some())
        .collect();
    order.sort_by(|&a, &b| {
        trials[a]
            .filtered
            .rms_m
            .total_cmp(&trials[b].filtered.rms_m)
    });
    let &best = order.first()?;
    let w = &trials[best];
    let next = order
        .get(1)
        .map(|&i| {
            format!(
                "; next {} at {:.2} um",
                trials[i].label,
                trials[i].filtered.rms_m * 1e6
            )
        })
        .unwrap_or_default();
    Some((
        best,
        format!(
            "{} tracks the trial reference best: filtered RMS {:.2} um{next}",
            w.label,
            w.filtered.rms_m * 1e6
        ),
    ))
}

/// The band of the true-error estimate for a loop filter of `filter_hz` at `rate_hz`.
pub fn estimate_band_hz(filter_hz: f64, rate_hz: f64) -> f64 {
    (ESTIMATE_BAND_PER_FILTER_HZ * filter_hz).min(0.4 * rate_hz)
}

/// PI gains `--tune` tries on the rig, and the margins of the loop with them and the
/// chosen model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GainCandidate {
    pub label: String,
    pub kp: f64,
    pub ki: f64,
    /// The worst phase margin over the model's slopes (and g = 1), degrees.
    pub phase_margin_deg: Option<f64>,
    /// The worst gain margin there, dB.
    pub gain_margin_db: Option<f64>,
}

/// The gain sets to run on the rig for the chosen model (`chosen`, its `[control]` the
/// daemon's gains and limits): the daemon's own gains, then the margin-tuned gains
/// (`tuned`) scaled by [`GAIN_SCALES`] — both gains together, so the PI keeps its shape.
/// A scaled set is kept only if the loop is stable at every slope of the model with no
/// margin under the warning thresholds (`msmctl margins`, docs/control.md §6) and the
/// daemon's gain limits admit it; the daemon's own gains are the baseline and always run.
pub fn gain_candidates(chosen: &Config, tuned: &Tuning) -> Vec<GainCandidate> {
    let c = &chosen.control;
    let of = |label: String, kp: f64, ki: f64| {
        let mut cfg = chosen.clone();
        cfg.control.kp = kp;
        cfg.control.ki = ki;
        let m = super::margins::report(&cfg);
        let ok = m.stable && m.warnings.is_empty();
        let candidate = GainCandidate {
            label,
            kp,
            ki,
            phase_margin_deg: m.sweep.phase_margin_deg,
            gain_margin_db: m.sweep.gain_margin_db,
        };
        (candidate, ok)
    };
    let mut out = vec![of("daemon's gains".into(), c.kp, c.ki).0];
    for s in GAIN_SCALES {
        let (kp, ki) = (tuned.kp * s, tuned.ki * s);
        if kp > c.kp_max || ki > c.ki_max || ki > c.ki_over_kp_max * kp {
            continue;
        }
        let (candidate, ok) = of(format!("tuned x{s}"), kp, ki);
        if ok {
            out.push(candidate);
        }
    }
    out
}

/// One gain set's run of the trial reference with the chosen model.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GainTrial {
    pub gains: GainCandidate,
    pub score: TrialScore,
}

/// The gain trial's winner (index into `trials`) and why: the lowest true-position
/// error estimated from the sensor; `None` when no trial has an estimate.
pub fn gain_winner(trials: &[GainTrial]) -> Option<(usize, String)> {
    let est = |t: &GainTrial| t.score.estimated.map(|e| e.rms_m);
    let (best, rms) = trials
        .iter()
        .enumerate()
        .filter_map(|(i, t)| est(t).map(|e| (i, e)))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let w = &trials[best];
    let baseline = trials
        .first()
        .and_then(|t| est(t).map(|e| format!("; the daemon's gains {:.2} um", e * 1e6)))
        .unwrap_or_default();
    Some((
        best,
        format!(
            "{} (kp {:.0}, ki {:.0}) has the lowest error against the true position estimated \
             from the sensor: {:.2} um{baseline}",
            w.gains.label,
            w.gains.kp,
            w.gains.ki,
            rms * 1e6
        ),
    ))
}

/// The feedforward lead to propose for `cfg`'s plant (docs/control.md §3, "The lead"):
/// its dead time, the group delay a1/a0 of its second-order block and the feedforward
/// integrator's 1/K, rounded to whole cycles and at most [`FF_LEAD_MAX_S`].
pub fn proposed_lead_s(cfg: &Config) -> f64 {
    let m = &cfg.model;
    let delay = m.delay_s + m.plant_a1 / m.plant_a0 + 1.0 / cfg.control.ff_gain;
    let ts = 1.0 / cfg.loop_.rate_hz;
    let lead = (delay / ts).round() * ts;
    if lead.is_finite() {
        lead.clamp(0.0, FF_LEAD_MAX_S)
    } else {
        0.0
    }
}

/// A fit as the model the daemon loads and a `[model]` table holds.
pub fn hysteresis_model(fit: &HysteresisFit) -> HysteresisModel {
    HysteresisModel {
        dc_gain: fit.dc_gain,
        alpha: fit.alpha.clone(),
        beta: fit.beta.clone(),
        gamma: fit.gamma.clone(),
        m: fit.m.clone(),
    }
}

/// One candidate row of the report, errors in metres.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateRow {
    pub label: String,
    pub points: usize,
    pub smoothness: f64,
    /// Flank width in half grid steps (1: tiling).
    pub flank: f64,
    pub operators: usize,
    pub training: FitError,
    pub validation: FitError,
}

impl CandidateRow {
    fn of(c: &CandidateScore) -> Self {
        CandidateRow {
            label: c.candidate.label(),
            points: c.candidate.points,
            smoothness: c.candidate.smoothness,
            flank: c.candidate.flank,
            operators: c.operators,
            training: c.training,
            validation: c.validation,
        }
    }
}

/// Everything `msmctl commission` found, as printed and as `--json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CommissionSummary {
    /// UTC, RFC 3339.
    pub date: String,
    pub socket: String,
    pub backend: String,
    pub training_s: f64,
    pub validation_s: f64,
    pub training_log: String,
    pub validation_log: String,
    pub candidates: Vec<CandidateRow>,
    pub seed_training: FitError,
    pub seed_validation: FitError,
    /// Index into `candidates`: the validation winner.
    pub validation_winner: usize,
    pub validation_reason: String,
    /// The closed-loop trials, in the shortlist's order (empty without the trial).
    pub trials: Vec<TrialScore>,
    /// Index into `candidates`: the model chosen (the trial's winner, else the
    /// validation winner).
    pub winner: usize,
    pub reason: String,
    pub model: HysteresisFit,
    /// The loop's margins with the daemon's gains and the chosen model.
    pub margins: MarginsReport,
    /// Gains proposed for the chosen model by their margins (`--tune`).
    pub tuning: Option<Tuning>,
    /// `--tune`: the gain sets run on the rig with the chosen model.
    pub gain_trials: Vec<GainTrial>,
    /// `--tune`: index into `gain_trials` of the gains proposed, and why.
    pub gain_winner: Option<usize>,
    pub gain_reason: Option<String>,
    /// `--tune`: the feedforward lead proposed for the plant, s (`control.ff_lead_s`),
    /// and the daemon's own.
    pub lead_s: Option<f64>,
    pub daemon_lead_s: f64,
    /// Whether the chosen model was left loaded in the daemon.
    pub applied: bool,
    /// Wall time of the whole run, s.
    pub wall_s: f64,
}

impl CommissionSummary {
    /// The candidate columns and the trials from a report.
    pub fn rows(report: &CommissionReport) -> Vec<CandidateRow> {
        report.candidates.iter().map(CandidateRow::of).collect()
    }

    /// "; trial FILTERED, TRUTH" (µm) for the trial of `candidate` (`None`: the daemon's
    /// own model), empty when it had none: a row's tail in [`Self::toml`]'s comment.
    fn trial_note(&self, candidate: Option<usize>) -> String {
        self.trials
            .iter()
            .find(|t| t.candidate == candidate)
            .map(|t| {
                format!(
                    "; trial {:.2}, {}",
                    t.filtered.rms_m * 1e6,
                    t.truth
                        .map(|e| format!("{:.2}", e.rms_m * 1e6))
                        .unwrap_or_else(|| "-".into())
                )
            })
            .unwrap_or_default()
    }

    /// The chosen model as a `[model]` table of the hysteresis keys under a comment block
    /// saying where it came from: a `[model] file`, or the hysteresis part of an inline
    /// `[model]` (docs/config.md).
    pub fn toml(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!(
            "# msmctl commission, {} — daemon at {} ({} backend)\n",
            self.date, self.socket, self.backend
        ));
        s.push_str(&format!(
            "# training {:.1} s ({}), validation {:.1} s ({})\n",
            self.training_s, self.training_log, self.validation_s, self.validation_log
        ));
        s.push_str("# errors in um: training rms, validation rms; trial filtered rms, truth rms\n");
        for (i, c) in self.candidates.iter().enumerate() {
            let trial = self.trial_note(Some(i));
            let mark = if i == self.winner { "  <- winner" } else { "" };
            s.push_str(&format!(
                "#   {:<20} {:>4} ops  {:>8.2} {:>8.2}{trial}{mark}\n",
                c.label,
                c.operators,
                c.training.rms_m * 1e6,
                c.validation.rms_m * 1e6
            ));
        }
        let seed_trial = self.trial_note(None);
        s.push_str(&format!(
            "#   {:<20}          {:>8.2} {:>8.2}{seed_trial}\n",
            "seed [model]",
            self.seed_training.rms_m * 1e6,
            self.seed_validation.rms_m * 1e6
        ));
        s.push_str(&format!("# validation: {}\n", self.validation_reason));
        s.push_str(&format!("# winner: {}\n", self.reason));
        if let Some(w) = self.gain_winner {
            s.push_str("# gains run on the rig with the winner, um: filtered rms; truth estimated from the sensor\n");
            for (i, t) in self.gain_trials.iter().enumerate() {
                let mark = if i == w { "  <- proposed" } else { "" };
                s.push_str(&format!(
                    "#   {:<16} kp {:>8.1} ki {:>10.1}  {:>6.2} {:>6}{mark}\n",
                    t.gains.label,
                    t.gains.kp,
                    t.gains.ki,
                    t.score.filtered.rms_m * 1e6,
                    t.score
                        .estimated
                        .map(|e| format!("{:.2}", e.rms_m * 1e6))
                        .unwrap_or_else(|| "-".into())
                ));
            }
            let g = &self.gain_trials[w].gains;
            s.push_str(&format!(
                "# proposed [control]: kp = {:.1}, ki = {:.1} (msmctl gains --kp {:.1} --ki {:.1})\n",
                g.kp, g.ki, g.kp, g.ki
            ));
        }
        if let Some(l) = self.lead_s {
            s.push_str(&format!(
                "# proposed [control]: ff_lead_s = {l} (the plant's delay; the daemon runs {})\n",
                self.daemon_lead_s
            ));
        }
        s.push_str(&hysteresis_model(&self.model).to_toml_table());
        s
    }
}

/// The chosen fit as the config's `[model]` (the plant of `base`).
pub fn model_config(base: &ModelConfig, fit: &HysteresisFit) -> ModelConfig {
    let mut m = base.clone();
    hysteresis_model(fit).apply_to(&mut m);
    m
}

/// The highest current a commissioning excitation may reach: the daemon's limit, never
/// above the amplifier's.
pub fn excitation_top(lim: &DaemonLimits) -> f64 {
    lim.current_max.min(CURRENT_LIMIT_A)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::commission::{commission, Candidate, ExcitationSpec, SelectOptions};
    use crate::config::Config;

    #[test]
    fn trial_errors_are_rms_and_max_and_a_nan_is_refused() {
        let e = TrackingError::of([3.0, -4.0].into_iter()).unwrap();
        assert!((e.rms_m - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(e.max_m, 4.0);
        assert!(TrackingError::of([1.0, f64::NAN].into_iter()).is_none());
        assert!(TrackingError::of(std::iter::empty()).is_none());
    }

    fn score(candidate: usize, rms: f64) -> TrialScore {
        TrialScore {
            candidate: Some(candidate),
            label: format!("c{candidate}"),
            filtered: TrackingError {
                rms_m: rms,
                max_m: 2.0 * rms,
            },
            truth: None,
            estimated: None,
            samples: 10,
            file: String::new(),
        }
    }

    #[test]
    fn the_proposed_lead_is_the_plants_delay_in_whole_cycles_inside_its_limit() {
        let mut cfg = Config::default();
        let m = &cfg.model;
        let delay = m.delay_s + m.plant_a1 / m.plant_a0 + 1.0 / cfg.control.ff_gain;
        let lead = proposed_lead_s(&cfg);
        let cycles = lead * cfg.loop_.rate_hz;
        assert!((cycles - cycles.round()).abs() < 1e-9, "{lead}");
        assert!(
            (lead - delay).abs() <= 0.5 / cfg.loop_.rate_hz,
            "{lead} against {delay}"
        );
        cfg.model.delay_s = 1.0;
        assert_eq!(proposed_lead_s(&cfg), FF_LEAD_MAX_S);
    }

    #[test]
    fn the_gain_winner_is_the_lowest_estimate_and_a_trial_without_one_never_wins() {
        let trial = |label: &str, est: Option<f64>| GainTrial {
            gains: GainCandidate {
                label: label.into(),
                kp: 1.0,
                ki: 2.0,
                phase_margin_deg: None,
                gain_margin_db: None,
            },
            score: TrialScore {
                estimated: est.map(|rms_m| TrueErrorEstimate {
                    rms_m,
                    noise_m: 8e-6,
                    band_hz: 50.0,
                }),
                ..score(0, 1e-6)
            },
        };
        let t = [
            trial("own", Some(2e-6)),
            trial("a", None),
            trial("b", Some(1.5e-6)),
            trial("c", Some(1.7e-6)),
        ];
        let (w, why) = gain_winner(&t).unwrap();
        assert_eq!(w, 2);
        assert!(why.starts_with("b (kp 1, ki 2)"), "{why}");
        assert!(why.contains("the daemon's gains 2.00 um"), "{why}");
        assert!(gain_winner(&[trial("a", None)]).is_none());
        assert!(gain_winner(&[]).is_none());
    }

    #[test]
    fn gain_candidates_start_with_the_daemons_and_keep_only_sets_with_margins() {
        use crate::analysis::tune::{tune, TuneTarget};
        let cfg = Config::default();
        let t = tune(&cfg, &TuneTarget::DEFAULT).unwrap();
        let c = gain_candidates(&cfg, &t);
        assert_eq!((c[0].kp, c[0].ki), (cfg.control.kp, cfg.control.ki));
        assert!(c.len() > 1 && c.len() <= GAIN_SCALES.len() + 1);
        for g in &c[1..] {
            assert!(g.phase_margin_deg.is_none_or(|p| p >= 45.0), "{g:?}");
            assert!(g.gain_margin_db.is_none_or(|d| d >= 6.0), "{g:?}");
            assert!((g.ki / g.kp - t.ki / t.kp).abs() < 1e-9 * t.ki / t.kp);
        }
        // Gain limits below the tuned gains leave only the sets under them.
        let mut low = cfg.clone();
        low.control.kp_max = 0.6 * t.kp;
        let c = gain_candidates(&low, &t);
        assert!(c[1..].iter().all(|g| g.kp <= low.control.kp_max), "{c:?}");
        assert!(c.len() < GAIN_SCALES.len() + 1);
    }

    #[test]
    fn the_trial_winner_is_the_lowest_filtered_rms() {
        let baseline = TrialScore {
            candidate: None,
            ..score(0, 1e-6)
        };
        let t = [score(4, 3e-6), score(1, 2e-6), baseline, score(7, 5e-6)];
        // The baseline tracks best here, but only candidates win.
        let (w, why) = trial_winner(&t).unwrap();
        assert_eq!(w, 1);
        assert!(why.starts_with("c1 tracks"), "{why}");
        assert!(why.contains("next c4 at 3.00 um"), "{why}");
        assert!(trial_winner(&[]).is_none());
    }

    #[test]
    fn the_written_model_parses_as_config_and_carries_the_fit() {
        use crate::analysis::identify::{synthetic_run, QuasiStaticOptions};
        use crate::model::KpHysteresis;
        let cfg = Config::default();
        let plant = PlantModel::from_config(&cfg.model);
        let rows = |spec: ExcitationSpec| {
            let u = spec.design().unwrap().samples(2000.0);
            let x = synthetic_run(
                &mut KpHysteresis::from_config(&cfg.model),
                &plant,
                &u,
                2000.0,
                1e-6,
                3,
            );
            quasi_static(
                &u,
                &x,
                2000.0,
                &QuasiStaticOptions {
                    dc_gain: cfg.model.dc_gain,
                    delay_samples: quasi_static_delay(&plant, 2000.0),
                    rows: 300,
                },
            )
            .unwrap()
        };
        let t = rows(ExcitationSpec::training(5.0, 5.0));
        let v = rows(ExcitationSpec::validation(5.0, 5.0));
        let seed = KpHysteresis::from_config(&cfg.model);
        let cands = [Candidate::grid(6, 0.0), Candidate::grid(8, 1e-4)];
        let r = commission(&t, &v, &cands, &seed, &SelectOptions::over(0.0, 5.0)).unwrap();
        let w = r.winner();
        let summary = CommissionSummary {
            date: "2026-12-15T09:00:00Z".into(),
            socket: "/tmp/x.sock".into(),
            backend: "mock".into(),
            training_s: 1.0,
            validation_s: 1.0,
            training_log: "a.mcap".into(),
            validation_log: "b.mcap".into(),
            candidates: CommissionSummary::rows(&r),
            seed_training: r.seed_training,
            seed_validation: r.seed_validation,
            validation_winner: r.winner,
            validation_reason: r.reason(),
            trials: vec![score(r.winner, 2e-6)],
            winner: r.winner,
            reason: "it won".into(),
            model: w.fit.clone(),
            margins: crate::analysis::margins::report(&cfg),
            tuning: None,
            gain_trials: vec![GainTrial {
                gains: GainCandidate {
                    label: "tuned x0.55".into(),
                    kp: 3961.7,
                    ki: 73651.7,
                    phase_margin_deg: Some(90.6),
                    gain_margin_db: Some(17.7),
                },
                score: score(r.winner, 1.2e-6),
            }],
            gain_winner: Some(0),
            gain_reason: Some("the lowest".into()),
            lead_s: Some(0.004),
            daemon_lead_s: 0.0,
            applied: false,
            wall_s: 1.0,
        };
        let text = summary.toml();
        assert!(
            text.contains(
                "# proposed [control]: kp = 3961.7, ki = 73651.7 (msmctl gains --kp 3961.7 --ki 73651.7)"
            ),
            "{text}"
        );
        assert!(
            text.contains("# proposed [control]: ff_lead_s = 0.004"),
            "{text}"
        );
        let parsed = Config::from_toml(&text).unwrap();
        assert_eq!(parsed.model, model_config(&cfg.model, &w.fit));
        // The same text is a `[model] file`.
        assert_eq!(
            HysteresisModel::from_toml(&text).unwrap(),
            hysteresis_model(&w.fit)
        );
        assert!(text.contains("<- winner"), "{text}");
        assert!(text.contains(&w.candidate.label()), "{text}");
        // The comment block is comments only: [model] is the one table.
        assert!(text
            .lines()
            .take_while(|l| !l.starts_with("[model]"))
            .all(|l| l.starts_with('#')));
        let j = serde_json::to_value(&summary).unwrap();
        assert_eq!(j["trials"][0]["filtered"]["rms_m"], 2e-6);
    }

    #[test]
    fn a_trial_must_be_periodic_whole_and_inside_the_position_limits() {
        let c = Config::default().control;
        let bounds = ReferenceBounds::new(
            c.position_min,
            c.position_max,
            "m",
            2000.0,
            c.max_reference_hz,
        );
        let sine = Reference::Sine {
            offset: 200e-6,
            amplitude: 150e-6,
            frequency: 1.0,
            cycles: None,
        };
        let t = Trial::new(sine, 3, &bounds).unwrap();
        assert_eq!(t.periods, 3.0);
        assert_eq!(t.plan().steps.len(), 2);
        let err = |r, n| Trial::new(r, n, &bounds).unwrap_err().to_string();
        assert!(err(sine, 1).contains("at least 2"));
        assert!(err(Reference::Step { value: 1e-4 }, 3).contains("sine or a triangle"));
        let high = Reference::Sine {
            offset: 400e-6,
            amplitude: 150e-6,
            frequency: 1.0,
            cycles: None,
        };
        assert!(err(high, 3).contains("outside"), "{}", err(high, 3));
    }
}
