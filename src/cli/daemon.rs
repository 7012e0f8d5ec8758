//! `msmctl`'s daemon verbs (docs/cli.md): they speak to a running `msmd` over its
//! socket (docs/protocol.md); [`super::status_text`] prints `status`, [`super::watch`] is
//! the live view. Values in lab units (docs/README.md, Names and units); the unit decides whether a
//! value is a position or a current, and it must fit the daemon's mode.

use super::status_text::format_status;
use crate::cli::units::{self, Quantity};
use crate::control::reference::lab_units;
use crate::ipc::client::{socket_path, Client};
use crate::ipc::Status;
use anyhow::bail;
use serde_json::{json, Value};
use std::path::PathBuf;

/// How to reach the daemon.
#[derive(Debug, Clone, clap::Args)]
pub struct Connection {
    /// The daemon's socket (default: socket.path of /etc/msmd/msmd.toml, else
    /// /run/msmd/msmd.sock).
    #[arg(long, env = "MSMD_SOCKET", value_name = "PATH")]
    pub socket: Option<PathBuf>,
}

impl Connection {
    pub fn path(&self) -> PathBuf {
        socket_path(self.socket.as_deref())
    }

    pub fn connect(&self) -> anyhow::Result<Client> {
        Ok(Client::connect(self.path())?)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RecordVerb {
    Start,
    Stop,
    Rotate,
}

/// The daemon verbs, flattened into `msmctl`'s subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum DaemonVerb {
    /// Show the daemon's state in lab units (--json: the raw status object).
    Status {
        #[arg(long)]
        json: bool,
        /// Wait up to this long for a daemon to answer (e.g. `--wait 10s` right after
        /// starting one); without it, fail at once when none does.
        #[arg(long)]
        wait: Option<String>,
        #[command(flatten)]
        conn: Connection,
    },
    /// Switch the mode: off, current, pi, ff, 2dof.
    Mode {
        mode: String,
        #[command(flatten)]
        conn: Connection,
    },
    /// Step the reference to V (e.g. 200um, 1.5A).
    Step {
        #[arg(allow_hyphen_values = true)]
        value: String,
        #[command(flatten)]
        conn: Connection,
    },
    /// Ramp the reference to V at --rate R (e.g. 100um/s, 0.5A/s).
    Ramp {
        #[arg(allow_hyphen_values = true)]
        value: String,
        #[arg(long)]
        rate: String,
        #[command(flatten)]
        conn: Connection,
    },
    /// A sine reference from phase 0.
    Sine {
        #[command(flatten)]
        wave: Periodic,
        #[command(flatten)]
        conn: Connection,
    },
    /// A triangle reference from phase 0.
    Triangle {
        #[command(flatten)]
        wave: Periodic,
        #[command(flatten)]
        conn: Connection,
    },
    /// A linear chirp f0 → f1 over --duration.
    Chirp {
        /// Centre value (e.g. 200um).
        #[arg(long, allow_hyphen_values = true)]
        offset: String,
        /// Amplitude (e.g. 10um).
        #[arg(long, allow_hyphen_values = true)]
        amplitude: String,
        /// Start frequency (e.g. 1Hz).
        #[arg(long)]
        f0: String,
        /// End frequency (e.g. 300Hz).
        #[arg(long)]
        f1: String,
        /// Sweep time (e.g. 10s).
        #[arg(long)]
        duration: String,
        #[command(flatten)]
        conn: Connection,
    },
    /// Keep the present reference.
    Hold {
        #[command(flatten)]
        conn: Connection,
    },
    /// Safe state: mode off, 0 A.
    Stop {
        #[command(flatten)]
        conn: Connection,
    },
    /// Set the PI gains: kp in A/m, ki in A/(m·s).
    Gains {
        #[arg(long, allow_hyphen_values = true)]
        kp: f64,
        #[arg(long, allow_hyphen_values = true)]
        ki: f64,
        #[command(flatten)]
        conn: Connection,
    },
    /// Start, stop or rotate the MCAP recording.
    Record {
        action: RecordVerb,
        #[command(flatten)]
        conn: Connection,
    },
    /// Live view of reference, position, current, error and loop statistics
    /// (q or Ctrl-C quits; prints lines when stdout is not a terminal).
    Watch {
        /// Samples per second to show.
        #[arg(long, default_value = "50Hz")]
        rate: String,
        /// Seconds of history in the plots.
        #[arg(long, default_value = "10s")]
        window: String,
        /// Stop after this many samples (default: until quit).
        #[arg(long)]
        count: Option<u64>,
        #[command(flatten)]
        conn: Connection,
    },
}

/// `--offset --amplitude --frequency [--cycles]` of sine and triangle.
#[derive(Debug, Clone, clap::Args)]
pub struct Periodic {
    /// Centre value (e.g. 200um, 2.5A).
    #[arg(long, allow_hyphen_values = true)]
    offset: String,
    /// Amplitude (e.g. 150um, 1A).
    #[arg(long, allow_hyphen_values = true)]
    amplitude: String,
    /// Frequency (e.g. 1Hz).
    #[arg(long)]
    frequency: String,
    /// Periods to run, then hold the last value (default: forever).
    #[arg(long)]
    cycles: Option<f64>,
}

pub fn run(verb: DaemonVerb) -> anyhow::Result<()> {
    match verb {
        DaemonVerb::Status { json, wait, conn } => {
            let wait = match wait {
                Some(w) => arg("--wait", &w, Quantity::Duration)?,
                None => 0.0,
            };
            if !(0.0..=3600.0).contains(&wait) {
                bail!("--wait {wait} s: give 0 to 1 h");
            }
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(wait);
            let reply = loop {
                let attempt = conn
                    .connect()
                    .and_then(|mut c| Ok(c.request(&json!({"cmd": "status"}))?));
                match attempt {
                    Ok(s) => break s,
                    Err(_) if std::time::Instant::now() < deadline => {
                        std::thread::sleep(std::time::Duration::from_millis(50))
                    }
                    Err(e) => return Err(e),
                }
            };
            if json {
                println!("{}", serde_json::to_string_pretty(&reply)?);
            } else {
                print!("{}", format_status(&Status::from_reply(&reply)?));
            }
            Ok(())
        }
        DaemonVerb::Mode { mode, conn } => {
            let m: crate::control::Mode = mode.parse().map_err(anyhow::Error::msg)?;
            send(&conn, json!({"cmd": "mode", "mode": m.as_str()}))
        }
        DaemonVerb::Step { value, conn } => {
            let mut c = conn.connect()?;
            let v = value_for_mode(&mut c, &[("value", &value)])?;
            confirm(c.request(&json!({"cmd": "step", "value": v[0]}))?)
        }
        DaemonVerb::Ramp { value, rate, conn } => {
            let mut c = conn.connect()?;
            let v = value_for_mode(&mut c, &[("value", &value)])?;
            let r = rate_for_mode(&mut c, &rate)?;
            confirm(c.request(&json!({"cmd": "ramp", "value": v[0], "rate": r}))?)
        }
        DaemonVerb::Sine { wave, conn } => periodic("sine", &wave, &conn),
        DaemonVerb::Triangle { wave, conn } => periodic("triangle", &wave, &conn),
        DaemonVerb::Chirp {
            offset,
            amplitude,
            f0,
            f1,
            duration,
            conn,
        } => {
            let mut c = conn.connect()?;
            let v = value_for_mode(&mut c, &[("offset", &offset), ("amplitude", &amplitude)])?;
            let req = json!({
                "cmd": "chirp",
                "offset": v[0],
                "amplitude": v[1],
                "f0": arg("f0", &f0, Quantity::Frequency)?,
                "f1": arg("f1", &f1, Quantity::Frequency)?,
                "duration": arg("duration", &duration, Quantity::Duration)?,
            });
            confirm(c.request(&req)?)
        }
        DaemonVerb::Hold { conn } => {
            let mut c = conn.connect()?;
            let r = c.request(&json!({"cmd": "hold"}))?;
            // What is held is the reference's present value.
            let s = c.status()?;
            let mode = r.get("mode").and_then(Value::as_str).unwrap_or("?");
            let v = f64::from(s.reference_value);
            let held = if mode == "current" {
                units::fmt_current(v)
            } else {
                units::fmt_position(v)
            };
            println!("ok: mode {mode}, holding {held}");
            Ok(())
        }
        DaemonVerb::Stop { conn } => send(&conn, json!({"cmd": "stop"})),
        DaemonVerb::Gains { kp, ki, conn } => {
            let mut c = conn.connect()?;
            c.set_gains(kp, ki)?;
            let g = c.status()?.gains;
            println!(
                "ok: gains in force: kp {:e} A/m, ki {:e} A/(m s)",
                g.kp, g.ki
            );
            Ok(())
        }
        DaemonVerb::Record { action, conn } => {
            let action = match action {
                RecordVerb::Start => "start",
                RecordVerb::Stop => "stop",
                RecordVerb::Rotate => "rotate",
            };
            let mut c = conn.connect()?;
            let r = c.request(&json!({"cmd": "record", "action": action}))?;
            match r.get("file").and_then(Value::as_str) {
                Some(f) => println!("recording to {f}"),
                None => println!("not recording"),
            }
            Ok(())
        }
        DaemonVerb::Watch {
            rate,
            window,
            count,
            conn,
        } => {
            let rate = arg("--rate", &rate, Quantity::Frequency)?;
            let window = arg("--window", &window, Quantity::Duration)?;
            if !(window > 0.0 && window <= 3600.0) {
                bail!("--window {window} s: give 0 < window ≤ 1 h");
            }
            super::watch::watch(&conn, rate, window, count)
        }
    }
}

fn arg(name: &str, text: &str, q: Quantity) -> anyhow::Result<f64> {
    units::parse(text, q).map_err(|e| anyhow::anyhow!("{name}: {e}"))
}

fn send(conn: &Connection, req: Value) -> anyhow::Result<()> {
    let mut c = conn.connect()?;
    confirm(c.request(&req)?)
}

/// Print what the daemon now runs, in lab units.
fn confirm(r: Value) -> anyhow::Result<()> {
    let mode = r.get("mode").and_then(Value::as_str).unwrap_or("?");
    let reference = r.get("reference").and_then(Value::as_str).unwrap_or("?");
    println!(
        "ok: mode {mode}, reference {}",
        lab_units(reference, mode == "current")
    );
    Ok(())
}

fn periodic(kind: &str, w: &Periodic, conn: &Connection) -> anyhow::Result<()> {
    let mut c = conn.connect()?;
    let v = value_for_mode(
        &mut c,
        &[("offset", &w.offset), ("amplitude", &w.amplitude)],
    )?;
    let mut req = json!({
        "cmd": kind,
        "offset": v[0],
        "amplitude": v[1],
        "frequency": arg("--frequency", &w.frequency, Quantity::Frequency)?,
    });
    if let Some(n) = w.cycles {
        req["cycles"] = json!(n);
    }
    confirm(c.request(&req)?)
}

/// What a value's unit says it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ValueUnit {
    Position,
    Current,
    /// A bare number: SI of whatever the mode takes.
    SiOfTheMode,
}

