//! `msmctl commission` (docs/cli.md): from nothing to a validated KP model on a running
//! daemon — the training and validation excitations in mode `current`, the candidate
//! fits, a closed-loop trial of the best few in `2dof`, the winner written as `[model]`
//! and, with `--apply`, left loaded. This module parses the arguments, shows progress
//! and prints; the daemon checks, the trial, its score and the TOML are
//! [`crate::analysis::commission_run`], the fits [`crate::analysis::commission`], the
//! runs [`crate::analysis::experiment`]. Ctrl-C (SIGINT), SIGTERM and SIGHUP end the
//! run with the daemon in mode off at 0 A and its model reverted.

use std::path::PathBuf;
use std::time::{Instant, SystemTime};

use anyhow::{anyhow, bail, Context as _};

use crate::analysis::commission::{
    commission, default_candidates, Candidate, CommissionReport, ExcitationSpec, SelectOptions,
};
use crate::analysis::commission_run::{
    check_access, check_daemon, current_bounds, daemon_model, excitation_plan, excitation_top,
    gain_candidates, gain_winner, hysteresis_model, model_config, position_bounds, proposed_lead_s,
    rows_from_log, score_trial, trial_winner, CommissionSummary, GainCandidate, GainTrial, Trial,
    TrialScore,
};
use crate::analysis::excitation::ExcitationPlan;
use crate::analysis::experiment::{plan_start, run_plan_in};
use crate::analysis::identify::HysteresisFit;
use crate::analysis::margins;
use crate::analysis::tune::{tune, TuneTarget};
use crate::cli::daemon::Connection;
use crate::cli::experiment::{catch_interrupts, interrupted, Progress};
use crate::cli::units::{self, Quantity};
use crate::config::Config;
use crate::control::reference_text::parse_reference;
use crate::control::Mode;
use crate::ipc::client::Client;
use crate::model::KpHysteresis;

/// The trial reference of the demo: a 1 Hz sine 200 ± 150 µm.
const DEMO_TRIAL: &str = "sine:offset=200um,amplitude=150um,frequency=1Hz";

/// Arguments of `msmctl commission`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub conn: Connection,
    /// The daemon's config: the plant (κ, lag) the runs are reduced with and the seed
    /// `[model]` the candidates are compared with (default: /etc/msmd/msmd.toml if it
    /// exists, else the built-in defaults).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Write the chosen model as a `[model]` table with a comment block.
    #[arg(long, value_name = "FILE.toml")]
    pub out: Option<PathBuf>,
    /// Leave the chosen model loaded in the daemon (otherwise its own is reverted).
    #[arg(long)]
    pub apply: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Propose PI gains for the chosen model: tuned for their margins (`msmctl tune` with
    /// its defaults), then, with the trial, the tuned gains and lower ones run on the rig
    /// and the one with the lowest true-position error estimated from the sensor proposed
    /// (docs/control.md §9, "Gains from the rig"); and the feedforward lead for the plant.
    #[arg(long)]
    pub tune: bool,
    /// The closed-loop trial's reference, a sine or triangle in positions.
    #[arg(long, value_name = "REF", default_value = DEMO_TRIAL)]
    pub trial: String,
    /// Periods of the trial reference (the first is not scored).
    #[arg(long, value_name = "N", default_value_t = 4)]
    pub trial_periods: u32,
    /// Candidates tried in the closed-loop trial: the best N of the validation.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub trial_candidates: usize,
    /// Choose on the validation run alone: no closed-loop trial, no model command.
    #[arg(long, conflicts_with = "apply")]
    pub no_trial: bool,
    /// Candidate grids, `POINTS[:SMOOTHNESS[:FLANK]]` comma-separated, e.g. `8,12:1e-4,30:0:3`
    /// (FLANK: the operators' m in half grid steps, default 1; default set: 4 .. 30
    /// points, each with smoothness 0, 1e-5, 1e-4 and 1e-3, and 20, 30, 40 points with
    /// flank 3 and smoothness 0 and 1e-4).
    #[arg(long, value_name = "LIST")]
    pub candidates: Option<String>,
    /// Slope of every excitation ramp. The default 2 A/s keeps both runs under 2 minutes
    /// and the rows quasi-static (docs/control.md §9, "Wall time").
    #[arg(long, value_name = "RATE", default_value = "2A/s")]
    pub rate: String,
    /// Nested triangles of the training excitation (the validation has half).
    #[arg(long, value_name = "N", default_value_t = 6)]
    pub nested: usize,
    /// First-order reversal curves of the training excitation (the validation has 3/8).
    #[arg(long, value_name = "N", default_value_t = 8)]
    pub curves: usize,
    /// Random reversals of the training excitation (the validation has 4/3).
    #[arg(long, value_name = "N", default_value_t = 24)]
    pub random: usize,
    /// About this many quasi-static rows per run.
    #[arg(long, value_name = "N", default_value_t = 3000)]
    pub rows: usize,
}

