//! What keeps the output at 0 A however the daemon process ends (docs/service.md,
//! "How msmd ends").
//!
//! Three layers, each for what the one before cannot cover:
//!
//! 1. **Termination requests** — every catchable signal whose default action ends the
//!    process (SIGTERM, SIGINT, SIGHUP, SIGQUIT, SIGUSR1/2, SIGALRM, SIGPWR, the
//!    real-time signals, …) is blocked in every thread from the start and taken by
//!    one thread with `sigwait`, which asks the daemon to stop: the same orderly path
//!    as SIGTERM (a last cycle at 0 A, the MCAP finished, the socket removed). No
//!    code runs in signal context and no signal can arrive in a window before the
//!    handlers exist. SIGXFSZ is ignored, so a file-size limit is a write error the
//!    recorder reports, not the end of the loop.
//! 2. **Panics** — the panic hook writes 0 A through the [`EmergencyOutput`] (the
//!    panicking thread may be the control thread, which then never runs its last
//!    cycle), records the panic and asks for the orderly stop; the daemon then exits
//!    non-zero.
//! 3. **Fatal faults** (SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGTRAP, SIGSYS, SIGABRT —
//!    an `abort()` after a failed allocation, a stack overflow) — a handler writes
//!    0 A through the [`EmergencyOutput`] with one `pwrite`, which is
//!    async-signal-safe, restores the previous action and returns, so the fault
//!    takes its usual course (Rust's stack-overflow report, a core dump). When such a
//!    signal was sent by another process with `kill`, it is a request: it also asks
//!    for the orderly stop.
//!
//! SIGKILL cannot be caught: there the unit's `ExecStopPost=msmd --zero-output`
//! writes 0 A after the process is gone.

use std::os::fd::{AsRawFd, OwnedFd};
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicUsize, Ordering::*};
use std::sync::{Arc, Mutex, OnceLock};

use nix::sys::signal::Signal;

/// Longest pre-encoded "0 A" write the emergency path holds, bytes.
pub const EMERGENCY_BYTES: usize = 64;

/// A descriptor and the bytes that put the output at 0 A, written with one `pwrite`
/// at `offset` (an IIO DAC attribute) from any context, signal handlers included.
pub struct EmergencyOutput {
    fd: AtomicI32,
    len: AtomicUsize,
    bytes: [std::sync::atomic::AtomicU8; EMERGENCY_BYTES],
}

static EMERGENCY: EmergencyOutput = EmergencyOutput {
    fd: AtomicI32::new(-1),
    len: AtomicUsize::new(0),
    bytes: [const { std::sync::atomic::AtomicU8::new(0) }; EMERGENCY_BYTES],
};

impl EmergencyOutput {
    /// Arm the emergency path with `fd` (kept open by this module from now on: a
    /// duplicate, so the backend may close its own) and the bytes that mean 0 A.
    pub fn arm(fd: OwnedFd, bytes: &[u8]) {
        let len = bytes.len().min(EMERGENCY_BYTES);
        for (cell, &b) in EMERGENCY.bytes.iter().zip(&bytes[..len]) {
            cell.store(b, Relaxed);
        }
        EMERGENCY.len.store(len, Relaxed);
        let old = EMERGENCY
            .fd
            .swap(std::os::fd::IntoRawFd::into_raw_fd(fd), Release);
        if old >= 0 {
            // SAFETY: the descriptor was ours (a previous arm), nobody else closes it.
            unsafe { libc::close(old) };
        }
    }

    /// Write 0 A now; async-signal-safe (atomics, a stack buffer, one `pwrite`).
    /// Returns whether a write was made and complete.
    pub fn fire() -> bool {
        let fd = EMERGENCY.fd.load(Acquire);
        if fd < 0 {
            return false;
        }
        let len = EMERGENCY.len.load(Relaxed);
        let mut buf = [0u8; EMERGENCY_BYTES];
        for (b, cell) in buf.iter_mut().zip(&EMERGENCY.bytes).take(len) {
            *b = cell.load(Relaxed);
        }
        // SAFETY: pwrite from a stack buffer of `len` bytes to a descriptor we own.
        let n = unsafe { libc::pwrite(fd, buf.as_ptr() as *const libc::c_void, len, 0) };
        n == len as isize
    }

    /// Whether the emergency path is armed.
    pub fn armed() -> bool {
        EMERGENCY.fd.load(Acquire) >= 0
    }
}

