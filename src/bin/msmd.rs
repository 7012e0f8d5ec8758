//! `msmd`: the control daemon. Wires the edges around the control thread: the DAQ
//! backend, the recorder, the control socket, systemd notification and signals.
//!
//! How it ends is part of the design (docs/service.md, "How msmd ends"): everything
//! that can be checked is checked before the device is touched; a refused start
//! leaves the output at 0 A (unless another daemon owns the device); once the
//! control thread runs, every way out — a signal, a panic, an error — goes through
//! its last cycle at 0 A.

use anyhow::Context;
use clap::Parser;
use msmd::config::Config;
use msmd::daq::inject::{Injection, PanicOnRead};
use msmd::daq::zero::{self, OutputTarget, ZeroOutcome};
use msmd::ipc::server::{self, ServerContext};
use msmd::log::recorder;
use msmd::log::LogMeta;
use msmd::rt::control_loop::{self, RtSettings};
use msmd::rt::guard::{Signals, StopCause};
use msmd::rt::setup;
use msmd::rt::shared::{CommandSender, LoopShared};
use msmd::rt::{LoopHarness, PortSizes};
use msmd::sample::Sample;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering::*};
use std::sync::Arc;

#[derive(Parser)]
#[command(
    name = "msmd",
    version,
    about = "Real-time control daemon for hysteretic actuators (MSM)"
)]
struct Args {
    /// Config file (default /etc/msmd/msmd.toml if it exists, else the built-in defaults).
    #[arg(long, env = "MSMD_CONFIG")]
    config: Option<PathBuf>,
    /// Validate the config and everything it names (groups, socket path, log
    /// directory), print the effective config and the loop margins, exit.
    #[arg(long)]
    check_config: bool,
    /// Put the configured output at 0 A and exit, reading only what that needs (for
    /// `ExecStopPost=`: a daemon killed by the watchdog cannot do it itself). Leaves
    /// a device that another running msmd owns alone.
    #[arg(long)]
    zero_output: bool,
    /// Override `socket.path`.
    #[arg(long)]
    socket: Option<PathBuf>,
    /// Override `log.dir`.
    #[arg(long)]
    log_dir: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let log = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("MSMD_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false);
    // Under systemd the journal stamps every line itself.
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        log.without_time().init();
    } else {
        log.init();
    }
    if args.zero_output {
        return zero_output_only(args.config.as_deref());
    }
    if args.check_config {
        return report(check_config(&args));
    }
    // First, before any other thread exists: every thread inherits the blocked
    // termination signals, and the panic hook covers them all.
    let signals = match Signals::install() {
        Ok(s) => s,
        Err(e) => return report(Err(anyhow::anyhow!("cannot install signal handling: {e}"))),
    };
    report(run(args, &signals))
}

