//! scripts/soak in `--attach` mode against the in-process server:
//! the sampling, the table and each verdict check, passing and failing. The full
//! run (building and starting the real msmd) needs the daemon binary.
//!
//! The RSS the script reads is this test process's (the server's peer), so the
//! scenarios run one at a time.

mod common;

use common::ipc::Harness;
use serde_json::json;
use std::process::{Command, Output};
use std::sync::atomic::Ordering::SeqCst;
use std::sync::Mutex;
use std::time::Duration;

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn soak(h: &Harness, args: &[&str]) -> Output {
    Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/soak"))
        .arg("--attach")
        .arg(&h.path)
        .args(["--msmctl", env!("CARGO_BIN_EXE_msmctl")])
        .args(args)
        .env_remove("MSMD_SOCKET")
        .output()
        .expect("scripts/soak runs (python3)")
}

fn text(o: &Output) -> String {
    format!(
        "{}\n--- stderr\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn running_sine() -> Harness {
    let h = Harness::start();
    let mut c = h.conn();
    c.ok(json!({"cmd": "mode", "mode": "2dof"}));
    c.ok(json!({"cmd": "sine", "offset": 2e-4, "amplitude": 1.5e-4, "frequency": 1.0}));
    h
}

/// The loop's cycle-time p99 in the test harness (a debug build sharing the CPU with
/// the other tests) is no steady figure over 1 s windows; this scenario checks the
/// sampling and the other verdicts, so the p99 bound is loose here.
const LOOSE_P99: &[&str] = &["--p99-growth", "1000"];

#[test]
fn a_steady_daemon_passes_and_is_sent_nothing() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let h = running_sine();
    let popped = h.popped();
    let csv = h.dir.path().join("soak.csv");
    let o = soak(
        &h,
        &[
            &[
                "--duration",
                "3",
                "--interval",
                "1",
                "--warmup",
                "1",
                "--csv",
            ][..],
            &[csv.to_str().unwrap()],
            LOOSE_P99,
        ]
        .concat(),
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("verdict: PASS"), "{t}");
    for check in [
        "PASS  no drops",
        "PASS  memory flat",
        "PASS  cycle time not growing",
        "PASS  loop never stalled",
    ] {
        assert!(t.contains(check), "{check}: {t}");
    }
    // Attached: no shutdown of somebody else's daemon is judged.
    assert!(!t.contains("clean shutdown"), "{t}");
    // The table: the start and one row per interval.
    let stdout = String::from_utf8_lossy(&o.stdout);
    let head = stdout.lines().position(|l| l.contains("RSS MiB")).unwrap();
    let rows: Vec<&str> = stdout
        .lines()
        .skip(head + 1)
        .take_while(|l| !l.starts_with('('))
        .collect();
    assert_eq!(rows.len(), 4, "{t}");
    // Window rates near the loop's: the sampling reads real cycles.
    for r in &rows[1..] {
        let rate: f64 = r.split_whitespace().nth(3).unwrap().parse().unwrap();
        assert!(
            // A window is timed by a script on a loaded machine: its rate may read a
            // little high as well as low.
            rate > h.min_rate() && rate < 1.25 * h.config.loop_.rate_hz,
            "{r}"
        );
    }
    assert_eq!(h.popped(), popped, "--attach sent commands");
    assert_eq!(h.conn().status()["mode"], "2dof");
}

#[test]
fn lost_samples_fail_the_soak() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let h = running_sine();
    h.shared.samples_lost.store(3, SeqCst);
    let o = soak(
        &h,
        &[
            &["--duration", "2", "--interval", "1", "--warmup", "1"][..],
            LOOSE_P99,
        ]
        .concat(),
    );
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("FAIL  no drops: log.dropped 0, log.samples_lost 3"),
        "{t}"
    );
    assert!(t.contains("verdict: FAIL"), "{t}");
}

