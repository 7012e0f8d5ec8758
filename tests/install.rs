//! scripts/install.sh into a temporary DESTDIR (docs/service.md, "Install with
//! scripts/install.sh"): it lays out exactly the documented files with the documented
//! modes, strips the binaries, a second run changes nothing (contents, modes and mtimes), a
//! user's config is never overwritten, and --uninstall removes everything but that config.
//! The udev rules it generates (scripts/msmd-udev-rules) give the device group msmd-dev the
//! configured device only, and that group is not the socket's group msmd.
//! The binaries come from the test build (`--bin-dir`), not from a release build.

use std::collections::{BTreeMap, BTreeSet};
use std::hash::{DefaultHasher, Hasher};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn bin_dir() -> PathBuf {
    let msmd = Path::new(env!("CARGO_BIN_EXE_msmd"));
    let msmctl = Path::new(env!("CARGO_BIN_EXE_msmctl"));
    assert_eq!(
        msmd.parent(),
        msmctl.parent(),
        "msmd and msmctl built apart"
    );
    msmd.parent().unwrap().to_path_buf()
}

/// The documented layout for PREFIX=/usr/local and the default unit dir: path, mode.
const LAYOUT: [(&str, u32); 10] = [
    ("etc/msmd/msmd.toml", 0o644),
    ("etc/systemd/system/msmd.service", 0o644),
    ("etc/systemd/system/msmd@.service", 0o644),
    ("etc/udev/rules.d/70-msmd.rules", 0o644),
    ("usr/local/bin/msmctl", 0o755),
    ("usr/local/bin/msmd", 0o755),
    ("usr/local/sbin/msmd-udev-rules", 0o755),
    ("usr/local/share/doc/msmd/msmd.toml", 0o644),
    ("usr/local/share/doc/msmd/service.md", 0o644),
    ("usr/local/share/doc/msmd/wiring.md", 0o644),
];

/// Files install.sh writes from its list (everything but /etc/msmd/msmd.toml).
const LISTED: usize = LAYOUT.len() - 1;

