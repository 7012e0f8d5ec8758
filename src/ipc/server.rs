//! The control socket's server (SPEC §3; issue 3 item 4, issue 5 item 2): binding
//! the socket, one task per client, requests answered in order, motion commands
//! queued to the control thread and confirmed once applied, `subscribe` streams.

use super::peer::{lookup_group, Access, AccessPolicy, Peer};
use super::protocol::{
    error_response, ok_response, read_line_bounded, sample_line, ErrorCode, Line, Refusal, MAX_LINE,
};
use crate::config::{Config, SocketConfig};
use crate::control::{validate, Command, Limits, Mode, Reference};
use crate::log::{RecordAction, RecorderControl};
use crate::rt::shared::{CommandSender, LoopClock, LoopShared};
use crate::sample::Sample;
use anyhow::{bail, Context as _};
use serde_json::{json, Map, Value};
use std::future::Future;
use std::io;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering::*};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncWriteExt, BufReader};
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::{broadcast, mpsc};
use tokio::task::{JoinHandle, JoinSet};

/// Clients served at once; one more gets `busy` and is closed.
pub const DEFAULT_MAX_CLIENTS: usize = 64;

/// Response and sample lines queued per client. A client that does not read loses
/// samples beyond this (never memory, never anyone else's time).
pub const CLIENT_QUEUE_LINES: usize = 64;

/// Everything the server needs from the daemon.
pub struct ServerContext {
    pub config: Config,
    pub limits: Limits,
    pub shared: Arc<LoopShared>,
    pub commands: CommandSender,
    pub recorder: Arc<dyn RecorderControl>,
    /// Every sample the loop produced (the daemon forwards them; lagging is fine).
    pub live: broadcast::Sender<Sample>,
    /// Who gets read-only access (from `socket.readonly_group`).
    pub access: AccessPolicy,
    pub max_clients: usize,
    /// How long a motion command may take to be applied before `internal`.
    pub apply_timeout: Duration,
    state: State,
}

struct State {
    /// Motion commands one at a time, validate → queue → applied.
    motion: tokio::sync::Mutex<()>,
    /// `describe()` of the last applied reference, or "off"/"hold".
    reference: Mutex<String>,
    /// The gains last applied (the config's until a `gains` command).
    gains: Mutex<(f64, f64)>,
    clients: AtomicUsize,
}

impl ServerContext {
    /// The context for `config`; `socket.readonly_group` is resolved here (an error
    /// names it if it does not exist).
    pub fn new(
        config: Config,
        shared: Arc<LoopShared>,
        commands: CommandSender,
        recorder: Arc<dyn RecorderControl>,
        live: broadcast::Sender<Sample>,
    ) -> anyhow::Result<Self> {
        let access = AccessPolicy::from_config(&config.socket).map_err(anyhow::Error::msg)?;
        let start = if config.control.mode == Mode::Off {
            "off"
        } else {
            "hold"
        };
        let gains = (config.control.kp, config.control.ki);
        let timeout = Duration::from_secs_f64((200.0 / config.loop_.rate_hz).max(1.0));
        Ok(Self {
            limits: Limits::from_config(&config),
            config,
            shared,
            commands,
            recorder,
            live,
            access,
            max_clients: DEFAULT_MAX_CLIENTS,
            apply_timeout: timeout,
            state: State {
                motion: tokio::sync::Mutex::new(()),
                reference: Mutex::new(start.to_string()),
                gains: Mutex::new(gains),
                clients: AtomicUsize::new(0),
            },
        })
    }

    /// Clients connected right now.
    pub fn clients(&self) -> usize {
        self.state.clients.load(Relaxed)
    }

    /// The reference the loop runs (it publishes it each cycle), or "off".
    fn reference_description(&self) -> String {
        if self.shared.safe_state.load(Acquire) || self.shared.mode() == Mode::Off {
            return "off".into();
        }
        self.shared.reference.load().describe()
    }

    fn set_reference_description(&self, text: String) {
        *self
            .state
            .reference
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = text;
    }
}

