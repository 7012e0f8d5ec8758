//! `msmctl tune`: PI gains for target margins.

/// Arguments of `msmctl tune`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl tune is not built yet")
}