#[test]
fn growing_memory_fails_the_soak() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let h = running_sine();
    // This process grows by 8 MiB every 200 ms from 1 s on, until the soak ends: the
    // growth after its warm-up reference sample does not depend on when, on a loaded
    // machine, the script took that sample.
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let grow = {
        let done = done.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(1000));
            let mut held: Vec<Vec<u8>> = Vec::new();
            while !done.load(SeqCst) && held.len() < 64 {
                held.push(vec![1u8; 8 << 20]);
                std::thread::sleep(Duration::from_millis(200));
            }
            held.iter().map(|v| v.len()).sum::<usize>()
        })
    };
    let o = soak(
        &h,
        &[
            &["--duration", "3", "--interval", "1", "--warmup", "1"][..],
            LOOSE_P99,
        ]
        .concat(),
    );
    done.store(true, SeqCst);
    assert!(grow.join().unwrap() >= 8 << 20);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(t.contains("FAIL  memory flat"), "{t}");
    assert!(t.contains("PASS  no drops"), "{t}");
}

#[test]
fn a_stalled_loop_fails_the_soak() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let h = running_sine();
    let control = h.control.clone();
    // The loop hangs from 1.2 s to past the end of the 3 s run.
    let hang = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(1200));
        control.paused.store(true, SeqCst);
        std::thread::sleep(Duration::from_millis(2500));
        control.paused.store(false, SeqCst);
    });
    let o = soak(
        &h,
        &[
            &["--duration", "3", "--interval", "1", "--warmup", "1"][..],
            LOOSE_P99,
        ]
        .concat(),
    );
    hang.join().unwrap();
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains("FAIL  loop never stalled: no cycles in the windows ending at"),
        "{t}"
    );
}

#[test]
fn bad_arguments_are_named() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let h = Harness::start();
    for (args, needle) in [
        (
            &["--interval", "10", "--duration", "5"][..],
            "--interval 10 is longer than --duration 5",
        ),
        (
            &["--duration", "2", "--interval", "1", "--warmup", "5"],
            "no window after --warmup 5",
        ),
        (&["--duration", "-1"], "--duration -1"),
        (&["--rss-growth", "nan"], "--rss-growth"),
    ] {
        let o = soak(&h, args);
        let t = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {t}");
        assert!(t.contains(needle), "{args:?}: {t}");
    }
    let o = Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/soak"))
        .args([
            "--attach",
            "/nonexistent/msmd.sock",
            "--duration",
            "2",
            "--interval",
            "1",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("/nonexistent/msmd.sock"), "{}", text(&o));
}

/// Without --attach the script starts the daemon itself; one that dies at start is
/// reported with its own message.
#[test]
fn a_daemon_dying_at_start_is_reported_with_its_stderr() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("msmd");
    std::fs::write(
        &fake,
        "#!/bin/sh\n[ \"$1\" = --config ] && [ -f \"$2\" ] || exit 9\n\
         echo \"msmd: config $2: daq.backend: no such device\" >&2\nexit 3\n",
    )
    .unwrap();
    std::fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let o = Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/soak"))
        .args(["--no-build", "--duration", "2", "--interval", "1"])
        .arg("--msmd")
        .arg(&fake)
        .args(["--msmctl", env!("CARGO_BIN_EXE_msmctl")])
        .arg("--dir")
        .arg(dir.path())
        .output()
        .unwrap();
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("msmd exited with status 3 at start"), "{t}");
    assert!(t.contains("daq.backend: no such device"), "{t}");
    // Its temporary directory is gone (no --keep).
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("msmd-soak-"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// The whole script on the real daemon: build skipped, the test profile's msmd.
#[test]
fn the_real_msmd_soaks_and_shuts_down_cleanly() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let o = Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/soak"))
        .args([
            "--no-build",
            "--duration",
            "4",
            "--interval",
            "1",
            "--warmup",
            "1",
        ])
        .args(["--msmd", env!("CARGO_BIN_EXE_msmd")])
        .args(["--msmctl", env!("CARGO_BIN_EXE_msmctl")])
        .args(LOOSE_P99)
        .output()
        .unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("PASS  clean shutdown: SIGTERM -> exit 0"), "{t}");
    assert!(t.contains("PASS  no drops"), "{t}");
    assert!(t.contains("bytes/sample"), "{t}");
}

