//! Real-time setup of the process and the control thread: mlockall, a prefaulted
//! stack, SCHED_FIFO, CPU pinning, `/dev/cpu_dma_latency` held at 0.

use super::shared::RealtimeInfo;
use std::fs::File;
use std::io::Write;
use std::sync::Arc;

/// Stack the control thread prefaults before its first cycle, bytes.
pub const PREFAULT_STACK_BYTES: usize = 256 * 1024;

/// What did not work; with `require_realtime` any of these refuses the start.
#[derive(Debug, Default, Clone)]
pub struct SetupReport {
    pub info: RealtimeInfo,
    pub problems: Vec<SetupError>,
}

/// One part of the real-time setup that failed (docs/service.md, real-time tuning).
#[derive(Debug, Clone, thiserror::Error)]
pub enum SetupError {
    #[error("mlockall failed ({0}): needs CAP_IPC_LOCK or LimitMEMLOCK=infinity")]
    MemoryLock(nix::errno::Errno),
    /// The process-side [`lock_memory`] failed before the thread started.
    #[error("memory is not locked (mlockall failed)")]
    MemoryNotLocked,
    #[error("/dev/cpu_dma_latency: {0}")]
    DmaLatency(Arc<std::io::Error>),
    #[error("cpu {cpu}: {errno}")]
    NoSuchCpu {
        cpu: usize,
        errno: nix::errno::Errno,
    },
    #[error("pinning to cpu {cpu} failed: {errno}")]
    Pin {
        cpu: usize,
        errno: nix::errno::Errno,
    },
    #[error("priority {priority}: {reason}")]
    BadPriority { priority: i32, reason: String },
    #[error("SCHED_FIFO {priority} failed ({reason}): needs CAP_SYS_NICE or LimitRTPRIO")]
    Fifo { priority: i32, reason: String },
}

/// Allocations from this size up get their own mapping, returned to the kernel when
/// freed, bytes. Below glibc's initial 128 KiB so that the mcap writer's mid-size
/// blocks — its chunk index, a Vec that doubles past 48 KiB, and the per-chunk
/// message indexes — never leave holes in the heap, which `mlockall` keeps resident.
pub const MMAP_THRESHOLD_BYTES: i32 = 32 * 1024;

/// Keep the process's resident memory flat over days: fix glibc's mmap threshold at
/// [`MMAP_THRESHOLD_BYTES`] (and the trim threshold at twice that). Left dynamic,
/// glibc raises the threshold the first time a large block is freed — the recorder's
/// zstd context (several MiB) at the first log rotation — and from then on serves
/// such blocks from the heap: a permanent step of one context in RSS. Fixed, each
/// file's context and the larger blocks of its index are mapped while the file is
/// open and unmapped at rotation, so RSS stays flat across rotations. Call before
/// any thread starts. Returns false if the C library refused (or is not glibc).
pub fn fix_malloc_thresholds() -> bool {
    #[cfg(target_env = "gnu")]
    {
        // SAFETY: mallopt only sets allocator parameters; called before other threads.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, 2 * MMAP_THRESHOLD_BYTES) == 1
        }
    }
    #[cfg(not(target_env = "gnu"))]
    {
        false
    }
}

/// Lock all present and future pages of the process (before spawning the loop).
pub fn lock_memory() -> Result<(), SetupError> {
    use nix::sys::mman::{mlockall, MlockAllFlags};
    mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE).map_err(SetupError::MemoryLock)
}

/// Keep the CPUs out of deep idle states while the returned file is open.
pub fn hold_dma_latency() -> Result<File, SetupError> {
    let dma = |e| SetupError::DmaLatency(Arc::new(e));
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .map_err(dma)?;
    f.write_all(&0i32.to_ne_bytes()).map_err(dma)?;
    Ok(f)
}

/// Touch the stack so no page fault happens in the loop.
#[inline(never)]
pub fn prefault_stack() {
    let mut buf = [0u8; PREFAULT_STACK_BYTES];
    for i in (0..buf.len()).step_by(4096) {
        buf[i] = 1;
    }
    std::hint::black_box(&mut buf);
}

/// Pin the calling thread to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> Result<(), SetupError> {
    use nix::sched::{sched_setaffinity, CpuSet};
    use nix::unistd::Pid;
    let mut set = CpuSet::new();
    set.set(cpu)
        .map_err(|errno| SetupError::NoSuchCpu { cpu, errno })?;
    sched_setaffinity(Pid::from_raw(0), &set).map_err(|errno| SetupError::Pin { cpu, errno })
}

/// SCHED_FIFO at `priority` for the calling thread.
pub fn set_fifo(priority: i32) -> Result<(), SetupError> {
    use thread_priority::unix::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadSchedulePolicy,
    };
    use thread_priority::{ThreadPriority, ThreadPriorityValue};
    let value = ThreadPriorityValue::try_from(priority as u8)
        .map_err(|reason| SetupError::BadPriority { priority, reason })?;
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| SetupError::Fifo {
        priority,
        reason: format!("{e:?}"),
    })
}

/// The thread-side setup: pinning, SCHED_FIFO, stack. `mlocked` comes from the
/// process-side [`lock_memory`].
pub fn setup_thread(priority: i32, cpu: Option<usize>, mlocked: bool, dma: bool) -> SetupReport {
    let mut r = SetupReport::default();
    r.info.mlocked = mlocked;
    r.info.dma_latency_held = dma;
    if let Some(c) = cpu {
        match pin_to_cpu(c) {
            Ok(()) => r.info.cpu = Some(c),
            Err(e) => r.problems.push(e),
        }
    }
    match set_fifo(priority) {
        Ok(()) => {
            r.info.fifo = true;
            r.info.priority = priority;
        }
        Err(e) => r.problems.push(e),
    }
    prefault_stack();
    r
}
