//! `msmctl log`: MCAP log maintenance: recover, info.

/// Arguments of `msmctl log`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl log is not built yet")
}
