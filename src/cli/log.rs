//! `msmctl log`: MCAP log maintenance (docs/cli.md, docs/mcap.md): `recover FILE [-o OUT]`, `info FILE`.

use crate::log::info::LogInfo;
use crate::log::recover::{default_output, recover};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `msmctl log`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub verb: Verb,
}

#[derive(Debug, clap::Subcommand)]
pub enum Verb {
    /// Write a complete copy of an unfinished (crashed) log: every complete chunk's
    /// samples, events and metadata. Never modifies FILE.
    Recover {
        /// The log to recover.
        file: PathBuf,
        /// Output file (default: FILE.recovered.mcap beside FILE); never overwritten.
        #[arg(short = 'o', long = "out")]
        out: Option<PathBuf>,
    },
    /// Duration, samples, seq gaps, drops, flags, events and config of a log.
    Info {
        /// The log to describe.
        file: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Read every sample even when the file's summary has the counts.
        #[arg(long)]
        scan: bool,
    },
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.verb {
        Verb::Recover { file, out } => {
            let out = out.unwrap_or_else(|| default_output(&file));
            let r = recover(&file, &out)?;
            println!(
                "{} → {}: {} samples (seq {} … {}), {} events, {} complete chunks",
                r.input.display(),
                r.output.display(),
                r.samples,
                r.first_seq.map_or("-".into(), |s| s.to_string()),
                r.last_seq.map_or("-".into(), |s| s.to_string()),
                r.events,
                r.chunks,
            );
            for c in &r.corrupt_chunks {
                println!("left out a corrupt chunk at byte {}: {}", c.offset, c.what);
            }
            if r.input_complete {
                println!("the input was already complete (it has its summary)");
            } else if let Some(cut) = &r.cut {
                println!(
                    "kept {} of {} bytes; dropped the rest from byte {}: {}",
                    r.kept_bytes, r.input_bytes, cut.offset, cut.what
                );
            } else {
                println!(
                    "kept {} of {} bytes (the input ended at a record boundary without its summary)",
                    r.kept_bytes, r.input_bytes
                );
            }
            Ok(())
        }
        Verb::Info { file, json, scan } => {
            let info = if scan {
                LogInfo::scan(&file)?
            } else {
                LogInfo::read(&file)?
            };
            let text = if json {
                format!("{}\n", serde_json::to_string_pretty(&info)?)
            } else {
                info.to_string()
            };
            let mut out = std::io::stdout().lock();
            match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
                // `msmctl log info FILE | head` is fine.
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
                r => Ok(r?),
            }
        }
    }
}
