//! `msmctl experiment hysteresis|frf` (docs/cli.md): drive a
//! running `msmd` over its control socket (docs/protocol.md) through the seed's
//! identification excitations (docs/control.md §7) in `current` mode, each excitation in a
//! log file of its own (docs/mcap.md), then back to 0 A and mode `off`.
//!
//! - `hysteresis`: for each amplitude A a triangle spanning 0..A (offset A/2,
//!   amplitude A/2), reached by a ramp to its offset, for `msmctl identify hysteresis`.
//! - `frf`: a sine sequence at log-spaced frequencies around a bias current, for
//!   `msmctl identify frf`.
//!
//! Every argument is checked before the first motion command; the daemon's limits
//! come from its `status`. Each reference is waited for in controller time (the
//! status `seq`, docs/mcap.md: t = seq / rate_hz), never the wall clock. Ctrl-C (SIGINT),
//! SIGTERM and SIGHUP, a refusal or any other failure after the first motion
//! command send `stop` (docs/protocol.md: mode off, 0 A) before exiting non-zero, unless
//! another client has taken the daemon over.

use crate::cli::daemon::Connection;
use crate::cli::units::{self, Quantity};
use crate::config::CURRENT_LIMIT_A;
use crate::control::{Command, Mode, Reference};
use crate::ipc::client::Client;
use anyhow::{anyhow, bail, Context as _};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::{json, Value};
use std::io::IsTerminal as _;
use std::sync::atomic::{AtomicI32, Ordering::SeqCst};
use std::time::{Duration, Instant};

/// How often the daemon's `status` is polled while a reference runs.
const POLL: Duration = Duration::from_millis(20);

/// A control loop whose `seq` does not advance for this long is not running.
const STALL: Duration = Duration::from_secs(2);

/// Cycles waited beyond a reference's own duration: the reference is set at the
/// cycle boundary before the confirmation, so one cycle is enough; two for margin.
const MARGIN_CYCLES: u64 = 2;

/// Arguments of `msmctl experiment`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

/// Which excitation to run.
#[derive(Debug, clap::Subcommand)]
pub enum What {
    /// Triangles 0..A for each amplitude (the seed's 0.1 Hz, 5 A triangle and smaller
    /// ones), for `msmctl identify hysteresis`.
    Hysteresis(HysteresisArgs),
    /// A sine sequence at log-spaced frequencies around a bias current, for
    /// `msmctl identify frf`.
    Frf(FrfArgs),
}

/// Arguments of `msmctl experiment hysteresis`.
#[derive(Debug, clap::Args)]
pub struct HysteresisArgs {
    /// Peak currents, comma-separated; each triangle spans 0 A .. the amplitude.
    #[arg(long, default_value = "5A,4A,3A,2A", value_name = "LIST")]
    pub amplitudes: String,
    /// Triangle frequency.
    #[arg(long, default_value = "0.1Hz")]
    pub frequency: String,
    /// Periods of each triangle.
    #[arg(long, default_value = "1", allow_hyphen_values = true)]
    pub cycles: String,
    /// Rate of the ramps between triangles and back to 0 A (default: the slope of
    /// the triangle that follows, or of the last one for the return).
    #[arg(long, value_name = "RATE")]
    pub ramp_rate: Option<String>,
    #[command(flatten)]
    pub conn: Connection,
}

/// Arguments of `msmctl experiment frf`.
#[derive(Debug, clap::Args)]
pub struct FrfArgs {
    /// Centre current of every sine.
    #[arg(long, default_value = "2.5A", allow_hyphen_values = true)]
    pub bias: String,
    /// Sine amplitude.
    #[arg(long, default_value = "0.5A", allow_hyphen_values = true)]
    pub amplitude: String,
    /// Lowest frequency.
    #[arg(long, default_value = "1Hz")]
    pub from: String,
    /// Highest frequency (at most the daemon's `control.max_reference_hz`, 100 Hz by
    /// default: raise it in the daemon's config to identify higher).
    #[arg(long, default_value = "100Hz")]
    pub to: String,
    /// Number of log-spaced frequencies from --from to --to.
    #[arg(long, default_value = "20", allow_hyphen_values = true)]
    pub points: String,
    /// Periods measured at each frequency.
    #[arg(long, default_value = "10", allow_hyphen_values = true)]
    pub periods: String,
    /// Periods run before the measured ones at each frequency, for the transient.
    #[arg(long, default_value = "3", allow_hyphen_values = true)]
    pub settle_periods: String,
    /// Rate of the ramps to the bias and back to 0 A (default: the slope of the
    /// seed's identification triangle, 5 A at 0.1 Hz, docs/control.md §7).
    #[arg(long, default_value = "1A/s", value_name = "RATE")]
    pub ramp_rate: String,
    #[command(flatten)]
    pub conn: Connection,
}