fn kind_of(text: &str, position: Quantity, current: Quantity) -> ValueUnit {
    let p = units::parse(text, position).is_ok();
    let c = units::parse(text, current).is_ok();
    match (p, c) {
        (true, true) => ValueUnit::SiOfTheMode,
        (true, false) => ValueUnit::Position,
        (false, true) => ValueUnit::Current,
        (false, false) => ValueUnit::SiOfTheMode,
    }
}

fn daemon_mode(c: &mut Client) -> anyhow::Result<crate::control::Mode> {
    Ok(c.status()?.mode)
}

/// Parse reference values; a unit must fit the daemon's mode (docs/README.md, Names and units: positions
/// in position modes, currents in `current` mode).
fn value_for_mode(c: &mut Client, values: &[(&str, &str)]) -> anyhow::Result<Vec<f64>> {
    let mut out = Vec::new();
    let mut mode = None;
    for (name, text) in values {
        let v = arg(name, text, Quantity::Value)?;
        let kind = kind_of(text, Quantity::Position, Quantity::Current);
        if kind != ValueUnit::SiOfTheMode {
            let m = match mode {
                Some(m) => m,
                None => *mode.insert(daemon_mode(c)?),
            };
            check_kind(name, text, kind, m)?;
        }
        out.push(v);
    }
    Ok(out)
}

