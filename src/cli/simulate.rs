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
    let outcome = match &args.out {
        Some(path) => {
            let mut sink = sim::McapSink::create(path, &cfg)?;
            let o = sim::run_with(&cfg, &plan, settle, &commands, &mut sink)?;
            sink.finish()?;
            o
        }
        None => sim::run_with(&cfg, &plan, settle, &commands, &mut NullSink)?,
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
        if let Some(p) = &args.out {
            println!("log: {}", p.display());
        }
    }
    Ok(())
}