struct Run {
    ok: bool,
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

fn install(destdir: &Path, args: &[&str], prefix: &str) -> Run {
    let out = Command::new("bash")
        .arg(repo().join("scripts/install.sh"))
        .args(args)
        .env("DESTDIR", destdir)
        .env("PREFIX", prefix)
        .env_remove("CARGO_TARGET_DIR")
        .output()
        .expect("running scripts/install.sh");
    Run {
        ok: out.status.success(),
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn install_ok(destdir: &Path, args: &[&str]) -> String {
    let r = install(destdir, args, "/usr/local");
    assert!(
        r.ok,
        "install.sh {args:?} failed:\n{}\n{}",
        r.stdout, r.stderr
    );
    r.stdout
}

/// One entry of a tree listing: kind, mode, size, content checksum, mtime in ns.
#[derive(Debug, PartialEq, Eq)]
struct Entry {
    kind: char,
    mode: u32,
    size: u64,
    checksum: u64,
    mtime_ns: i128,
}

fn listing(root: &Path) -> BTreeMap<String, Entry> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Entry>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let path = e.unwrap().path();
            let meta = std::fs::symlink_metadata(&path).unwrap();
            let rel = path
                .strip_prefix(root)
                .unwrap()
                .to_string_lossy()
                .into_owned();
            let (kind, checksum) = if meta.is_dir() {
                ('d', 0)
            } else if meta.file_type().is_symlink() {
                let target = std::fs::read_link(&path).unwrap();
                let mut h = DefaultHasher::new();
                h.write(target.as_os_str().as_encoded_bytes());
                ('l', h.finish())
            } else {
                let mut h = DefaultHasher::new();
                h.write(&std::fs::read(&path).unwrap());
                ('f', h.finish())
            };
            out.insert(
                rel,
                Entry {
                    kind,
                    mode: meta.permissions().mode() & 0o7777,
                    size: if meta.is_dir() { 0 } else { meta.len() },
                    checksum,
                    mtime_ns: i128::from(meta.mtime()) * 1_000_000_000
                        + i128::from(meta.mtime_nsec()),
                },
            );
            if meta.is_dir() {
                walk(root, &path, out);
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

fn files(list: &BTreeMap<String, Entry>) -> Vec<(String, u32)> {
    list.iter()
        .filter(|(_, e)| e.kind != 'd')
        .map(|(p, e)| (p.clone(), e.mode))
        .collect()
}

fn expected() -> Vec<(String, u32)> {
    LAYOUT.iter().map(|(p, m)| (p.to_string(), *m)).collect()
}

#[test]
fn installs_exactly_the_documented_files() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    let out = install_ok(root.path(), &["--bin-dir", bins.to_str().unwrap()]);
    let list = listing(root.path());
    assert_eq!(files(&list), expected(), "install.sh output:\n{out}");

    for name in ["msmd", "msmctl"] {
        let path = root.path().join("usr/local/bin").join(name);
        let installed = std::fs::read(&path).unwrap();
        let built = std::fs::read(bins.join(name)).unwrap();
        let built_debug = debug_sections(&built);
        assert!(
            !built_debug.is_empty(),
            "the test build of {name} has no debug info, so this check proves nothing"
        );
        let left = debug_sections(&installed);
        assert!(
            left.is_empty(),
            "installed {name} is not stripped: {left:?}"
        );
        assert!(
            installed.len() < built.len(),
            "installed {name} ({} B) is not smaller than the build ({} B)",
            installed.len(),
            built.len()
        );
        let out = Command::new(&path).arg("--version").output().unwrap();
        assert!(
            out.status.success() && String::from_utf8_lossy(&out.stdout).contains(name),
            "the stripped {name} does not run: {out:?}"
        );
    }
    for unit in ["msmd.service", "msmd@.service"] {
        let text =
            std::fs::read_to_string(root.path().join("etc/systemd/system").join(unit)).unwrap();
        let exec: Vec<&str> = text
            .lines()
            .filter(|l| l.starts_with("ExecStart="))
            .collect();
        assert_eq!(exec.len(), 1, "{unit}: {exec:?}");
        assert!(
            exec[0].starts_with("ExecStart=/usr/local/bin/msmd --config /etc/msmd/"),
            "{unit}: ExecStart not rewritten to the installed binary: {}",
            exec[0]
        );
        assert!(
            text.contains("file:///usr/local/share/doc/msmd/service.md"),
            "{unit}"
        );
        let stop: Vec<&str> = text
            .lines()
            .filter(|l| l.starts_with("ExecStopPost="))
            .collect();
        assert_eq!(
            stop,
            [format!(
                "ExecStopPost=/usr/local/bin/msmd --config /etc/msmd/{}.toml --zero-output",
                if unit == "msmd.service" { "msmd" } else { "%i" }
            )],
            "{unit}: ExecStopPost not rewritten to the installed binary"
        );
    }
    let config = std::fs::read(root.path().join("etc/msmd/msmd.toml")).unwrap();
    assert_eq!(
        config,
        std::fs::read(repo().join("config/msmd.toml")).unwrap()
    );
    assert!(
        out.contains("skipped    user msmd, groups msmd, msmd-ro, msmd-dev: DESTDIR is set"),
        "{out}"
    );

    let doc = std::fs::read_to_string(repo().join("docs/service.md")).unwrap();
    for (path, mode) in LAYOUT {
        let abs = format!("/{path}");
        assert!(doc.contains(&abs), "docs/service.md does not list {abs}");
        assert!(
            doc.lines()
                .any(|l| l.contains(&abs) && l.contains(&format!("{mode:04o}"))),
            "docs/service.md does not give {abs} the mode {mode:04o}"
        );
    }
}

#[test]
fn a_second_run_changes_nothing() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    let args = ["--bin-dir", bins.to_str().unwrap()];
    install_ok(root.path(), &args);
    let first = listing(root.path());
    let out = install_ok(root.path(), &args);
    let second = listing(root.path());
    assert_eq!(first, second, "the second run changed the tree:\n{out}");
    assert!(
        !out.lines().any(|l| l.starts_with("installed")),
        "the second run says it installed something:\n{out}"
    );
    assert_eq!(
        out.lines().filter(|l| l.starts_with("unchanged")).count(),
        LISTED,
        "{out}"
    );
}

#[test]
fn never_overwrites_a_users_config_and_repairs_a_changed_file() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    let args = ["--bin-dir", bins.to_str().unwrap()];
    install_ok(root.path(), &args);
    let config = root.path().join("etc/msmd/msmd.toml");
    std::fs::write(&config, "[loop]\nrate_hz = 1000.0\n").unwrap();
    let unit = root.path().join("etc/systemd/system/msmd.service");
    std::fs::set_permissions(&unit, std::fs::Permissions::from_mode(0o600)).unwrap();

    let out = install_ok(root.path(), &args);
    assert_eq!(
        std::fs::read_to_string(&config).unwrap(),
        "[loop]\nrate_hz = 1000.0\n"
    );
    assert!(out.contains("kept       /etc/msmd/msmd.toml"), "{out}");
    assert!(
        out.contains("installed  /etc/systemd/system/msmd.service"),
        "a unit with the wrong mode was not reinstalled:\n{out}"
    );
    assert_eq!(files(&listing(root.path())), expected());
}

#[test]
fn uninstall_removes_all_but_the_config() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    install_ok(root.path(), &["--bin-dir", bins.to_str().unwrap()]);
    let out = install_ok(root.path(), &["--uninstall"]);
    assert_eq!(
        files(&listing(root.path())),
        vec![("etc/msmd/msmd.toml".to_string(), 0o644)],
        "uninstall output:\n{out}"
    );
    assert!(!root.path().join("usr/local/share/doc/msmd").exists());
    assert!(out.contains("kept       /etc/msmd"), "{out}");
    // The listed files and the doc directory.
    assert_eq!(
        out.lines().filter(|l| l.starts_with("removed")).count(),
        LISTED + 1,
        "{out}"
    );

