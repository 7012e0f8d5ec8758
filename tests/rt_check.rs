//! scripts/rt-check.sh (docs/service.md, "Real-time tuning"): it reads the loop's priority,
//! period and CPU from the config, refuses bad arguments by name, measures with cyclictest
//! at that priority and period, and puts a running daemon's `msmctl status --json` figures
//! beside it. cyclictest (Debian's rt-tests) is installed by .ci/run; without it, or when not
//! root, the cyclictest case fails under CI=true and is skipped, loudly, elsewhere.

use std::path::Path;
use std::process::Command;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

fn rt_check(args: &[&str]) -> Run {
    let out = Command::new("bash")
        .arg(repo().join("scripts/rt-check.sh"))
        .arg("--no-install")
        .args(args)
        .output()
        .expect("running scripts/rt-check.sh");
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn write_config(dir: &Path, text: &str) -> String {
    let path = dir.join("msmd.toml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_string()
}

#[test]
fn reports_the_machine_and_takes_the_loop_from_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = write_config(
        dir.path(),
        "[control]\npriority = 7\n\n[loop]\nrate_hz = 1000.0  # Hz\npriority = 42\ncpu = 0\n",
    );
    let r = rt_check(&["--duration", "0", "--config", &cfg]);
    assert_eq!(r.code, Some(0), "{}\n{}", r.stdout, r.stderr);
    assert!(
        r.stdout.contains("(priority 42, period 1000 us, cpu 0)"),
        "{}",
        r.stdout
    );
    for section in [
        "preemption",
        "isolcpus",
        "governor",
        "SMT",
        "RT throttling",
        "irqbalance",
    ] {
        assert!(r.stdout.contains(section), "no {section} in:\n{}", r.stdout);
    }
    let rt_runtime = std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us").unwrap();
    assert!(
        r.stdout
            .contains(&format!("sched_rt_runtime_us={}", rt_runtime.trim())),
        "{}",
        r.stdout
    );
}

#[test]
fn bad_arguments_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 5] = [
        (&["--frob"], "unknown option '--frob'"),
        (
            &["--duration", "ten"],
            "--duration must be whole seconds, got 'ten'",
        ),
        (&["--priority", "120"], "priority must be 1..99, got '120'"),
        (&["--cpu", "4096"], "CPU 4096 does not exist"),
        (
            &["--config", "/nonexistent/msmd.toml"],
            "config '/nonexistent/msmd.toml' does not exist",
        ),
    ];
    for (args, message) in cases {
        let r = rt_check(args);
        assert_eq!(r.code, Some(2), "{args:?}: {}", r.stderr);
        assert!(r.stderr.contains(message), "{args:?}: {}", r.stderr);
    }
    let cfg = write_config(dir.path(), "[loop]\nrate_hz = 0.0\n");
    let r = rt_check(&["--config", &cfg]);
    assert_eq!(r.code, Some(2));
    assert!(r.stderr.contains("rate_hz"), "{}", r.stderr);
}

