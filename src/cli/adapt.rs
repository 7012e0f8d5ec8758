//! `msmctl adapt on|off|reset` (docs/cli.md): online adaptation of the daemon's model
//! weights (docs/control.md §9). Parses, sends `{"cmd":"adapt","action":...}`, prints the
//! `status.adapt` the daemon answers with.

use super::daemon::Connection;
use crate::ipc::status::AdaptStatus;
use serde_json::{json, Value};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Action {
    /// Adapt whenever the mode is ff or 2dof.
    On,
    /// Stop adapting; the last accepted weights stay in force.
    Off,
    /// Back to the commissioned weights (adapting stays on or off).
    Reset,
}

/// Arguments of `msmctl adapt`.
#[derive(Debug, clap::Args)]
pub struct Args {
    pub action: Action,
    /// Print the reply's `adapt` object as JSON.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub conn: Connection,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let action = match args.action {
        Action::On => "on",
        Action::Off => "off",
        Action::Reset => "reset",
    };
    let mut c = args.conn.connect()?;
    let r = c.request(&json!({"cmd": "adapt", "action": action}))?;
    let a = r.get("adapt").cloned().unwrap_or(Value::Null);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&a)?);
        return Ok(());
    }
    let s: AdaptStatus = serde_json::from_value(a)
        .map_err(|e| anyhow::anyhow!("the daemon's adapt reply does not read: {e}"))?;
    println!("{}", summary(&s));
    Ok(())
}

/// One line: state, counts, the held-out error in µm, the weights.
pub fn summary(s: &AdaptStatus) -> String {
    let um = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.2} um", v * 1e6));
    let weights: Vec<String> = s.weights.iter().map(|g| format!("{g:.4}")).collect();
    format!(
        "ok: adapt {}, {} accepted, {} rejected, held-out rms {}, weights [{}]{}",
        s.state.as_str(),
        s.accepted,
        s.rejected,
        um(s.held_out_rms_m),
        weights.join(", "),
        if s.commissioned {
            " (commissioned)"
        } else {
            ""
        }
    )
}
