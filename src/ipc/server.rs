//! The control socket's server: binding the socket, one task per client, requests
//! answered in order, motion commands queued to the control thread and confirmed
//! once applied, `subscribe` streams. The limits a client meets (places, the
//! reservation for full-access peers, eviction, the line timeout, subscribe rates,
//! the record rate limit, duplicate keys) are in `docs/protocol-limits.md`.

use super::peer::{lookup_group, Access, AccessPolicy, GroupError, Peer};
use super::protocol::{
    error_response, ok_response, parse_request, read_line_bounded, sample_line, ErrorCode, Line,
    Refusal, MAX_LINE,
};
use super::status::{
    DaqStatus, GainsStatus, LearnView, LimitsStatus, LogStatus, LoopStatus, ModelReply,
    ModelStatus, Status, TrajectoryLimits,
};
use crate::config::{Config, ConfigError, SocketConfig};
use crate::control::trajectory::{
    PlayTable, Trajectory, TrajectoryBounds, TrajectoryPoints, TrajectoryUnit,
};
use crate::control::{validate, Command, Limits, Mode, Reference};
use crate::log::{RecordAction, RecorderControl};
use crate::model::hysteresis::{HysteresisModel, ModelErrorKind, ModelSource};
use crate::rt::shared::{CommandSender, LoopClock, LoopShared, PlayQueueError};
use crate::rt::ModelPort;
use crate::sample::Sample;
use serde_json::{json, Map, Value};
use std::future::Future;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering::*};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::unix::OwnedReadHalf;
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::{broadcast, mpsc, oneshot};
use tokio::task::{JoinHandle, JoinSet};

/// Clients served at once. When every place is taken, a full-access peer takes the
/// place of the longest-idle connection (a read-only one first); anyone else gets
/// `busy` and is closed.
pub const DEFAULT_MAX_CLIENTS: usize = 64;

/// Of [`DEFAULT_MAX_CLIENTS`], the places read-only peers may never take: however
/// many read-only connections there are, a full-access peer finds a free place
/// without evicting anyone.
pub const DEFAULT_RESERVED_FULL: usize = 8;

/// How long a client may hold an incomplete request line (bytes without their
/// newline), counted from the line's first byte; then it gets `invalid_argument`
/// and is closed. Idle time between lines is not limited.
pub const DEFAULT_LINE_TIMEOUT: Duration = Duration::from_secs(5);

/// The lowest `subscribe` rate, Hz (one sample every 100 s). Below it the decimation
/// would be meaningless and its arithmetic would overflow.
pub const MIN_SUBSCRIBE_HZ: f64 = 0.01;

/// `record` actions (start, stop, rotate) allowed at once before the rate limit…
pub const DEFAULT_RECORD_BURST: u32 = 5;

/// …and then one per this interval: each start or rotation is a new file.
pub const DEFAULT_RECORD_INTERVAL: Duration = Duration::from_secs(1);

/// Response and sample lines queued per client: half a second of a 2 kHz
/// subscription, so a reader (or the daemon's own tokio threads) stalled for a moment
/// loses nothing. A client that does not read loses samples beyond this (never
/// memory beyond the bound — about 250 KiB a client — never anyone else's time).
pub const CLIENT_QUEUE_LINES: usize = 1024;

/// The writer sends what is queued in one write of at most this many bytes.
const WRITE_BATCH_BYTES: usize = 64 * 1024;

/// Refusals (`busy` to a client that found no place) being written at once; beyond
/// this a refused connection is closed without its message, so a flood of
/// connections cannot pile up file descriptors.
const MAX_REFUSING: usize = 64;

/// How long an evicted client's last lines (its `busy` included) may take to be
/// written before its socket is closed anyway.
const EVICTED_WRITE_TIMEOUT: Duration = Duration::from_millis(250);

/// Everything the server needs from the daemon.
pub struct ServerContext {
    pub config: Config,
    pub limits: Limits,
    pub shared: Arc<LoopShared>,
    pub commands: CommandSender,
    /// New hysteresis models into the loop, and which one runs (docs/protocol.md, `model`).
    pub model: ModelPort,
    pub recorder: Arc<dyn RecorderControl>,
    /// Every sample the loop produced (the daemon forwards them; lagging is fine).
    pub live: broadcast::Sender<Sample>,
    /// Who gets read-only access (from `socket.readonly_group`).
    pub access: AccessPolicy,
    /// Clients served at once ([`DEFAULT_MAX_CLIENTS`]).
    pub max_clients: usize,
    /// Places only full-access peers may take ([`DEFAULT_RESERVED_FULL`]).
    pub reserved_full: usize,
    /// How long an incomplete request line may be held ([`DEFAULT_LINE_TIMEOUT`]).
    pub line_timeout: Duration,
    /// `record` actions allowed at once ([`DEFAULT_RECORD_BURST`]) and then one per
    /// `record_interval` ([`DEFAULT_RECORD_INTERVAL`]).
    pub record_burst: u32,
    pub record_interval: Duration,
    /// How long a motion command may take to be applied before `internal`.
    pub apply_timeout: Duration,
    /// The adaptation thread (docs/control.md §9), if the daemon runs one: `adapt` and
    /// `status.adapt`. Without it, `adapt` is refused.
    pub adapt: Option<Arc<crate::rt::adapt::AdaptHandle>>,
    state: State,
}

struct State {
    /// Motion commands one at a time, validate → queue → applied.
    motion: tokio::sync::Mutex<()>,
    /// The gains last applied (the config's until a `gains` command).
    gains: Mutex<(f64, f64)>,
    clients: Mutex<Clients>,
    /// `record` actions left in the burst, refilled at one per `record_interval`.
    record_budget: Mutex<Budget>,
    /// Refusals being written right now (at most [`MAX_REFUSING`]).
    refusing: AtomicUsize,
    /// The number of the next trajectory table (docs/protocol.md, `trajectory`).
    next_table: AtomicU64,
}

impl ServerContext {
    /// The context for `config`; `socket.readonly_group` is resolved here (an error
    /// names it if it does not exist).
    pub fn new(
        config: Config,
        shared: Arc<LoopShared>,
        commands: CommandSender,
        model: ModelPort,
        recorder: Arc<dyn RecorderControl>,
        live: broadcast::Sender<Sample>,
    ) -> Result<Self, GroupError> {
        let access = AccessPolicy::from_config(&config.socket)?;
        let gains = (config.control.kp, config.control.ki);
        let timeout = Duration::from_secs_f64((200.0 / config.loop_.rate_hz).max(1.0));
        Ok(Self {
            limits: Limits::from_config(&config),
            config,
            shared,
            commands,
            model,
            recorder,
            live,
            access,
            max_clients: DEFAULT_MAX_CLIENTS,
            reserved_full: DEFAULT_RESERVED_FULL,
            line_timeout: DEFAULT_LINE_TIMEOUT,
            record_burst: DEFAULT_RECORD_BURST,
            record_interval: DEFAULT_RECORD_INTERVAL,
            apply_timeout: timeout,
            adapt: None,
            state: State {
                motion: tokio::sync::Mutex::new(()),
                gains: Mutex::new(gains),
                clients: Mutex::new(Clients::default()),
                record_budget: Mutex::new(Budget::default()),
                refusing: AtomicUsize::new(0),
                next_table: AtomicU64::new(1),
            },
        })
    }