/// The hysteresis excitation, its arguments checked and in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Hysteresis {
    /// Peak currents, A.
    pub amplitudes: Vec<f64>,
    /// Hz.
    pub frequency: f64,
    /// Periods per triangle.
    pub cycles: f64,
    /// A/s; `None`: each triangle's own slope.
    pub ramp_rate: Option<f64>,
}

/// The FRF excitation, its arguments checked and in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Frf {
    /// A.
    pub bias: f64,
    /// A.
    pub amplitude: f64,
    /// Hz.
    pub from: f64,
    /// Hz.
    pub to: f64,
    pub points: u32,
    pub periods: u32,
    pub settle_periods: u32,
    /// A/s.
    pub ramp_rate: f64,
}

/// What the daemon allows, from its `status`.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonLimits {
    /// The loop rate, Hz (`loop.rate_hz`).
    pub rate_hz: f64,
    /// Highest current reference, A.
    pub current_max: f64,
    /// Where `current_max` came from, for messages.
    pub current_max_source: &'static str,
    /// Highest reference frequency the daemon accepts, Hz (`control.max_reference_hz`),
    /// if it reports one.
    pub max_reference_hz: Option<f64>,
}

impl DaemonLimits {
    /// Read the limits off a `status` object (docs/protocol.md): `loop.rate_hz`, and
    /// `limits.current_max` if the daemon reports it, else the amplifier limit of
    /// 5 A (docs/config.md, docs/control.md §4: current_max ≤ 5 A).
    pub fn from_status(status: &Value) -> anyhow::Result<DaemonLimits> {
        let rate_hz = status["loop"]["rate_hz"]
            .as_f64()
            .filter(|r| r.is_finite() && *r > 0.0)
            .with_context(|| {
                format!(
                    "the daemon's status has no valid loop.rate_hz (got {})",
                    status["loop"]["rate_hz"]
                )
            })?;
        let reported = status["limits"]["current_max"]
            .as_f64()
            .filter(|c| c.is_finite() && *c > 0.0);
        let (current_max, current_max_source) = match reported {
            Some(c) if c <= CURRENT_LIMIT_A => (c, "the daemon's control.current_max"),
            _ => (
                CURRENT_LIMIT_A,
                "the amplifier limit (the daemon's status reports no lower current_max)",
            ),
        };
        let max_reference_hz = status["limits"]["max_reference_hz"]
            .as_f64()
            .filter(|f| f.is_finite() && *f > 0.0);
        Ok(DaemonLimits {
            rate_hz,
            current_max,
            current_max_source,
            max_reference_hz,
        })
    }

    fn nyquist(&self) -> f64 {
        self.rate_hz / 2.0
    }
}

/// One experiment as the daemon will run it: the references in order, all in
/// `current` mode, then a ramp back to 0 A at `return_rate`.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// `hysteresis` or `frf`: the `msmctl identify` verb the log is for.
    pub kind: &'static str,
    pub steps: Vec<Reference>,
    /// A/s.
    pub return_rate: f64,
}

fn parse_arg(name: &str, text: &str, q: Quantity) -> anyhow::Result<f64> {
    units::parse(text, q).map_err(|e| anyhow!("{name}: {e}"))
}

fn positive(name: &str, text: &str, q: Quantity) -> anyhow::Result<f64> {
    let v = parse_arg(name, text, q)?;
    if v <= 0.0 {
        bail!("{name} {text} must be positive");
    }
    Ok(v)
}

fn count(name: &str, text: &str, min: u32) -> anyhow::Result<u32> {
    let n: u32 = text
        .trim()
        .parse()
        .map_err(|_| anyhow!("{name}: `{text}` is not a whole number"))?;
    if n < min {
        bail!("{name} {n} must be at least {min}");
    }
    Ok(n)
}

fn rate(name: &str, text: &str) -> anyhow::Result<f64> {
    let t = text.trim_end();
    if t.ends_with("m/s") {
        bail!("{name} {text} is a position rate; the experiment runs in current mode (give A/s or mA/s)");
    }
    positive(name, text, Quantity::Rate)
}

impl Hysteresis {
    /// Check the arguments that need no daemon (units, signs, counts).
    pub fn from_args(a: &HysteresisArgs) -> anyhow::Result<Hysteresis> {
        let mut amplitudes = Vec::new();
        for part in a.amplitudes.split(',') {
            let part = part.trim();
            if part.is_empty() {
                bail!(
                    "--amplitudes `{}`: an empty entry (give e.g. 5A,4A,3A,2A)",
                    a.amplitudes
                );
            }
            let a = positive("--amplitudes", part, Quantity::Current)?;
            if a > CURRENT_LIMIT_A {
                bail!("--amplitudes: {part} is above the amplifier limit of {CURRENT_LIMIT_A} A");
            }
            amplitudes.push(a);
        }
        let frequency = positive("--frequency", &a.frequency, Quantity::Frequency)?;
        let cycles = positive("--cycles", &a.cycles, Quantity::Count)?;
        let ramp_rate = a
            .ramp_rate
            .as_deref()
            .map(|r| rate("--ramp-rate", r))
            .transpose()?;
        Ok(Hysteresis {
            amplitudes,
            frequency,
            cycles,
            ramp_rate,
        })
    }

