//! `msmctl margins`: loop margins of MODEL §6 from the config.

/// Arguments of `msmctl margins`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl margins is not built yet")
}