    /// Clients connected right now.
    pub fn clients(&self) -> usize {
        self.state
            .clients
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entries
            .len()
    }

    /// The reference the loop runs (it publishes it each cycle), or "off".
    fn reference_description(&self) -> String {
        if self.shared.safe_state.load(Acquire) || self.shared.mode() == Mode::Off {
            return "off".into();
        }
        self.shared.reference.load().describe()
    }

    /// One `record` action from the shared budget, or `busy` saying when the next
    /// one will be allowed.
    fn take_record_budget(&self, now: Instant) -> Result<(), Refusal> {
        let mut b = self
            .state
            .record_budget
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        b.take(now, self.record_burst, self.record_interval)
            .map_err(|wait| {
                Refusal::new(
                    ErrorCode::Busy,
                    format!(
                        "too many record actions: {} at once, then one per {} s; \
                         try again in {:.1} s",
                        self.record_burst,
                        self.record_interval.as_secs_f64(),
                        wait.as_secs_f64()
                    ),
                )
            })
    }
}

/// A token bucket: `burst` actions at once, refilled at one per `interval`.
#[derive(Debug, Default)]
struct Budget {
    /// Actions used, in units of actions, at `at` (0 = the full burst is there).
    used: f64,
    at: Option<Instant>,
}

impl Budget {
    /// Take one action at `now`, or say how long until one is available.
    fn take(&mut self, now: Instant, burst: u32, interval: Duration) -> Result<(), Duration> {
        let per_s = 1.0 / interval.as_secs_f64().max(1e-9);
        let refilled = self.at.map_or(0.0, |t| {
            now.saturating_duration_since(t).as_secs_f64() * per_s
        });
        let used = (self.used - refilled).max(0.0);
        if used + 1.0 <= f64::from(burst) {
            self.used = used + 1.0;
            self.at = Some(now);
            Ok(())
        } else {
            self.used = used;
            self.at = Some(now);
            Err(Duration::from_secs_f64(
                (used + 1.0 - f64::from(burst)) / per_s,
            ))
        }
    }
}

/// Why the control socket could not be bound (docs/protocol.md, docs/service.md).
#[derive(Debug, thiserror::Error)]
pub enum BindError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Group(#[from] GroupError),
    #[error("socket.path `{}` names no file", .0.display())]
    NoFileName(PathBuf),
    #[error("another daemon is live on {} (it accepted a connection); stop it first", .0.display())]
    Live(PathBuf),
    #[error("{} is a symbolic link (to {target}); refusing to follow or replace it", path.display())]
    Symlink { path: PathBuf, target: String },
    #[error("{} exists and is not a socket; refusing to replace it", .0.display())]
    NotASocket(PathBuf),
    #[error(
        "{} appeared while the socket was being bound (another daemon starting?); refusing \
         to replace it",
        .0.display()
    )]
    Appeared(PathBuf),
    /// A system call failed; `what` says which step (the error is part of the message).
    #[error("{what}: {error}")]
    Io { what: String, error: io::Error },
}

fn io_error(what: String, error: io::Error) -> BindError {
    BindError::Io { what, error }
}

/// Bind the socket of `[socket]`: create the parent directory if missing, refuse if
/// a live daemon answers on the path or if the path is anything but a socket (a
/// symbolic link included: it is neither followed nor replaced), and put the socket
/// in place with `socket.mode` and `socket.group` already applied. The listener is
/// returned in non-blocking mode, ready for [`tokio::net::UnixListener::from_std`].
///
/// Why not `bind` then `chmod`/`chown` by path: between the two the socket would be
/// reachable with the mode the umask gave it, and a path-based `chmod` follows a
/// symbolic link planted there meanwhile, to a file of the attacker's choosing.
/// `fchmod`/`fchown` on the socket's descriptor do not help: on Linux they change
/// the socket's own inode, not the file `bind` created. So the socket is bound as
/// `s` inside a fresh private directory (`mkdtemp`, mode 0700, in the same parent
/// directory, so on the same file system); its mode and group are set there
/// relative to a descriptor of that directory, where nobody but this user can
/// create or swap anything; then it is renamed onto the configured path in one
/// step that never replaces anything (`RENAME_NOREPLACE`, or `link` where the file
/// system lacks it). A stale socket is removed first; anything that appears at the
/// path between the checks and the rename makes the bind fail instead of being
/// overwritten — a second daemon starting at the same time included.
pub fn bind(cfg: &SocketConfig) -> Result<std::os::unix::net::UnixListener, BindError> {
    use std::os::unix::fs::FileTypeExt;
    let path = cfg.path.as_path();
    let mode = cfg.mode_bits()?;
    let gid = if cfg.group.is_empty() {
        None
    } else {
        Some(lookup_group(&cfg.group, "socket.group")?)
    };
    if path.file_name().is_none() {
        return Err(BindError::NoFileName(path.to_path_buf()));
    }
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => {
            std::fs::create_dir_all(dir).map_err(|e| {
                io_error(
                    format!("cannot create the socket directory {}", dir.display()),
                    e,
                )
            })?;
            dir
        }
        None => Path::new("."),
    };
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.file_type().is_socket() => {
            match std::os::unix::net::UnixStream::connect(path) {
                Ok(_) => return Err(BindError::Live(path.to_path_buf())),
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {
                    match std::fs::remove_file(path) {
                        Ok(()) => {}
                        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                        Err(e) => {
                            return Err(io_error(
                                format!("cannot remove the stale socket {}", path.display()),
                                e,
                            ))
                        }
                    }
                    tracing::info!(path = %path.display(), "removed a stale socket");
                }
                Err(e) => {
                    return Err(io_error(
                        format!("cannot probe the existing socket {}", path.display()),
                        e,
                    ))
                }
            }
        }
        Ok(meta) if meta.file_type().is_symlink() => {
            let target = std::fs::read_link(path)
                .map_or_else(|e| format!("unreadable: {e}"), |t| t.display().to_string());
            return Err(BindError::Symlink {
                path: path.to_path_buf(),
                target,
            });
        }
        Ok(_) => return Err(BindError::NotASocket(path.to_path_buf())),
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(io_error(format!("cannot inspect {}", path.display()), e)),
    }
    let private = PrivateDir::create(dir)?;
    let staged = private.0.join("s");
    let listener = std::os::unix::net::UnixListener::bind(&staged).map_err(|e| {
        io_error(
            format!(
                "cannot bind the socket {} (staged as {})",
                path.display(),
                staged.display()
            ),
            e,
        )
    })?;
    listener
        .set_nonblocking(true)
        .map_err(|e| io_error("cannot make the socket non-blocking".into(), e))?;
    {
        use nix::fcntl::{open, AtFlags, OFlag};
        use nix::sys::stat::{fchmodat, FchmodatFlags, Mode as FileMode};
        let dirfd = open(
            &private.0,
            OFlag::O_DIRECTORY | OFlag::O_NOFOLLOW | OFlag::O_CLOEXEC | OFlag::O_RDONLY,
            FileMode::empty(),
        )
        .map_err(|e| io_error(format!("cannot open {}", private.0.display()), e.into()))?;
        let dirfd = unsafe_owned(dirfd);
        use std::os::fd::AsRawFd;
        if let Some(gid) = gid {
            nix::unistd::fchownat(
                Some(dirfd.as_raw_fd()),
                "s",
                None,
                Some(nix::unistd::Gid::from_raw(gid)),
                AtFlags::AT_SYMLINK_NOFOLLOW,
            )
            .map_err(|e| {
                io_error(
                    format!(
                        "cannot give {} to group `{}` (gid {gid})",
                        path.display(),
                        cfg.group
                    ),
                    e.into(),
                )
            })?;
        }
        fchmodat(
            Some(dirfd.as_raw_fd()),
            "s",
            FileMode::from_bits_truncate(mode),
            FchmodatFlags::FollowSymlink,
        )
        .map_err(|e| {
            io_error(
                format!("cannot set mode {mode:o} on {}", path.display()),
                e.into(),
            )
        })?;
    }
    place_without_replacing(&staged, path)?;
    Ok(listener)
}