    /// Check against the daemon's limits.
    pub fn check(&self, lim: &DaemonLimits) -> anyhow::Result<()> {
        for &a in &self.amplitudes {
            if a > lim.current_max {
                bail!(
                    "--amplitudes: {} is above {} A, {}",
                    units::fmt_current(a),
                    lim.current_max,
                    lim.current_max_source
                );
            }
        }
        if self.frequency >= lim.nyquist() {
            bail!(
                "--frequency {} Hz must be below the daemon's Nyquist rate {} Hz",
                self.frequency,
                lim.nyquist()
            );
        }
        if let Some(f) = lim.max_reference_hz.filter(|&f| self.frequency > f) {
            bail!(
                "--frequency {} Hz is above the daemon's control.max_reference_hz = {f} Hz",
                self.frequency
            );
        }
        Ok(())
    }

    /// Slope of the 0..A triangle at `frequency`: 2·A per period, A/s.
    fn slope(&self, a: f64) -> f64 {
        2.0 * a * self.frequency
    }

    /// For each amplitude A: a ramp to A/2, then a triangle of offset A/2 and
    /// amplitude A/2 (it starts at its offset going up, docs/control.md §7, so it spans 0..A).
    pub fn plan(&self) -> Plan {
        let mut steps = Vec::new();
        for &a in &self.amplitudes {
            steps.push(Reference::Ramp {
                value: a / 2.0,
                rate: self.ramp_rate.unwrap_or(self.slope(a)),
            });
            steps.push(Reference::Triangle {
                offset: a / 2.0,
                amplitude: a / 2.0,
                frequency: self.frequency,
                cycles: Some(self.cycles),
            });
        }
        let last = self.amplitudes.last().copied().unwrap_or(CURRENT_LIMIT_A);
        Plan {
            kind: "hysteresis",
            steps,
            return_rate: self.ramp_rate.unwrap_or(self.slope(last)),
        }
    }
}

impl Frf {
    /// Check the arguments that need no daemon (units, signs, counts, the span
    /// above 0 A).
    pub fn from_args(a: &FrfArgs) -> anyhow::Result<Frf> {
        let bias = parse_arg("--bias", &a.bias, Quantity::Current)?;
        let amplitude = positive("--amplitude", &a.amplitude, Quantity::Current)?;
        if bias - amplitude < 0.0 {
            bail!(
                "--bias {} minus --amplitude {} goes below 0 A (current mode takes 0 A .. current_max)",
                a.bias,
                a.amplitude
            );
        }
        if bias + amplitude > CURRENT_LIMIT_A {
            bail!(
                "--bias {} plus --amplitude {} goes above the amplifier limit of {CURRENT_LIMIT_A} A",
                a.bias,
                a.amplitude
            );
        }
        let from = positive("--from", &a.from, Quantity::Frequency)?;
        let to = positive("--to", &a.to, Quantity::Frequency)?;
        if to < from {
            bail!("--to {} is below --from {}", a.to, a.from);
        }
        let points = count("--points", &a.points, 1)?;
        if points == 1 && to != from {
            bail!(
                "--points 1 measures one frequency: give --to equal to --from, or at least 2 points"
            );
        }
        if points >= 2 && to == from {
            bail!(
                "--points {points} between --from {} and --to {}: one frequency needs --points 1",
                a.from,
                a.to
            );
        }
        let periods = count("--periods", &a.periods, 1)?;
        let settle_periods = count("--settle-periods", &a.settle_periods, 0)?;
        let ramp_rate = rate("--ramp-rate", &a.ramp_rate)?;
        Ok(Frf {
            bias,
            amplitude,
            from,
            to,
            points,
            periods,
            settle_periods,
            ramp_rate,
        })
    }

    /// Check against the daemon's limits.
    pub fn check(&self, lim: &DaemonLimits) -> anyhow::Result<()> {
        let top = self.bias + self.amplitude;
        if top > lim.current_max {
            bail!(
                "--bias {} plus --amplitude {} reaches {}, above {} A, {}",
                units::fmt_current(self.bias),
                units::fmt_current(self.amplitude),
                units::fmt_current(top),
                lim.current_max,
                lim.current_max_source
            );
        }
        if self.to >= lim.nyquist() {
            bail!(
                "--to {} Hz must be below the daemon's Nyquist rate {} Hz",
                self.to,
                lim.nyquist()
            );
        }
        if let Some(f) = lim.max_reference_hz.filter(|&f| self.to > f) {
            bail!(
                "--to {} Hz is above the daemon's control.max_reference_hz = {f} Hz: \
                 lower --to, or raise control.max_reference_hz in the daemon's config \
                 for the identification run",
                self.to
            );
        }
        Ok(())
    }

