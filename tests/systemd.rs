//! The systemd units of docs/service.md: `systemd-analyze verify` passes on both,
//! the offline security exposure of each is 4.0 or lower ("OK"), every remaining exposure
//! item is explained in docs/service.md, the system call filter keeps what the real-time
//! setup needs, and the template differs from msmd.service only where it must.
//!
//! `systemd-analyze` comes with Debian's `systemd` package (.ci/run installs it). Without it
//! these tests fail under CI=true and are skipped, loudly, elsewhere. The unit's `User=msmd`
//! need not exist for either check (systemd 252 resolves users only when it starts a unit).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

const MAX_EXPOSURE: f64 = 4.0;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The path of `systemd-analyze`, or `None` (skip) when it is missing outside CI.
fn systemd_analyze() -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    let found = std::env::split_paths(&path)
        .chain([PathBuf::from("/usr/bin"), PathBuf::from("/bin")])
        .map(|d| d.join("systemd-analyze"))
        .find(|p| p.is_file());
    if found.is_none() {
        let ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false");
        assert!(
            !ci,
            "systemd-analyze not found; install Debian's `systemd` package (.ci/run does)"
        );
        eprintln!("SKIPPED: systemd-analyze not found (apt-get install systemd)");
    }
    found
}

/// A copy of `systemd/<name>` in `dir` whose ExecStart runs the freshly built `msmd`, since
/// `verify` checks that the binary exists.
fn unit_copy(dir: &Path, name: &str) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("systemd").join(name))
        .unwrap_or_else(|e| panic!("reading systemd/{name}: {e}"));
    let bin = env!("CARGO_BIN_EXE_msmd");
    let prefix = "ExecStart=/usr/bin/msmd ";
    assert!(
        text.lines().any(|l| l.starts_with(prefix)),
        "systemd/{name} has no line starting with {prefix:?} (install.sh and the .deb rely on it)"
    );
    let rewritten = text.replace(prefix, &format!("ExecStart={bin} ")).replace(
        "ExecStopPost=/usr/bin/msmd ",
        &format!("ExecStopPost={bin} "),
    );
    let path = dir.join(name);
    std::fs::write(&path, rewritten).unwrap();
    path
}

fn run(tool: &Path, args: &[&str], cwd: &Path) -> (bool, String, String) {
    let out = Command::new(tool)
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e}", tool.display()));
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `verify` exits 0 even for unknown keys (it only warns), so any output is a failure too.
fn assert_verifies(tool: &Path, dir: &Path, unit: &str) {
    let (ok, stdout, stderr) = run(tool, &["verify", &format!("./{unit}")], dir);
    assert!(
        ok && stdout.trim().is_empty() && stderr.trim().is_empty(),
        "systemd-analyze verify {unit} failed (ok={ok}):\n{stdout}\n{stderr}"
    );
}

#[test]
fn verify_passes_on_msmd_service() {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    unit_copy(dir.path(), "msmd.service");
    assert_verifies(&tool, dir.path(), "msmd.service");
}

#[test]
fn verify_passes_on_the_template_and_an_instance() {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    unit_copy(dir.path(), "msmd@.service");
    std::os::unix::fs::symlink("msmd@.service", dir.path().join("msmd@rig1.service")).unwrap();
    assert_verifies(&tool, dir.path(), "msmd@.service");
    assert_verifies(&tool, dir.path(), "msmd@rig1.service");
}

#[test]
fn verify_catches_a_misspelt_key() {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = unit_copy(dir.path(), "msmd.service");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("WatchdogSec=", "WatchdogSecs=")).unwrap();
    let (ok, stdout, stderr) = run(&tool, &["verify", "./msmd.service"], dir.path());
    assert!(
        !ok || !stdout.trim().is_empty() || !stderr.trim().is_empty(),
        "verify accepted a misspelt key silently; the checks above would prove nothing"
    );
}