/// Take ownership of a raw descriptor `nix::fcntl::open` returned.
fn unsafe_owned(fd: std::os::fd::RawFd) -> std::os::fd::OwnedFd {
    use std::os::fd::FromRawFd;
    // SAFETY: `fd` was just opened by this thread and is owned by nothing else.
    unsafe { std::os::fd::OwnedFd::from_raw_fd(fd) }
}

/// Rename `from` onto `to` unless something is at `to` already.
fn place_without_replacing(from: &Path, to: &Path) -> Result<(), BindError> {
    use nix::fcntl::{renameat2, RenameFlags};
    let taken = || BindError::Appeared(to.to_path_buf());
    let failed = |e: io::Error| {
        io_error(
            format!("cannot put the socket in place at {}", to.display()),
            e,
        )
    };
    match renameat2(None, from, None, to, RenameFlags::RENAME_NOREPLACE) {
        Ok(()) => Ok(()),
        Err(nix::errno::Errno::EEXIST) => Err(taken()),
        Err(nix::errno::Errno::EINVAL) | Err(nix::errno::Errno::ENOSYS) => {
            // A file system without RENAME_NOREPLACE: a hard link never replaces.
            match std::fs::hard_link(from, to) {
                Ok(()) => Ok(()),
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => Err(taken()),
                Err(e) => Err(failed(e)),
            }
        }
        Err(e) => Err(failed(e.into())),
    }
}

/// A `mkdtemp` directory next to the socket, removed with whatever is left in it.
struct PrivateDir(PathBuf);

impl PrivateDir {
    fn create(parent: &Path) -> Result<PrivateDir, BindError> {
        let template = parent.join(".msmd-XXXXXX");
        let dir = nix::unistd::mkdtemp(&template).map_err(|e| {
            io_error(
                format!(
                    "cannot create a private directory in {} to bind the socket",
                    parent.display()
                ),
                e.into(),
            )
        })?;
        Ok(PrivateDir(dir))
    }
}

impl Drop for PrivateDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(self.0.join("s"));
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// Aborts a task when dropped, so a connection's helpers end with it.
struct AbortOnDrop(JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// Serve clients on `listener` until `shutdown` resolves; then every connection is
/// closed, the socket file (`socket.path`) is removed and the function returns.
pub async fn serve(
    ctx: Arc<ServerContext>,
    listener: UnixListener,
    shutdown: impl Future,
) -> io::Result<()> {
    let path = ctx.config.socket.path.clone();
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
                let peer = match Peer::from_stream(&stream) {
                    Ok(p) => p,
                    Err(e) => {
                        tracing::warn!("cannot read the peer's credentials (SO_PEERCRED): {e}");
                        continue;
                    }
                };
                let access = ctx.access.access(peer.uid, &peer.groups);
                match admit(&ctx, &peer, access) {
                    Ok((slot, evicted)) => {
                        let ctx = ctx.clone();
                        tasks.spawn(async move {
                            connection(&ctx, stream, peer, access, slot, evicted).await;
                        });
                    }
                    Err(r) => {
                        tracing::info!(uid = peer.uid, pid = ?peer.pid, "refused a client: {}", r.message);
                        if let Some(guard) = RefusingGuard::take(&ctx) {
                            tasks.spawn(refuse(stream, r, guard));
                        }
                    }
                }
            }
        }
    }
    tasks.shutdown().await;
    drop(listener);
    if let Err(e) = std::fs::remove_file(&path) {
        tracing::warn!(path = %path.display(), "cannot remove the socket: {e}");
    }
    Ok(())
}

/// The connections holding a place.
#[derive(Default)]
struct Clients {
    next_id: u64,
    entries: Vec<Entry>,
}

struct Entry {
    id: u64,
    access: Access,
    uid: u32,
    pid: Option<i32>,
    /// When its last complete request line arrived (or it connected).
    last_request: Instant,
    /// Between queueing a motion command and its confirmation: never evicted then,
    /// so what `status` reports stays what the loop applied.
    applying: bool,
    /// Tells the connection it was evicted.
    evict: Option<oneshot::Sender<()>>,
}