fn socket_mode(cfg: &SocketConfig) -> anyhow::Result<u32> {
    let txt = cfg.mode.trim_start_matches("0o");
    match u32::from_str_radix(txt, 8) {
        Ok(m) if m <= 0o777 => Ok(m),
        _ => bail!(
            "socket.mode: `{}` is not an octal file mode like \"0660\"",
            cfg.mode
        ),
    }
}

/// Bind the socket of `[socket]` (SPEC §2, issue 5 item 2): create the parent
/// directory if missing, refuse if a live daemon answers on the path, remove a stale
/// socket, then apply `socket.mode` and `socket.group`. The listener is returned in
/// non-blocking mode, ready for [`tokio::net::UnixListener::from_std`].
pub fn bind(cfg: &SocketConfig) -> anyhow::Result<std::os::unix::net::UnixListener> {
    use std::os::unix::fs::{FileTypeExt, PermissionsExt};
    let path = cfg.path.as_path();
    let mode = socket_mode(cfg)?;
    let gid = if cfg.group.is_empty() {
        None
    } else {
        Some(lookup_group(&cfg.group, "socket.group").map_err(anyhow::Error::msg)?)
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the socket directory {}", dir.display()))?;
    }
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.file_type().is_socket() => {
            match std::os::unix::net::UnixStream::connect(path) {
                Ok(_) => bail!(
                    "another daemon is live on {} (it accepted a connection); stop it first",
                    path.display()
                ),
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
                    std::fs::remove_file(path).with_context(|| {
                        format!("cannot remove the stale socket {}", path.display())
                    })?;
                    tracing::info!(path = %path.display(), "removed a stale socket");
                }
                Err(e) => bail!("cannot probe the existing socket {}: {e}", path.display()),
            }
        }
        Ok(_) => bail!(
            "{} exists and is not a socket; refusing to replace it",
            path.display()
        ),
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => bail!("cannot inspect {}: {e}", path.display()),
    }
    let listener = std::os::unix::net::UnixListener::bind(path)
        .with_context(|| format!("cannot bind the socket {}", path.display()))?;
    let cleanup = |e: anyhow::Error| {
        let _ = std::fs::remove_file(path);
        e
    };
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("cannot set mode {:o} on {}", mode, path.display()))
        .map_err(cleanup)?;
    if let Some(gid) = gid {
        nix::unistd::chown(path, None, Some(nix::unistd::Gid::from_raw(gid)))
            .with_context(|| {
                format!(
                    "cannot give {} to group `{}` (gid {gid})",
                    path.display(),
                    cfg.group
                )
            })
            .map_err(cleanup)?;
    }
    listener
        .set_nonblocking(true)
        .context("cannot make the socket non-blocking")
        .map_err(cleanup)?;
    Ok(listener)
}