/// One row of `systemd-analyze security --json=short`.
struct Item {
    name: String,
    description: String,
    exposure: f64,
}

/// The overall exposure (0.0 to 10.0), its label, and the items that add to it.
fn security(tool: &Path, dir: &Path, unit: &str) -> (f64, String, Vec<Item>) {
    let arg = format!("./{unit}");
    let (ok, stdout, stderr) = run(tool, &["security", "--offline=yes", &arg], dir);
    assert!(
        ok,
        "systemd-analyze security {unit} failed:\n{stdout}\n{stderr}"
    );
    let line = stdout
        .lines()
        .find(|l| l.contains("Overall exposure level for"))
        .unwrap_or_else(|| panic!("no overall exposure line in:\n{stdout}"));
    let rest = line.rsplit_once(": ").expect("score after ': '").1;
    let mut words = rest.split_whitespace();
    let score: f64 = words
        .next()
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("no number in {line:?}"));
    let label = words.next().unwrap_or_default().to_string();

    let (ok, json, stderr) = run(
        tool,
        &["security", "--offline=yes", "--json=short", &arg],
        dir,
    );
    assert!(
        ok,
        "systemd-analyze security --json {unit} failed:\n{stderr}"
    );
    let rows: Vec<serde_json::Value> = serde_json::from_str(&json).expect("security JSON");
    let items = rows
        .iter()
        .filter_map(|r| {
            let exposure = match &r["exposure"] {
                serde_json::Value::String(s) => s.parse().ok()?,
                serde_json::Value::Number(n) => n.as_f64()?,
                _ => return None,
            };
            (exposure > 0.0).then(|| Item {
                name: r["name"].as_str().unwrap_or_default().to_string(),
                description: r["description"].as_str().unwrap_or_default().to_string(),
                exposure,
            })
        })
        .collect();
    (score, label, items)
}

fn assert_exposure_ok(unit_file: &str, instance: &str) {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    unit_copy(dir.path(), unit_file);
    if instance != unit_file {
        std::os::unix::fs::symlink(unit_file, dir.path().join(instance)).unwrap();
    }
    let (score, label, items) = security(&tool, dir.path(), instance);
    eprintln!("{instance}: exposure {score} {label}");
    for i in &items {
        eprintln!("  {:<48} {:>4}  {}", i.name, i.exposure, i.description);
    }
    assert!(
        score <= MAX_EXPOSURE && label == "OK",
        "{instance}: exposure {score} {label}, want <= {MAX_EXPOSURE} OK"
    );
    assert!(!items.is_empty(), "no exposure items parsed from the JSON");

    // Markdown tables escape `|` as `\|`.
    let doc = std::fs::read_to_string(repo().join("docs/service.md"))
        .unwrap()
        .replace("\\|", "|");
    let undocumented: Vec<&str> = items
        .iter()
        .map(|i| i.name.as_str())
        .filter(|n| !doc.contains(&format!("`{n}`")))
        .collect();
    assert!(
        undocumented.is_empty(),
        "docs/service.md does not explain these remaining exposure items: {undocumented:?}"
    );
}

#[test]
fn msmd_service_exposure_is_ok_and_documented() {
    assert_exposure_ok("msmd.service", "msmd.service");
}

#[test]
fn template_instance_exposure_is_ok_and_documented() {
    assert_exposure_ok("msmd@.service", "msmd@rig1.service");
}

/// `Key=value` assignments of one section, in order, comments dropped.
fn section(text: &str, name: &str) -> Vec<(String, String)> {
    let header = format!("[{name}]");
    let mut inside = false;
    let mut out = Vec::new();
    for line in text.lines().map(str::trim) {
        if line.starts_with('[') {
            inside = line == header;
        } else if inside && !line.is_empty() && !line.starts_with('#') {
            let (k, v) = line
                .split_once('=')
                .unwrap_or_else(|| panic!("not Key=value: {line:?}"));
            out.push((k.to_string(), v.to_string()));
        }
    }
    out
}