/// Not a test: the stand-in daemon of `the_launch_path_...`. The soak starts it
/// as its `msmd --config FILE` (through a two-line shell wrapper); it loads FILE
/// with msmd's own config parser, serves the in-process server on the socket
/// FILE names, and exits 0 on SIGTERM as msmd does. Without its environment
/// variable it does nothing.
#[test]
#[ignore = "a helper process of the launch-path test, not a test"]
fn helper_stand_in_msmd() {
    use nix::sys::signal::{sigaction, SaFlags, SigAction, SigHandler, SigSet, Signal};
    use std::sync::atomic::AtomicBool;
    static TERM: AtomicBool = AtomicBool::new(false);
    extern "C" fn on_term(_: libc::c_int) {
        TERM.store(true, SeqCst);
    }
    let Some(path) = std::env::var_os("SOAK_STAND_IN_CONFIG") else {
        return;
    };
    let cfg = msmd::config::Config::load(std::path::Path::new(&path))
        .unwrap_or_else(|e| panic!("msmd would refuse the soak's config: {e}"));
    let act = SigAction::new(
        SigHandler::Handler(on_term),
        SaFlags::empty(),
        SigSet::empty(),
    );
    // SAFETY: the handler only stores to an atomic.
    unsafe { sigaction(Signal::SIGTERM, &act) }.unwrap();
    let h = Harness::with(|c| *c = cfg, |_| {}, Default::default());
    // The harness binds the config's socket; `h.path` is its own default.
    let socket = h.config.socket.path.clone();
    eprintln!("stand-in msmd serving {}", socket.display());
    while !TERM.load(SeqCst) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let s = msmd::ipc::client::Client::connect(&socket)
        .unwrap()
        .request(&json!({"cmd": "status"}))
        .unwrap();
    eprintln!(
        "stand-in msmd at SIGTERM: mode {} reference {} recording {}",
        s["mode"], s["reference"], s["log"]["recording"]
    );
    drop(h);
    std::process::exit(0);
}

#[test]
fn the_launch_path_starts_drives_samples_and_stops_the_daemon() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("msmd");
    std::fs::write(
        &fake,
        format!(
            "#!/bin/sh\n[ \"$1\" = --config ] || exit 9\n\
             SOAK_STAND_IN_CONFIG=\"$2\" exec {} helper_stand_in_msmd --exact --ignored --nocapture\n",
            std::env::current_exe().unwrap().display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let o = Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/soak"))
        .args([
            "--no-build",
            "--duration",
            "3",
            "--interval",
            "1",
            "--warmup",
            "1",
        ])
        .arg("--msmd")
        .arg(&fake)
        .args(["--msmctl", env!("CARGO_BIN_EXE_msmctl")])
        .arg("--dir")
        .arg(dir.path())
        .args(LOOSE_P99)
        .arg("--keep")
        .env_remove("MSMD_SOCKET")
        .output()
        .unwrap();
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("2000 Hz, mock backend, 2dof, 1 Hz sine"), "{t}");
    assert!(t.contains("PASS  clean shutdown: SIGTERM -> exit 0"), "{t}");
    assert!(t.contains("verdict: PASS"), "{t}");
    assert!(t.contains("soak: kept "), "{t}");
    // What the daemon ran, as it said at SIGTERM (its stderr is kept with --keep).
    let kept = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .find(|e| e.file_name().to_string_lossy().starts_with("msmd-soak-"))
        .expect("the kept directory");
    let daemon = std::fs::read_to_string(kept.path().join("msmd.stderr")).unwrap();
    assert!(
        daemon.contains(
            "at SIGTERM: mode \"2dof\" reference \"sine offset=2e-4 amplitude=1.5e-4 frequency=1\" \
             recording true"
        ),
        "{daemon}"
    );
}

#[test]
fn a_decimated_stream_still_sees_every_sample_due() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let h = running_sine();
    let o = soak(
        &h,
        &[
            &[
                "--duration",
                "2",
                "--interval",
                "1",
                "--warmup",
                "1",
                "--stream-rate",
                "200",
            ][..],
            LOOSE_P99,
        ]
        .concat(),
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("from a 200 Hz subscribe stream"), "{t}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let head = stdout.lines().position(|l| l.contains("RSS MiB")).unwrap();
    for r in stdout
        .lines()
        .skip(head + 2)
        .take_while(|l| !l.starts_with('('))
    {
        let seen: f64 = r.split_whitespace().nth(13).unwrap().parse().unwrap();
        assert!((90.0..=105.0).contains(&seen), "{r}");
    }
}
