//! `msmctl demo`: the seed's experiment on the mock rig.

/// Arguments of `msmctl demo`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl demo is not built yet")
}
