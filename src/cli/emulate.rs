//! `msmctl emulate serial`: the serial DAQ device emulator of
//! [`crate::daq::emulator`] on a pseudo-terminal (docs/cli.md; docs/daq.md, Serial protocol).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;

use super::units::{parse, Quantity};
use crate::config::Config;
use crate::daq::emulator::{Emulator, Faults, Options, Window};

/// Arguments of `msmctl emulate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    device: Device,
}

#[derive(Debug, clap::Subcommand)]
enum Device {
    /// A serial DAQ board speaking protocol 1 on a pseudo-terminal; prints the pty's
    /// path on stdout and runs until interrupted.
    Serial(SerialArgs),
}

#[derive(Debug, clap::Args)]
struct SerialArgs {
    /// Config whose [loop], [model], [daq.mock] and [daq.serial] the device uses.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Keep a symlink at PATH pointing at the pty (point daq.serial.port at it).
    #[arg(long, value_name = "PATH")]
    link: Option<PathBuf>,
    /// Send sample k+1 only after the command for sample k: deterministic, as fast
    /// as the host.
    #[arg(long)]
    lockstep: bool,
    /// Seed of the rig's noise and the fault draws (default: daq.mock.seed).
    #[arg(long)]
    seed: Option<u64>,
    /// A fault, repeatable: corrupt=P, drop=P, late=P (probabilities per frame or
    /// sample), stall=AT+FOR, disconnect=AT+FOR (durations, e.g. 1s+50ms).
    #[arg(long, value_name = "FAULT")]
    fault: Vec<String>,
    /// Device watchdog: DAC 0 after this long without a valid COMMAND.
    #[arg(long, default_value = "10ms")]
    watchdog: String,
    /// Protocol version announced (only to test a host's refusal).
    #[arg(long, default_value_t = 1)]
    protocol: u8,
    /// Rate announced, Hz (default loop.rate_hz; another only to test a refusal).
    #[arg(long)]
    announce_rate: Option<u32>,
    /// ADC resolution, bits (signed codes).
    #[arg(long, default_value_t = 24)]
    adc_bits: u8,
    /// DAC resolution, bits.
    #[arg(long, default_value_t = 16)]
    dac_bits: u8,
    /// Serve at this SCHED_FIFO priority (1–99), as a board answers in microseconds
    /// whatever else the machine runs; refused with the reason if not permitted.
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    priority: Option<i32>,
}

fn window(key: &str, v: &str) -> Result<Window, String> {
    let (at, dur) = v
        .split_once('+')
        .ok_or_else(|| format!("--fault {key}={v}: expected AT+FOR, e.g. {key}=1s+50ms"))?;
    let at_s = parse(at, Quantity::Duration).map_err(|e| format!("--fault {key}: {e}"))?;
    let for_s = parse(dur, Quantity::Duration).map_err(|e| format!("--fault {key}: {e}"))?;
    if at_s < 0.0 || for_s <= 0.0 {
        return Err(format!(
            "--fault {key}={v}: AT must not be negative and FOR must be positive"
        ));
    }
    Ok(Window { at_s, for_s })
}

fn probability(key: &str, v: &str) -> Result<f64, String> {
    let p: f64 = v
        .parse()
        .map_err(|_| format!("--fault {key}={v}: `{v}` is not a probability"))?;
    if !(0.0..=1.0).contains(&p) {
        return Err(format!("--fault {key}={v}: a probability is in [0, 1]"));
    }
    Ok(p)
}

/// Parse the `--fault` list.
pub fn parse_faults(specs: &[String]) -> Result<Faults, String> {
    let mut f = Faults::default();
    for spec in specs {
        let (key, v) = spec.split_once('=').ok_or_else(|| {
            format!(
                "--fault `{spec}`: expected KIND=VALUE (corrupt, drop, late, stall, disconnect)"
            )
        })?;
        match key {
            "corrupt" => f.corrupt = probability(key, v)?,
            "drop" => f.drop = probability(key, v)?,
            "late" => f.late = probability(key, v)?,
            "stall" => f.stall = Some(window(key, v)?),
            "disconnect" => f.disconnect = Some(window(key, v)?),
            other => {
                return Err(format!(
                    "--fault `{spec}`: unknown fault `{other}` (corrupt, drop, late, stall, disconnect)"
                ))
            }
        }
    }
    Ok(f)
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let Device::Serial(a) = args.device;
    let (cfg, _) = Config::resolve(a.config.as_deref())?;
    let faults = parse_faults(&a.fault).map_err(anyhow::Error::msg)?;
    let watchdog_s =
        parse(&a.watchdog, Quantity::Duration).map_err(|e| anyhow::anyhow!("--watchdog: {e}"))?;
    if watchdog_s <= 0.0 {
        anyhow::bail!("--watchdog: must be positive");
    }
    let opts = Options {
        lockstep: a.lockstep,
        seed: a.seed,
        link: a.link,
        faults,
        watchdog_s,
        protocol: a.protocol,
        rate_hz: a.announce_rate,
        adc_bits: a.adc_bits,
        dac_bits: a.dac_bits,
        announce: true,
        ..Options::default()
    };
    let handler = nix::sys::signal::SigHandler::Handler(on_signal);
    for sig in [
        nix::sys::signal::Signal::SIGINT,
        nix::sys::signal::Signal::SIGTERM,
    ] {
        // SAFETY: the handler only stores to an atomic.
        unsafe { nix::sys::signal::signal(sig, handler) }.context("installing a signal handler")?;
    }
    let link = opts.link.clone();
    if let Some(priority) = a.priority {
        crate::rt::setup::set_fifo(priority)
            .map_err(|e| anyhow::anyhow!("--priority {priority}: {e}"))?;
    }
    let mut emu = Emulator::new(&cfg, opts)?;
    let result = emu.run(&STOP);
    if let Some(link) = link {
        if std::fs::read_link(&link).ok().as_deref() == emu.tty_path() {
            let _ = std::fs::remove_file(&link);
        }
    }
    let stats = result?;
    eprintln!(
        "emulate serial: {} samples, {} sent, {} dropped, {} corrupted, {} commands, {} late, {} watchdog",
        stats.samples,
        stats.sent,
        stats.dropped,
        stats.corrupted,
        stats.commands,
        stats.late,
        stats.watchdog
    );
    Ok(())
}
