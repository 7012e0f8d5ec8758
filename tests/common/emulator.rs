//! `msmctl emulate serial --lockstep` as a process (docs/daq.md): the device emulator on
//! a real pseudo-terminal with the default rig, serving at SCHED_FIFO 70 (below the
//! daemon's 80) as a board answers at once; killed when dropped.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, Stdio};

pub struct Emulator(Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start the emulator linked at `link`, with `extra` arguments (`--fault …`,
/// `--config …`), once it has printed the pseudo-terminal it serves; panics with its
/// stderr if it does not.
pub fn emulator(link: &Path, extra: &[&str]) -> Emulator {
    let mut child = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args([
            "emulate",
            "serial",
            "--lockstep",
            "--priority",
            "70",
            "--link",
        ])
        .arg(link)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    if !line.trim().starts_with("/dev/pts/") {
        let mut err = String::new();
        let _ = child.stderr.take().unwrap().read_to_string(&mut err);
        panic!("emulator printed {line:?}, stderr: {err}");
    }
    Emulator(child)
}
