//! `msmctl`'s daemon verbs (docs/cli.md): they speak to a running `msmd` over its
//! socket (docs/protocol.md). Values in lab units (docs/README.md, Names and units); the unit decides whether a
//! value is a position or a current, and it must fit the daemon's mode.

use crate::cli::units::{self, Quantity};
use crate::ipc::client::{socket_path, Client};
use anyhow::{bail, Context as _};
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
            let s = loop {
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
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                print!("{}", format_status(&s));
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
            let s = c.request(&json!({"cmd": "status"}))?;
            let mode = r.get("mode").and_then(Value::as_str).unwrap_or("?");
            let v = num(&s, &["reference_value"]);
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
            c.request(&json!({"cmd": "gains", "kp": kp, "ki": ki}))?;
            let s = c.request(&json!({"cmd": "status"}))?;
            println!(
                "ok: gains in force: kp {:e} A/m, ki {:e} A/(m s)",
                num(&s, &["gains", "kp"]),
                num(&s, &["gains", "ki"])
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
        lab_description(reference, mode == "current")
    );
    Ok(())
}

/// A reference description of the socket in lab units
/// ([`crate::control::reference::lab_units`]).
pub fn lab_description(desc: &str, current_mode: bool) -> String {
    crate::control::reference::lab_units(desc, current_mode)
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

/// What a unit suffix says a value is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Position,
    Current,
    /// A bare number: SI of whatever the mode takes.
    Bare,
}

fn kind_of(text: &str, position: Quantity, current: Quantity) -> Kind {
    let p = units::parse(text, position).is_ok();
    let c = units::parse(text, current).is_ok();
    match (p, c) {
        (true, true) => Kind::Bare,
        (true, false) => Kind::Position,
        (false, true) => Kind::Current,
        (false, false) => Kind::Bare,
    }
}

fn daemon_mode(c: &mut Client) -> anyhow::Result<crate::control::Mode> {
    let s = c.request(&json!({"cmd": "status"}))?;
    s.get("mode")
        .and_then(Value::as_str)
        .and_then(|m| m.parse().ok())
        .context("the daemon's status has no valid `mode`")
}