/// `POINTS[:SMOOTHNESS[:FLANK]]`, comma-separated.
fn parse_candidates(text: &str) -> anyhow::Result<Vec<Candidate>> {
    let mut out = Vec::new();
    for part in text.split(',') {
        let part = part.trim();
        let mut fields = part.split(':');
        let p = fields.next().unwrap_or("");
        let s = fields.next().unwrap_or("0");
        let f = fields.next().unwrap_or("1");
        if fields.next().is_some() {
            bail!("--candidates: `{part}` has more than POINTS:SMOOTHNESS:FLANK");
        }
        let points: usize = p
            .trim()
            .parse()
            .map_err(|_| anyhow!("--candidates: `{part}`: `{p}` is not a number of points"))?;
        let smoothness: f64 = s
            .trim()
            .parse()
            .map_err(|_| anyhow!("--candidates: `{part}`: `{s}` is not a smoothness"))?;
        let flank: f64 = f
            .trim()
            .parse()
            .map_err(|_| anyhow!("--candidates: `{part}`: `{f}` is not a flank width"))?;
        let c = Candidate {
            points,
            smoothness,
            flank,
        };
        c.check()
            .map_err(|e| anyhow!("--candidates: `{part}`: {e}"))?;
        out.push(c);
    }
    Ok(out)
}

impl Args {
    /// The training and validation specs at the daemon's `top` current.
    fn specs(&self, top: f64) -> anyhow::Result<(ExcitationSpec, ExcitationSpec)> {
        if self.rate.trim_end().ends_with("m/s") {
            bail!(
                "--rate {} is a position rate; the excitation is a current (A/s)",
                self.rate
            );
        }
        let rate = units::parse(&self.rate, Quantity::Rate).map_err(|e| anyhow!("--rate: {e}"))?;
        if rate <= 0.0 {
            bail!("--rate {} must be positive", self.rate);
        }
        let training = ExcitationSpec {
            nested_peaks: self.nested,
            reversal_curves: self.curves,
            random_reversals: self.random,
            ..ExcitationSpec::training(top, rate)
        };
        let validation = ExcitationSpec {
            nested_peaks: self.nested.div_ceil(2),
            reversal_curves: (self.curves * 3).div_ceil(8),
            random_reversals: (self.random * 4).div_ceil(3),
            ..ExcitationSpec::validation(top, rate)
        };
        Ok((training, validation))
    }
}