/// Duplicate `fd` for [`EmergencyOutput::arm`].
pub fn dup_for_emergency(fd: &impl AsRawFd) -> std::io::Result<OwnedFd> {
    // SAFETY: F_DUPFD_CLOEXEC on an open descriptor returns a new one we own.
    let n = unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_DUPFD_CLOEXEC, 0) };
    if n < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: `n` is a fresh descriptor nobody else owns.
    Ok(unsafe { std::os::fd::FromRawFd::from_raw_fd(n) })
}

/// Why the daemon was asked to stop.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopCause {
    Signal(String),
    Panic(String),
}

/// The termination-request side: blocked signals, the thread that takes them, and
/// what asked for the stop.
pub struct Signals {
    stop: Arc<tokio::sync::Notify>,
    requested: Arc<AtomicBool>,
}

static CAUSE: Mutex<Option<StopCause>> = Mutex::new(None);
static PANICKED: AtomicBool = AtomicBool::new(false);
/// A fault signal sent by another process, turned into a stop request (named in the
/// journal instead of the SIGTERM that carries it).
static FORWARDED: AtomicI32 = AtomicI32::new(0);
static INSTALLED: OnceLock<()> = OnceLock::new();

/// Every catchable signal whose default action terminates the process (without a
/// core or with one), taken by the signal thread. The synchronous faults
/// (SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGTRAP, SIGSYS) and SIGABRT are not: blocking
/// them would turn a real fault into an immediate kill without the emergency write.
pub fn termination_signals() -> Vec<i32> {
    let mut v = vec![
        libc::SIGHUP,
        libc::SIGINT,
        libc::SIGQUIT,
        libc::SIGTERM,
        libc::SIGUSR1,
        libc::SIGUSR2,
        libc::SIGALRM,
        libc::SIGVTALRM,
        libc::SIGPROF,
        libc::SIGIO,
        libc::SIGPWR,
        libc::SIGSTKFLT,
        libc::SIGXCPU,
    ];
    // The real-time signals (from SIGRTMIN: glibc keeps the ones below for itself).
    v.extend(libc::SIGRTMIN()..=libc::SIGRTMAX());
    v
}

fn sigset_of(signals: &[i32]) -> libc::sigset_t {
    // SAFETY: sigemptyset/sigaddset on a local set with valid signal numbers.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for &n in signals {
            libc::sigaddset(&mut set, n);
        }
        set
    }
}

fn signal_name(n: i32) -> String {
    if n >= libc::SIGRTMIN() && n <= libc::SIGRTMAX() {
        return format!("SIGRTMIN+{}", n - libc::SIGRTMIN());
    }
    Signal::try_from(n).map_or_else(|_| format!("signal {n}"), |s| s.as_str().to_string())
}

impl Signals {
    /// Block the termination signals in this thread (and so in every thread spawned
    /// after it), ignore SIGXFSZ, install the fault handlers and the panic hook, and
    /// start the signal thread. Call first in `main`, before any other thread exists.
    pub fn install() -> std::io::Result<Signals> {
        if INSTALLED.set(()).is_err() {
            return Err(std::io::Error::other(
                "signal handling is already installed",
            ));
        }
        let set = sigset_of(&termination_signals());
        // SAFETY: blocking a valid set in the calling thread.
        let r = unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
        if r != 0 {
            return Err(std::io::Error::from_raw_os_error(r));
        }
        // SAFETY: setting SIGXFSZ to SIG_IGN.
        unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
        install_fault_handlers();
        install_panic_hook();
        let stop = Arc::new(tokio::sync::Notify::new());
        let requested = Arc::new(AtomicBool::new(false));
        let (s, r) = (stop.clone(), requested.clone());
        std::thread::Builder::new()
            .name("msmd-signals".into())
            .spawn(move || loop {
                let mut n: libc::c_int = 0;
                // SAFETY: sigwait on a valid set of signals blocked in every thread.
                if unsafe { libc::sigwait(&set, &mut n) } != 0 {
                    continue;
                }
                let cause = if n == libc::SIGTERM && PANICKED.load(Acquire) {
                    CAUSE.lock().unwrap_or_else(|e| e.into_inner()).clone()
                } else {
                    None
                };
                let forwarded = FORWARDED.swap(0, AcqRel);
                let n = if n == libc::SIGTERM && forwarded != 0 {
                    forwarded
                } else {
                    n
                };
                let cause = cause.unwrap_or_else(|| StopCause::Signal(signal_name(n)));
                if r.swap(true, AcqRel) {
                    tracing::warn!(signal = signal_name(n), "already stopping");
                    continue;
                }
                match &cause {
                    StopCause::Signal(name) => {
                        tracing::info!(signal = name.as_str(), "{name}: stopping")
                    }
                    StopCause::Panic(what) => {
                        tracing::error!(panic = what.as_str(), "a thread panicked: stopping")
                    }
                }
                let mut c = CAUSE.lock().unwrap_or_else(|e| e.into_inner());
                if c.is_none() {
                    *c = Some(cause);
                }
                drop(c);
                s.notify_one();
            })?;
        Ok(Signals { stop, requested })
    }

