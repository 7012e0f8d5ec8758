//! `msmctl`: the client of `msmd` and the offline tools (docs/cli.md).

use clap::{Parser, Subcommand};
use msmd::cli;

#[derive(Parser)]
#[command(
    name = "msmctl",
    version,
    about = "Client and offline tools of the msmd control daemon"
)]
struct Cli {
    #[command(subcommand)]
    verb: Verb,
}

#[derive(Subcommand)]
enum Verb {
    #[command(flatten)]
    Daemon(cli::daemon::DaemonVerb),
    /// Learning feedforward of a running daemon: on, off, reset (docs/control.md §8).
    Learn(cli::learn::Args),
    /// Online adaptation of the daemon's model weights: on, off, reset.
    Adapt(cli::adapt::Args),
    /// Closed loop against the mock rig, as fast as the CPU allows; writes an MCAP.
    Simulate(cli::simulate::Args),
    /// Loop margins (docs/control.md §6) from the config.
    Margins(cli::margins::Args),
    /// The seed paper's experiment on the mock rig: step and 1 Hz sine, pi/ff/2dof.
    Demo(cli::demo::Args),
    /// Metrics, CSV and plots from MCAP logs; --resim re-runs the controller.
    Replay(cli::replay::Args),
    /// Identify the KP hysteresis or the plant's frequency response from a log.
    Identify(cli::identify::Args),
    /// PI gains for target phase and gain margins.
    Tune(cli::tune::Args),
    /// Drive a running daemon through an identification excitation.
    Experiment(cli::experiment::Args),
    /// Commission a KP model on a running daemon: excite, fit, validate, trial, write.
    Commission(cli::commission::Args),
    /// MCAP log maintenance: recover, info.
    Log(cli::log::Args),
    /// Device emulators for tests and users without hardware.
    Emulate(cli::emulate::Args),
    /// Play a trajectory from a CSV file on the daemon, --repeat N times.
    Play(cli::play::Args),
    /// Live view in Foxglove or Lichtblick: a WebSocket bridge to the daemon's socket.
    Foxglove(cli::foxglove::Args),
    /// The running daemon's hysteresis model: load FILE.toml, show, revert.
    Model(cli::model::Args),
}

/// `msmctl --socket P VERB ...` is accepted as well as `msmctl VERB --socket P ...`
/// (docs/cli.md): a leading `--socket` is moved behind the verb.
fn arguments() -> Vec<std::ffi::OsString> {
    let mut args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    let first = args.get(1).and_then(|a| a.to_str()).unwrap_or("");
    let take = if first == "--socket" {
        2
    } else if first.starts_with("--socket=") {
        1
    } else {
        0
    };
    if take > 0 && args.len() > 1 + take {
        let moved: Vec<_> = args.drain(1..1 + take).collect();
        let at = 2.min(args.len());
        for (i, a) in moved.into_iter().enumerate() {
            args.insert(at + i, a);
        }
    }
    args
}

/// The offline verbs write reports, tables and CSV to stdout, often into a pager or
/// `head`: like any Unix filter they end quietly when the reader goes away. Rust
/// ignores SIGPIPE, which turns that into a panic on the next `println!`; the
/// default disposition restores the conventional ending. The verbs that talk to the
/// daemon keep SIGPIPE ignored, so a connection the daemon closes stays an error
/// with a message instead of a silent death.
fn end_quietly_on_a_closed_stdout() {
    // SAFETY: called first in main, before any other thread exists; SIG_DFL is a
    // valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse_from(arguments());
    if matches!(
        cli.verb,
        Verb::Simulate(_)
            | Verb::Margins(_)
            | Verb::Demo(_)
            | Verb::Replay(_)
            | Verb::Identify(_)
            | Verb::Tune(_)
            | Verb::Log(_)
    ) {
        end_quietly_on_a_closed_stdout();
    }
    let result = match cli.verb {
        Verb::Daemon(v) => cli::daemon::run(v),
        Verb::Learn(a) => cli::learn::run(a),
        Verb::Adapt(a) => cli::adapt::run(a),
        Verb::Simulate(a) => cli::simulate::run(a),
        Verb::Margins(a) => cli::margins::run(a),
        Verb::Demo(a) => cli::demo::run(a),
        Verb::Replay(a) => cli::replay::run(a),
        Verb::Identify(a) => cli::identify::run(a),
        Verb::Tune(a) => cli::tune::run(a),
        Verb::Experiment(a) => cli::experiment::run(a),
        Verb::Commission(a) => cli::commission::run(a),
        Verb::Log(a) => cli::log::run(a),
        Verb::Emulate(a) => cli::emulate::run(a),
        Verb::Foxglove(a) => cli::foxglove::run(a),
        Verb::Play(a) => cli::play::run(a),
        Verb::Model(a) => cli::model::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("msmctl: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
