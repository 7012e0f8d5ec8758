//! `msmctl`'s verbs, one module each; `bin/msmctl.rs` only dispatches.

pub mod adapt;
pub mod commission;
pub mod daemon;
pub mod demo;
pub mod emulate;
pub mod experiment;
pub mod foxglove;
pub mod identify;
pub mod learn;
pub mod log;
pub mod margins;
pub mod model;
pub mod play;
pub mod replay;
pub mod simulate;
pub mod status_text;
pub mod tune;
pub mod units;
pub mod watch;

/// Test support: the `clap::Args` of one subcommand parsed from `argv` (its first
/// element the program name), as the subcommand would see them.
#[cfg(test)]
pub(crate) fn parse_args<A: clap::Args>(argv: &[&str]) -> Result<A, clap::Error> {
    #[derive(clap::Parser)]
    struct Wrap<A: clap::Args> {
        #[command(flatten)]
        args: A,
    }
    <Wrap<A> as clap::Parser>::try_parse_from(argv).map(|w| w.args)
}