fn rate_for_mode(c: &mut Client, text: &str) -> anyhow::Result<f64> {
    let v = arg("--rate", text, Quantity::Rate)?;
    let is_current = text.trim_end().ends_with("A/s");
    let is_position = text.trim_end().ends_with("m/s");
    let kind = match (is_position, is_current) {
        (true, _) => ValueUnit::Position,
        (_, true) => ValueUnit::Current,
        _ => ValueUnit::SiOfTheMode,
    };
    if kind != ValueUnit::SiOfTheMode {
        check_kind("--rate", text, kind, daemon_mode(c)?)?;
    }
    Ok(v)
}

fn check_kind(
    name: &str,
    text: &str,
    kind: ValueUnit,
    mode: crate::control::Mode,
) -> anyhow::Result<()> {
    use crate::control::Mode;
    match (kind, mode) {
        (ValueUnit::Position, Mode::Current) => {
            bail!("{name} {text} is a position but the daemon is in current mode (give A or mA)")
        }
        (ValueUnit::Current, m) if m.is_position() => {
            bail!("{name} {text} is a current but the daemon is in {m} mode (give m, mm or um)")
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Mode;

    #[test]
    fn replies_are_printed_in_lab_units() {
        assert_eq!(lab_units("step value=2e-4", false), "step value=200.0 um");
        assert_eq!(
            lab_units("sine offset=2.5e0 amplitude=1e0 frequency=0.5", true),
            "sine offset=2.500 A amplitude=1.000 A frequency=0.5 Hz"
        );
        assert_eq!(
            lab_units("ramp value=1e-4 rate=5e-5", false),
            "ramp value=100.0 um rate=50.0 um/s"
        );
        assert_eq!(lab_units("hold", false), "hold");
        assert_eq!(lab_units("off", false), "off");
    }

    #[test]
    fn units_decide_position_or_current() {
        let k = |t| kind_of(t, Quantity::Position, Quantity::Current);
        assert_eq!(k("200um"), ValueUnit::Position);
        assert_eq!(k("0.2mm"), ValueUnit::Position);
        assert_eq!(k("1.5A"), ValueUnit::Current);
        assert_eq!(k("500mA"), ValueUnit::Current);
        assert_eq!(k("2e-4"), ValueUnit::SiOfTheMode);
        assert!(check_kind("value", "1.5A", ValueUnit::Current, Mode::TwoDof).is_err());
        assert!(check_kind("value", "200um", ValueUnit::Position, Mode::Current).is_err());
        assert!(check_kind("value", "200um", ValueUnit::Position, Mode::Pi).is_ok());
        assert!(check_kind("value", "1A", ValueUnit::Current, Mode::Current).is_ok());
    }
}
