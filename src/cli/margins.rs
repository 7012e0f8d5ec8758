//! `msmctl margins`: the loop margins of the config, for g = 1,
//! for the steepest and flattest nonzero slopes of the configured `[model]` and the
//! worst over the slopes between them. An unstable loop is reported on stdout and
//! ends the command with an error (non-zero exit).

use std::path::PathBuf;

use crate::analysis::margins::report;
use crate::config::Config;

/// Arguments of `msmctl margins`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Config file (default: /etc/msmd/msmd.toml if it exists, else the built-in defaults).
    #[arg(long, value_name = "PATH")]
    pub config: Option<PathBuf>,
    /// Print the report as JSON (SI units: rad/s, Hz, degrees, dB).
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (cfg, _) = Config::resolve(args.config.as_deref())?;
    let r = report(&cfg);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        print!("{r}");
    }
    if !r.stable {
        anyhow::bail!(
            "the configured loop (kp = {}, ki = {}) is unstable: {}",
            r.kp,
            r.ki,
            r.warnings.first().map_or("", String::as_str)
        );
    }
    Ok(())
}
