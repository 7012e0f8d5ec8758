//! `msmctl emulate`: a serial DAQ device emulator on a pseudo-terminal.

/// Arguments of `msmctl emulate`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("msmctl emulate is not built yet")
}
