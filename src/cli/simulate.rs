//! `msmctl simulate`: the closed loop against the mock rig, as fast as the CPU
//! allows, writing the daemon's MCAP and printing per-segment metrics.

use crate::analysis::metrics;
use crate::config::Config;
use crate::control::reference_text::parse_reference;
use crate::control::{Command, LearnCommand, Mode};
use crate::sim::{self, NullSink, Plan};
use std::path::PathBuf;

/// Arguments of `msmctl simulate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Config file (default /etc/msmd/msmd.toml if it exists, else the built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Control mode for the run.
    #[arg(long, default_value = "2dof")]
    pub mode: Mode,
    /// Reference segment `KIND:key=value,...[,for=DURATION]`; repeat to chain.
    #[arg(long = "reference", short = 'r', required = true)]
    pub references: Vec<String>,
    /// Seed of the mock rig's noise (overrides daq.mock.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// MCAP file to write (refuses to overwrite).
    #[arg(long, short = 'o')]
    pub out: Option<PathBuf>,
    /// Metrics start this long into each segment (e.g. 1s, 500ms).
    #[arg(long, default_value = "1s")]
    pub settle: String,
    /// Print the metrics as JSON.
    #[arg(long)]
    pub json: bool,
    /// Learn periodic references (docs/control.md §8): `learn.enabled = true`.
    #[arg(long)]
    pub learn: bool,
    /// Send `learn on` this far into the run (e.g. 22s): the periods before it are the
    /// no-learning baseline of the learning curve.
    #[arg(long, value_name = "TIME", conflicts_with = "learn")]
    pub learn_at: Option<String>,
    /// Adapt the model's weights online (docs/control.md §9): the daemon's estimator
    /// (`[adapt]`) on the simulated sample stream, its sets put in force through the
    /// loop's weights port; `adapt.enabled = true`.
    #[arg(long)]
    pub adapt: bool,
    /// Run the feedforward on this model (a `[model]` table, as `msmctl commission
    /// --out` writes), loaded before the first cycle as `msmctl model load` does: the
    /// mock rig stays the config's.
    #[arg(long, value_name = "FILE.toml")]
    pub model: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (mut cfg, _) = Config::resolve(args.config.as_deref())?;
    if let Some(seed) = args.seed {
        cfg.daq.mock.seed = seed;
    }
    if args.learn {
        cfg.learn.enabled = true;
    }
    let settle = crate::cli::units::parse(&args.settle, crate::cli::units::Quantity::Duration)
        .map_err(|e| anyhow::anyhow!("--settle: {e}"))?;
    let segments = args
        .references
        .iter()
        .map(|r| parse_reference(r).map_err(|e| anyhow::anyhow!("--reference {r}: {e}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let plan = Plan {
        mode: args.mode,
        segments,
    };
    plan.validate(&cfg)?;
    let rate = cfg.loop_.rate_hz;
    let commands = match &args.learn_at {
        Some(text) => {
            let t = crate::cli::units::parse(text, crate::cli::units::Quantity::Duration)
                .map_err(|e| anyhow::anyhow!("--learn-at: {e}"))?;
            let total: u64 = plan.segment_cycles(rate).iter().sum();
            let at = (t * rate).round();
            if !(at >= 0.0 && (at as u64) < total) {
                anyhow::bail!(
                    "--learn-at {text}: the run lasts {:.3} s, so `learn on` at {t} s would never be sent",
                    total as f64 / rate
                );
            }
            vec![(at as u64, Command::Learn(LearnCommand::On))]
        }
        None => Vec::new(),
    };
    if args.adapt {
        cfg.adapt.enabled = true;
    }
    let model = match &args.model {
        Some(p) => Some(crate::model::HysteresisModel::load(p)?),
        None => None,
    };
    let run = |sink: &mut dyn sim::Sink| -> anyhow::Result<_> {
        let (o, a) = sim::run_on_model(
            &cfg,
            &plan,
            settle,
            &commands,
            model.as_ref(),
            args.adapt,
            sink,
        )?;
        Ok((o, a.map(|a| AdaptSummary::of(&a, rate))))
    };
    let (outcome, adapt) = match &args.out {
        Some(path) => {
            let mut sink = sim::McapSink::create(path, &cfg)?;
            let o = run(&mut sink)?;
            sink.finish()?;
            o
        }
        None => run(&mut NullSink)?,
    };
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "samples": outcome.samples,
                "simulated_s": outcome.simulated_s,
                "wall_s": outcome.elapsed.as_secs_f64(),
                "speedup": outcome.speedup(),
                "out": args.out,
                "segments": outcome.metrics,
                "adapt": adapt,
            })
        );
    } else {
        print!("{}", metrics::table(&outcome.metrics));
        print!("{}", metrics::truth_and_curves(&outcome.metrics));
        println!(
            "{} samples, {:.1} s simulated in {:.3} s ({:.0}× real time), metrics after {:.2} s settle",
            outcome.samples,
            outcome.simulated_s,
            outcome.elapsed.as_secs_f64(),
            outcome.speedup(),
            settle
        );
        if let Some(a) = &adapt {
            println!(
                "adapt: {} updates accepted, {} rejected ({}); window end to weights in force {:.1} ms; weights {:?}",
                a.accepted,
                a.rejected,
                a.reasons,
                a.to_force_ms,
                a.weights
            );
        }
        if let Some(p) = &args.out {
            println!("log: {}", p.display());
        }
    }
    Ok(())
}

/// What the estimator did in a `simulate --adapt` run.
#[derive(Debug, serde::Serialize)]
struct AdaptSummary {
    accepted: u64,
    rejected: u64,
    /// `reason=count` of the updates that changed nothing.
    reasons: String,
    /// From the cycle of a window's newest sample to the cycle its set took effect, ms
    /// (the simulator's handoff: the next cycle).
    to_force_ms: f64,
    /// The weights in force at the end.
    weights: Vec<f64>,
}

impl AdaptSummary {
    fn of(a: &sim::SimAdaptation, rate: f64) -> Self {
        use crate::analysis::adapt::Outcome;
        let c = a.estimator().counters();
        let reasons = [
            ("not_better", c.not_better),
            ("not_enough_data", c.not_enough_data),
            ("at_noise_floor", c.at_noise_floor),
            ("nothing_excited", c.nothing_excited),
            ("non_finite", c.non_finite),
        ]
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(w, n)| format!("{w}={n}"))
        .collect::<Vec<_>>()
        .join(", ");
        let lags: Vec<f64> = a
            .updates
            .iter()
            .filter(|u| matches!(u.outcome, Outcome::Accepted { .. }))
            .filter_map(|u| u.applied_seq.map(|s| (s - u.seq) as f64 / rate * 1e3))
            .collect();
        Self {
            accepted: c.accepted,
            rejected: c.not_better
                + c.not_enough_data
                + c.at_noise_floor
                + c.nothing_excited
                + c.non_finite,
            reasons,
            to_force_ms: lags.iter().cloned().fold(0.0, f64::max),
            weights: a.estimator().weights().to_vec(),
        }
    }
}