/// Aborts a task when dropped, so a connection's helpers end with it.
struct AbortOnDrop(JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Serve clients on `listener` until `shutdown` resolves; then every connection is
/// closed, the socket file is removed and the function returns.
pub async fn serve(
    ctx: Arc<ServerContext>,
    listener: UnixListener,
    shutdown: impl Future,
) -> io::Result<()> {
    let path = listener
        .local_addr()?
        .as_pathname()
        .map(|p| p.to_path_buf());
    let mut tasks = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        while tasks.try_join_next().is_some() {}
        tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => {
                let stream = match accepted {
                    Ok((s, _)) => s,
                    Err(e) => {
                        // EMFILE and friends: back off instead of spinning.
                        tracing::warn!("accept on the control socket failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let ctx = ctx.clone();
                let Some(slot) = ClientSlot::take(&ctx) else {
                    tasks.spawn(refuse_busy(stream, ctx.max_clients));
                    continue;
                };
                tasks.spawn(async move {
                    let _slot = slot;
                    connection(&ctx, stream).await;
                });
            }
        }
    }
    tasks.shutdown().await;
    drop(listener);
    if let Some(p) = path {
        if let Err(e) = std::fs::remove_file(&p) {
            tracing::warn!(path = %p.display(), "cannot remove the socket: {e}");
        }
    }
    Ok(())
}

/// One of the `max_clients` places, given back however the connection ends.
struct ClientSlot(Arc<ServerContext>);

impl ClientSlot {
    fn take(ctx: &Arc<ServerContext>) -> Option<ClientSlot> {
        let n = &ctx.state.clients;
        let mut cur = n.load(Acquire);
        loop {
            if cur >= ctx.max_clients {
                return None;
            }
            match n.compare_exchange_weak(cur, cur + 1, AcqRel, Acquire) {
                Ok(_) => return Some(ClientSlot(ctx.clone())),
                Err(now) => cur = now,
            }
        }
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        self.0.state.clients.fetch_sub(1, AcqRel);
    }
}

async fn refuse_busy(mut stream: UnixStream, max: usize) {
    let r = Refusal::new(
        ErrorCode::Busy,
        format!("too many clients (at most {max}); try again later"),
    );
    let mut line = error_response(None, &r).to_string();
    line.push('\n');
    let _ = tokio::time::timeout(Duration::from_secs(1), stream.write_all(line.as_bytes())).await;
}

async fn connection(ctx: &Arc<ServerContext>, stream: UnixStream) {
    let peer = match Peer::from_stream(&stream) {
        Ok(p) => p,
        Err(e) => {
            tracing::warn!("cannot read the peer's credentials (SO_PEERCRED): {e}");
            return;
        }
    };
    let access = ctx.access.access(peer.uid, &peer.groups);
    let (read, mut write) = stream.into_split();
    let (tx, mut rx) = mpsc::channel::<String>(CLIENT_QUEUE_LINES);
    let writer = tokio::spawn(async move {
        while let Some(line) = rx.recv().await {
            if write.write_all(line.as_bytes()).await.is_err() {
                return;
            }
        }
        let _ = write.shutdown().await;
    });
    let mut reader = BufReader::new(read);
    let mut buf = Vec::new();
    let mut subscription: Option<AbortOnDrop> = None;
    let mut too_long = false;
    loop {
        let line = match read_line_bounded(&mut reader, &mut buf, MAX_LINE).await {
            Ok(l) => l,
            Err(_) => break,
        };
        match line {
            Line::TooLong => {
                let r = Refusal::new(
                    ErrorCode::InvalidArgument,
                    format!("request line longer than {MAX_LINE} bytes; closing the connection"),
                );
                let _ = tx.send(line_of(&error_response(None, &r))).await;
                too_long = true;
                break;
            }
            Line::Eof if buf.iter().all(u8::is_ascii_whitespace) => break,
            Line::Eof | Line::Complete => {
                let eof = line == Line::Eof;
                if !buf.iter().all(u8::is_ascii_whitespace) {
                    let (response, sub) = handle(ctx, &peer, access, &buf).await;
                    if tx.send(line_of(&response)).await.is_err() {
                        break;
                    }
                    if let Some(rate) = sub {
                        subscription = Some(AbortOnDrop(tokio::spawn(stream_samples(
                            ctx.live.subscribe(),
                            ctx.limits.rate_hz,
                            rate,
                            tx.clone(),
                        ))));
                    }
                }
                if eof {
                    break;
                }
            }
        }
    }
    drop(subscription);
    drop(tx);
    let _ = tokio::time::timeout(Duration::from_secs(2), writer).await;
    if too_long {
        // Closing with unread input would reset the connection before the client
        // read the refusal: discard what is in flight (bounded), then close.
        let _ = tokio::time::timeout(Duration::from_secs(1), drain(&mut reader, 4 << 20)).await;
    }
}

async fn drain<R: tokio::io::AsyncRead + Unpin>(reader: &mut R, max: usize) {
    use tokio::io::AsyncReadExt;
    let mut scratch = [0u8; 4096];
    let mut total = 0;
    while total < max {
        match reader.read(&mut scratch).await {
            Ok(0) | Err(_) => return,
            Ok(n) => total += n,
        }
    }
}

fn line_of(v: &Value) -> String {
    let mut s = v.to_string();
    s.push('\n');
    s
}

/// Forward every `n`-th sample (n = loop rate / subscribed rate) without ever
/// waiting for the client: a full queue drops the sample.
async fn stream_samples(
    mut rx: broadcast::Receiver<Sample>,
    loop_hz: f64,
    rate_hz: f64,
    tx: mpsc::Sender<String>,
) {
    let every = ((loop_hz / rate_hz).round() as u64).max(1);
    let mut next: Option<u64> = None;
    loop {
        let s = match rx.recv().await {
            Ok(s) => s,
            Err(broadcast::error::RecvError::Lagged(_)) => continue,
            Err(broadcast::error::RecvError::Closed) => return,
        };
        let due = next.is_none_or(|n| s.seq >= n);
        if !due {
            continue;
        }
        next = Some(match next {
            Some(n) if s.seq - n < every => n + every,
            _ => s.seq + every,
        });
        if tx.capacity() == 0 {
            // The client is not reading: drop without the cost of serializing.
            if tx.is_closed() {
                return;
            }
            continue;
        }
        match tx.try_send(sample_line(&s)) {
            Ok(()) | Err(mpsc::error::TrySendError::Full(_)) => {}
            Err(mpsc::error::TrySendError::Closed(_)) => return,
        }
    }
}

/// One request → its response, and the rate if it started a subscription.
async fn handle(
    ctx: &ServerContext,
    peer: &Peer,
    access: Access,
    line: &[u8],
) -> (Value, Option<f64>) {
    let value: Value = match serde_json::from_slice(line) {
        Ok(v) => v,
        Err(e) => {
            let r = Refusal::new(ErrorCode::ParseError, format!("not valid JSON: {e}"));
            return (error_response(None, &r), None);
        }
    };
    let Value::Object(obj) = value else {
        let r = Refusal::new(
            ErrorCode::ParseError,
            "a request is one JSON object, like {\"cmd\":\"status\"}",
        );
        return (error_response(None, &r), None);
    };
    let id = obj.get("id").cloned();
    match dispatch(ctx, peer, access, &obj).await {
        Ok((fields, sub)) => (ok_response(id.as_ref(), fields), sub),
        Err(r) => (error_response(id.as_ref(), &r), None),
    }
}

type Handled = Result<(Map<String, Value>, Option<f64>), Refusal>;

async fn dispatch(
    ctx: &ServerContext,
    peer: &Peer,
    access: Access,
    obj: &Map<String, Value>,
) -> Handled {
    let cmd = match obj.get("cmd") {
        Some(Value::String(s)) => s.as_str(),
        Some(_) => {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                "`cmd` must be a string",
            ))
        }
        None => {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                "a request needs `cmd`",
            ))
        }
    };
    let read_only = matches!(cmd, "status" | "subscribe");
    if let Some(parsed) = Command::from_request(obj, &["id"]) {
        let command = parsed?;
        refuse_read_only(access, cmd, peer)?;
        return motion(ctx, peer, command).await.map(|m| (m, None));
    }
    if !read_only && matches!(cmd, "record") {
        refuse_read_only(access, cmd, peer)?;
    }
    match cmd {
        "status" => {
            only_keys(obj, cmd, &[])?;
            Ok((status(ctx), None))
        }
        "record" => {
            only_keys(obj, cmd, &["action"])?;
            record(ctx, peer, obj).map(|m| (m, None))
        }
        "subscribe" => {
            only_keys(obj, cmd, &["rate_hz"])?;
            let rate = subscribe_rate(obj, ctx.limits.rate_hz)?;
            let mut m = Map::new();
            m.insert("rate_hz".into(), json!(rate));
            Ok((m, Some(rate)))
        }
        other => Err(Refusal::new(
            ErrorCode::UnknownCommand,
            format!(
                "unknown command `{other}` (status, mode, step, ramp, sine, triangle, chirp, \
                 hold, stop, gains, record, subscribe)"
            ),
        )),
    }
}