    /// `points` frequencies from `from` to `to`, equally spaced on a log axis,
    /// both ends exact.
    pub fn frequencies(&self) -> Vec<f64> {
        let n = self.points as usize;
        if n == 1 {
            return vec![self.from];
        }
        let ratio = (self.to / self.from).ln();
        (0..n)
            .map(|k| match k {
                0 => self.from,
                k if k == n - 1 => self.to,
                k => self.from * (ratio * k as f64 / (n - 1) as f64).exp(),
            })
            .collect()
    }

    /// A ramp to the bias, then one sine per frequency of `settle_periods +
    /// periods` whole periods (each starts and ends at the bias, docs/control.md §7).
    pub fn plan(&self) -> Plan {
        let mut steps = vec![Reference::Ramp {
            value: self.bias,
            rate: self.ramp_rate,
        }];
        let cycles = f64::from(self.settle_periods + self.periods);
        for f in self.frequencies() {
            steps.push(Reference::Sine {
                offset: self.bias,
                amplitude: self.amplitude,
                frequency: f,
                cycles: Some(cycles),
            });
        }
        Plan {
            kind: "frf",
            steps,
            return_rate: self.ramp_rate,
        }
    }
}

impl Plan {
    /// Every step as the daemon will validate it (docs/protocol.md), a last guard before
    /// anything moves.
    pub fn validate(&self, lim: &DaemonLimits) -> anyhow::Result<()> {
        for r in self.steps.iter().chain([&self.return_ramp()]) {
            r.validate(0.0, lim.current_max, "A", lim.rate_hz)
                .map_err(|e| anyhow!("{}: {e}", describe(r)))?;
            if r.duration(0.0).is_none() {
                bail!("{} never ends", describe(r));
            }
        }
        Ok(())
    }

    fn return_ramp(&self) -> Reference {
        Reference::Ramp {
            value: 0.0,
            rate: self.return_rate,
        }
    }

    /// Control cycles each step takes from `start` A (the present current), the
    /// return ramp last.
    fn cycles(&self, start: f64, rate_hz: f64) -> Vec<u64> {
        let mut at = start;
        let mut out = Vec::new();
        for r in self.steps.iter().chain([&self.return_ramp()]) {
            let d = r.duration(at).unwrap_or(0.0);
            out.push(cycles_of(d, rate_hz));
            at = r.value_at(d, at);
        }
        out
    }
}

fn cycles_of(duration_s: f64, rate_hz: f64) -> u64 {
    (duration_s * rate_hz).ceil() as u64 + MARGIN_CYCLES
}

/// A reference in lab units, for progress and messages.
pub fn describe(r: &Reference) -> String {
    let a = units::fmt_current;
    match *r {
        Reference::Ramp { value, rate } => format!("ramp to {} at {rate} A/s", a(value)),
        Reference::Triangle {
            offset,
            amplitude,
            frequency,
            cycles,
        } => format!(
            "triangle {} .. {} at {frequency} Hz, {}",
            a(offset - amplitude),
            a(offset + amplitude),
            periods(cycles)
        ),
        Reference::Sine {
            offset,
            amplitude,
            frequency,
            cycles,
        } => format!(
            "sine {} ± {} at {frequency:.4} Hz, {}",
            a(offset),
            a(amplitude),
            periods(cycles)
        ),
        other => other.describe(),
    }
}

fn periods(cycles: Option<f64>) -> String {
    match cycles {
        Some(1.0) => "1 period".into(),
        Some(c) => format!("{c} periods"),
        None => "endless".into(),
    }
}

/// The signal that interrupted the run, 0 while none has.
static INTERRUPTED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    INTERRUPTED.store(sig, SeqCst);
}

/// SIGINT, SIGTERM and SIGHUP set a flag the run checks between polls. The
/// handlers reset themselves (SA_RESETHAND), so a second Ctrl-C kills at once.
fn catch_interrupts() -> anyhow::Result<()> {
    use nix::sys::signal::{sigaction, SaFlags, SigAction, SigHandler, SigSet, Signal};
    let act = SigAction::new(
        SigHandler::Handler(on_signal),
        SaFlags::SA_RESETHAND,
        SigSet::empty(),
    );
    for sig in [Signal::SIGINT, Signal::SIGTERM, Signal::SIGHUP] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe { sigaction(sig, &act) }.with_context(|| format!("cannot catch {sig}"))?;
    }
    Ok(())
}

/// Either excitation, its daemon-free arguments checked.
enum Excitation {
    Hysteresis(Hysteresis),
    Frf(Frf),
}

