//! `msmctl identify hysteresis|frf FILE` (docs/cli.md): KP hysteresis
//! and plant FRF identification from a current-mode MCAP log (docs/mcap.md).
//!
//! The log is read with [`crate::log::reader::LogReader`] (complete or crashed files).

use std::path::{Path, PathBuf};

use anyhow::bail;

use crate::analysis::frf;
use crate::analysis::identify::{
    fit_grid, fit_operators, quasi_static, quasi_static_delay, QuasiStaticOptions,
    MAX_RELATIVE_RMS_PCT,
};
use crate::cli::units::{parse, Quantity};
use crate::config::Config;
use crate::control::Mode;
use crate::model::{KpHysteresis, PlantModel};

/// Arguments of `msmctl identify`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

/// What to identify.
#[derive(Debug, clap::Subcommand)]
pub enum What {
    /// Fit a KP model to a current-mode run (the seed: 0.1 Hz, 5 A triangles).
    Hysteresis(HysteresisArgs),
    /// Estimate the FRF of a current-mode sine sequence and fit G(s) with its delay.
    Frf(FrfArgs),
}

/// Arguments of `msmctl identify hysteresis`.
#[derive(Debug, clap::Args)]
pub struct HysteresisArgs {
    /// The MCAP log of a current-mode run.
    pub file: PathBuf,
    /// Config file: the plant (κ, delay) and the starting model come from its [model].
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Number of KP operators (α, β, γ each; m fixed).
    #[arg(long, default_value_t = 3, conflicts_with = "grid")]
    pub operators: usize,
    /// Fit a Preisach-plane grid of N×N thresholds (α ≥ β) instead, weights by NNLS.
    #[arg(long, value_name = "N")]
    pub grid: Option<usize>,
    /// Operator saturation m (default: the config's first m; for a grid half its step).
    #[arg(long)]
    pub m: Option<f64>,
    /// Search a common saturation m too (starting from --m or the config's).
    #[arg(long, conflicts_with = "grid")]
    pub fit_m: bool,
    /// Lowest grid threshold, e.g. `0A` (default: the run's lowest current).
    #[arg(long, value_name = "CURRENT")]
    pub grid_low: Option<String>,
    /// Highest grid threshold, e.g. `5A` (default: the run's highest current).
    #[arg(long, value_name = "CURRENT")]
    pub grid_high: Option<String>,
    /// Plant DC gain κ in m/A (default: the config's model.dc_gain).
    #[arg(long)]
    pub dc_gain: Option<f64>,
    /// Lag of the position behind the current in samples (default: from the config's
    /// plant, round((T + a1/a0)·rate)).
    #[arg(long)]
    pub delay_samples: Option<usize>,
    /// About this many quasi-static rows are fitted.
    #[arg(long, default_value_t = 3000)]
    pub rows: usize,
    /// Print a fit that explains too little of the run (RMS error above 50 % of the
    /// positions' RMS deviation) instead of refusing it, with a warning.
    #[arg(long)]
    pub accept_poor_fit: bool,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `msmctl identify frf`.
#[derive(Debug, clap::Args)]
pub struct FrfArgs {
    /// The MCAP log of a current-mode sine sequence.
    pub file: PathBuf,
    /// Config file: its [model] KP maps the current to the equivalent current G sees.
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Use the commanded current itself as G's input (the FRF then includes H's gain
    /// and phase, so the fit is printed for reference only, not as `[model]` lines).
    #[arg(long)]
    pub raw_current: bool,
    /// Print a fit that explains too little of the response (RMS relative error above
    /// 50 %) instead of refusing it, with a warning.
    #[arg(long)]
    pub accept_poor_fit: bool,
    /// Skip this long at the start of each frequency (and at least two periods).
    #[arg(long, default_value = "100ms")]
    pub settle: String,
    /// Largest delay considered by the fit.
    #[arg(long, default_value = "10ms")]
    pub max_delay: String,
    /// Print the points and the fit as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        What::Hysteresis(a) => hysteresis(a),
        What::Frf(a) => frf_cmd(a),
    }
}

