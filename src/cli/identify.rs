//! `msmctl identify`: KP hysteresis and FRF identification from logs.

/// Arguments of `msmctl identify`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl identify is not built yet")
}