/// A place for a new connection, or the `busy` refusal that says why not: a
/// read-only peer may use `max_clients - reserved_full` places; a full-access peer
/// any, and when all are taken it takes the place of the longest-idle connection
/// that is not applying a command, read-only ones first.
fn admit(
    ctx: &Arc<ServerContext>,
    peer: &Peer,
    access: Access,
) -> Result<(ClientSlot, oneshot::Receiver<()>), Refusal> {
    let max = ctx.max_clients;
    let mut clients = ctx.state.clients.lock().unwrap_or_else(|e| e.into_inner());
    let taken = clients.entries.len();
    if access == Access::ReadOnly {
        let cap = max.saturating_sub(ctx.reserved_full);
        let readonly = clients
            .entries
            .iter()
            .filter(|e| e.access == Access::ReadOnly)
            .count();
        if taken >= max || readonly >= cap {
            return Err(Refusal::new(
                ErrorCode::Busy,
                format!(
                    "no place for another read-only client ({readonly} of the {cap} places \
                     read-only clients may use are taken; {} of the {max} are kept for \
                     full-access clients); try again later",
                    ctx.reserved_full.min(max)
                ),
            ));
        }
    } else if taken >= max {
        let now = Instant::now();
        let victim = clients
            .entries
            .iter()
            .enumerate()
            .filter(|(_, e)| !e.applying)
            .min_by_key(|(_, e)| (e.access == Access::Full, e.last_request))
            .map(|(i, _)| i);
        let Some(i) = victim else {
            return Err(Refusal::new(
                ErrorCode::Busy,
                format!("all {max} places are applying commands; try again"),
            ));
        };
        let mut e = clients.entries.swap_remove(i);
        tracing::info!(
            uid = e.uid,
            pid = ?e.pid,
            idle_s = now.duration_since(e.last_request).as_secs_f64(),
            "evicted the longest-idle client to make room for a full-access one"
        );
        if let Some(tx) = e.evict.take() {
            let _ = tx.send(());
        }
    }
    let id = clients.next_id;
    clients.next_id += 1;
    let (tx, rx) = oneshot::channel();
    clients.entries.push(Entry {
        id,
        access,
        uid: peer.uid,
        pid: peer.pid,
        last_request: Instant::now(),
        applying: false,
        evict: Some(tx),
    });
    Ok((
        ClientSlot {
            ctx: ctx.clone(),
            id,
        },
        rx,
    ))
}

/// A connection's place, given back however the connection ends (unless it was
/// evicted: then it is already someone else's).
struct ClientSlot {
    ctx: Arc<ServerContext>,
    id: u64,
}

impl ClientSlot {
    fn with<T>(&self, f: impl FnOnce(&mut Entry) -> T) -> Option<T> {
        let mut clients = self
            .ctx
            .state
            .clients
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        clients.entries.iter_mut().find(|e| e.id == self.id).map(f)
    }

    /// A complete request line arrived.
    fn touch(&self) {
        self.with(|e| e.last_request = Instant::now());
    }

    /// Not to be evicted until the guard drops.
    fn applying(&self) -> Applying<'_> {
        self.with(|e| e.applying = true);
        Applying(self)
    }
}

struct Applying<'a>(&'a ClientSlot);

impl Drop for Applying<'_> {
    fn drop(&mut self) {
        self.0.with(|e| e.applying = false);
    }
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        let mut clients = self
            .ctx
            .state
            .clients
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        clients.entries.retain(|e| e.id != self.id);
    }
}

/// One of the [`MAX_REFUSING`] refusals in flight.
struct RefusingGuard(Arc<ServerContext>);

impl RefusingGuard {
    fn take(ctx: &Arc<ServerContext>) -> Option<RefusingGuard> {
        let n = &ctx.state.refusing;
        let mut cur = n.load(Acquire);
        loop {
            if cur >= MAX_REFUSING {
                return None;
            }
            match n.compare_exchange_weak(cur, cur + 1, AcqRel, Acquire) {
                Ok(_) => return Some(RefusingGuard(ctx.clone())),
                Err(now) => cur = now,
            }
        }
    }
}

impl Drop for RefusingGuard {
    fn drop(&mut self) {
        self.0.state.refusing.fetch_sub(1, AcqRel);
    }
}

/// Tell a client it found no place, then close. Its request, if it sent one, is
/// left unread: it was not served.
async fn refuse(mut stream: UnixStream, r: Refusal, _guard: RefusingGuard) {
    let line = line_of(&error_response(None, &r));
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        stream.write_all(line.as_bytes()).await?;
        stream.shutdown().await
    })
    .await;
}

/// How a connection's request loop ended.
enum End {
    /// The client closed, or the socket failed.
    Closed,
    /// A line over [`MAX_LINE`]: refused, the rest is drained.
    TooLong,
    /// An incomplete line held past the line timeout: refused.
    Stalled,
}

async fn connection(
    ctx: &Arc<ServerContext>,
    stream: UnixStream,
    peer: Peer,
    access: Access,
    slot: ClientSlot,
    evicted: oneshot::Receiver<()>,
) {
    let (read, mut write) = stream.into_split();
    let (tx, mut rx) = mpsc::channel::<String>(CLIENT_QUEUE_LINES);
    let mut writer = AbortOnDrop(tokio::spawn(async move {
        // Whatever is queued goes out in one write: a 2 kHz stream is a few writes a
        // millisecond apart, not one system call per sample.
        let mut batch = String::new();
        while let Some(line) = rx.recv().await {
            batch.clear();
            batch.push_str(&line);
            while batch.len() < WRITE_BATCH_BYTES {
                match rx.try_recv() {
                    Ok(more) => batch.push_str(&more),
                    Err(_) => break,
                }
            }
            if write.write_all(batch.as_bytes()).await.is_err() {
                return;
            }
        }
        let _ = write.shutdown().await;
    }));
    let mut reader = BufReader::new(read);
    let started = Instant::now();
    let end = tokio::select! {
        end = requests(ctx, &peer, access, &slot, &mut reader, &tx) => Some(end),
        Ok(()) = evicted => None,
    };
    let Some(end) = end else {
        let r = Refusal::new(
            ErrorCode::Busy,
            format!(
                "closed to make room for a full-access client: every place was taken and \
                 this connection (open {:.1} s) was the longest idle; reconnect later",
                started.elapsed().as_secs_f64()
            ),
        );
        let _ = tx.try_send(line_of(&error_response(None, &r)));
        drop(tx);
        let _ = tokio::time::timeout(EVICTED_WRITE_TIMEOUT, &mut writer.0).await;
        return;
    };
    drop(tx);
    let _ = tokio::time::timeout(Duration::from_secs(2), &mut writer.0).await;
    drop(writer);
    if matches!(end, End::TooLong) {
        // Closing with unread input would reset the connection before the client
        // read the refusal: discard what is in flight (bounded), then close.
        let _ = tokio::time::timeout(Duration::from_secs(1), drain(&mut reader, 4 << 20)).await;
    }
}