/// "2026-12-15 09:35:00 UTC".
fn now_utc() -> String {
    let s = crate::log::recorder::file_stem(SystemTime::now());
    let d = &s["msmd-".len()..];
    format!(
        "{}-{}-{} {}:{}:{} UTC",
        &d[0..4],
        &d[4..6],
        &d[6..8],
        &d[9..11],
        &d[11..13],
        &d[13..15]
    )
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let (cfg, _) = Config::resolve(args.config.as_deref())?;
    let candidates = match &args.candidates {
        Some(t) => parse_candidates(t)?,
        None => default_candidates(),
    };
    let trial_ref = parse_reference(&args.trial)
        .map_err(|e| anyhow!("--trial: {e}"))?
        .reference;
    let mut client = args.conn.connect()?;
    let status = client.status()?;
    let lim = check_daemon(&status)?;
    let top = excitation_top(&lim);
    let (train_spec, valid_spec) = args.specs(top)?;
    let bounds = current_bounds(&lim);
    let mut designs = Vec::new();
    for (what, spec) in [("training", &train_spec), ("validation", &valid_spec)] {
        let e =
            spec.design()
                .and_then(|e| e.check(&bounds).map(|()| e))
                .map_err(|error| {
                    crate::analysis::commission_run::CommissionRunError::Excitation { what, error }
                })?;
        designs.push(e);
    }
    let trial = if args.no_trial {
        None
    } else {
        Some(Trial::new(
            trial_ref,
            args.trial_periods,
            &position_bounds(&status),
        )?)
    };
    check_access(&mut client, &status)?;
    // The seed: the model the daemon runs, or without the trial (an older daemon may
    // lack the `model` command) the config's.
    let seed_model = if args.no_trial {
        crate::model::HysteresisModel::from_config(&cfg.model)
    } else {
        daemon_model(&mut client)?
    };
    drop(client);
    // κ of the model in force reduces the runs' rows and goes with the chosen model.
    let mut cfg = cfg;
    seed_model.apply_to(&mut cfg.model);
    catch_interrupts()?;
    eprintln!(
        "commission: training {:.0} s, validation {:.0} s{}, on {} up to {top:.3} A",
        designs[0].duration_s(),
        designs[1].duration_s(),
        trial
            .map(|t| format!(
                ", then {} trials of {:.0} s",
                args.trial_candidates + 1,
                t.periods * t.period_s
            ))
            .unwrap_or_default(),
        args.conn.path().display()
    );
    let mut logs = Vec::new();
    let mut rows = Vec::new();
    for (what, e) in [("training", &designs[0]), ("validation", &designs[1])] {
        let files = run_on_daemon(&args.conn, Mode::Current, &excitation_plan(e), what)?;
        let (qs, warning) = rows_from_log(what, &files, &cfg.model, args.rows)?;
        if let Some(w) = warning {
            eprintln!("msmctl: {w}");
        }
        logs.push(files[0].clone());
        rows.push(qs);
    }
    if let Some(sig) = interrupted() {
        bail!("interrupted by {sig}; msmd was left in mode off at 0 A");
    }
    let seed: KpHysteresis = seed_model.kp();
    let report = commission(
        &rows[0],
        &rows[1],
        &candidates,
        &seed,
        &SelectOptions::over(0.0, top),
    )?;
    if !args.json {
        print!("{report}");
    }
    let trials = match &trial {
        Some(t) => run_trials(&args, &report, t, cfg.control.filter_hz)?,
        None => Vec::new(),
    };
    let (winner, reason) = match trial_winner(&trials) {
        Some((i, why)) => (trials[i].candidate.unwrap_or(report.winner), why),
        None => (report.winner, report.reason()),
    };
    if let Some(sig) = interrupted() {
        bail!("interrupted by {sig}; msmd was left in mode off at 0 A with its own model");
    }
    let fit = report.candidates[winner].fit.clone();
    if !args.json && !trials.is_empty() {
        print_trials(&trials, winner);
    }
    // The margins of the daemon's loop (its gains) with the chosen model.
    let mut chosen = cfg.clone();
    chosen.model = model_config(&cfg.model, &fit);
    chosen.control.kp = status.gains.kp;
    chosen.control.ki = status.gains.ki;
    let margins = margins::report(&chosen);
    let tuning = if args.tune {
        Some(tune(&chosen, &TuneTarget::DEFAULT)?)
    } else {
        None
    };
    let gain_trials = match (&tuning, &trial) {
        (Some(t), Some(tr)) => {
            let cands = gain_candidates(&chosen, t);
            let baseline = trials.iter().find(|t| t.candidate == Some(winner));
            run_gain_trials(&args, &fit, &cands, baseline, tr, cfg.control.filter_hz)?
        }
        _ => Vec::new(),
    };
    let (gain_winner, gain_reason) = match gain_winner(&gain_trials) {
        Some((i, why)) => (Some(i), Some(why)),
        None => (None, None),
    };
    let mut summary = CommissionSummary {
        date: now_utc(),
        socket: args.conn.path().display().to_string(),
        backend: status.daq.backend.clone(),
        training_s: designs[0].duration_s(),
        validation_s: designs[1].duration_s(),
        training_log: logs[0].clone(),
        validation_log: logs[1].clone(),
        candidates: CommissionSummary::rows(&report),
        seed_training: report.seed_training,
        seed_validation: report.seed_validation,
        validation_winner: report.winner,
        validation_reason: report.reason(),
        trials,
        winner,
        reason,
        model: fit,
        margins,
        lead_s: tuning.as_ref().map(|_| proposed_lead_s(&cfg)),
        daemon_lead_s: status.gains.ff_lead_s,
        tuning,
        gain_trials,
        gain_winner,
        gain_reason,
        applied: false,
        wall_s: 0.0,
    };
    if let Some(out) = &args.out {
        std::fs::write(out, summary.toml())
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    if args.apply {
        let mut c = args.conn.connect()?;
        c.load_model(&hysteresis_model(&summary.model))
            .context("loading the chosen model into the daemon")?;
        if let Some(w) = summary.gain_winner {
            let g = &summary.gain_trials[w].gains;
            c.set_gains(g.kp, g.ki)
                .context("setting the proposed gains in the daemon")?;
        }
        summary.applied = true;
    }
    summary.wall_s = t0.elapsed().as_secs_f64();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_end(&summary, &args);
    }
    for w in &summary.margins.warnings {
        eprintln!("warning: {w}");
    }
    if !summary.margins.warnings.is_empty() && !args.tune {
        eprintln!("(msmctl commission --tune proposes gains for the chosen model)");
    }
    Ok(())
}