#[test]
fn puts_the_daemons_figures_beside_cyclictest() {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("msmd.sock");
    let fake = dir.path().join("msmctl");
    std::fs::write(
        &fake,
        format!(
            "#!/bin/sh\n\
             [ \"$*\" = \"status --json\" ] || {{ echo \"unexpected args: $*\" >&2; exit 3; }}\n\
             [ \"$MSMD_SOCKET\" = \"{}\" ] || {{ echo \"wrong MSMD_SOCKET $MSMD_SOCKET\" >&2; exit 4; }}\n\
             echo '{{\"ok\":true,\"mode\":\"pi\",\"loop\":{{\"rate_hz\":2000.0,\"cycles\":123456,\
             \"overruns\":2,\"wake_latency_us\":{{\"p50\":7.5,\"p99\":31.25,\"p999\":88.0,\"max\":140.5}},\
             \"cycle_time_us\":{{\"p50\":3.0,\"p99\":9.0,\"p999\":12.0,\"max\":20.0}}}},\
             \"realtime\":{{\"fifo\":true,\"priority\":80,\"mlocked\":true,\"cpu\":1}}}}'\n",
            socket.display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();

    let r = rt_check(&[
        "--duration",
        "0",
        "--socket",
        socket.to_str().unwrap(),
        "--msmctl",
        fake.to_str().unwrap(),
    ]);
    assert_eq!(r.code, Some(0), "{}\n{}", r.stdout, r.stderr);
    let row = r
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("msmd ("))
        .unwrap_or_else(|| panic!("no daemon row in:\n{}", r.stdout));
    let numbers: Vec<&str> = row.split_whitespace().rev().take(4).collect();
    assert_eq!(numbers, ["140.5", "88", "31.25", "7.5"], "{row}");
    assert!(
        r.stdout.contains("123456 cycles, 2 overruns"),
        "{}",
        r.stdout
    );

    std::fs::write(&fake, "#!/bin/sh\necho 'daemon not running' >&2\nexit 1\n").unwrap();
    let r = rt_check(&[
        "--duration",
        "0",
        "--socket",
        socket.to_str().unwrap(),
        "--msmctl",
        fake.to_str().unwrap(),
    ]);
    assert_eq!(r.code, Some(1), "{}", r.stdout);
    assert!(r.stdout.contains("daemon not running"), "{}", r.stdout);
}

#[test]
fn cyclictest_runs_at_the_configured_priority_and_period() {
    let have = Command::new("sh")
        .args(["-c", "command -v cyclictest"])
        .output()
        .is_ok_and(|o| o.status.success());
    // SCHED_FIFO needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO; CI runs as root.
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    if !have || !root {
        let why = if have {
            "not root"
        } else {
            "cyclictest not found"
        };
        let ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false");
        assert!(
            !ci,
            "{why}: CI runs as root with Debian's rt-tests (.ci/run installs it)"
        );
        eprintln!("SKIPPED: {why} (apt-get install rt-tests; run as root)");
        return;
    }
    let r = rt_check(&["--duration", "2", "--priority", "10", "--interval", "1000"]);
    assert_eq!(r.code, Some(0), "{}\n{}", r.stdout, r.stderr);
    assert!(
        r.stdout
            .contains("--priority=10 --interval=1000 --threads=1 --duration=2s"),
        "{}",
        r.stdout
    );
    let row = r
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("cyclictest P10 1000us 2s"))
        .unwrap_or_else(|| panic!("no cyclictest row in:\n{}", r.stdout));
    let figures: Vec<f64> = row
        .split_whitespace()
        .rev()
        .take(4)
        .map(|w| w.parse().unwrap_or(f64::INFINITY))
        .collect();
    let (max, p999, p99, p50) = (figures[0], figures[1], figures[2], figures[3]);
    assert!(p50 <= p99 && p99 <= p999 && p999 <= max, "{row}");
    let cycles: f64 = r
        .stdout
        .lines()
        .find_map(|l| {
            l.trim()
                .strip_prefix('(')?
                .split(" cycles")
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no cycle count in:\n{}", r.stdout));
    assert!(
        (1500.0..=2100.0).contains(&cycles),
        "{cycles} cycles of 1 ms in 2 s:\n{}",
        r.stdout
    );
}

/// A PATH without cyclictest: links to every program of the usual directories but that one,
/// and an `apt-get` that only records its arguments in `apt-get.log` and fails.
fn path_without_cyclictest(dir: &Path) -> std::path::PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let bin = dir.join("bin");
    std::fs::create_dir(&bin).unwrap();
    for d in ["/usr/local/bin", "/usr/bin", "/bin", "/usr/sbin", "/sbin"] {
        let Ok(entries) = std::fs::read_dir(d) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name();
            let link = bin.join(&name);
            if name == "cyclictest" || name == "apt-get" || link.exists() {
                continue;
            }
            std::os::unix::fs::symlink(e.path(), link).unwrap();
        }
    }
    let apt = bin.join("apt-get");
    std::fs::write(
        &apt,
        format!(
            "#!/bin/sh\necho \"$*\" >>'{}'\nexit 1\n",
            dir.join("apt-get.log").display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&apt, std::fs::Permissions::from_mode(0o755)).unwrap();
    bin
}

#[test]
fn a_missing_cyclictest_is_reported_and_installed_only_with_install() {
    let dir = tempfile::tempdir().unwrap();
    let bin = path_without_cyclictest(dir.path());
    let log = dir.path().join("apt-get.log");
    let run = |extra: &[&str]| {
        let out = Command::new(bin.join("bash"))
            .arg(repo().join("scripts/rt-check.sh"))
            .args(["--duration", "1"])
            .args(extra)
            .env("PATH", &bin)
            .output()
            .expect("running scripts/rt-check.sh");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
        )
    };

    let (code, stdout) = run(&[]);
    assert_eq!(code, Some(1), "{stdout}");
    assert!(
        stdout.contains("cyclictest: not installed; skipped. Install it: apt-get install rt-tests"),
        "{stdout}"
    );
    assert!(stdout.contains("--install"), "{stdout}");
    assert!(
        !log.exists(),
        "rt-check.sh ran apt-get without --install: {}",
        std::fs::read_to_string(&log).unwrap_or_default()
    );

    let (code, stdout) = run(&["--install"]);
    assert_eq!(code, Some(1), "{stdout}");
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    if root {
        let calls = std::fs::read_to_string(&log).unwrap_or_default();
        assert!(
            calls
                .lines()
                .any(|l| l.contains("install") && l.contains("rt-tests")),
            "--install as root did not run apt-get install rt-tests: {calls:?}\n{stdout}"
        );
    } else {
        assert!(stdout.contains("--install: not root"), "{stdout}");
        assert!(!log.exists());
    }
}