/// Read and answer request lines until the client closes or breaks a limit.
async fn requests(
    ctx: &Arc<ServerContext>,
    peer: &Peer,
    access: Access,
    slot: &ClientSlot,
    reader: &mut BufReader<OwnedReadHalf>,
    tx: &mpsc::Sender<String>,
) -> End {
    let mut buf = Vec::new();
    let mut _subscription: Option<AbortOnDrop> = None;
    // This connection's trajectory upload in progress: gone with the connection.
    let mut upload: Option<Upload> = None;
    loop {
        // Idle between lines for as long as the client likes…
        match reader.fill_buf().await {
            Ok([]) | Err(_) => return End::Closed,
            Ok(_) => {}
        }
        // …but a line, once begun, must end within the line timeout.
        let read = read_line_bounded(reader, &mut buf, MAX_LINE);
        let line = match tokio::time::timeout(ctx.line_timeout, read).await {
            Ok(Ok(line)) => line,
            Ok(Err(_)) => return End::Closed,
            Err(_) => {
                let r = Refusal::new(
                    ErrorCode::InvalidArgument,
                    format!(
                        "incomplete request line: no newline within {} s of its first byte \
                         ({} bytes received); closing the connection",
                        ctx.line_timeout.as_secs_f64(),
                        buf.len()
                    ),
                );
                let _ = tx.try_send(line_of(&error_response(None, &r)));
                return End::Stalled;
            }
        };
        match line {
            Line::TooLong => {
                let r = Refusal::new(
                    ErrorCode::InvalidArgument,
                    format!("request line longer than {MAX_LINE} bytes; closing the connection"),
                );
                let _ = tx.try_send(line_of(&error_response(None, &r)));
                return End::TooLong;
            }
            Line::Eof if buf.iter().all(u8::is_ascii_whitespace) => return End::Closed,
            Line::Eof | Line::Complete => {
                let eof = line == Line::Eof;
                slot.touch();
                if !buf.iter().all(u8::is_ascii_whitespace) {
                    let (response, sub) = handle(ctx, peer, access, slot, &mut upload, &buf).await;
                    if tx.send(line_of(&response)).await.is_err() {
                        return End::Closed;
                    }
                    if let Some(rate) = sub {
                        _subscription = Some(AbortOnDrop(tokio::spawn(stream_samples(
                            ctx.live.subscribe(),
                            ctx.limits.rate_hz,
                            rate,
                            tx.clone(),
                        ))));
                    }
                }
                if eof {
                    return End::Closed;
                }
            }
        }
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

/// Loop cycles per streamed sample for a subscription at `rate_hz`: loop rate /
/// rate, rounded, at least 1, and finite whatever the inputs.
fn decimation(loop_hz: f64, rate_hz: f64) -> u64 {
    let every = (loop_hz / rate_hz).round();
    if every.is_nan() || every < 1.0 {
        1
    } else if every >= u64::MAX as f64 {
        u64::MAX
    } else {
        every as u64
    }
}

/// The sequence number the next streamed sample is due at, after streaming the
/// one at `seq` that was due at `due` (`None`: the first). On time, the grid of
/// `due + every` is kept; after a gap (a lagging receiver) it restarts at `seq`.
/// Saturates instead of overflowing.
fn next_due(due: Option<u64>, seq: u64, every: u64) -> u64 {
    match due {
        Some(n) if seq.saturating_sub(n) < every => n.saturating_add(every),
        _ => seq.saturating_add(every),
    }
}

/// Forward every `n`-th sample (n = [`decimation`]) without ever waiting for the
/// client: a full queue drops the sample.
async fn stream_samples(
    mut rx: broadcast::Receiver<Sample>,
    loop_hz: f64,
    rate_hz: f64,
    tx: mpsc::Sender<String>,
) {
    let every = decimation(loop_hz, rate_hz);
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
        next = Some(next_due(next, s.seq, every));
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
    slot: &ClientSlot,
    upload: &mut Option<Upload>,
    line: &[u8],
) -> (Value, Option<f64>) {
    let obj = match parse_request(line) {
        Ok(obj) => obj,
        Err(r) => return (error_response(None, &r), None),
    };
    let id = obj.get("id").cloned();
    match dispatch(ctx, peer, access, slot, upload, &obj).await {
        Ok((fields, sub)) => (ok_response(id.as_ref(), fields), sub),
        Err(r) => (error_response(id.as_ref(), &r), None),
    }
}

type Handled = Result<(Map<String, Value>, Option<f64>), Refusal>;

async fn dispatch(
    ctx: &ServerContext,
    peer: &Peer,
    access: Access,
    slot: &ClientSlot,
    upload: &mut Option<Upload>,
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
    if cmd == "trajectory" {
        refuse_read_only(access, cmd, peer)?;
        return trajectory(ctx, peer, slot, upload, obj)
            .await
            .map(|m| (m, None));
    }
    if let Some(parsed) = Command::from_request(obj, &["id"]) {
        let command = parsed?;
        refuse_read_only(access, cmd, peer)?;
        if let Command::Adapt(action) = command {
            return adapt(ctx, peer, action).await.map(|m| (m, None));
        }
        return motion(ctx, peer, slot, command).await.map(|m| (m, None));
    }
    if !read_only && matches!(cmd, "record") {
        refuse_read_only(access, cmd, peer)?;
    }
    if cmd == "model" {
        if obj.get("action").and_then(Value::as_str) != Some("show") {
            refuse_read_only(access, "model load/revert", peer)?;
        }
        only_keys(obj, cmd, &["action", "model", "source"])?;
        let action = model_action(obj)?;
        return model(ctx, peer, slot, action).await.map(|m| (m, None));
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
                 hold, trajectory, stop, gains, learn, model, adapt, record, subscribe)"
            ),
        )),
    }
}

