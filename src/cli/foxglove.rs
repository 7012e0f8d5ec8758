//! `msmctl foxglove`: serve a running daemon live to Foxglove or Lichtblick over the
//! Foxglove WebSocket protocol (docs/foxglove.md).

use crate::bridge::{self, BridgeConfig};
use crate::cli::daemon::Connection;
use anyhow::Context as _;
use std::io::IsTerminal as _;
use std::net::SocketAddr;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub conn: Connection,
    /// Address and port of the WebSocket server (keep it on loopback; see docs/foxglove.md
    /// for reaching it from another machine through SSH).
    #[arg(long, value_name = "ADDR:PORT", default_value = bridge::DEFAULT_LISTEN)]
    pub listen: SocketAddr,
    /// Samples per second on /msm/sample (default: the loop rate, every sample).
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Forward setParameters (gains, mode) and /msm/command service calls to the daemon,
    /// with this process's socket rights. Without it both are refused.
    #[arg(long)]
    pub allow_commands: bool,
    /// Samples queued per client; a client that falls further behind loses samples.
    #[arg(long, value_name = "SAMPLES", default_value_t = bridge::DEFAULT_CLIENT_QUEUE)]
    pub client_queue: usize,
    /// Samples are gathered this long, then written to each client at once.
    #[arg(long, value_name = "MS", default_value_t = bridge::DEFAULT_BATCH_MS)]
    pub batch_ms: u64,
    /// WebSocket clients served at once; one more gets HTTP 503.
    #[arg(long, value_name = "N", default_value_t = bridge::DEFAULT_MAX_CLIENTS)]
    pub max_clients: usize,
    /// A client whose socket takes no data for this long is disconnected.
    #[arg(long, value_name = "SECONDS", default_value_t = bridge::STUCK_TIMEOUT.as_secs())]
    pub stuck_timeout: u64,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("MSMD_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_target(false)
        .try_init();
    if !a.listen.ip().is_loopback() {
        eprintln!(
            "msmctl foxglove: warning: listening on {}, not loopback: anyone who reaches it sees \
             the rig{}",
            a.listen,
            if a.allow_commands {
                " and can command it"
            } else {
                ""
            }
        );
    }
    let cfg = BridgeConfig {
        socket: a.conn.path(),
        listen: a.listen,
        rate_hz: a.rate,
        allow_commands: a.allow_commands,
        client_queue: a.client_queue,
        batch_ms: a.batch_ms,
        max_clients: a.max_clients,
        stuck_timeout: std::time::Duration::from_secs(a.stuck_timeout),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("msmctl-foxglove")
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let socket = cfg.socket.clone();
    let allow = cfg.allow_commands;
    runtime.block_on(bridge::run(cfg, |addr| {
        eprintln!(
            "msmctl foxglove: listening on ws://{addr} (msmd at {}, commands {})",
            socket.display(),
            if allow { "allowed" } else { "refused" }
        );
    }))?;
    Ok(())
}