fn read_unit(name: &str) -> String {
    std::fs::read_to_string(repo().join("systemd").join(name)).unwrap()
}

fn values<'a>(sec: &'a [(String, String)], key: &str) -> Vec<&'a str> {
    sec.iter()
        .filter(|(k, _)| k == key)
        .map(|(_, v)| v.as_str())
        .collect()
}

#[test]
fn service_has_the_contracted_settings() {
    for name in ["msmd.service", "msmd@.service"] {
        let text = read_unit(name);
        let s = section(&text, "Service");
        let one = |key: &str| -> &str {
            let v = values(&s, key);
            assert_eq!(v.len(), 1, "{name}: want exactly one {key}=, got {v:?}");
            v[0]
        };
        assert_eq!(one("Type"), "notify", "{name}");
        assert_eq!(one("NotifyAccess"), "main", "{name}");
        assert_eq!(one("Restart"), "on-failure", "{name}");
        assert_eq!(one("User"), "msmd", "{name}");
        assert_eq!(one("Group"), "msmd", "{name}");
        // The device group (the udev rules' GROUP) is not the socket's group, and no group
        // that lab users are commonly in (dialout) opens the DAQ to them.
        assert_eq!(one("SupplementaryGroups"), "msmd-dev", "{name}");
        assert_eq!(one("LimitRTPRIO"), "99", "{name}");
        assert_eq!(one("LimitMEMLOCK"), "infinity", "{name}");
        assert_eq!(one("NoNewPrivileges"), "yes", "{name}");
        assert_eq!(one("ProtectSystem"), "strict", "{name}");
        assert_eq!(one("RestrictAddressFamilies"), "AF_UNIX", "{name}");
        assert_eq!(one("RuntimeDirectory"), "msmd", "{name}");
        let watchdog = one("WatchdogSec");
        let secs: f64 = watchdog
            .trim_end_matches('s')
            .parse()
            .unwrap_or_else(|_| panic!("{name}: WatchdogSec={watchdog} is not N or Ns"));
        assert!(
            (0.5..=10.0).contains(&secs),
            "{name}: WatchdogSec={watchdog}"
        );
        let caps: BTreeSet<&str> = one("AmbientCapabilities").split_whitespace().collect();
        assert_eq!(
            caps,
            BTreeSet::from(["CAP_IPC_LOCK", "CAP_SYS_NICE"]),
            "{name}: ambient capabilities"
        );
        let bounding: BTreeSet<&str> = one("CapabilityBoundingSet").split_whitespace().collect();
        assert_eq!(
            bounding, caps,
            "{name}: the bounding set must be exactly the ambient set"
        );
        assert!(
            values(&s, "RestrictRealtime").iter().all(|v| *v == "no"),
            "{name}: RestrictRealtime=yes forbids SCHED_FIFO"
        );
        assert!(
            values(&s, "PrivateUsers").iter().all(|v| *v == "no"),
            "{name}: PrivateUsers=yes makes the capabilities useless outside the namespace"
        );
        let devices = values(&s, "DeviceAllow").join(" ");
        for dev in [
            "/dev/cpu_dma_latency",
            "char-ttyS",
            "char-ttyACM",
            "char-ttyUSB",
            "char-ttyAMA",
        ] {
            assert!(devices.contains(dev), "{name}: DeviceAllow lacks {dev}");
        }
    }
    let template = section(&read_unit("msmd@.service"), "Service");
    assert_eq!(
        values(&template, "ExecStart"),
        ["/usr/bin/msmd --config /etc/msmd/%i.toml"]
    );
    assert_eq!(values(&template, "StateDirectory"), ["msmd/%i"]);
}