impl Excitation {
    /// The plan, once the arguments also fit the daemon's limits.
    fn plan(&self, lim: &DaemonLimits) -> anyhow::Result<Plan> {
        match self {
            Excitation::Hysteresis(h) => {
                h.check(lim)?;
                Ok(h.plan())
            }
            Excitation::Frf(f) => {
                f.check(lim)?;
                Ok(f.plan())
            }
        }
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (conn, excitation) = match args.what {
        What::Hysteresis(a) => (
            a.conn.clone(),
            Excitation::Hysteresis(Hysteresis::from_args(&a)?),
        ),
        What::Frf(a) => (a.conn.clone(), Excitation::Frf(Frf::from_args(&a)?)),
    };
    let mut client = conn.connect()?;
    let status = client.request(&json!({"cmd": "status"}))?;
    let lim = DaemonLimits::from_status(&status)?;
    let plan = excitation.plan(&lim)?;
    plan.validate(&lim)?;
    catch_interrupts()?;
    let files = execute(&conn, client, &plan, &status, lim.rate_hz)?;
    for f in &files {
        println!("{f}");
    }
    if let [one] = files.as_slice() {
        eprintln!("next: msmctl identify {} {one}", plan.kind);
    } else {
        eprintln!(
            "the excitation spans {} files (the log rotated by size); msmctl identify {} takes one",
            files.len(),
            plan.kind
        );
    }
    Ok(())
}

/// Run `plan` on the daemon behind `client`; returns the log file(s) holding the
/// excitation. On failure after the first motion command, `stop` is sent.
fn execute(
    conn: &Connection,
    client: Client,
    plan: &Plan,
    status: &Value,
    rate_hz: f64,
) -> anyhow::Result<Vec<String>> {
    let start = if status["mode"] == "current" {
        status["reference_value"].as_f64()
    } else {
        status["current"].as_f64()
    }
    .unwrap_or(0.0);
    let cycles = plan.cycles(start, rate_hz);
    let visible = std::io::stderr().is_terminal();
    let target = if visible {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let bar = ProgressBar::with_draw_target(Some(cycles.iter().sum()), target);
    bar.set_style(
        ProgressStyle::with_template("{msg:60!} [{wide_bar}] {percent:>3}% eta {eta}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let mut run = Run {
        client,
        rate_hz,
        bar,
        visible,
        moved: false,
        taken_over: false,
        files: Vec::new(),
        track_files: false,
        done: 0,
    };
    let was_recording = status["log"]["recording"].as_bool() == Some(true);
    let result = run.sequence(plan, &cycles, was_recording);
    run.bar.finish_and_clear();
    match result {
        Ok(()) => Ok(run.files),
        Err(e) => Err(run.abort(conn, e)),
    }
}

struct Run {
    client: Client,
    rate_hz: f64,
    bar: ProgressBar,
    visible: bool,
    /// A motion command was sent: on failure the daemon must be stopped.
    moved: bool,
    /// Another client changed the mode or reference: leave the daemon to it.
    taken_over: bool,
    /// The excitation's log files, in order.
    files: Vec<String>,
    /// Whether `status.log.file` changes are the excitation's (size rotation).
    track_files: bool,
    /// Cycles of the steps done, for the progress bar.
    done: u64,
}

impl Run {
    fn sequence(&mut self, plan: &Plan, cycles: &[u64], was_recording: bool) -> anyhow::Result<()> {
        self.interrupted()?;
        self.moved = true;
        self.command(Command::Mode(Mode::Current))?;
        let action = if was_recording { "rotate" } else { "start" };
        let file = self
            .record(action)?
            .with_context(|| format!("`record {action}` named no log file for the excitation"))?;
        self.note(&format!("recording to {file}"));
        self.files.push(file);
        let dropped_before = self.dropped()?;
        self.track_files = true;
        let n = plan.steps.len();
        for (i, (r, &c)) in plan.steps.iter().zip(cycles).enumerate() {
            self.note(&format!("{}/{n} {}", i + 1, describe(r)));
            self.reference(*r, c)?;
        }
        self.track_files = false;
        let after = self.dropped()?;
        // The recorder may already count the queue's losses in `dropped`: the larger
        // change, so that nothing is counted twice.
        let dropped = after
            .0
            .saturating_sub(dropped_before.0)
            .max(after.1.saturating_sub(dropped_before.1));
        self.record(if was_recording { "rotate" } else { "stop" })?;
        let back = plan.return_ramp();
        self.note(&format!("back: {}", describe(&back)));
        self.reference(back, cycles[n])?;
        self.command(Command::Mode(Mode::Off))?;
        if dropped > 0 {
            eprintln!(
                "warning: {dropped} samples were dropped from the log during the experiment; \
                 the file has gaps"
            );
        }
        Ok(())
    }

    /// A step message: in the bar's message on a terminal, a line otherwise.
    fn note(&self, text: &str) {
        if self.visible {
            self.bar.set_message(text.to_string());
        } else {
            eprintln!("experiment: {text}");
        }
    }

    fn interrupted(&self) -> anyhow::Result<()> {
        let sig = INTERRUPTED.load(SeqCst);
        if sig != 0 {
            let name = nix::sys::signal::Signal::try_from(sig)
                .map(|s| s.as_str())
                .unwrap_or("a signal");
            bail!("interrupted by {name}");
        }
        Ok(())
    }

    fn status(&mut self) -> anyhow::Result<Value> {
        Ok(self.client.request(&json!({"cmd": "status"}))?)
    }

    /// `log.dropped` (the recorder's losses) and `log.samples_lost` (the loop's
    /// queue to it), docs/protocol.md status.
    fn dropped(&mut self) -> anyhow::Result<(u64, u64)> {
        let s = self.status()?;
        Ok((
            s["log"]["dropped"].as_u64().unwrap_or(0),
            s["log"]["samples_lost"].as_u64().unwrap_or(0),
        ))
    }

    /// Send a motion command; a refusal is an error carrying the daemon's message.
    fn command(&mut self, cmd: Command) -> anyhow::Result<Value> {
        let req = cmd.to_request();
        self.client
            .request(&req)
            .map_err(|e| anyhow!("msmd refused {req}: {e}"))
    }

    fn record(&mut self, action: &str) -> anyhow::Result<Option<String>> {
        let r = self
            .client
            .request(&json!({"cmd": "record", "action": action}))
            .map_err(|e| anyhow!("msmd refused `record {action}`: {e}"))?;
        Ok(r["file"].as_str().map(str::to_string))
    }

    /// Set `r` and wait, in controller time, the cycles it takes from the
    /// reference in force (a ramp's length depends on it; `planned` is the plan's
    /// estimate, for the progress bar). Every poll checks that the daemon still runs it.
    fn reference(&mut self, r: Reference, planned: u64) -> anyhow::Result<()> {
        self.interrupted()?;
        let before = self.status()?;
        let start = before["reference_value"]
            .as_f64()
            .context("the daemon's status has no `reference_value`")?;
        let duration = r
            .duration(start)
            .with_context(|| format!("{} never ends", describe(&r)))?;
        let cycles = cycles_of(duration, self.rate_hz);
        self.command(Command::Reference(r))?;
        let expected = r.describe();
        let mut seq0 = None;
        let mut last = (0u64, Instant::now());
        loop {
            let s = self.status()?;
            let seq = s["seq"]
                .as_u64()
                .context("the daemon's status has no `seq`")?;
            let mode = s["mode"].as_str().unwrap_or("?");
            if s["safe_state"].as_bool() == Some(true) {
                bail!(
                    "the daemon went to its safe state (mode off, 0 A) during {}",
                    describe(&r)
                );
            }
            if mode != "current" {
                self.taken_over = true;
                bail!(
                    "the daemon's mode changed to `{mode}` during {} (another client?)",
                    describe(&r)
                );
            }
            let now = s["reference"].as_str().unwrap_or("?");
            if now != expected {
                self.taken_over = true;
                bail!(
                    "the daemon's reference changed to `{now}` during {} (another client?)",
                    describe(&r)
                );
            }
            if self.track_files {
                if s["log"]["recording"].as_bool() != Some(true) {
                    bail!(
                        "the daemon stopped recording during the experiment{}",
                        s["log"]["error"]
                            .as_str()
                            .map(|e| format!(": {e}"))
                            .unwrap_or_default()
                    );
                }
                if let Some(f) = s["log"]["file"].as_str() {
                    if !self.files.iter().any(|g| g == f) {
                        self.files.push(f.to_string());
                    }
                }
            }
            let seq0 = *seq0.get_or_insert(seq);
            let ran = seq - seq0;
            self.bar.set_position(self.done + ran.min(planned));
            if ran >= cycles {
                break;
            }
            if seq != last.0 {
                last = (seq, Instant::now());
            } else if last.1.elapsed() > STALL {
                bail!(
                    "the control loop is not running: seq stuck at {seq} for {} s",
                    STALL.as_secs()
                );
            }
            self.interrupted()?;
            std::thread::sleep(POLL);
        }
        self.done += planned;
        Ok(())
    }

    /// The error to report for `e`, after making the daemon safe.
    fn abort(&mut self, conn: &Connection, e: anyhow::Error) -> anyhow::Error {
        let mut msg = format!("{e:#}");
        if self.moved && !self.taken_over {
            match stop(conn) {
                Ok(()) => msg.push_str("; msmd stopped (mode off, 0 A)"),
                Err(s) => msg.push_str(&format!(
                    "; and `stop` failed too ({s:#}): stop the daemon by hand (msmctl stop)"
                )),
            }
        } else if self.taken_over {
            msg.push_str("; the daemon is left as the other client set it");
        }
        if !self.files.is_empty() {
            msg.push_str(&format!("; partial log: {}", self.files.join(", ")));
        }
        anyhow!(msg)
    }
}

/// `stop` on a connection of its own (the run's may be mid-request).
fn stop(conn: &Connection) -> anyhow::Result<()> {
    let mut c = conn.connect()?;
    c.set_read_timeout(Some(Duration::from_secs(5)))?;
    c.request(&json!({"cmd": "stop"}))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::daemon::Connection;

    fn conn() -> Connection {
        Connection { socket: None }
    }

    fn hyst(amplitudes: &str, frequency: &str, cycles: &str) -> anyhow::Result<Hysteresis> {
        Hysteresis::from_args(&HysteresisArgs {
            amplitudes: amplitudes.into(),
            frequency: frequency.into(),
            cycles: cycles.into(),
            ramp_rate: None,
            conn: conn(),
        })
    }

    fn frf(bias: &str, amplitude: &str, from: &str, to: &str, points: &str) -> anyhow::Result<Frf> {
        Frf::from_args(&FrfArgs {
            bias: bias.into(),
            amplitude: amplitude.into(),
            from: from.into(),
            to: to.into(),
            points: points.into(),
            periods: "10".into(),
            settle_periods: "3".into(),
            ramp_rate: "1A/s".into(),
            conn: conn(),
        })
    }

    fn lim(current_max: f64) -> DaemonLimits {
        DaemonLimits {
            rate_hz: 2000.0,
            current_max,
            current_max_source: "test",
            max_reference_hz: Some(100.0),
        }
    }

    #[test]
    fn a_frequency_above_the_daemon_s_bound_is_refused_before_anything_moves() {
        let e = frf("1A", "0.5A", "1Hz", "150Hz", "5")
            .unwrap()
            .check(&lim(5.0))
            .unwrap_err();
        assert!(e.to_string().contains("control.max_reference_hz"), "{e}");
        frf("1A", "0.5A", "1Hz", "100Hz", "5")
            .unwrap()
            .check(&lim(5.0))
            .unwrap();
    }

    #[test]
    fn triangles_span_zero_to_each_amplitude() {
        let h = hyst("5A,4A,3A,2A", "0.1Hz", "1").unwrap();
        let plan = h.plan();
        assert_eq!(plan.steps.len(), 8);
        for (i, a) in [5.0, 4.0, 3.0, 2.0].into_iter().enumerate() {
            let tri = plan.steps[2 * i + 1];
            let (lo, hi) = tri.span().unwrap();
            assert_eq!((lo, hi), (0.0, a), "{tri:?}");
            // The ramp ends where the triangle starts, at the slope it rises with.
            let Reference::Ramp { value, rate } = plan.steps[2 * i] else {
                panic!("{:?}", plan.steps[2 * i]);
            };
            assert_eq!(value, tri.value_at(0.0, 0.0));
            let dt = 1e-3;
            assert!((tri.value_at(dt, 0.0) - value - rate * dt).abs() < 1e-12);
        }
        assert_eq!(plan.return_rate, 2.0 * 2.0 * 0.1);
        assert!(plan.validate(&lim(5.0)).is_ok());
    }

    #[test]
    fn the_run_takes_its_periods_in_cycles() {
        let h = hyst("2A", "1Hz", "2").unwrap();
        let c = h.plan().cycles(0.0, 2000.0);
        // Ramp 0 → 1 A at 4 A/s: 0.25 s; triangle 2 periods: 2 s; the triangle
        // ends at its offset, so the return 1 → 0 A is 0.25 s again.
        assert_eq!(
            c,
            vec![
                500 + MARGIN_CYCLES,
                4000 + MARGIN_CYCLES,
                500 + MARGIN_CYCLES
            ]
        );
    }

    #[test]
    fn hysteresis_arguments_are_named_when_wrong() {
        let e = |r: anyhow::Result<Hysteresis>| r.unwrap_err().to_string();
        assert!(e(hyst("5A,,2A", "0.1Hz", "1")).contains("empty entry"));
        assert!(e(hyst("5V", "0.1Hz", "1")).contains("--amplitudes"));
        assert!(e(hyst("-1A", "0.1Hz", "1")).contains("must be positive"));
        assert!(e(hyst("2A", "0Hz", "1")).contains("--frequency"));
        assert!(e(hyst("2A", "1Hz", "0")).contains("--cycles"));
        assert!(e(hyst("2A", "1Hz", "nan")).contains("--cycles"));
        assert!(e(hyst("6A", "0.1Hz", "1")).contains("amplifier limit of 5 A"));
        let h = hyst("4A", "0.1Hz", "1").unwrap();
        let msg = h.check(&lim(3.0)).unwrap_err().to_string();
        assert!(
            msg.contains("--amplitudes") && msg.contains("4.000 A") && msg.contains("above 3 A"),
            "{msg}"
        );
        let h = hyst("2A", "1kHz", "1").unwrap();
        assert!(h
            .check(&lim(5.0))
            .unwrap_err()
            .to_string()
            .contains("Nyquist"));
        let bad = Hysteresis::from_args(&HysteresisArgs {
            amplitudes: "2A".into(),
            frequency: "1Hz".into(),
            cycles: "1".into(),
            ramp_rate: Some("1mm/s".into()),
            conn: conn(),
        });
        assert!(e(bad).contains("position rate"));
    }

    #[test]
    fn frf_frequencies_are_log_spaced_with_exact_ends() {
        let f = frf("2.5A", "0.5A", "1Hz", "300Hz", "20").unwrap();
        let fs = f.frequencies();
        assert_eq!(fs.len(), 20);
        assert_eq!((fs[0], fs[19]), (1.0, 300.0));
        let r0 = fs[1] / fs[0];
        for w in fs.windows(2) {
            assert!((w[1] / w[0] - r0).abs() < 1e-12, "{fs:?}");
        }
        let plan = f.plan();
        assert_eq!(plan.steps.len(), 21);
        assert_eq!(
            plan.steps[0],
            Reference::Ramp {
                value: 2.5,
                rate: 1.0
            }
        );
        for s in &plan.steps[1..] {
            let Reference::Sine {
                offset,
                amplitude,
                frequency,
                cycles,
            } = *s
            else {
                panic!("{s:?}");
            };
            assert_eq!((offset, amplitude, cycles), (2.5, 0.5, Some(13.0)));
            // Whole periods: each sine ends at the bias, where the next starts.
            assert!((s.value_at(13.0 / frequency, 0.0) - 2.5).abs() < 1e-9);
        }
        assert!(plan.validate(&lim(5.0)).is_ok());
        assert_eq!(
            frf("1A", "0.5A", "7Hz", "7Hz", "1").unwrap().frequencies(),
            vec![7.0]
        );
    }

    #[test]
    fn frf_arguments_are_named_when_wrong() {
        let e = |r: anyhow::Result<Frf>| r.unwrap_err().to_string();
        assert!(e(frf("0.3A", "0.5A", "1Hz", "300Hz", "20")).contains("below 0 A"));
        assert!(e(frf("2A", "0A", "1Hz", "300Hz", "20")).contains("--amplitude"));
        assert!(e(frf("2A", "0.5A", "10Hz", "1Hz", "20")).contains("--to"));
        assert!(e(frf("2A", "0.5A", "1Hz", "300Hz", "1")).contains("--points 1"));
        assert!(e(frf("2A", "0.5A", "1Hz", "300Hz", "0")).contains("--points"));
        assert!(e(frf("2A", "0.5A", "1Hz", "300Hz", "2.5")).contains("whole number"));
        assert!(e(frf("2A", "0.5A", "5Hz", "5Hz", "3")).contains("--points 1"));
        assert!(e(frf("2umA", "0.5A", "1Hz", "300Hz", "20")).contains("--bias"));
        assert!(e(frf("4.8A", "0.5A", "1Hz", "300Hz", "20")).contains("amplifier limit of 5 A"));
        let f = frf("2.8A", "0.5A", "1Hz", "300Hz", "20").unwrap();
        let msg = f.check(&lim(3.0)).unwrap_err().to_string();
        assert!(
            msg.contains("3.300 A") && msg.contains("above 3 A"),
            "{msg}"
        );
        let f = frf("2A", "0.5A", "1Hz", "1kHz", "20").unwrap();
        assert!(f.check(&lim(5.0)).unwrap_err().to_string().contains("--to"));
        assert!(f
            .check(&lim(5.0))
            .unwrap_err()
            .to_string()
            .contains("Nyquist"));
    }

    #[test]
    fn limits_come_from_status_when_reported() {
        let s = json!({"loop": {"rate_hz": 1000.0}, "limits": {"current_max": 3.0}});
        let l = DaemonLimits::from_status(&s).unwrap();
        assert_eq!((l.rate_hz, l.current_max), (1000.0, 3.0));
        let s = json!({"loop": {"rate_hz": 2000.0}});
        let l = DaemonLimits::from_status(&s).unwrap();
        assert_eq!(l.current_max, CURRENT_LIMIT_A);
        assert!(l.current_max_source.contains("amplifier"));
        // A daemon claiming more than the amplifier takes is not believed.
        let s = json!({"loop": {"rate_hz": 2000.0}, "limits": {"current_max": 9.0}});
        assert_eq!(
            DaemonLimits::from_status(&s).unwrap().current_max,
            CURRENT_LIMIT_A
        );
        let e = DaemonLimits::from_status(&json!({"loop": {}})).unwrap_err();
        assert!(e.to_string().contains("loop.rate_hz"), "{e}");
    }
}
