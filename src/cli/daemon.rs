//! `msmctl`'s daemon verbs (SPEC §4): they speak to a running `msmd` over its socket.

/// The daemon verbs, flattened into `msmctl`'s subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum DaemonVerb {
    /// Show the daemon's state.
    Status,
}

pub fn run(_verb: DaemonVerb) -> anyhow::Result<()> {
    anyhow::bail!("daemon verbs are not built yet")
}