fn report(r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The config with the command-line overrides, validated again (an override is as
/// much input as the file).
fn load_config(args: &Args) -> anyhow::Result<(Config, Option<PathBuf>)> {
    let (mut cfg, path) = Config::resolve(args.config.as_deref())?;
    if let Some(s) = &args.socket {
        cfg.socket.path = s.clone();
    }
    if let Some(d) = &args.log_dir {
        cfg.log.dir = d.clone();
    }
    cfg.validate()
        .context("after the command-line overrides (--socket, --log-dir)")?;
    Ok((cfg, path))
}

fn config_path(args: &Args) -> Option<PathBuf> {
    args.config.clone().or_else(|| {
        let sys = Path::new(msmd::config::SYSTEM_CONFIG);
        sys.exists().then(|| sys.to_path_buf())
    })
}

fn check_config(args: &Args) -> anyhow::Result<()> {
    let (cfg, path) = load_config(args)?;
    preflight(&cfg, false)?;
    println!(
        "# effective config ({})",
        path.map_or("built-in defaults".into(), |p| p.display().to_string())
    );
    println!("{}", cfg.to_toml());
    println!("{}", msmd::analysis::margins::report(&cfg));
    loop_is_stable(&cfg)
}

/// Refuse a config whose closed loop is unstable at a slope its own model can take
/// (docs/control.md §6): the daemon would drive the rig into oscillation there.
fn loop_is_stable(cfg: &Config) -> anyhow::Result<()> {
    let r = msmd::analysis::margins::report(cfg);
    if r.stable {
        return Ok(());
    }
    anyhow::bail!(
        "the loop is unstable with kp = {:e}, ki = {:e} for this [model]: {} \
         (see `msmctl margins --config ...`; lower the gains or check the model)",
        r.kp,
        r.ki,
        r.warnings.join("; ")
    )
}

/// Everything the config names that can fail, checked before the device is opened:
/// the groups exist, the socket path fits `sun_path`, the log directory can be
/// created and written, the sample queue can be allocated. `create`: make the log
/// directory (the daemon) or only check that it could be made (`--check-config`).
fn preflight(cfg: &Config, create: bool) -> anyhow::Result<()> {
    msmd::ipc::peer::AccessPolicy::from_config(&cfg.socket).map_err(anyhow::Error::msg)?;
    if !cfg.socket.group.is_empty() {
        msmd::ipc::peer::lookup_group(&cfg.socket.group, "socket.group")
            .map_err(anyhow::Error::msg)?;
    }
    let sock = cfg.socket.path.as_os_str().len();
    if sock > SUN_PATH_MAX {
        anyhow::bail!(
            "socket.path is {sock} bytes long; a Unix socket path holds at most {SUN_PATH_MAX} \
             bytes: {}",
            cfg.socket.path.display()
        );
    }
    let dir = &cfg.log.dir;
    if dir.as_os_str().is_empty() {
        anyhow::bail!("log.dir is empty: name the directory for the MCAP logs");
    }
    if create {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("log.dir: cannot create {}", dir.display()))?;
        let probe = dir.join(format!(".msmd-write-test-{}", std::process::id()));
        std::fs::write(&probe, b"")
            .with_context(|| format!("log.dir: cannot write in {}", dir.display()))?;
        let _ = std::fs::remove_file(&probe);
    } else {
        let existing = dir
            .ancestors()
            .find(|a| a.exists())
            .unwrap_or(Path::new("/"));
        let meta = std::fs::metadata(existing)
            .with_context(|| format!("log.dir: cannot inspect {}", existing.display()))?;
        if !meta.is_dir() {
            anyhow::bail!(
                "log.dir: {} is not a directory (log.dir = {})",
                existing.display(),
                dir.display()
            );
        }
    }
    let mut probe: Vec<Sample> = Vec::new();
    probe
        .try_reserve_exact(cfg.loop_.queue_samples)
        .map_err(|e| {
            anyhow::anyhow!(
                "loop.queue_samples = {} ({} MiB) cannot be allocated: {e}",
                cfg.loop_.queue_samples,
                cfg.loop_
                    .queue_samples
                    .saturating_mul(std::mem::size_of::<Sample>())
                    >> 20
            )
        })?;
    Ok(())
}

/// `sun_path` holds 108 bytes with the terminating NUL.
const SUN_PATH_MAX: usize = 107;

/// `msmd --zero-output`: the lenient config, the minimal write (docs/service.md).
fn zero_output_only(config: Option<&Path>) -> ExitCode {
    let path = config.map(Path::to_path_buf).or_else(|| {
        let sys = Path::new(msmd::config::SYSTEM_CONFIG);
        sys.exists().then(|| sys.to_path_buf())
    });
    let target = match OutputTarget::from_file_lenient(path.as_deref()) {
        Ok(t) => t,
        Err(e) => {
            tracing::error!("zero-output: {e}; nothing was written");
            return ExitCode::FAILURE;
        }
    };
    for w in &target.warnings {
        tracing::warn!("zero-output: {w}");
    }
    if zero_safely(&target) {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// Put `target` at 0 A and say what happened; `false` if it could not be done.
fn zero_safely(target: &OutputTarget) -> bool {
    match zero::zero_output(target) {
        Ok(ZeroOutcome::Zeroed(what)) => {
            tracing::info!("output at 0 A: {what}");
            true
        }
        Ok(ZeroOutcome::NothingToDo(what)) => {
            tracing::info!("{what}");
            true
        }
        Ok(ZeroOutcome::OwnedElsewhere(what)) => {
            tracing::warn!("left the output alone: {what}");
            true
        }
        Err(e) => {
            tracing::error!("could not put the output at 0 A: {e}");
            false
        }
    }
}

/// A start refused before the control thread ran: put the output at 0 A (unless
/// another daemon owns the device), then report why.
fn refuse(cfg: &Config, e: anyhow::Error) -> anyhow::Error {
    tracing::error!("start refused: {e:#}");
    zero_safely(&OutputTarget::from_config(cfg));
    e
}

/// The control thread, stopped and joined however the rest of `run` ends: its
/// last cycle is at 0 A (or, if it panicked, its backend's drop wrote 0 A).
struct LoopGuard {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl LoopGuard {
    /// Stop and join; `Err` if the control thread panicked.
    fn finish(&mut self) -> anyhow::Result<()> {
        self.stop.store(true, Relaxed);
        match self.handle.take().map(|h| h.join()) {
            Some(Err(_)) => anyhow::bail!("the control thread panicked"),
            _ => Ok(()),
        }
    }
}

impl Drop for LoopGuard {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

fn run(args: Args, signals: &Signals) -> anyhow::Result<()> {
    let (cfg, path) = match load_config(&args) {
        Ok(c) => c,
        Err(e) => {
            // The config is refused as a whole, but its output can still be found.
            if let Ok(t) = OutputTarget::from_file_lenient(config_path(&args).as_deref()) {
                zero_safely(&t);
            }
            return Err(e);
        }
    };
    let injection = match std::env::var("MSMD_FAULT_INJECT") {
        Ok(v) => Some(Injection::parse(&v).map_err(|e| refuse(&cfg, anyhow::anyhow!(e)))?),
        Err(_) => None,
    };
    tracing::info!(
        config = %path.as_ref().map_or("built-in defaults".into(), |p| p.display().to_string()),
        backend = cfg.daq.backend.as_str(),
        rate_hz = cfg.loop_.rate_hz,
        "msmd {} starting",
        env!("CARGO_PKG_VERSION")
    );
    preflight(&cfg, true).map_err(|e| refuse(&cfg, e))?;
    loop_is_stable(&cfg).map_err(|e| refuse(&cfg, e))?;

    // The socket first: refuse early if another daemon owns it.
    let listener = server::bind(&cfg.socket)
        .context("control socket")
        .map_err(|e| refuse(&cfg, e))?;
    let _socket_file = SocketFile(cfg.socket.path.clone());

    // Process-wide real-time setup.
    if !setup::fix_malloc_thresholds() {
        tracing::warn!("cannot fix the malloc mmap threshold: RSS may step up at log rotations");
    }
    let mlocked = match setup::lock_memory() {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!("{e}");
            false
        }
    };
    let dma = match setup::hold_dma_latency() {
        Ok(f) => Some(f),
        Err(e) => {
            tracing::warn!("cannot hold cpu_dma_latency at 0: {e}");
            None
        }
    };

    // Everything the loop needs, allocated now.
    let mut daq = msmd::daq::open(&cfg)
        .context("DAQ")
        .map_err(|e| refuse(&cfg, e))?;
    if let Some(Injection::PanicControl(n)) = injection {
        tracing::warn!(read = n, "MSMD_FAULT_INJECT: the control thread will panic");
        daq = Box::new(PanicOnRead::new(daq, n));
    }
    let LoopHarness { control: lp, ports } = LoopHarness::new(&cfg, daq, PortSizes::daemon(&cfg));
    let shared = ports.shared.clone();
    let (live, _) = tokio::sync::broadcast::channel::<Sample>(4096);
    // Subscribed before the loop's first cycle: the estimator follows every current.
    let adapt_samples = live.subscribe();
    let meta = LogMeta::for_config(&cfg);
    let recorder = Arc::new(
        recorder::spawn(
            &cfg,
            meta,
            ports.samples,
            ports.events,
            live.clone(),
            shared.clone(),
            ports.model.book.clone(),
        )
        .context("recorder")
        .map_err(|e| refuse(&cfg, e))?,
    );

    // The estimator thread (docs/control.md §9), below the control thread: it reads the
    // sample stream and hands weight sets to the loop through `ports.weights`.
    let adapt = Arc::new(
        msmd::rt::adapt::spawn(
            &cfg,
            adapt_samples,
            ports.weights,
            shared.clone(),
            recorder.clone(),
            Some((ports.model.in_force.clone(), ports.model.book.clone())),
        )
        .context("adaptation")
        .map_err(|e| refuse(&cfg, e))?,
    );

    let stop = Arc::new(AtomicBool::new(false));
    let rt = RtSettings {
        priority: cfg.loop_.priority,
        cpu: cfg.loop_.cpu,
        require_realtime: cfg.loop_.require_realtime,
        mlocked,
        dma_latency_held: dma.is_some(),
    };
    let (control, report) =
        control_loop::spawn(lp, rt, stop.clone()).map_err(|e| refuse(&cfg, e.into()))?;
    // From here on, however `run` ends, the loop's last cycle is at 0 A.
    let mut control = LoopGuard {
        stop,
        handle: Some(control),
    };
    for p in &report.problems {
        tracing::warn!("real-time: {p} (running without it; set loop.require_realtime to refuse)");
    }
    tracing::info!(
        fifo = report.info.fifo,
        priority = report.info.priority,
        mlocked = report.info.mlocked,
        cpu = ?report.info.cpu,
        "control loop running"
    );

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let mut ctx = ServerContext::new(
        cfg.clone(),
        shared.clone(),
        CommandSender::new(ports.commands).with_trajectories(ports.trajectories),
        ports.model,
        recorder.clone(),
        live,
    )
    .context("control socket")?;
    ctx.adapt = Some(adapt.clone());
    let ctx = Arc::new(ctx);
    let result = runtime.block_on(async {
        let listener = tokio::net::UnixListener::from_std(listener)?;
        if let Some(Injection::PanicServer(ms)) = injection {
            tracing::warn!(after_ms = ms, "MSMD_FAULT_INJECT: a server task will panic");
            tokio::spawn(async move {
                tokio::time::sleep(std::time::Duration::from_millis(ms)).await;
                panic!("injected fault: panic in a socket server task (MSMD_FAULT_INJECT)");
            });
        }
        let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Ready]);
        tracing::info!(socket = %cfg.socket.path.display(), "ready");
        let watchdog = tokio::spawn(watchdog(shared.clone()));
        let r = server::serve(ctx.clone(), listener, signals.stopped()).await;
        watchdog.abort();
        r
    });
    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Stopping]);
    let joined = control.finish();
    drop(runtime);
    drop(ctx);
    adapt.stop();
    drop(adapt);
    let recorder = Arc::try_unwrap(recorder)
        .map_err(|_| anyhow::anyhow!("recorder still in use at shutdown"))?;
    match recorder.shutdown() {
        Ok(Some(file)) => tracing::info!(file = %file.display(), "log finished"),
        Ok(None) => {}
        Err(e) => tracing::error!("finishing the log failed: {e:#}"),
    }
    drop(dma);
    result.context("control socket")?;
    joined?;
    if let Some(StopCause::Panic(what)) = signals.cause() {
        anyhow::bail!("stopped at 0 A after a panic: {what}");
    }
    tracing::info!("stopped at 0 A");
    Ok(())
}

/// Removes our socket file however `run` ends (a refused start leaves nothing behind).
struct SocketFile(PathBuf);

impl Drop for SocketFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Ping systemd's watchdog only while the control thread's heartbeat advances, so a
/// hung loop gets the service restarted.
async fn watchdog(shared: Arc<LoopShared>) {
    let mut usec = 0u64;
    if !sd_notify::watchdog_enabled(false, &mut usec) || usec == 0 {
        return;
    }
    let every = std::time::Duration::from_micros(usec / 3);
    let mut last = shared.cycles.load(Acquire);
    loop {
        tokio::time::sleep(every).await;
        let now = shared.cycles.load(Acquire);
        if now != last {
            let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Watchdog]);
        } else {
            tracing::error!(
                cycles = now,
                "control loop heartbeat stalled: not pinging the watchdog"
            );
        }
        last = now;
    }
}