    let again = install_ok(root.path(), &["--uninstall"]);
    assert!(
        !again.contains("removed"),
        "a second uninstall removed something:\n{again}"
    );
}

#[test]
fn prefix_and_unit_dir_are_honoured() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    let r = install(
        root.path(),
        &[
            "--bin-dir",
            bins.to_str().unwrap(),
            "--unit-dir",
            "/opt/msmd/lib/systemd/system",
        ],
        "/opt/msmd",
    );
    assert!(r.ok, "{}\n{}", r.stdout, r.stderr);
    let unit = root
        .path()
        .join("opt/msmd/lib/systemd/system/msmd@.service");
    let text = std::fs::read_to_string(&unit).unwrap();
    assert!(
        text.contains("\nExecStart=/opt/msmd/bin/msmd --config /etc/msmd/%i.toml\n"),
        "{text}"
    );
    assert!(root.path().join("opt/msmd/bin/msmd").is_file());
    assert!(!root.path().join("etc/systemd").exists());
}

#[test]
fn bad_input_is_refused_by_name_and_changes_nothing() {
    let root = tempfile::tempdir().unwrap();
    let r = install(root.path(), &["--frobnicate"], "/usr/local");
    assert_eq!(r.code, Some(2));
    assert!(
        r.stderr.contains("unknown option '--frobnicate'"),
        "{}",
        r.stderr
    );

    let missing = root.path().join("no-such-dir");
    let r = install(
        root.path(),
        &["--bin-dir", missing.to_str().unwrap()],
        "/usr/local",
    );
    assert!(!r.ok);
    assert!(r.stderr.contains("no-such-dir/msmd"), "{}", r.stderr);

    let r = install(root.path(), &["--no-build"], "usr/local");
    assert!(!r.ok);
    assert!(
        r.stderr.contains("PREFIX must be an absolute path"),
        "{}",
        r.stderr
    );

    assert!(
        listing(root.path()).is_empty(),
        "a refused run left files behind"
    );
}