/// Parse reference values; a unit must fit the daemon's mode (docs/README.md, Names and units: positions
/// in position modes, currents in `current` mode).
fn value_for_mode(c: &mut Client, values: &[(&str, &str)]) -> anyhow::Result<Vec<f64>> {
    let mut out = Vec::new();
    let mut mode = None;
    for (name, text) in values {
        let v = arg(name, text, Quantity::Value)?;
        let kind = kind_of(text, Quantity::Position, Quantity::Current);
        if kind != Kind::Bare {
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
        (true, _) => Kind::Position,
        (_, true) => Kind::Current,
        _ => Kind::Bare,
    };
    if kind != Kind::Bare {
        check_kind("--rate", text, kind, daemon_mode(c)?)?;
    }
    Ok(v)
}

fn check_kind(
    name: &str,
    text: &str,
    kind: Kind,
    mode: crate::control::Mode,
) -> anyhow::Result<()> {
    use crate::control::Mode;
    match (kind, mode) {
        (Kind::Position, Mode::Current) => {
            bail!("{name} {text} is a position but the daemon is in current mode (give A or mA)")
        }
        (Kind::Current, m) if m.is_position() => {
            bail!("{name} {text} is a current but the daemon is in {m} mode (give m, mm or um)")
        }
        _ => Ok(()),
    }
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut cur = v;
    for p in path {
        cur = &cur[*p];
    }
    cur.as_f64().unwrap_or(f64::NAN)
}

fn percentiles(v: &Value) -> String {
    format!(
        "p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1} us",
        num(v, &["p50"]),
        num(v, &["p99"]),
        num(v, &["p999"]),
        num(v, &["max"])
    )
}

/// The `status` object in lab units.
pub fn format_status(s: &Value) -> String {
    let mode = s["mode"].as_str().unwrap_or("?");
    let current_mode = mode == "current";
    let mut out = String::new();
    let mut line = |t: String| {
        out.push_str(&t);
        out.push('\n');
    };
    line(format!(
        "mode        {mode}{}",
        if s["safe_state"].as_bool() == Some(true) {
            " (safe state)"
        } else {
            ""
        }
    ));
    line(format!(
        "reference   {}",
        lab_description(s["reference"].as_str().unwrap_or("?"), current_mode)
    ));
    let r = num(s, &["reference_value"]);
    if !r.is_nan() {
        line(format!(
            "  value     {}",
            if current_mode {
                units::fmt_current(r)
            } else {
                units::fmt_position(r)
            }
        ));
    }
    line(format!(
        "position    {}",
        units::fmt_position(num(s, &["position"]))
    ));
    line(format!(
        "  filtered  {}",
        units::fmt_position(num(s, &["position_filtered"]))
    ));
    line(format!(
        "current     {}",
        units::fmt_current(num(s, &["current"]))
    ));
    out.push_str(&format_stats(s));
    out
}

/// The loop, log, DAQ and real-time lines of `status`.
pub(super) fn format_stats(s: &Value) -> String {
    let lp = &s["loop"];
    let log = &s["log"];
    let rt = &s["realtime"];
    let daq = &s["daq"];
    let mut out = String::new();
    let mut line = |t: String| {
        out.push_str(&t);
        out.push('\n');
    };
    if s["gains"].is_object() {
        line(format!(
            "gains       kp {:e} A/m  ki {:e} A/(m s)",
            num(s, &["gains", "kp"]),
            num(s, &["gains", "ki"])
        ));
    }
    line(format!(
        "loop        {}, {} cycles, {} overruns, {} missed periods",
        clock_text(lp),
        lp["cycles"],
        lp["overruns"],
        lp["missed_periods"]
    ));
    line(format!("  wake      {}", wake_text(lp)));
    line(format!("  cycle     {}", percentiles(&lp["cycle_time_us"])));
    let file = log["file"].as_str().unwrap_or("-");
    line(format!(
        "log         {} ({}), {} samples, {} dropped{}",
        file,
        if log["recording"].as_bool() == Some(true) {
            "recording"
        } else {
            "not recording"
        },
        log["samples"],
        log["dropped"],
        log["error"]
            .as_str()
            .map(|e| format!(", error: {e}"))
            .unwrap_or_default()
    ));
    let faults = &daq["faults"];
    line(format!(
        "daq         {}, {} faults{}",
        daq["backend"].as_str().unwrap_or("?"),
        faults["faults"],
        faults
            .as_object()
            .map(|f| f
                .iter()
                .filter(|(k, v)| *k != "faults" && v.as_u64().unwrap_or(0) > 0)
                .map(|(k, v)| format!(", {k} {v}"))
                .collect::<String>())
            .unwrap_or_default()
    ));
    line(format!(
        "realtime    {}, priority {}, {}, cpu {}",
        if rt["fifo"].as_bool() == Some(true) {
            "SCHED_FIFO"
        } else {
            "not SCHED_FIFO"
        },
        rt["priority"],
        if rt["mlocked"].as_bool() == Some(true) {
            "memory locked"
        } else {
            "memory not locked"
        },
        rt["cpu"]
            .as_u64()
            .map(|c| c.to_string())
            .unwrap_or("any".into())
    ));
    out
}

pub(super) fn loop_text(s: &Value) -> String {
    let lp = &s["loop"];
    let wake = if lp["wake_latency_us"].is_object() {
        format!(
            "wake p99 {:.1} us max {:.1} us",
            num(lp, &["wake_latency_us", "p99"]),
            num(lp, &["wake_latency_us", "max"])
        )
    } else {
        "wake n/a".to_string()
    };
    format!(
        "loop {} | {} cycles, {} overruns | {wake} | cycle p99 {:.1} us | log {} samples, {} dropped",
        clock_text(lp),
        lp["cycles"],
        lp["overruns"],
        num(lp, &["cycle_time_us", "p99"]),
        s["log"]["samples"],
        s["log"]["dropped"],
    )
}

/// Which clock drives the loop and the rate it really runs at.
fn clock_text(lp: &Value) -> String {
    let nominal = num(lp, &["rate_hz"]);
    let measured = match lp["measured_rate_hz"].as_f64() {
        Some(r) => format!("{r:.0} Hz measured"),
        None => "rate not measured yet".to_string(),
    };
    match lp["clock"].as_str() {
        Some("device") => format!("device-clocked ({nominal} Hz nominal, {measured})"),
        Some("lockstep") => format!(
            "lockstep with the device: as fast as it answers, {measured} ({nominal} Hz nominal)"
        ),
        _ => format!("own timer at {nominal} Hz ({measured})"),
    }
}

/// Wake latency, or why there is none: a device-clocked loop waits on the device.
fn wake_text(lp: &Value) -> String {
    if lp["wake_latency_us"].is_object() {
        percentiles(&lp["wake_latency_us"])
    } else {
        "n/a (device-clocked: the loop waits for the device's sample, not a timer)".to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Mode;

    #[test]
    fn replies_are_printed_in_lab_units() {
        assert_eq!(
            lab_description("step value=2e-4", false),
            "step value=200.0 um"
        );
        assert_eq!(
            lab_description("sine offset=2.5e0 amplitude=1e0 frequency=0.5", true),
            "sine offset=2.500 A amplitude=1.000 A frequency=0.5 Hz"
        );
        assert_eq!(
            lab_description("ramp value=1e-4 rate=5e-5", false),
            "ramp value=100.0 um rate=50.0 um/s"
        );
        assert_eq!(lab_description("hold", false), "hold");
        assert_eq!(lab_description("off", false), "off");
    }

    #[test]
    fn units_decide_position_or_current() {
        let k = |t| kind_of(t, Quantity::Position, Quantity::Current);
        assert_eq!(k("200um"), Kind::Position);
        assert_eq!(k("0.2mm"), Kind::Position);
        assert_eq!(k("1.5A"), Kind::Current);
        assert_eq!(k("500mA"), Kind::Current);
        assert_eq!(k("2e-4"), Kind::Bare);
        assert!(check_kind("value", "1.5A", Kind::Current, Mode::TwoDof).is_err());
        assert!(check_kind("value", "200um", Kind::Position, Mode::Current).is_err());
        assert!(check_kind("value", "200um", Kind::Position, Mode::Pi).is_ok());
        assert!(check_kind("value", "1A", Kind::Current, Mode::Current).is_ok());
    }

    #[test]
    fn status_reads_in_lab_units() {
        let s = json!({
            "mode": "2dof", "reference": "step value=2e-4", "reference_value": 2e-4,
            "position": 1.995e-4, "position_filtered": 2e-4, "current": 2.5,
            "safe_state": false, "gains": {"kp": 1.13e4, "ki": 3.06e5},
            "loop": {"rate_hz": 2000.0, "cycles": 10, "overruns": 0, "missed_periods": 0,
                "wake_latency_us": {"p50": 5.0, "p99": 20.0, "p999": 30.0, "max": 40.0},
                "cycle_time_us": {"p50": 1.0, "p99": 2.0, "p999": 3.0, "max": 4.0}},
            "log": {"file": null, "samples": 0, "dropped": 0, "recording": false, "error": null},
            "daq": {"backend": "mock", "faults": {"faults": 0, "timeouts": 2}},
            "realtime": {"fifo": false, "priority": 0, "mlocked": false, "cpu": null}
        });
        let t = format_status(&s);
        assert!(t.contains("position    199.5 um"), "{t}");
        assert!(t.contains("value     200.0 um"), "{t}");
        assert!(t.contains("current     2.500 A"), "{t}");
        assert!(t.contains("p99 20.0"), "{t}");
        assert!(t.contains("timeouts 2"), "{t}");
        assert!(t.contains("cpu any"), "{t}");
    }
}