/// Run `plan` in `mode` on a connection of its own with a progress bar; the log files.
fn run_on_daemon(
    conn: &Connection,
    mode: Mode,
    plan: &ExcitationPlan,
    what: &str,
) -> anyhow::Result<Vec<String>> {
    let mut client = conn.connect()?;
    let status = client.status()?;
    let total: u64 = plan
        .cycles(plan_start(mode, &status), status.loop_.rate_hz)
        .iter()
        .sum();
    let mut progress = Progress::new(total, "commission");
    progress.bar.set_message(what.to_string());
    let result = run_plan_in(mode, &conn.path(), client, plan, &status, &mut progress);
    progress.bar.finish_and_clear();
    let outcome = result.with_context(|| format!("the {what} run"))?;
    if outcome.dropped > 0 {
        bail!(
            "{} samples were dropped from the log during the {what} run; its file has gaps",
            outcome.dropped
        );
    }
    Ok(outcome.files)
}

/// One run of the trial reference in `2dof` with whatever model and gains the daemon
/// holds, scored from its log (`what` names it on the progress bar and in errors).
fn run_trial(
    args: &Args,
    trial: &Trial,
    what: &str,
    filter_hz: f64,
    candidate: Option<usize>,
    label: String,
) -> anyhow::Result<TrialScore> {
    let files = run_on_daemon(&args.conn, Mode::TwoDof, &trial.plan(), what)?;
    let [file] = files.as_slice() else {
        bail!("the {what} run spans {} log files", files.len());
    };
    Ok(score_trial(file, trial, filter_hz, candidate, label)?)
}

/// The closed-loop trial of the shortlist: each candidate loaded and run on the trial
/// reference in `2dof`. On any failure, and at the end, the daemon's model is reverted
/// (the run itself leaves it in mode off at 0 A).
fn run_trials(
    args: &Args,
    report: &CommissionReport,
    trial: &Trial,
    filter_hz: f64,
) -> anyhow::Result<Vec<TrialScore>> {
    let shortlist: Vec<usize> = report
        .ranking
        .iter()
        .copied()
        .take(args.trial_candidates.max(1))
        .collect();
    let mut scores = Vec::new();
    let n = shortlist.len() + 1;
    let result = (|| -> anyhow::Result<()> {
        // The daemon's own model first, as the baseline; then each candidate.
        for (k, i) in std::iter::once(None)
            .chain(shortlist.iter().copied().map(Some))
            .enumerate()
        {
            if let Some(sig) = interrupted() {
                bail!("interrupted by {sig}; msmd is in mode off at 0 A");
            }
            let label = match i {
                None => "seed [model]".to_string(),
                Some(i) => {
                    let c = &report.candidates[i];
                    let label = c.candidate.label();
                    let mut client: Client = args.conn.connect()?;
                    client
                        .load_model(&hysteresis_model(&c.fit))
                        .with_context(|| format!("loading {label} into the daemon"))?;
                    label
                }
            };
            let what = format!("trial {}/{n} {label}", k + 1);
            scores.push(run_trial(args, trial, &what, filter_hz, i, label)?);
        }
        Ok(())
    })();
    let revert = Client::connect(args.conn.path())
        .map_err(anyhow::Error::from)
        .and_then(|mut c| Ok(c.revert_model()?));
    match (result, revert) {
        (Ok(()), Ok(_)) => Ok(scores),
        (Ok(()), Err(e)) => Err(e.context("reverting the daemon's model after the trial")),
        (Err(e), Ok(_)) => Err(e.context("the trial failed; the daemon's own model is back")),
        (Err(e), Err(r)) => Err(e.context(format!(
            "the trial failed, and reverting the daemon's model failed too ({r:#}): \
             restart msmd to get its configured model back"
        ))),
    }
}