fn refuse_read_only(access: Access, cmd: &str, peer: &Peer) -> Result<(), Refusal> {
    if access == Access::ReadOnly {
        tracing::info!(uid = peer.uid, pid = ?peer.pid, cmd, "refused: read-only peer");
        return Err(Refusal::new(
            ErrorCode::NotAllowed,
            format!("`{cmd}` refused: your group has read-only access (status, subscribe)"),
        ));
    }
    Ok(())
}

fn only_keys(obj: &Map<String, Value>, cmd: &str, allowed: &[&str]) -> Result<(), Refusal> {
    for k in obj.keys() {
        if k != "cmd" && k != "id" && !allowed.contains(&k.as_str()) {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                format!("`{cmd}` takes no argument `{k}`"),
            ));
        }
    }
    Ok(())
}

fn subscribe_rate(obj: &Map<String, Value>, loop_hz: f64) -> Result<f64, Refusal> {
    let rate = match obj.get("rate_hz") {
        None => {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                "`subscribe` needs `rate_hz`",
            ))
        }
        Some(Value::Number(n)) => n.as_f64().filter(|v| v.is_finite()).ok_or_else(|| {
            Refusal::new(
                ErrorCode::InvalidArgument,
                "`rate_hz` must be a finite number",
            )
        })?,
        Some(_) => {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                "`rate_hz` must be a number, Hz",
            ))
        }
    };
    if rate <= 0.0 || rate > loop_hz {
        return Err(Refusal::new(
            ErrorCode::OutOfRange,
            format!("rate_hz = {rate} must be in (0, {loop_hz}] Hz (the loop rate)"),
        ));
    }
    Ok(rate)
}