fn refuse_read_only(access: Access, cmd: &str, peer: &Peer) -> Result<(), Refusal> {
    if access == Access::ReadOnly {
        tracing::info!(uid = peer.uid, pid = ?peer.pid, cmd, "refused: read-only peer");
        return Err(Refusal::new(
            ErrorCode::NotAllowed,
            format!(
                "`{cmd}` refused: your group has read-only access (status, subscribe, \
                 model show)"
            ),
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
    if !(MIN_SUBSCRIBE_HZ..=loop_hz).contains(&rate) {
        return Err(Refusal::new(
            ErrorCode::OutOfRange,
            format!(
                "rate_hz = {rate} must be in [{MIN_SUBSCRIBE_HZ}, {loop_hz}] Hz \
                 (one sample per 100 s up to the loop rate)"
            ),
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
    ctx.take_record_budget(Instant::now())?;
    tracing::info!(uid = peer.uid, pid = ?peer.pid, ?action, "record");
    match ctx.recorder.request(action) {
        Ok(file) => {
            let mut m = Map::new();
            m.insert("file".into(), json!(file.map(|f| f.display().to_string())));
            Ok(m)
        }
        Err(e) => Err(Refusal::new(ErrorCode::Internal, e.to_string())),
    }
}

/// `adapt on|off|reset` (docs/protocol.md): carried out by the adaptation thread; the
/// reply is `status.adapt` once it is done (after `reset`: once the loop runs on the
/// commissioned weights).
async fn adapt(
    ctx: &ServerContext,
    peer: &Peer,
    action: crate::control::AdaptCommand,
) -> Result<Map<String, Value>, Refusal> {
    let Some(handle) = ctx.adapt.as_ref() else {
        return Err(Refusal::new(
            ErrorCode::NotAllowed,
            "this daemon runs no adaptation thread",
        ));
    };
    tracing::info!(uid = peer.uid, pid = ?peer.pid, action = action.as_str(), "adapt");
    ctx.recorder.note(&format!(
        "uid {} pid {} sent {}",
        peer.uid,
        peer.pid.map_or("?".to_string(), |p| p.to_string()),
        Command::Adapt(action).to_request()
    ));
    let s = handle
        .request(action)
        .await
        .map_err(|e| Refusal::new(ErrorCode::Internal, e.to_string()))?;
    let mut m = Map::new();
    m.insert(
        "adapt".into(),
        serde_json::to_value(&s).map_err(|e| Refusal::new(ErrorCode::Internal, e.to_string()))?,
    );
    Ok(m)
}

/// Validate against the loop's mode, queue, and wait until the control thread
/// has applied it: a confirmed command is in force.
async fn motion(
    ctx: &ServerContext,
    peer: &Peer,
    slot: &ClientSlot,
    cmd: Command,
) -> Result<Map<String, Value>, Refusal> {
    motion_with(ctx, peer, slot, cmd, None).await
}

/// [`motion`], with the trajectory table `cmd` plays sent just before it.
async fn motion_with(
    ctx: &ServerContext,
    peer: &Peer,
    slot: &ClientSlot,
    cmd: Command,
    play: Option<(PlayTable, &TrajectoryPoints)>,
) -> Result<Map<String, Value>, Refusal> {
    let _one_at_a_time = ctx.state.motion.lock().await;
    // From here to the answer this connection is not evicted (waiting for the
    // lock above it may be: nothing has happened yet).
    let _applying = slot.applying();
    let mode = ctx.shared.mode();
    validate(&cmd, mode, &ctx.limits)?;
    let queued_at = ctx.shared.cycles.load(Acquire);
    if let Some((table, points)) = play {
        let unit = table.trajectory.unit();
        if !unit.fits(mode) {
            return Err(Refusal::new(
                ErrorCode::NotAllowed,
                format!(
                    "a trajectory in {} does not fit mode {mode}: positions play in pi, ff \
                     and 2dof, currents in mode current",
                    unit.si()
                ),
            ));
        }
        // In the log before the loop can apply it (docs/mcap.md, `trajectory`).
        ctx.recorder.trajectory(table.id, points);
        if let Err(e) = ctx.commands.send_trajectory(table, cmd) {
            let code = match e {
                PlayQueueError::Full => ErrorCode::Busy,
                PlayQueueError::NoPort => ErrorCode::Internal,
            };
            return Err(Refusal::new(code, e.to_string()));
        }
    } else if ctx.commands.send(cmd).is_err() {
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
        Command::Reference(_) if now == Mode::Off => {
            return Err(Refusal::new(
                ErrorCode::NotAllowed,
                "the loop went to its safe state (mode off) before the reference took effect",
            ));
        }
        Command::Reference(r @ Reference::Trajectory { .. })
            if ctx.shared.reference.load() != r =>
        {
            return Err(Refusal::new(
                ErrorCode::Internal,
                "the control loop did not take the trajectory (its table did not arrive \
                 with it); nothing is playing it",
            ));
        }
        Command::Gains { kp, ki } => {
            *ctx.state.gains.lock().unwrap_or_else(|e| e.into_inner()) = (kp, ki);
        }
        _ => {}
    }
    let mut m = Map::new();
    m.insert("mode".into(), now.to_json());
    m.insert("reference".into(), json!(ctx.reference_description()));
    Ok(m)
}

/// A trajectory being uploaded on one connection (docs/protocol.md, `trajectory`):
/// nothing of it reaches the loop before `play`, and it is gone with a bad chunk, a
/// `cancel`, a new `begin` or the connection.
struct Upload {
    unit: TrajectoryUnit,
    /// Points announced by `begin` (at most `control.max_trajectory_points`).
    expected: usize,
    t: Vec<f64>,
    v: Vec<f64>,
}

/// `{"cmd":"trajectory","action":...}`: `begin`, `data`, `play`, `cancel`.
async fn trajectory(
    ctx: &ServerContext,
    peer: &Peer,
    slot: &ClientSlot,
    upload: &mut Option<Upload>,
    obj: &Map<String, Value>,
) -> Result<Map<String, Value>, Refusal> {
    let invalid = |m: String| Refusal::new(ErrorCode::InvalidArgument, m);
    let action = match obj.get("action") {
        Some(Value::String(s)) => s.as_str(),
        _ => {
            return Err(invalid(
                "`trajectory` needs `action` (begin, data, play, cancel)".into(),
            ))
        }
    };
    let mut m = Map::new();
    match action {
        "begin" => {
            // A new upload replaces the one in progress, also when refused.
            *upload = None;
            only_keys(obj, "trajectory begin", &["action", "unit", "points"])?;
            let unit = match obj.get("unit") {
                Some(Value::String(u)) => TrajectoryUnit::from_si(u).ok_or_else(|| {
                    invalid(format!(
                        "unit `{u}` is not m or A (uploads are in SI: m for positions, A \
                         for currents)"
                    ))
                })?,
                _ => return Err(invalid("`trajectory begin` needs `unit` (m or A)".into())),
            };
            let max = ctx.config.control.max_trajectory_points;
            let expected = match obj.get("points").and_then(Value::as_u64) {
                Some(n) => n as usize,
                None => {
                    return Err(invalid(
                        "`trajectory begin` needs `points`, a whole number".into(),
                    ))
                }
            };
            if !(2..=max).contains(&expected) {
                return Err(Refusal::new(
                    ErrorCode::OutOfRange,
                    format!(
                        "points = {expected}: a trajectory has 2 to {max} points \
                         (control.max_trajectory_points)"
                    ),
                ));
            }
            *upload = Some(Upload {
                unit,
                expected,
                t: Vec::new(),
                v: Vec::new(),
            });
            m.insert("points".into(), json!(expected));
        }
        "data" => {
            let result = upload_chunk(upload.as_mut(), obj);
            match result {
                Ok(received) => {
                    m.insert("received".into(), json!(received));
                }
                Err(r) => {
                    *upload = None;
                    return Err(r);
                }
            }
        }
        "cancel" => {
            only_keys(obj, "trajectory cancel", &["action"])?;
            m.insert("discarded".into(), json!(upload.take().is_some()));
        }
        "play" => {
            let up = upload.take();
            only_keys(obj, "trajectory play", &["action", "repeat"])?;
            let up = up.ok_or_else(|| {
                Refusal::new(
                    ErrorCode::NotAllowed,
                    "no trajectory uploaded on this connection: `begin` and `data` first",
                )
            })?;
            let repeat = match obj.get("repeat") {
                None => 1,
                Some(v) => v.as_u64().filter(|&n| n >= 1).ok_or_else(|| {
                    invalid(format!("`repeat` must be a whole number ≥ 1, got {v}"))
                })?,
            };
            if up.t.len() != up.expected {
                return Err(invalid(format!(
                    "{} of the {} points announced arrived; the upload is discarded",
                    up.t.len(),
                    up.expected
                )));
            }
            let t0 = up.t[0];
            let points = TrajectoryPoints {
                unit: up.unit,
                points: up.t.iter().zip(&up.v).map(|(&t, &v)| (t - t0, v)).collect(),
                // Numbered from 1 in the messages: the client maps them to its lines.
                lines: (1..=up.t.len()).collect(),
            };
            let bounds = TrajectoryBounds::for_rig(
                up.unit,
                &ctx.limits,
                ctx.config.control.slew_a_per_s,
                ctx.config.learn.max_period_s,
            );
            let tr = Trajectory::new(&points, &bounds, repeat > 1).map_err(|e| {
                // The errors name lines of a file; here they are the points as sent.
                let e = e.to_string();
                let e = e
                    .strip_prefix("line ")
                    .map_or(e.clone(), |r| format!("point {r}"));
                Refusal::new(ErrorCode::OutOfRange, format!("trajectory refused: {e}"))
            })?;
            let id = ctx.state.next_table.fetch_add(1, Relaxed);
            let duration = tr.duration();
            let cmd = Command::Reference(Reference::Trajectory {
                table: id as f64,
                duration,
                repeat: repeat as f64,
            });
            let table = PlayTable { id, trajectory: tr };
            m = motion_with(ctx, peer, slot, cmd, Some((table, &points))).await?;
            m.insert("table".into(), json!(id));
            m.insert("duration".into(), json!(duration));
            m.insert("points".into(), json!(points.points.len()));
        }
        other => {
            *upload = None;
            return Err(invalid(format!(
                "unknown trajectory action `{other}` (begin, data, play, cancel)"
            )));
        }
    }
    Ok(m)
}

/// Append a `data` chunk to `upload`; the points received so far.
fn upload_chunk(upload: Option<&mut Upload>, obj: &Map<String, Value>) -> Result<usize, Refusal> {
    let invalid = |m: String| Refusal::new(ErrorCode::InvalidArgument, m);
    let up = upload.ok_or_else(|| {
        Refusal::new(
            ErrorCode::NotAllowed,
            "no trajectory upload in progress on this connection: `begin` first",
        )
    })?;
    only_keys(obj, "trajectory data", &["action", "t", "v"])?;
    let nums = |k: &str| -> Result<Vec<f64>, Refusal> {
        let Some(Value::Array(a)) = obj.get(k) else {
            return Err(invalid(format!(
                "`trajectory data` needs `{k}`, an array of numbers; the upload is discarded"
            )));
        };
        a.iter()
            .enumerate()
            .map(|(i, x)| {
                x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                    invalid(format!(
                        "`{k}`[{i}] = {x} is not a finite number; the upload is discarded"
                    ))
                })
            })
            .collect()
    };
    let (t, v) = (nums("t")?, nums("v")?);
    if t.len() != v.len() || t.is_empty() {
        return Err(invalid(format!(
            "`t` has {} numbers and `v` {}: a chunk holds at least one point, as many \
             times as values; the upload is discarded",
            t.len(),
            v.len()
        )));
    }
    if up.t.len() + t.len() > up.expected {
        return Err(Refusal::new(
            ErrorCode::OutOfRange,
            format!(
                "{} points sent, {} announced by `begin`; the upload is discarded",
                up.t.len() + t.len(),
                up.expected
            ),
        ));
    }
    up.t.extend(t);
    up.v.extend(v);
    Ok(up.t.len())
}

/// A parsed `model` request (docs/protocol.md, `model`).
enum ModelAction {
    Load(Box<HysteresisModel>, ModelSource),
    Show,
    Revert,
}

/// The `model` request's action and arguments, validated whole (a bad model names its key).
fn model_action(obj: &Map<String, Value>) -> Result<ModelAction, Refusal> {
    const ACTIONS: &str = "load, show, revert";
    let invalid = |m: String| Refusal::new(ErrorCode::InvalidArgument, m);
    let action = match obj.get("action") {
        Some(Value::String(a)) => a.as_str(),
        Some(_) => return Err(invalid(format!("`action` must be a string ({ACTIONS})"))),
        None => return Err(invalid(format!("`model` needs `action` ({ACTIONS})"))),
    };
    match action {
        "load" => {
            let source = match obj.get("source") {
                None => ModelSource::Socket,
                Some(Value::String(s)) => match ModelSource::parse(s) {
                    Some(src @ (ModelSource::Socket | ModelSource::Adapt)) => src,
                    _ => {
                        return Err(invalid(format!(
                            "`source` {s:?} is not one a client sets (socket, adapt)"
                        )))
                    }
                },
                Some(_) => return Err(invalid("`source` must be a string (socket, adapt)".into())),
            };
            let Some(v) = obj.get("model") else {
                return Err(invalid(
                    "`model load` needs `model` {dc_gain, alpha, beta, gamma, m}".into(),
                ));
            };
            let m = HysteresisModel::from_json(v).map_err(|e| {
                let code = match e.kind {
                    ModelErrorKind::Invalid => ErrorCode::InvalidArgument,
                    ModelErrorKind::OutOfRange => ErrorCode::OutOfRange,
                };
                Refusal::new(code, format!("model refused, nothing changed: {e}"))
            })?;
            Ok(ModelAction::Load(Box::new(m), source))
        }
        "show" | "revert" => {
            for k in ["model", "source"] {
                if obj.contains_key(k) {
                    return Err(invalid(format!("`model {action}` takes no argument `{k}`")));
                }
            }
            Ok(if action == "show" {
                ModelAction::Show
            } else {
                ModelAction::Revert
            })
        }
        other => Err(invalid(format!(
            "unknown model action `{other}` ({ACTIONS})"
        ))),
    }
}

/// `model`: show the model in force, or swap one in and answer once the loop runs it.
async fn model(
    ctx: &ServerContext,
    peer: &Peer,
    slot: &ClientSlot,
    action: ModelAction,
) -> Result<Map<String, Value>, Refusal> {
    let (m, source) = match action {
        ModelAction::Show => return Ok(model_reply(ctx)?.to_map()),
        ModelAction::Load(m, source) => (*m, source),
        ModelAction::Revert => (ctx.model.book.start().model, ModelSource::Revert),
    };
    // One swap or motion command at a time, and not evicted while it is applied.
    let _one_at_a_time = ctx.state.motion.lock().await;
    let _applying = slot.applying();
    let change = ctx
        .model
        .send(&ctx.config, &m, source)
        .map_err(|e| Refusal::new(ErrorCode::Busy, e.to_string()))?;
    let what = format!(
        "model {} ({} operators, dc_gain {:e}, source {source}) as swap {change}",
        if source == ModelSource::Revert {
            "revert"
        } else {
            "load"
        },
        m.operators(),
        m.dc_gain
    );
    tracing::info!(uid = peer.uid, pid = ?peer.pid, "{what} queued");
    ctx.recorder.note(&format!(
        "uid {} pid {} sent {what}",
        peer.uid,
        peer.pid.map_or("?".to_string(), |p| p.to_string()),
    ));
    let deadline = Instant::now() + ctx.apply_timeout;
    while ctx.model.in_force.get().0 < change {
        if Instant::now() >= deadline {
            return Err(Refusal::new(
                ErrorCode::Internal,
                format!(
                    "the control loop did not take the model within {} ms \
                     (it is queued and may still take effect)",
                    ctx.apply_timeout.as_millis()
                ),
            ));
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    // The replaced feedforward is freed here, never on the control thread.
    ctx.model.reclaim();
    Ok(model_reply(ctx)?.to_map())
}

/// The model in force and its status.
fn model_reply(ctx: &ServerContext) -> Result<ModelReply, Refusal> {
    let (change, since_seq) = ctx.model.in_force.get();
    let r = ctx.model.book.get(change).ok_or_else(|| {
        Refusal::new(
            ErrorCode::Internal,
            format!("the loop runs model swap {change}, which the server has no record of"),
        )
    })?;
    Ok(ModelReply {
        model_status: ModelStatus {
            source: r.source,
            operators: r.model.operators(),
            since_seq,
            changes: change,
            dc_gain: r.model.dc_gain,
        },
        model: r.model,
    })
}

/// The `status` object (docs/protocol.md, `status`).
fn status(ctx: &ServerContext) -> Map<String, Value> {
    let sh = &ctx.shared;
    let last = sh.last.load();
    let log = ctx.recorder.status();
    let (kp, ki) = *ctx.state.gains.lock().unwrap_or_else(|e| e.into_inner());
    let clock = sh.clock();
    Status {
        mode: sh.mode(),
        reference: ctx.reference_description(),
        seq: last.seq,
        reference_value: last.reference,
        position: last.position,
        position_filtered: last.position_filtered,
        current: last.current,
        error: last.error,
        safe_state: sh.safe_state.load(Acquire),
        gains: GainsStatus {
            kp,
            ki,
            ff_lead_s: ctx.config.control.ff_lead_s,
        },
        limits: LimitsStatus {
            current_max: ctx.limits.current_max,
            position_min: ctx.limits.position_min,
            position_max: ctx.limits.position_max,
            kp_max: ctx.limits.kp_max,
            ki_max: ctx.limits.ki_max,
            ki_over_kp_max: ctx.limits.ki_over_kp_max,
            max_reference_hz: ctx.limits.max_reference_hz,
            slew_a_per_s: ctx.config.control.slew_a_per_s,
        },
        loop_: LoopStatus {
            rate_hz: sh.rate_hz,
            clock,
            measured_rate_hz: sh.measured_rate_hz(),
            cycles: sh.cycles.load(Acquire),
            overruns: sh.overruns.load(Relaxed),
            missed_periods: sh.missed_periods.load(Relaxed),
            // A device-clocked loop does not sleep to a deadline: no wake latency.
            wake_latency_us: (clock == LoopClock::Timer).then(|| sh.wake_latency.percentiles_us()),
            cycle_time_us: sh.cycle_time.percentiles_us(),
            running: sh.running.load(Relaxed),
        },
        log: LogStatus {
            file: log.file.map(|f| f.display().to_string()),
            samples: log.samples,
            dropped: log.dropped,
            recording: log.recording,
            error: log.error,
            total_samples: log.total_samples,
            samples_lost: sh.samples_lost.load(Relaxed),
        },
        daq: DaqStatus {
            backend: sh.backend.to_string(),
            faults: sh.daq.load(),
            consecutive_faults: sh.daq_consecutive_faults.load(Relaxed),
        },
        realtime: sh.realtime.get().copied().unwrap_or_default(),
        clients: ctx.clients(),
        learn: Some(LearnView::new(&sh.learn.load(), ctx.config.learn.acts_on)),
        trajectory: Some(TrajectoryLimits {
            max_points: ctx.config.control.max_trajectory_points,
            max_duration_s: ctx.config.learn.max_period_s,
        }),
        model: model_reply(ctx).ok().map(|r| r.model_status),
        adapt: ctx.adapt.as_ref().map(|a| a.status()),
    }
    .to_map()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_is_finite_and_at_least_one() {
        assert_eq!(decimation(2000.0, 100.0), 20);
        assert_eq!(decimation(2000.0, 2000.0), 1);
        assert_eq!(decimation(2000.0, MIN_SUBSCRIBE_HZ), 200_000);
        assert_eq!(decimation(2000.0, 3000.0), 1);
        // What the bounds keep out still gives a usable answer.
        assert_eq!(decimation(2000.0, 1e-300), u64::MAX);
        assert_eq!(decimation(2000.0, 0.0), u64::MAX);
        assert_eq!(decimation(2000.0, f64::NAN), 1);
        assert_eq!(decimation(2000.0, f64::INFINITY), 1);
    }

    #[test]
    fn the_next_due_sample_never_overflows() {
        assert_eq!(next_due(None, 7, 20), 27);
        assert_eq!(next_due(Some(27), 27, 20), 47);
        // Late by less than a period: the grid is kept.
        assert_eq!(next_due(Some(27), 30, 20), 47);
        // After a gap it restarts at the sample streamed.
        assert_eq!(next_due(Some(27), 100, 20), 120);
        // Far out: saturates instead of wrapping to a due sample in the past.
        assert_eq!(next_due(None, 5, u64::MAX), u64::MAX);
        assert_eq!(next_due(Some(u64::MAX - 1), u64::MAX, 10), u64::MAX);
        assert_eq!(next_due(Some(3), u64::MAX, u64::MAX), u64::MAX);
    }

    #[test]
    fn the_record_budget_allows_a_burst_then_one_per_interval() {
        let mut b = Budget::default();
        let t0 = Instant::now();
        let s = Duration::from_secs(1);
        for _ in 0..5 {
            b.take(t0, 5, s).unwrap();
        }
        let wait = b.take(t0, 5, s).unwrap_err();
        assert!((wait.as_secs_f64() - 1.0).abs() < 1e-9, "{wait:?}");
        let wait = b.take(t0 + Duration::from_millis(400), 5, s).unwrap_err();
        assert!((wait.as_secs_f64() - 0.6).abs() < 1e-6, "{wait:?}");
        b.take(t0 + Duration::from_millis(1000), 5, s).unwrap();
        assert!(b.take(t0 + Duration::from_millis(1500), 5, s).is_err());
        b.take(t0 + Duration::from_millis(2000), 5, s).unwrap();
        // A long pause refills the burst, not more.
        let later = t0 + Duration::from_secs(100);
        for _ in 0..5 {
            b.take(later, 5, s).unwrap();
        }
        assert!(b.take(later, 5, s).is_err());
    }
}