/// The names of an ELF64 file's debug info: its `.debug_*` and `.zdebug_*` sections that are
/// not loaded (`.debug_gdb_scripts` is loaded, and stays after strip(1)).
fn debug_sections(elf: &[u8]) -> Vec<String> {
    assert!(
        elf.len() > 64 && &elf[..4] == b"\x7fELF" && elf[4] == 2 && elf[5] == 1,
        "not a little-endian ELF64 file"
    );
    let u16_at = |o: usize| u16::from_le_bytes(elf[o..o + 2].try_into().unwrap()) as usize;
    let u32_at = |o: usize| u32::from_le_bytes(elf[o..o + 4].try_into().unwrap()) as usize;
    let u64_at = |o: usize| u64::from_le_bytes(elf[o..o + 8].try_into().unwrap()) as usize;
    let (shoff, shentsize, shnum, shstrndx) =
        (u64_at(0x28), u16_at(0x3a), u16_at(0x3c), u16_at(0x3e));
    let header = |i: usize| shoff + i * shentsize;
    let strtab = u64_at(header(shstrndx) + 0x18);
    const SHF_ALLOC: usize = 0x2;
    (0..shnum)
        .filter(|&i| u64_at(header(i) + 0x08) & SHF_ALLOC == 0)
        .map(|i| {
            let name = strtab + u32_at(header(i));
            let end = elf[name..].iter().position(|&b| b == 0).unwrap() + name;
            String::from_utf8_lossy(&elf[name..end]).into_owned()
        })
        .filter(|n| n.starts_with(".debug_") || n.starts_with(".zdebug_"))
        .collect()
}

/// The rule lines (no comments, no blank lines) of a rules file.
fn rule_lines(text: &str) -> Vec<&str> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect()
}

fn put_config(root: &Path, name: &str, text: &str) {
    let dir = root.join("etc/msmd");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(name), text).unwrap();
}

const CPU_DMA_RULE: &str = r#"KERNEL=="cpu_dma_latency", GROUP="msmd-dev", MODE="0660""#;

#[test]
fn the_generated_rules_name_only_the_configured_devices() {
    let root = tempfile::tempdir().unwrap();
    put_config(
        root.path(),
        "msmd.toml",
        "[daq]\nbackend = \"iio\"\n[daq.iio]\ndevice = \"/sys/bus/iio/devices/iio:device2\"\n\
         name = \"ad5592r\"\ncurrent_channel = \"voltage1\"\n",
    );
    put_config(
        root.path(),
        "rig1.toml",
        "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"/dev/ttyUSB3\"\n\
         [socket]\npath = \"/run/msmd/rig1.sock\"\n",
    );
    put_config(
        root.path(),
        "rig2.toml",
        "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"/dev/serial/by-id/usb-Lab_DAQ_42-if00\"\n",
    );
    put_config(root.path(), "sim.toml", "[daq]\nbackend = \"mock\"\n");
    let bins = bin_dir();
    let out = install_ok(root.path(), &["--bin-dir", bins.to_str().unwrap()]);
    let text = std::fs::read_to_string(root.path().join("etc/udev/rules.d/70-msmd.rules"))
        .unwrap_or_else(|e| panic!("no 70-msmd.rules ({e}):\n{out}"));
    assert_eq!(
        rule_lines(&text),
        [
            CPU_DMA_RULE,
            "SUBSYSTEM==\"iio\", KERNEL==\"iio:device2\", ATTR{name}==\"ad5592r\", \
             ACTION==\"add|change\", RUN+=\"/bin/chgrp msmd-dev /sys%p/out_voltage1_raw\", \
             RUN+=\"/bin/chmod g+w /sys%p/out_voltage1_raw\"",
            r#"SUBSYSTEM=="tty", KERNEL=="ttyUSB3", GROUP="msmd-dev", MODE="0660""#,
            r#"SUBSYSTEM=="tty", SYMLINK=="serial/by-id/usb-Lab_DAQ_42-if00", GROUP="msmd-dev", MODE="0660""#,
        ],
        "70-msmd.rules:\n{text}"
    );
    // No wildcard: every rule matches one device; the comments name the configs as they
    // are on the target system.
    for line in rule_lines(&text) {
        assert!(!line.contains('*'), "a wildcard rule: {line}");
    }
    for cfg in ["msmd", "rig1", "rig2", "sim"] {
        assert!(
            text.contains(&format!("# /etc/msmd/{cfg}.toml: backend ")),
            "no comment for /etc/msmd/{cfg}.toml:\n{text}"
        );
    }
    assert!(!text.contains(&root.path().display().to_string()), "{text}");
}

