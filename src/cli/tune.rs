//! `msmctl tune`: PI gains for target phase and gain margins on the configured G, F
//! and delay, by default at every slope of the configured model's KP hysteresis;
//! `--nominal` at the unit slope only.

use std::path::PathBuf;

use crate::analysis::tune::{tune, TuneTarget};
use crate::config::Config;

/// Arguments of `msmctl tune`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Config file (default: /etc/msmd/msmd.toml if it exists, else the built-in defaults).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Required phase margin, degrees (the seed asks for more than 60).
    #[arg(long, default_value_t = 60.0, value_name = "DEG")]
    pub phase_margin: f64,
    /// Required gain margin, dB.
    #[arg(long, default_value_t = 6.0, value_name = "DB")]
    pub gain_margin: f64,
    /// Meet the margins at the unit slope g = 1 only, not at every slope of the model
    /// (the default); the result says what the other slopes get.
    #[arg(long, conflicts_with = "robust")]
    pub nominal: bool,
    /// Meet the margins at every slope from the model's flattest to its steepest
    /// (the default; kept for scripts written before it was).
    #[arg(long, hide = true)]
    pub robust: bool,
    /// Integral corner over crossover, ωi/ωc = (ki/kp)/ωc (default: the configured gains').
    #[arg(long, value_name = "RATIO")]
    pub integral_ratio: Option<f64>,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    fn target(&self) -> TuneTarget {
        TuneTarget {
            phase_margin_deg: self.phase_margin,
            gain_margin_db: self.gain_margin,
            integral_ratio: self.integral_ratio,
            robust: !self.nominal,
        }
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (cfg, _) = Config::resolve(args.config.as_deref())?;
    let t = tune(&cfg, &args.target())?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&t)?);
    } else {
        print!("{t}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_the_default_target() {
        let args: Args = crate::cli::parse_args(&["tune"]).unwrap();
        assert_eq!(args.target(), TuneTarget::DEFAULT);
    }
}