/// `--tune` on the rig: the chosen model loaded, the trial run once per gain set (the
/// first, the daemon's own gains, is the model trial's run of the winner when there is
/// one: `baseline`). At the
/// end, and on any failure or interrupt, the daemon gets its own gains and model back
/// (the run itself leaves it in mode off at 0 A).
fn run_gain_trials(
    args: &Args,
    fit: &HysteresisFit,
    candidates: &[GainCandidate],
    baseline: Option<&TrialScore>,
    trial: &Trial,
    filter_hz: f64,
) -> anyhow::Result<Vec<GainTrial>> {
    let own = args.conn.connect()?.status()?.gains;
    let set_gains = |kp: f64, ki: f64| -> anyhow::Result<()> {
        let mut c: Client = args.conn.connect()?;
        c.set_gains(kp, ki)
            .with_context(|| format!("setting the gains kp {kp}, ki {ki}"))?;
        Ok(())
    };
    let mut out = Vec::new();
    let n = candidates.len();
    let result = (|| -> anyhow::Result<()> {
        let mut client: Client = args.conn.connect()?;
        client
            .load_model(&hysteresis_model(fit))
            .context("loading the chosen model into the daemon")?;
        for (k, g) in candidates.iter().enumerate() {
            if k == 0 {
                if let Some(t) = baseline {
                    // The daemon's gains with this model: the model trial's run.
                    out.push(GainTrial {
                        gains: g.clone(),
                        score: t.clone(),
                    });
                    continue;
                }
            }
            if let Some(sig) = interrupted() {
                bail!("interrupted by {sig}; msmd is in mode off at 0 A");
            }
            set_gains(g.kp, g.ki)?;
            let what = format!("gains {}/{n} {}", k + 1, g.label);
            let score = run_trial(args, trial, &what, filter_hz, None, g.label.clone())?;
            out.push(GainTrial {
                gains: g.clone(),
                score,
            });
        }
        Ok(())
    })();
    let restore = set_gains(own.kp, own.ki).and_then(|()| {
        let mut c = Client::connect(args.conn.path())?;
        c.revert_model()?;
        Ok(())
    });
    match (result, restore) {
        (Ok(()), Ok(())) => Ok(out),
        (Ok(()), Err(e)) => {
            Err(e.context("restoring the daemon's gains and model after the gain trial"))
        }
        (Err(e), Ok(())) => {
            Err(e.context("the gain trial failed; the daemon's own gains and model are back"))
        }
        (Err(e), Err(r)) => Err(e.context(format!(
            "the gain trial failed, and restoring the daemon's gains and model failed too \
             ({r:#}): restart msmd to get its configured ones back"
        ))),
    }
}

fn print_gain_trials(s: &CommissionSummary) {
    let Some(w) = s.gain_winner else { return };
    println!();
    println!(
        "{:<16} {:>10} {:>11} {:>8} {:>7} {:>13} {:>15} {:>10}",
        "gains", "kp", "ki", "PM deg", "GM dB", "filtered rms", "estimated rms", "truth rms"
    );
    for (i, t) in s.gain_trials.iter().enumerate() {
        let o = |v: Option<f64>| v.map(|v| format!("{v:.1}")).unwrap_or_else(|| "inf".into());
        let um = |v: Option<f64>| {
            v.map(|v| format!("{:.2}", v * 1e6))
                .unwrap_or_else(|| "-".into())
        };
        let mark = if i == w { "  <- proposed" } else { "" };
        println!(
            "{:<16} {:>10.1} {:>11.1} {:>8} {:>7} {:>13.2} {:>15} {:>10}{mark}",
            t.gains.label,
            t.gains.kp,
            t.gains.ki,
            o(t.gains.phase_margin_deg),
            o(t.gains.gain_margin_db),
            t.score.filtered.rms_m * 1e6,
            um(t.score.estimated.map(|e| e.rms_m)),
            um(t.score.truth.map(|e| e.rms_m)),
        );
    }
    if let Some(r) = &s.gain_reason {
        println!("{r}");
    }
}