#[test]
fn the_socket_group_is_not_the_device_group() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    install_ok(root.path(), &["--bin-dir", bins.to_str().unwrap()]);
    let rules =
        std::fs::read_to_string(root.path().join("etc/udev/rules.d/70-msmd.rules")).unwrap();
    let device_groups: Vec<&str> = rule_lines(&rules)
        .iter()
        .flat_map(|l| l.split(", "))
        .filter_map(|kv| kv.strip_prefix("GROUP=\""))
        .map(|g| g.trim_end_matches('"'))
        .collect();
    assert!(!device_groups.is_empty(), "{rules}");
    assert!(
        rule_lines(&rules)
            .iter()
            .all(|l| !l.contains("chgrp ") || l.contains("chgrp msmd-dev ")),
        "{rules}"
    );
    for unit in ["msmd.service", "msmd@.service"] {
        let text =
            std::fs::read_to_string(root.path().join("etc/systemd/system").join(unit)).unwrap();
        let value = |key: &str| -> Vec<String> {
            text.lines()
                .filter_map(|l| l.strip_prefix(&format!("{key}=")))
                .map(str::to_string)
                .collect()
        };
        // The socket's group: [socket] group is empty by default, i.e. the daemon's Group=.
        assert_eq!(value("Group"), ["msmd"], "{unit}");
        assert_eq!(value("SupplementaryGroups"), ["msmd-dev"], "{unit}");
        for g in &device_groups {
            assert_ne!(*g, "msmd", "{unit}: a device given to the socket's group");
            assert_eq!(*g, "msmd-dev", "{unit}: rules give devices to {g}");
        }
    }
    let defaults = std::fs::read_to_string(root.path().join("etc/msmd/msmd.toml")).unwrap();
    assert!(
        defaults.contains("group = \"\"") && defaults.contains("readonly_group = \"\""),
        "the default socket group changed; this test assumes the daemon's group msmd"
    );
}

#[test]
fn a_config_the_rules_cannot_name_is_refused_and_nothing_is_installed() {
    let cases = [
        (
            "[daq]\nbackend = \"iio\"\n[daq.iio]\ndevice = \"/srv/adc\"\n",
            "daq.iio.device = '/srv/adc' does not end in iio:deviceN",
        ),
        (
            "[daq]\nbackend = \"iio\"\n[daq.iio]\nname = \"ad*\"\n",
            "daq.iio.name = 'ad*' holds characters a udev rule cannot match literally",
        ),
        (
            "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"ttyACM0\"\n",
            "daq.serial.port = 'ttyACM0' is not a device below /dev",
        ),
        ("[daq]\nbackend = \"usb\"\n", "daq.backend"),
    ];
    let bins = bin_dir();
    for (config, message) in cases {
        let root = tempfile::tempdir().unwrap();
        put_config(root.path(), "msmd.toml", config);
        let before = listing(root.path());
        let r = install(
            root.path(),
            &["--bin-dir", bins.to_str().unwrap()],
            "/usr/local",
        );
        assert_eq!(r.code, Some(2), "{config}: {}\n{}", r.stdout, r.stderr);
        assert!(
            r.stderr.contains(message) && r.stderr.contains("/etc/msmd/msmd.toml"),
            "{config}: the error does not name the file and the key ({message}):\n{}",
            r.stderr
        );
        assert_eq!(
            listing(root.path()),
            before,
            "{config}: a refused install changed the tree"
        );
    }
}

