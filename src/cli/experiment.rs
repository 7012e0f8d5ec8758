//! `msmctl experiment hysteresis|frf` (docs/cli.md): the seed's identification
//! excitations run on a daemon in `current` mode. This module parses the arguments (lab
//! units, signs, counts, the amplifier's limit), catches Ctrl-C (SIGINT), SIGTERM and
//! SIGHUP, and shows the progress; the excitation design and its check against the
//! daemon's limits are [`crate::analysis::excitation`], the run on the daemon (and the
//! `stop` after a failure) [`crate::analysis::experiment`].

use crate::analysis::excitation::{
    DaemonLimits, Excitation, ExcitationPlan, FrfExcitation, HysteresisExcitation,
};
use crate::analysis::experiment::{run_plan, RunObserver};
use crate::cli::daemon::Connection;
use crate::cli::units::{self, Quantity};
use crate::config::CURRENT_LIMIT_A;

use crate::ipc::client::Client;
use crate::ipc::Status;
use anyhow::{anyhow, bail, Context as _};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use std::io::IsTerminal as _;
use std::sync::atomic::{AtomicI32, Ordering::SeqCst};

/// Arguments of `msmctl experiment`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub excitation: ExcitationVerb,
}

/// Which excitation to run.
#[derive(Debug, clap::Subcommand)]
pub enum ExcitationVerb {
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

impl HysteresisArgs {
    /// The excitation in SI, the arguments that need no daemon checked (units, signs,
    /// counts, the amplifier's limit).
    pub fn excitation(&self) -> anyhow::Result<HysteresisExcitation> {
        let a = self;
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
        Ok(HysteresisExcitation {
            amplitudes,
            frequency,
            cycles,
            ramp_rate,
        })
    }
}

impl FrfArgs {
    /// The excitation in SI, the arguments that need no daemon checked (units, signs,
    /// counts, the span within 0 A .. the amplifier's limit).
    pub fn excitation(&self) -> anyhow::Result<FrfExcitation> {
        let a = self;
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
        Ok(FrfExcitation {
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
}

/// The signal that interrupted the run, 0 while none has.
static INTERRUPTED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    INTERRUPTED.store(sig, SeqCst);
}

/// SIGINT, SIGTERM and SIGHUP set a flag the run checks between polls. The
/// handlers reset themselves (SA_RESETHAND), so a second Ctrl-C kills at once.
pub(crate) fn catch_interrupts() -> anyhow::Result<()> {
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

pub fn run(args: Args) -> anyhow::Result<()> {
    let (conn, excitation) = match args.excitation {
        ExcitationVerb::Hysteresis(a) => (a.conn.clone(), Excitation::Hysteresis(a.excitation()?)),
        ExcitationVerb::Frf(a) => (a.conn.clone(), Excitation::Frf(a.excitation()?)),
    };
    let mut client = conn.connect()?;
    let status = client.status()?;
    let lim = DaemonLimits::from_status(&status)?;
    let plan = excitation.plan(&lim)?;
    catch_interrupts()?;
    let files = execute(&conn, client, &plan, &status)?;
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

/// The progress bar on a terminal, `experiment: ...` lines otherwise; interrupts from
/// the signal handlers.
pub(crate) struct Progress {
    pub(crate) bar: ProgressBar,
    visible: bool,
    /// What the lines printed off a terminal start with (`experiment`).
    prefix: &'static str,
}

impl Progress {
    /// A bar of `total` planned cycles on stderr if it is a terminal.
    pub(crate) fn new(total: u64, prefix: &'static str) -> Progress {
        let visible = std::io::stderr().is_terminal();
        let target = if visible {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(total), target);
        bar.set_style(
            ProgressStyle::with_template("{msg:60!} [{wide_bar}] {percent:>3}% eta {eta}")
                .expect("a valid template")
                .progress_chars("=> "),
        );
        Progress {
            bar,
            visible,
            prefix,
        }
    }
}

/// The signal that interrupted the run, if one has: its name.
pub(crate) fn interrupted() -> Option<String> {
    let sig = INTERRUPTED.load(SeqCst);
    (sig != 0).then(|| {
        nix::sys::signal::Signal::try_from(sig)
            .map(|s| s.as_str())
            .unwrap_or("a signal")
            .to_string()
    })
}

impl RunObserver for Progress {
    fn note(&mut self, text: &str) {
        if self.visible {
            self.bar.set_message(text.to_string());
        } else {
            eprintln!("{}: {text}", self.prefix);
        }
    }

    fn progress(&mut self, cycles_done: u64) {
        self.bar.set_position(cycles_done);
    }

    fn interrupted(&self) -> Option<String> {
        interrupted()
    }
}

/// Run `plan` with a progress bar sized to its cycles; returns the log file(s).
fn execute(
    conn: &Connection,
    client: Client,
    plan: &ExcitationPlan,
    status: &Status,
) -> anyhow::Result<Vec<String>> {
    let start = f64::from(if status.current_mode() {
        status.reference_value
    } else {
        status.current
    });
    let total: u64 = plan.cycles(start, status.loop_.rate_hz).iter().sum();
    let mut progress = Progress::new(total, "experiment");
    let result = run_plan(&conn.path(), client, plan, status, &mut progress);
    progress.bar.finish_and_clear();
    let outcome = result?;
    if outcome.dropped > 0 {
        eprintln!(
            "warning: {} samples were dropped from the log during the experiment; \
             the file has gaps",
            outcome.dropped
        );
    }
    Ok(outcome.files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn conn() -> Connection {
        Connection { socket: None }
    }

    fn hyst(
        amplitudes: &str,
        frequency: &str,
        cycles: &str,
    ) -> anyhow::Result<HysteresisExcitation> {
        HysteresisArgs {
            amplitudes: amplitudes.into(),
            frequency: frequency.into(),
            cycles: cycles.into(),
            ramp_rate: None,
            conn: conn(),
        }
        .excitation()
    }

    fn frf(
        bias: &str,
        amplitude: &str,
        from: &str,
        to: &str,
        points: &str,
    ) -> anyhow::Result<FrfExcitation> {
        FrfArgs {
            bias: bias.into(),
            amplitude: amplitude.into(),
            from: from.into(),
            to: to.into(),
            points: points.into(),
            periods: "10".into(),
            settle_periods: "3".into(),
            ramp_rate: "1A/s".into(),
            conn: conn(),
        }
        .excitation()
    }

    #[test]
    fn arguments_read_in_lab_units() {
        let h = hyst("5A,500mA", "0.1Hz", "2").unwrap();
        assert_eq!(h.amplitudes, vec![5.0, 0.5]);
        assert_eq!((h.frequency, h.cycles, h.ramp_rate), (0.1, 2.0, None));
        let f = frf("2.5A", "500mA", "1Hz", "1kHz", "20").unwrap();
        assert_eq!((f.bias, f.amplitude, f.from, f.to), (2.5, 0.5, 1.0, 1000.0));
        assert_eq!(
            (f.points, f.periods, f.settle_periods, f.ramp_rate),
            (20, 10, 3, 1.0)
        );
    }

    #[test]
    fn hysteresis_arguments_are_named_when_wrong() {
        let e = |r: anyhow::Result<HysteresisExcitation>| r.unwrap_err().to_string();
        assert!(e(hyst("5A,,2A", "0.1Hz", "1")).contains("empty entry"));
        assert!(e(hyst("5V", "0.1Hz", "1")).contains("--amplitudes"));
        assert!(e(hyst("-1A", "0.1Hz", "1")).contains("must be positive"));
        assert!(e(hyst("2A", "0Hz", "1")).contains("--frequency"));
        assert!(e(hyst("2A", "1Hz", "0")).contains("--cycles"));
        assert!(e(hyst("2A", "1Hz", "nan")).contains("--cycles"));
        assert!(e(hyst("6A", "0.1Hz", "1")).contains("amplifier limit of 5 A"));
        let bad = HysteresisArgs {
            amplitudes: "2A".into(),
            frequency: "1Hz".into(),
            cycles: "1".into(),
            ramp_rate: Some("1mm/s".into()),
            conn: conn(),
        }
        .excitation();
        assert!(e(bad).contains("position rate"));
    }

    #[test]
    fn frf_arguments_are_named_when_wrong() {
        let e = |r: anyhow::Result<FrfExcitation>| r.unwrap_err().to_string();
        assert!(e(frf("0.3A", "0.5A", "1Hz", "300Hz", "20")).contains("below 0 A"));
        assert!(e(frf("2A", "0A", "1Hz", "300Hz", "20")).contains("--amplitude"));
        assert!(e(frf("2A", "0.5A", "10Hz", "1Hz", "20")).contains("--to"));
        assert!(e(frf("2A", "0.5A", "1Hz", "300Hz", "1")).contains("--points 1"));
        assert!(e(frf("2A", "0.5A", "1Hz", "300Hz", "0")).contains("--points"));
        assert!(e(frf("2A", "0.5A", "1Hz", "300Hz", "2.5")).contains("whole number"));
        assert!(e(frf("2A", "0.5A", "5Hz", "5Hz", "3")).contains("--points 1"));
        assert!(e(frf("2umA", "0.5A", "1Hz", "300Hz", "20")).contains("--bias"));
        assert!(e(frf("4.8A", "0.5A", "1Hz", "300Hz", "20")).contains("amplifier limit of 5 A"));
    }
}