#[test]
fn template_differs_from_msmd_service_only_where_it_must() {
    let plain = read_unit("msmd.service");
    let template = read_unit("msmd@.service");
    let allowed = ["Description", "ExecStart", "ExecStopPost", "StateDirectory"];
    for sec in ["Unit", "Service", "Install"] {
        let a: BTreeMap<String, Vec<String>> =
            section(&plain, sec)
                .into_iter()
                .fold(BTreeMap::new(), |mut m, (k, v)| {
                    m.entry(k).or_default().push(v);
                    m
                });
        let b: BTreeMap<String, Vec<String>> =
            section(&template, sec)
                .into_iter()
                .fold(BTreeMap::new(), |mut m, (k, v)| {
                    m.entry(k).or_default().push(v);
                    m
                });
        let keys: BTreeSet<&String> = a.keys().chain(b.keys()).collect();
        for k in keys {
            if !allowed.contains(&k.as_str()) {
                assert_eq!(a.get(k), b.get(k), "[{sec}] {k} differs between the units");
            }
        }
    }
}

/// The syscalls of a `systemd-analyze syscall-filter` group, nested groups expanded.
fn expand_group(tool: &Path, group: &str, out: &mut BTreeSet<String>) {
    let (ok, stdout, stderr) = run(tool, &["syscall-filter", group], Path::new("/"));
    assert!(ok, "syscall-filter {group}: {stderr}");
    for line in stdout.lines().skip(1).map(str::trim) {
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if line.starts_with('@') {
            expand_group(tool, line, out);
        } else {
            out.insert(line.to_string());
        }
    }
}

/// The allowed set of `SystemCallFilter=` lines, by systemd.exec(5): the first line decides
/// between allow and deny list; later lines add (no `~`) or remove (`~`).
#[test]
fn syscall_filter_keeps_what_the_realtime_setup_needs() {
    let Some(tool) = systemd_analyze() else {
        return;
    };
    let text = read_unit("msmd.service");
    let s = section(&text, "Service");
    let lines = values(&s, "SystemCallFilter");
    assert!(
        lines.first().is_some_and(|l| !l.starts_with('~')),
        "the filter should start with an allow list, got {lines:?}"
    );
    let mut allowed = BTreeSet::new();
    for line in lines {
        let (deny, list) = match line.strip_prefix('~') {
            Some(rest) => (true, rest),
            None => (false, line),
        };
        for entry in list.split_whitespace() {
            let mut set = BTreeSet::new();
            if entry.starts_with('@') {
                expand_group(&tool, entry, &mut set);
            } else {
                set.insert(entry.to_string());
            }
            if deny {
                allowed.retain(|c| !set.contains(c));
            } else {
                allowed.extend(set);
            }
        }
    }
    let needed = [
        "sched_setscheduler",
        "sched_setaffinity",
        "sched_getaffinity",
        "mlockall",
        "clock_nanosleep",
        "clock_gettime",
        "fchown",
        "chmod",
        "socket",
        "bind",
        "listen",
        "accept4",
        "getsockopt",
        "epoll_wait",
        "pread64",
        "pwrite64",
        "ioctl",
        "openat",
        "prlimit64",
        "futex",
        "clone3",
        "mmap",
        "madvise",
        "rseq",
        "set_robust_list",
        "getrandom",
        "prctl",
        "eventfd2",
        "timerfd_create",
        "fchmod",
        "unlinkat",
        "renameat2",
        "fsync",
        "fdatasync",
        "statx",
    ];
    let missing: Vec<&str> = needed
        .iter()
        .copied()
        .filter(|c| !allowed.contains(*c))
        .collect();
    assert!(missing.is_empty(), "SystemCallFilter refuses {missing:?}");
    let forbidden = [
        "reboot",
        "init_module",
        "mount",
        "ptrace",
        "swapon",
        "settimeofday",
    ];
    let open: Vec<&str> = forbidden
        .iter()
        .copied()
        .filter(|c| allowed.contains(*c))
        .collect();
    assert!(open.is_empty(), "SystemCallFilter allows {open:?}");
}