#[test]
fn a_pseudo_terminal_port_gets_no_rule_and_mock_gets_none() {
    let dir = tempfile::tempdir().unwrap();
    let pty = dir.path().join("pty.toml");
    std::fs::write(
        &pty,
        "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"/dev/pts/7\"\n",
    )
    .unwrap();
    let mock = dir.path().join("mock.toml");
    std::fs::write(&mock, "").unwrap();
    let out = Command::new("bash")
        .arg(repo().join("scripts/msmd-udev-rules"))
        .args(["--msmd", env!("CARGO_BIN_EXE_msmd"), "--config"])
        .arg(&pty)
        .arg("--config")
        .arg(&mock)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(rule_lines(&text), [CPU_DMA_RULE], "{text}");
    assert!(
        text.contains("backend serial on the pseudo-terminal /dev/pts/7, no udev device"),
        "{text}"
    );
    assert!(text.contains("backend mock, no device"), "{text}");
}

#[test]
fn the_rules_of_an_older_install_are_removed_and_foreign_ones_kept() {
    let bins = bin_dir();
    let args = ["--bin-dir", bins.to_str().unwrap()];
    let legacy = "etc/udev/rules.d/60-msmd.rules";

    let root = tempfile::tempdir().unwrap();
    let old = root.path().join(legacy);
    std::fs::create_dir_all(old.parent().unwrap()).unwrap();
    std::fs::write(
        &old,
        "# udev rules for msmd (docs/service.md, \"Permissions\"): the daemon runs as user msmd\n\
         SUBSYSTEM==\"iio\", ACTION==\"add\", RUN+=\"/bin/sh -c 'chgrp msmd /sys%p/out_*_raw'\"\n",
    )
    .unwrap();
    let out = install_ok(root.path(), &args);
    assert!(!old.exists(), "the old all-DACs rule survived:\n{out}");
    assert!(
        out.contains("removed    /etc/udev/rules.d/60-msmd.rules"),
        "{out}"
    );
    assert_eq!(files(&listing(root.path())), expected());

    let root = tempfile::tempdir().unwrap();
    let foreign = root.path().join(legacy);
    std::fs::create_dir_all(foreign.parent().unwrap()).unwrap();
    std::fs::write(&foreign, "# the admin's own rules\n").unwrap();
    install_ok(root.path(), &args);
    assert_eq!(
        std::fs::read_to_string(&foreign).unwrap(),
        "# the admin's own rules\n"
    );
}

#[test]
fn help_names_every_unit_key_it_rewrites() {
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir();
    let r = install(root.path(), &["--help"], "/usr/local");
    assert!(r.ok, "{}", r.stderr);
    let help = r.stdout;
    install_ok(root.path(), &["--bin-dir", bins.to_str().unwrap()]);
    for unit in ["msmd.service", "msmd@.service"] {
        let source = std::fs::read_to_string(repo().join("systemd").join(unit)).unwrap();
        let installed =
            std::fs::read_to_string(root.path().join("etc/systemd/system").join(unit)).unwrap();
        let src: Vec<&str> = source.lines().collect();
        let dst: Vec<&str> = installed.lines().collect();
        assert_eq!(src.len(), dst.len(), "{unit}: lines added or dropped");
        let rewritten: BTreeSet<&str> = src
            .iter()
            .zip(&dst)
            .filter(|(a, b)| a != b)
            .map(|(a, _)| a.split_once('=').map_or(*a, |(k, _)| k))
            .collect();
        assert_eq!(
            rewritten,
            BTreeSet::from(["Documentation", "ExecStart", "ExecStopPost"]),
            "{unit}"
        );
        for key in rewritten {
            assert!(
                help.contains(key),
                "--help does not say it rewrites {key}:\n{help}"
            );
        }
        for path in ["/usr/bin/msmd", "/usr/share/doc/msmd"] {
            assert!(
                !installed.contains(path),
                "{unit}: {path} left in the installed unit"
            );
        }
    }
}
