//! scripts/install.sh into a temporary DESTDIR (docs/service.md, "Install with
//! scripts/install.sh"; issue 5): it lays out exactly the documented files with the
//! documented modes, a second run changes nothing (contents, modes and mtimes), a user's
//! config is never overwritten, and --uninstall removes everything but that config.
//! The binaries come from the test build (`--bin-dir`), not from a release build.

use std::collections::BTreeMap;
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
const LAYOUT: [(&str, u32); 8] = [
    ("etc/msmd/msmd.toml", 0o644),
    ("etc/systemd/system/msmd.service", 0o644),
    ("etc/systemd/system/msmd@.service", 0o644),
    ("etc/udev/rules.d/60-msmd.rules", 0o644),
    ("usr/local/bin/msmctl", 0o755),
    ("usr/local/bin/msmd", 0o755),
    ("usr/local/share/doc/msmd/msmd.toml", 0o644),
    ("usr/local/share/doc/msmd/service.md", 0o644),
];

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
        let installed = std::fs::read(root.path().join("usr/local/bin").join(name)).unwrap();
        let built = std::fs::read(bins.join(name)).unwrap();
        assert!(
            installed == built,
            "installed {name} is not the built binary"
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
    }
    let config = std::fs::read(root.path().join("etc/msmd/msmd.toml")).unwrap();
    assert_eq!(
        config,
        std::fs::read(repo().join("config/msmd.toml")).unwrap()
    );
    assert!(
        out.contains("skipped    user and group msmd: DESTDIR is set"),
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
        7,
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
    assert_eq!(
        out.lines().filter(|l| l.starts_with("removed")).count(),
        8,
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
