//! `msmd`: the control daemon. Wires the edges around the control thread: the DAQ
//! backend, the recorder, the control socket, systemd notification and signals.

use anyhow::Context;
use clap::Parser;
use msmd::config::Config;
use msmd::control::{Command, Controller};
use msmd::ipc::server::{self, ServerContext};
use msmd::log::recorder;
use msmd::log::LogMeta;
use msmd::rt::control_loop::{self, ControlLoop, RtSettings};
use msmd::rt::setup;
use msmd::rt::shared::{CommandSender, LoopShared};
use msmd::sample::{LoopEvent, Sample};
use std::path::PathBuf;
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
    /// Validate the config, print the effective config and the loop margins, exit.
    #[arg(long)]
    check_config: bool,
    /// Open the configured DAQ, command 0 A, stop it, exit (for `ExecStopPost=`: a
    /// daemon killed by the watchdog cannot do it itself).
    #[arg(long)]
    zero_output: bool,
    /// Override `socket.path`.
    #[arg(long)]
    socket: Option<PathBuf>,
    /// Override `log.dir`.
    #[arg(long)]
    log_dir: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("MSMD_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    match run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("msmd: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let (mut cfg, path) = Config::resolve(args.config.as_deref())?;
    if let Some(s) = args.socket {
        cfg.socket.path = s;
    }
    if let Some(d) = args.log_dir {
        cfg.log.dir = d;
    }
    if args.check_config {
        println!(
            "# effective config ({})",
            path.map_or("built-in defaults".into(), |p| p.display().to_string())
        );
        println!("{}", cfg.to_toml());
        println!("{}", msmd::analysis::margins::report(&cfg));
        return Ok(());
    }
    if args.zero_output {
        let mut daq = msmd::daq::open(&cfg).context("DAQ")?;
        daq.start().context("DAQ")?;
        daq.safe();
        daq.stop();
        tracing::info!(backend = daq.name(), "output at 0 A");
        return Ok(());
    }
    tracing::info!(
        config = %path.as_ref().map_or("built-in defaults".into(), |p| p.display().to_string()),
        backend = cfg.daq.backend.as_str(),
        rate_hz = cfg.loop_.rate_hz,
        "msmd {} starting",
        env!("CARGO_PKG_VERSION")
    );

    // The socket first: refuse early if another daemon owns it.
    let listener = server::bind(&cfg.socket).context("control socket")?;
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
    let daq = msmd::daq::open(&cfg).context("DAQ")?;
    let backend = daq.name();
    let shared = Arc::new(LoopShared::new(
        cfg.loop_.rate_hz,
        backend,
        cfg.control.mode,
    ));
    let (cmd_tx, cmd_rx) = rtrb::RingBuffer::<Command>::new(256);
    let (sample_tx, sample_rx) = rtrb::RingBuffer::<Sample>::new(cfg.loop_.queue_samples);
    let (event_tx, event_rx) = rtrb::RingBuffer::<LoopEvent>::new(4096);
    let (live, _) = tokio::sync::broadcast::channel::<Sample>(4096);
    let lp = ControlLoop::new(
        Controller::new(&cfg),
        daq,
        cmd_rx,
        sample_tx,
        event_tx,
        shared.clone(),
        cfg.loop_.rate_hz,
    );
    let meta = LogMeta::for_config(&cfg);
    let recorder = Arc::new(
        recorder::spawn(
            &cfg,
            meta,
            sample_rx,
            event_rx,
            live.clone(),
            shared.clone(),
        )
        .context("recorder")?,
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
        control_loop::spawn(lp, rt, stop.clone()).map_err(anyhow::Error::msg)?;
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
    let ctx = Arc::new(
        ServerContext::new(
            cfg.clone(),
            shared.clone(),
            CommandSender::new(cmd_tx),
            recorder.clone(),
            live,
        )
        .context("control socket")?,
    );
    let result = runtime.block_on(async {
        let listener = tokio::net::UnixListener::from_std(listener)?;
        let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Ready]);
        tracing::info!(socket = %cfg.socket.path.display(), "ready");
        let watchdog = tokio::spawn(watchdog(shared.clone()));
        let shutdown = async {
            use tokio::signal::unix::{signal, SignalKind};
            let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
            let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM: stopping"),
                _ = int.recv() => tracing::info!("SIGINT: stopping"),
            }
        };
        let r = server::serve(ctx.clone(), listener, shutdown).await;
        watchdog.abort();
        r
    });
    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Stopping]);
    stop.store(true, Relaxed);
    let _ = control.join();
    drop(runtime);
    drop(ctx);
    let recorder = Arc::try_unwrap(recorder)
        .map_err(|_| anyhow::anyhow!("recorder still in use at shutdown"))?;
    match recorder.shutdown() {
        Ok(Some(file)) => tracing::info!(file = %file.display(), "log finished"),
        Ok(None) => {}
        Err(e) => tracing::error!("finishing the log failed: {e:#}"),
    }
    drop(dma);
    result.context("control socket")?;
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