fn current(text: &Option<String>, what: &str) -> anyhow::Result<Option<f64>> {
    text.as_deref()
        .map(|t| parse(t, Quantity::Current).map_err(|e| anyhow::anyhow!("--{what}: {e}")))
        .transpose()
}

fn hysteresis(a: HysteresisArgs) -> anyhow::Result<()> {
    let (cfg, _) = Config::resolve(a.config.as_deref())?;
    let run = current_run::read_current_run(&a.file)?;
    let plant = PlantModel::from_config(&cfg.model);
    let dc_gain = a.dc_gain.unwrap_or(cfg.model.dc_gain);
    let delay = a
        .delay_samples
        .unwrap_or_else(|| quasi_static_delay(&plant, run.rate_hz));
    let qs = quasi_static(
        &run.current,
        &run.position,
        run.rate_hz,
        &QuasiStaticOptions {
            dc_gain,
            delay_samples: delay,
            rows: a.rows,
        },
    )?;
    let fit = match a.grid {
        Some(n) => {
            let lo = current(&a.grid_low, "grid-low")?.unwrap_or(qs.current_min);
            let hi = current(&a.grid_high, "grid-high")?.unwrap_or(qs.current_max);
            let m = a.m.unwrap_or((hi - lo) / (n.max(2) - 1) as f64 / 2.0);
            fit_grid(&qs, n, lo, hi, m)?
        }
        None => {
            let m = a.m.unwrap_or(cfg.model.m[0]);
            let start: Vec<(f64, f64)> = cfg
                .model
                .alpha
                .iter()
                .zip(&cfg.model.beta)
                .map(|(&x, &y)| (x, y))
                .collect();
            fit_operators(&qs, a.operators, m, a.fit_m, &[start])?
        }
    };
    let poor = !fit.error.is_usable();
    if poor {
        let what = format!(
            "{}: the KP fit explains too little of the run: RMS error {:.2} um is {:.1} % of the positions' RMS deviation (R² {:.3}; the limit is {} %)",
            a.file.display(),
            fit.error.rms_m * 1e6,
            fit.error.relative_rms_pct,
            fit.error.r_squared,
            MAX_RELATIVE_RMS_PCT
        );
        if !a.accept_poor_fit {
            bail!("{what}; is this a quasi-static current-mode run of the actuator, with the right --delay-samples? (--accept-poor-fit prints it anyway)");
        }
        eprintln!("msmctl: warning: {what}");
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&fit)?);
    } else {
        println!(
            "# {}: {} current-mode samples at {:.1} Hz, delay {} samples, κ = {:.4e} m/A",
            a.file.display(),
            run.current.len(),
            run.rate_hz,
            delay,
            dc_gain
        );
        if poor {
            println!(
                "# warning: a poor fit (R² {:.3}), printed because of --accept-poor-fit",
                fit.error.r_squared
            );
        }
        print!("{}", fit.toml());
    }
    Ok(())
}

