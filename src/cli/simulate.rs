//! `msmctl simulate`: the closed loop against the mock rig, as fast as the CPU allows.

/// Arguments of `msmctl simulate`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl simulate is not built yet")
}