fn print_trials(trials: &[TrialScore], winner: usize) {
    println!();
    println!(
        "{:<20} {:>13} {:>13} {:>11} {:>11}",
        "trial", "filtered rms", "filtered max", "truth rms", "truth max"
    );
    for t in trials {
        let (tr, tm) = t
            .truth
            .map(|e| {
                (
                    format!("{:.2}", e.rms_m * 1e6),
                    format!("{:.2}", e.max_m * 1e6),
                )
            })
            .unwrap_or(("-".into(), "-".into()));
        let mark = if t.candidate == Some(winner) {
            "  <- winner"
        } else {
            ""
        };
        println!(
            "{:<20} {:>13.2} {:>13.2} {tr:>11} {tm:>11}{mark}",
            t.label,
            t.filtered.rms_m * 1e6,
            t.filtered.max_m * 1e6
        );
    }
}

fn print_end(s: &CommissionSummary, args: &Args) {
    if !s.trials.is_empty() {
        println!("{}", s.reason);
    }
    let m = &s.margins.steepest;
    println!(
        "margins with kp = {:.4e}, ki = {:.4e} at the chosen model's steepest slope {:.3}: \
         phase {}, gain {}",
        s.margins.kp,
        s.margins.ki,
        m.slope,
        m.phase_margin_deg
            .map(|p| format!("{p:.1} deg"))
            .unwrap_or_else(|| "inf".into()),
        m.gain_margin_db
            .map(|g| format!("{g:.1} dB"))
            .unwrap_or_else(|| "inf".into()),
    );
    if let Some(t) = &s.tuning {
        println!(
            "gains tuned for their margins with the chosen model:\n{}",
            t.toml().trim_end()
        );
    }
    print_gain_trials(s);
    if let Some(w) = s.gain_winner {
        let g = &s.gain_trials[w].gains;
        println!(
            "proposed gains: kp = {:.1}, ki = {:.1}{}",
            g.kp,
            g.ki,
            if s.applied {
                " (set in the daemon)"
            } else {
                ""
            }
        );
    }
    if let Some(l) = s.lead_s {
        println!(
            "proposed feedforward lead (the plant's delay): control.ff_lead_s = {l}; the daemon runs {}",
            s.daemon_lead_s
        );
        if (l - s.daemon_lead_s).abs() > 1e-9 && !s.gain_trials.is_empty() {
            println!(
                "  the gain trial ran with the daemon's lead: restart msmd with control.ff_lead_s = {l} \
                 and commission --tune again for gains that go with it (docs/control.md §9)"
            );
        }
    }
    if let Some(out) = &args.out {
        println!("wrote {}", out.display());
    }
    println!(
        "{} ({:.0} s)",
        if s.applied {
            "the chosen model is loaded in the daemon (mode off, 0 A)"
        } else {
            "the daemon keeps its own model (mode off, 0 A)"
        },
        s.wall_s
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_read_as_points_and_smoothness() {
        let c = parse_candidates("8, 12:1e-4").unwrap();
        assert_eq!(c, vec![Candidate::grid(8, 0.0), Candidate::grid(12, 1e-4)]);
        let e = parse_candidates("8,x").unwrap_err().to_string();
        assert!(e.contains("`x` is not a number of points"), "{e}");
        let e = parse_candidates("8:y").unwrap_err().to_string();
        assert!(e.contains("`y` is not a smoothness"), "{e}");
        let c = parse_candidates("30:1e-4:3").unwrap();
        assert_eq!((c[0].points, c[0].smoothness, c[0].flank), (30, 1e-4, 3.0));
        let e = parse_candidates("30:0:z").unwrap_err().to_string();
        assert!(e.contains("`z` is not a flank width"), "{e}");
        let e = parse_candidates("30:0:50").unwrap_err().to_string();
        assert!(e.contains("`30:0:50`: candidate flank: 50 must be"), "{e}");
        let e = parse_candidates("61").unwrap_err().to_string();
        assert!(e.contains("`61`: candidate points"), "{e}");
        let e = parse_candidates("30:0:3:4").unwrap_err().to_string();
        assert!(e.contains("more than POINTS:SMOOTHNESS:FLANK"), "{e}");
    }

    #[test]
    fn the_date_is_utc_civil_time() {
        let d = now_utc();
        assert_eq!(d.len(), "2026-12-15 09:35:00 UTC".len(), "{d}");
        assert!(d.ends_with(" UTC") && d.as_bytes()[4] == b'-', "{d}");
    }
}