    /// Resolves once a stop was asked for (also when it was asked before the call).
    pub async fn stopped(&self) {
        if self.requested.load(Acquire) {
            return;
        }
        self.stop.notified().await;
    }

    /// Whether a stop was asked for.
    pub fn requested(&self) -> bool {
        self.requested.load(Acquire)
    }

    /// What asked for the stop, if anything did.
    pub fn cause(&self) -> Option<StopCause> {
        CAUSE.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Whether any thread panicked.
    pub fn panicked(&self) -> bool {
        PANICKED.load(Acquire)
    }
}

/// Ask the signal thread for the orderly stop, from anywhere (async-signal-safe).
fn request_stop() {
    // SAFETY: kill(getpid(), SIGTERM) is async-signal-safe; SIGTERM is blocked in
    // every thread and taken by the signal thread.
    unsafe { libc::kill(libc::getpid(), libc::SIGTERM) };
}

fn install_panic_hook() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        EmergencyOutput::fire();
        default(info);
        let thread = std::thread::current();
        let what = format!(
            "thread `{}` panicked: {}",
            thread.name().unwrap_or("unnamed"),
            info.payload()
                .downcast_ref::<&str>()
                .copied()
                .or_else(|| info.payload().downcast_ref::<String>().map(String::as_str))
                .unwrap_or("(no message)")
        );
        let mut c = CAUSE.lock().unwrap_or_else(|e| e.into_inner());
        if c.is_none() {
            *c = Some(StopCause::Panic(what));
        }
        drop(c);
        PANICKED.store(true, Release);
        request_stop();
    }));
}

const FAULT_SIGNALS: [libc::c_int; 7] = [
    libc::SIGSEGV,
    libc::SIGBUS,
    libc::SIGFPE,
    libc::SIGILL,
    libc::SIGTRAP,
    libc::SIGSYS,
    libc::SIGABRT,
];

/// The actions in force before ours, restored by the handler before it returns.
static mut PREVIOUS: [std::mem::MaybeUninit<libc::sigaction>; 7] =
    [const { std::mem::MaybeUninit::zeroed() }; 7];

extern "C" fn on_fault(sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    EmergencyOutput::fire();
    // SAFETY: `info` is the kernel's siginfo for this delivery.
    let (code, pid) = unsafe { ((*info).si_code, (*info).si_pid()) };
    // SAFETY: getpid is async-signal-safe.
    let from_elsewhere =
        (code == libc::SI_USER || code == libc::SI_QUEUE) && pid != unsafe { libc::getpid() };
    if from_elsewhere {
        // `kill -SEGV` and friends from another process: a stop request.
        FORWARDED.store(sig, Release);
        request_stop();
        return;
    }
    if let Some(i) = FAULT_SIGNALS.iter().position(|&s| s == sig) {
        // SAFETY: PREVIOUS[i] was written before this handler was installed and is
        // only read afterwards; sigaction is async-signal-safe.
        unsafe {
            let prev = std::ptr::addr_of!(PREVIOUS[i]) as *const libc::sigaction;
            libc::sigaction(sig, prev, std::ptr::null_mut());
        }
    }
    // Returning re-runs the faulting instruction (or, for abort(), lets it go on)
    // under the previous action.
}

fn install_fault_handlers() {
    for (i, &sig) in FAULT_SIGNALS.iter().enumerate() {
        // SAFETY: a zeroed sigaction with our handler, SA_SIGINFO for siginfo and
        // SA_ONSTACK for the alternate stack Rust gives each thread (a stack overflow
        // has no stack left); the previous action is stored first.
        unsafe {
            let mut act: libc::sigaction = std::mem::zeroed();
            act.sa_sigaction = on_fault as *const () as libc::sighandler_t;
            act.sa_flags = libc::SA_SIGINFO | libc::SA_ONSTACK;
            libc::sigemptyset(&mut act.sa_mask);
            let prev = std::ptr::addr_of_mut!(PREVIOUS[i]) as *mut libc::sigaction;
            libc::sigaction(sig, &act, prev);
        }
    }
}
