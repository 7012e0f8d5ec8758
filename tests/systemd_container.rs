//! The units under a real systemd (docs/service.md, "Tested under a real systemd"):
//! `scripts/container-test` packages the freshly built `msmd` and `msmctl` with cargo-deb,
//! boots a minimal Debian whose PID 1 is systemd in a `systemd-nspawn --boot` container,
//! installs the package there with apt-get and checks the device and socket groups, READY,
//! SCHED_FIFO and mlockall, the watchdog restart after SIGSTOP, ExecStopPost's 0 A on the
//! DAC file of a fake IIO device, `msmd@rig1` beside `msmd`, DevicePolicy, postinst and
//! postrm, and scripts/install.sh on that live system. Each check prints one `ok` line; the
//! script tears the container down whatever happens.
//!
//! It needs root, mmdebstrap, systemd-nspawn and cargo-deb (.ci/run installs them) and, for
//! the first run, the network (the rootfs is then cached under target/container/). When one
//! is missing the script exits 77: under CI=true that fails this test, elsewhere it is
//! skipped with a notice.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Far above the ~30 s of a cached run and the ~80 s of a first one on the 2-core VM.
const LIMIT: Duration = Duration::from_secs(480);

fn ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false")
}

#[test]
fn the_units_run_under_a_real_systemd() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bins = Path::new(env!("CARGO_BIN_EXE_msmd")).parent().unwrap();
    assert_eq!(
        Some(bins),
        Path::new(env!("CARGO_BIN_EXE_msmctl")).parent(),
        "msmd and msmctl built apart"
    );
    let mut child = Command::new("bash")
        .arg(repo.join("scripts/container-test"))
        .arg("--bin-dir")
        .arg(bins)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("running scripts/container-test");
    // Both pipes drained on threads, so a chatty failure cannot block the script.
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = r.read_to_string(&mut s);
            s
        })
    };
    let out = drain(Box::new(child.stdout.take().unwrap()));
    let err = drain(Box::new(child.stderr.take().unwrap()));
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if start.elapsed() > LIMIT {
            // SIGTERM: the script's trap tears the container down once its current command
            // (at most 90 s) returns; nspawn also has SIGTERM as its parent-death signal.
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(child.id() as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
            let grace = Instant::now();
            while grace.elapsed() < Duration::from_secs(120) {
                if child.try_wait().unwrap().is_some() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let (stdout, stderr) = (out.join().unwrap(), err.join().unwrap());
    eprintln!("{stdout}{stderr}");
    let Some(status) = status else {
        panic!("scripts/container-test took more than {LIMIT:?}; output above");
    };
    if status.code() == Some(77) {
        assert!(
            !ci(),
            "scripts/container-test cannot run here ({}); CI needs root, mmdebstrap, \
             systemd-container and cargo-deb (.ci/run installs them)",
            stderr.trim()
        );
        eprintln!("SKIPPED: {}", stderr.trim());
        return;
    }
    assert!(
        status.success(),
        "scripts/container-test failed ({status}); output above"
    );
    // The checks the docs promise, each one `ok` line.
    for check in [
        "booted systemd",
        "apt-get install",
        "groups: msmd-dev has no members",
        "postinst (reinstall) regenerated 70-msmd.rules",
        "systemctl start msmd: active (READY)",
        "\"fifo\":true",
        "\"mlocked\":true",
        "cannot write the DAC (Permission denied)",
        "her step is not_allowed",
        "journalctl -u msmd names why the rig stopped",
        "watchdog timeout, ExecStopPost wrote 0 A",
        "msmd@rig1 (mock",
        "DevicePolicy=closed",
        "systemctl stop msmd at 2 A",
        "postinst warns when msmd-dev has members",
        "apt purge: postrm removed 70-msmd.rules",
        "install.sh on the live system: created the groups and user",
        "passed     all checks",
    ] {
        assert!(
            stdout.contains(check),
            "no {check:?} in the output of scripts/container-test"
        );
    }
}