fn record(
    ctx: &ServerContext,
    peer: &Peer,
    obj: &Map<String, Value>,
) -> Result<Map<String, Value>, Refusal> {
    let action = match obj.get("action") {
        Some(Value::String(s)) => match s.as_str() {
            "start" => RecordAction::Start,
            "stop" => RecordAction::Stop,
            "rotate" => RecordAction::Rotate,
            other => {
                return Err(Refusal::new(
                    ErrorCode::InvalidArgument,
                    format!("unknown record action `{other}` (start, stop, rotate)"),
                ))
            }
        },
        Some(_) => {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                "`action` must be a string (start, stop, rotate)",
            ))
        }
        None => {
            return Err(Refusal::new(
                ErrorCode::InvalidArgument,
                "`record` needs `action` (start, stop, rotate)",
            ))
        }
    };
    tracing::info!(uid = peer.uid, pid = ?peer.pid, ?action, "record");
    match ctx.recorder.request(action) {
        Ok(file) => {
            let mut m = Map::new();
            m.insert("file".into(), json!(file.map(|f| f.display().to_string())));
            Ok(m)
        }
        Err(msg) => Err(Refusal::new(ErrorCode::Internal, msg)),
    }
}

/// Validate against the loop's mode, queue, and wait until the control thread
/// has applied it (SPEC §3: a confirmed command is in force).
async fn motion(
    ctx: &ServerContext,
    peer: &Peer,
    cmd: Command,
) -> Result<Map<String, Value>, Refusal> {
    let _one_at_a_time = ctx.state.motion.lock().await;
    let mode = ctx.shared.mode();
    validate(&cmd, mode, &ctx.limits)?;
    let queued_at = ctx.shared.cycles.load(Acquire);
    if ctx.commands.send(cmd).is_err() {
        return Err(Refusal::new(
            ErrorCode::Busy,
            "the control loop's command queue is full; try again",
        ));
    }
    tracing::info!(
        uid = peer.uid,
        pid = ?peer.pid,
        command = %cmd.to_request(),
        "command queued"
    );
    ctx.recorder.note(&format!(
        "uid {} pid {} sent {}",
        peer.uid,
        peer.pid.map_or("?".to_string(), |p| p.to_string()),
        cmd.to_request()
    ));
    let target_mode = match cmd {
        Command::Mode(m) => Some(m),
        Command::Stop => Some(Mode::Off),
        _ => None,
    };
    let deadline = Instant::now() + ctx.apply_timeout;
    loop {
        // The loop pops commands at the start of a cycle: two completed cycles
        // after queueing, it has been taken and applied.
        let applied = ctx.shared.cycles.load(Acquire) >= queued_at + 2
            && target_mode.is_none_or(|m| ctx.shared.mode() == m);
        if applied {
            break;
        }
        if Instant::now() >= deadline {
            return Err(Refusal::new(
                ErrorCode::Internal,
                format!(
                    "the control loop did not apply the command within {} ms \
                     (it is queued and may still take effect)",
                    ctx.apply_timeout.as_millis()
                ),
            ));
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let now = ctx.shared.mode();
    match cmd {
        Command::Reference(r) => {
            if now == Mode::Off {
                return Err(Refusal::new(
                    ErrorCode::NotAllowed,
                    "the loop went to its safe state (mode off) before the reference took effect",
                ));
            }
            ctx.set_reference_description(r.describe());
        }
        Command::Mode(m) => {
            if m == Mode::Off {
                ctx.set_reference_description("off".into());
            } else if !(mode.is_position() && m.is_position()) && m != mode {
                ctx.set_reference_description(Reference::Hold.describe());
            }
        }
        Command::Stop => ctx.set_reference_description("off".into()),
        Command::Gains { kp, ki } => {
            *ctx.state.gains.lock().unwrap_or_else(|e| e.into_inner()) = (kp, ki);
        }
    }
    let mut m = Map::new();
    m.insert("mode".into(), now.to_json());
    m.insert("reference".into(), json!(ctx.reference_description()));
    Ok(m)
}

/// The `status` object of SPEC §3.
fn status(ctx: &ServerContext) -> Map<String, Value> {
    let sh = &ctx.shared;
    let last = sh.last.load();
    let log = ctx.recorder.status();
    let (kp, ki) = *ctx.state.gains.lock().unwrap_or_else(|e| e.into_inner());
    let realtime = match sh.realtime.get() {
        Some(r) => json!({"fifo": r.fifo, "priority": r.priority, "mlocked": r.mlocked,
                          "cpu": r.cpu, "dma_latency_held": r.dma_latency_held}),
        None => json!({"fifo": false, "priority": 0, "mlocked": false, "cpu": null,
                       "dma_latency_held": false}),
    };
    let fields = json!({
        "mode": sh.mode().to_json(),
        "reference": ctx.reference_description(),
        "seq": last.seq,
        "reference_value": last.reference,
        "position": last.position,
        "position_filtered": last.position_filtered,
        "current": last.current,
        "error": last.error,
        "safe_state": sh.safe_state.load(Acquire),
        "gains": {"kp": kp, "ki": ki},
        "limits": {
            "current_max": ctx.limits.current_max,
            "position_min": ctx.limits.position_min,
            "position_max": ctx.limits.position_max,
            "kp_max": ctx.limits.kp_max,
            "ki_max": ctx.limits.ki_max,
            "ki_over_kp_max": ctx.limits.ki_over_kp_max,
            "max_reference_hz": ctx.limits.max_reference_hz,
            "slew_a_per_s": ctx.config.control.slew_a_per_s,
        },
        "loop": {
            "rate_hz": sh.rate_hz,
            "clock": sh.clock().as_str(),
            "measured_rate_hz": sh.measured_rate_hz(),
            "cycles": sh.cycles.load(Acquire),
            "overruns": sh.overruns.load(Relaxed),
            "missed_periods": sh.missed_periods.load(Relaxed),
            // A device-clocked loop does not sleep to a deadline: no wake latency.
            "wake_latency_us": (sh.clock() == LoopClock::Timer).then(|| sh.wake_latency.percentiles_us()),
            "cycle_time_us": sh.cycle_time.percentiles_us(),
            "running": sh.running.load(Relaxed),
        },
        "log": {
            "file": log.file.map(|f| f.display().to_string()),
            "samples": log.samples,
            "dropped": log.dropped,
            "recording": log.recording,
            "error": log.error,
            "total_samples": log.total_samples,
            "samples_lost": sh.samples_lost.load(Relaxed),
        },
        "daq": {
            "backend": sh.backend,
            "faults": sh.daq.load(),
            "consecutive_faults": sh.daq_consecutive_faults.load(Relaxed),
        },
        "realtime": realtime,
        "clients": ctx.clients(),
    });
    match fields {
        Value::Object(m) => m,
        _ => unreachable!("json! object"),
    }
}

/// `true` when something answers on `path` (a live daemon).
pub fn is_live(path: &Path) -> bool {
    std::os::unix::net::UnixStream::connect(path).is_ok()
}
