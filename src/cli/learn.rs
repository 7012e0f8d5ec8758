//! `msmctl learn on|off|reset`: the learning feedforward of a running daemon
//! (docs/control.md §8, docs/cli.md). Sends `{"cmd":"learn","action":…}` and prints the
//! learner's state from the status that follows.

use super::daemon::Connection;
use super::status_text::learn_text;
use serde_json::json;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Action {
    /// Learn whenever the reference is periodic (afresh, also after the monitor).
    On,
    /// Stop learning; the correction fades out.
    Off,
    /// Clear the table; learning starts again from the next period.
    Reset,
}

impl Action {
    fn as_str(self) -> &'static str {
        match self {
            Action::On => "on",
            Action::Off => "off",
            Action::Reset => "reset",
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct Args {
    pub action: Action,
    #[command(flatten)]
    pub conn: Connection,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut c = a.conn.connect()?;
    c.request(&json!({"cmd": "learn", "action": a.action.as_str()}))?;
    let status = c.status()?;
    match learn_text(&status) {
        Some(l) => println!("ok: {}", l.trim_start_matches("learn").trim_start()),
        None => println!("ok: learn {} applied", a.action.as_str()),
    }
    Ok(())
}
