//! Without real-time rights (CAP_SYS_NICE and CAP_IPC_LOCK dropped from the
//! bounding set, as for an unprivileged user) `msmd` warns and runs at normal
//! priority; with `loop.require_realtime = true` it refuses to start, saying why.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `setpriv` (util-linux) dropping the real-time capabilities, or `None` when it
/// cannot (not root, or no setpriv) outside CI.
fn unprivileged() -> Option<Command> {
    let ok = Command::new("setpriv")
        .args(["--bounding-set=-sys_nice,-ipc_lock", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: setpriv cannot drop capabilities"
        );
        eprintln!("skipped: setpriv cannot drop capabilities here (needs root)");
        return None;
    }
    let mut c = Command::new("setpriv");
    c.args([
        "--bounding-set=-sys_nice,-ipc_lock",
        "--inh-caps=-sys_nice,-ipc_lock",
    ]);
    // No RLIMIT_RTPRIO either: SCHED_FIFO is then refused to this process.
    c.args(["prlimit", "--rtprio=0", "--memlock=65536", "--"]);
    c.arg(env!("CARGO_BIN_EXE_msmd"));
    Some(c)
}

fn config(dir: &std::path::Path, extra: &str) -> std::path::PathBuf {
    let p = dir.join("msmd.toml");
    std::fs::write(
        &p,
        format!(
            "[socket]\npath = \"{}\"\n[log]\ndir = \"{}\"\n{extra}",
            dir.join("msmd.sock").display(),
            dir.join("logs").display()
        ),
    )
    .unwrap();
    p
}

#[test]
fn require_realtime_refuses_without_the_rights() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), "[loop]\nrequire_realtime = true\n");
    let Some(mut c) = unprivileged() else { return };
    let out = c
        .arg("--config")
        .arg(&cfg)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("require_realtime") && err.contains("SCHED_FIFO"),
        "{err}"
    );
    assert!(
        !dir.path().join("msmd.sock").exists(),
        "a refused start left its socket"
    );
}

#[test]
fn without_the_rights_it_warns_and_runs_at_normal_priority() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), "");
    let Some(mut c) = unprivileged() else { return };
    let child = c
        .arg("--config")
        .arg(&cfg)
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let sock = dir.path().join("msmd.sock");
    let t = Instant::now();
    let status = loop {
        assert!(t.elapsed() < Duration::from_secs(20), "no socket");
        if let Ok(s) = std::os::unix::net::UnixStream::connect(&sock) {
            use std::io::{BufRead, BufReader, Write};
            let mut w = s.try_clone().unwrap();
            w.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
            let mut line = String::new();
            BufReader::new(s).read_line(&mut line).unwrap();
            break serde_json::from_str::<serde_json::Value>(&line).unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status["realtime"]["fifo"], false, "{status}");
    assert!(status["loop"]["cycles"].as_u64().unwrap() > 0);
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("SCHED_FIFO") && err.contains("running without it"),
        "{err}"
    );
}
