//! `msmctl experiment`: drive a running daemon through identification excitations.

/// Arguments of `msmctl experiment`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl experiment is not built yet")
}
