//! Exclusive ownership of a DAQ device: one daemon per device (docs/service.md,
//! "One daemon per device").
//!
//! A claim is an advisory `flock(LOCK_EX | LOCK_NB)` on the device itself — the IIO
//! device directory, the serial port's descriptor — not on a lock file, so it holds
//! whatever socket, runtime directory or path spelling two daemons were given (a lock
//! is on the inode), needs no writable directory, and is released by the kernel when
//! the process dies however it dies. Every path that writes the output takes it
//! first: the daemon's start, `msmd --zero-output` and the refused-start cleanup, so
//! a second daemon (and its `ExecStopPost`) never touches the first one's output.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::Path;

use super::DaqError;

/// Whether another process holds the claim (as opposed to an error taking it).
pub fn is_held_elsewhere(e: &DaqError) -> bool {
    e.0.contains(HELD)
}

const HELD: &str = "is in use by another process";

/// Take the claim on an open descriptor of the device; `what` names it in errors.
pub fn claim_fd(fd: &impl AsRawFd, what: &Path) -> Result<(), DaqError> {
    // SAFETY: flock on a descriptor the caller keeps open.
    let r = unsafe { libc::flock(fd.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r == 0 {
        return Ok(());
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Err(DaqError(format!(
            "{} {HELD} (another msmd drives it); refusing to touch its output",
            what.display()
        )))
    } else {
        Err(DaqError(format!(
            "cannot lock {} for exclusive use: {e}",
            what.display()
        )))
    }
}

/// Open `dir` (a device directory) and take the claim on it; keep the returned file
/// open for as long as the device is driven.
pub fn claim_dir(dir: &Path) -> Result<File, DaqError> {
    let f = File::open(dir).map_err(|e| DaqError(format!("cannot open {}: {e}", dir.display())))?;
    claim_fd(&f, dir)?;
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_claim_on_the_same_directory_is_refused_until_the_first_ends() {
        let d = tempfile::tempdir().unwrap();
        let first = claim_dir(d.path()).unwrap();
        let e = claim_dir(d.path()).unwrap_err();
        assert!(is_held_elsewhere(&e), "{e}");
        assert!(e.0.contains(&d.path().display().to_string()), "{e}");
        drop(first);
        claim_dir(d.path()).unwrap();
    }
}