fn frf_cmd(a: FrfArgs) -> anyhow::Result<()> {
    let (cfg, _) = Config::resolve(a.config.as_deref())?;
    let settle =
        parse(&a.settle, Quantity::Duration).map_err(|e| anyhow::anyhow!("--settle: {e}"))?;
    let max_delay =
        parse(&a.max_delay, Quantity::Duration).map_err(|e| anyhow::anyhow!("--max-delay: {e}"))?;
    let run = current_run::read_current_run(&a.file)?;
    let input: Vec<f64> = if a.raw_current {
        run.current.clone()
    } else {
        let mut h = KpHysteresis::from_config(&cfg.model);
        run.current.iter().map(|&u| h.update(u)).collect()
    };
    // Segments come from the commanded current (the equivalent current may be clipped).
    let segs = frf::detect_segments(&run.current, run.rate_hz)?;
    let pts = frf::estimate(&input, &run.position, run.rate_hz, &segs, settle)?;
    let fit = frf::fit(&pts, max_delay)?;
    let poor = !fit.is_usable();
    if poor {
        let what = format!(
            "{}: the G(s) fit explains too little of the frequency response: RMS relative error {:.1} % (max {:.1} %) over {} points, the limit is {} %",
            a.file.display(),
            fit.rms_error_pct,
            fit.max_error_pct,
            fit.points,
            frf::MAX_RMS_ERROR_PCT
        );
        if !a.accept_poor_fit {
            bail!(
                "{what}{}; --accept-poor-fit prints it anyway",
                if a.raw_current {
                    " (with --raw-current the response includes the hysteresis, which a second-order plant cannot follow)"
                } else {
                    ""
                }
            );
        }
        eprintln!("msmctl: warning: {what}");
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"points": pts, "fit": fit}))?
        );
    } else {
        println!(
            "# {}: {} current-mode samples at {:.1} Hz, input {}",
            a.file.display(),
            run.current.len(),
            run.rate_hz,
            if a.raw_current {
                "commanded current"
            } else {
                "equivalent current H(i) of the config's [model]"
            }
        );
        println!("# freq_hz  gain  phase_deg  periods");
        for p in &pts {
            println!(
                "# {:8.2}  {:.4e}  {:8.2}  {}",
                p.freq_hz,
                p.magnitude(),
                p.im.atan2(p.re).to_degrees(),
                p.periods
            );
        }
        if poor {
            println!(
                "# warning: a poor fit (RMS error {:.1} %), printed because of --accept-poor-fit",
                fit.rms_error_pct
            );
        }
        if a.raw_current {
            // G fitted from the commanded current carries H's gain and lag: pasting it
            // behind the [model]'s own H would count the hysteresis twice.
            println!("# for reference only, not [model] lines: with --raw-current this G(s) includes the hysteresis H");
            for line in fit.toml().lines() {
                if line.starts_with('#') {
                    println!("{line}");
                } else {
                    println!("# {line}");
                }
            }
        } else {
            print!("{}", fit.toml());
        }
    }
    Ok(())
}

/// The current-mode part of a log.
pub mod current_run {
    use super::*;

    /// The longest stretch of consecutive current-mode samples of a log.
    #[derive(Debug, Clone, PartialEq)]
    pub struct CurrentRun {
        pub rate_hz: f64,
        pub current: Vec<f64>,
        pub position: Vec<f64>,
    }

    pub fn read_current_run(path: &Path) -> anyhow::Result<CurrentRun> {
        let log = crate::log::reader::LogReader::open(path)?;
        if let Some(w) = log.warning() {
            eprintln!("msmctl: {w}");
        }
        let (mut seq, mut mode, mut cur, mut pos) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for s in log.samples() {
            let s = s?;
            seq.push(s.seq);
            mode.push(s.mode);
            pos.push(s.position as f64);
            cur.push(s.current as f64);
        }
        if seq.is_empty() {
            bail!("{}: no /msm/sample messages", path.display());
        }
        // The longest run of consecutive seq in current mode.
        let (mut best, mut start) = ((0, 0), None::<usize>);
        for i in 0..=seq.len() {
            let ok = i < seq.len()
                && mode[i] == Mode::Current
                && start.is_none_or(|_| seq[i] == seq[i - 1] + 1);
            match (ok, start) {
                (true, None) => start = Some(i),
                (true, Some(_)) => {}
                (false, Some(s)) => {
                    if i - s > best.1 - best.0 {
                        best = (s, i);
                    }
                    start = if i < seq.len() && mode[i] == Mode::Current {
                        Some(i)
                    } else {
                        None
                    };
                }
                (false, None) => {}
            }
        }
        let (a, b) = best;
        if b - a < 2 {
            bail!(
                "{}: no current-mode run ({} samples, none in mode `current`)",
                path.display(),
                seq.len()
            );
        }
        let rate_hz = log.meta().rate_hz;
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            bail!("{}: the log's metadata holds no rate", path.display());
        }
        Ok(CurrentRun {
            rate_hz,
            current: cur[a..b].to_vec(),
            position: pos[a..b].to_vec(),
        })
    }
}
