//! `msmctl replay`: metrics, CSV and plots from MCAP logs; re-simulation.

/// Arguments of `msmctl replay`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl replay is not built yet")
}
