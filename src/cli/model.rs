//! `msmctl model load FILE.toml | show [--toml|--json] | revert` (docs/cli.md): swap the
//! running daemon's hysteresis model (docs/protocol.md, `model`). Thin: read the file,
//! call the client, print.

use super::daemon::Connection;
use crate::ipc::status::{ModelReply, ModelStatus};
use crate::model::HysteresisModel;
use anyhow::Context;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub action: Action,
}

#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Swap in the model of FILE (a TOML file with a `[model]` table: dc_gain, alpha,
    /// beta, gamma, m), bumplessly; answered once the loop runs it.
    Load {
        file: PathBuf,
        #[command(flatten)]
        conn: Connection,
    },
    /// The model in force and where it came from.
    Show {
        /// Print the model as a `[model]` table (for a file, or `[model] file`).
        #[arg(long, conflicts_with = "json")]
        toml: bool,
        /// Print the daemon's reply: `model_status` and `model`.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        conn: Connection,
    },
    /// Back to the model the daemon started with.
    Revert {
        #[command(flatten)]
        conn: Connection,
    },
}

/// One line: which model runs, since when.
pub fn status_line(s: &ModelStatus) -> String {
    format!(
        "{} operators, dc_gain {:e} m/A, from {} since seq {} ({} changes since start)",
        s.operators, s.dc_gain, s.source, s.since_seq, s.changes
    )
}

fn show_text(r: &ModelReply) -> String {
    let m = &r.model;
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    format!(
        "model   {}\nalpha   [{}] A\nbeta    [{}] A\ngamma   [{}]\nm       [{}]",
        status_line(&r.model_status),
        list(&m.alpha),
        list(&m.beta),
        list(&m.gamma),
        list(&m.m)
    )
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.action {
        Action::Load { file, conn } => {
            let model = HysteresisModel::load(&file)?;
            let s = conn
                .connect()?
                .load_model(&model)
                .with_context(|| format!("loading the model of {}", file.display()))?;
            println!("model   {}", status_line(&s));
        }
        Action::Show { toml, json, conn } => {
            let r = conn.connect()?.show_model()?;
            if toml {
                print!("{}", r.model.to_toml_table());
            } else if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{}", show_text(&r));
            }
        }
        Action::Revert { conn } => {
            let s = conn.connect()?.revert_model()?;
            println!("model   {}", status_line(&s));
        }
    }
    Ok(())
}
