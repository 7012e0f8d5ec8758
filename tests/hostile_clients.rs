//! Clients that try to lock others out, against the real `msmd` on the mock
//! backend over its real socket: connections hoarding every place (idle, half a
//! line, idle subscriptions, from read-only and full-access peers), lines that never
//! end, subscriptions slower than the floor, record floods, duplicate keys, and a
//! symbolic link planted at the socket's path. The limits are those of
//! `docs/protocol-limits.md`.
//!
//! Read-only peers are real other processes: this test binary run again as user
//! `nobody` with group `daemon` as its only group, which the daemon's config names
//! as `socket.readonly_group` (root, the test itself, keeps full access). That
//! needs root; elsewhere those tests say so and pass, in CI they fail.

mod common;

use common::daemon::Daemon;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::net::UnixStream;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The places of `socket` (64) and those read-only peers may not take (8).
const MAX_CLIENTS: usize = 64;
const RESERVED_FULL: usize = 8;
const NOBODY: u32 = 65534;

fn group_daemon() -> u32 {
    nix::unistd::Group::from_name("daemon")
        .unwrap()
        .expect("group daemon")
        .gid
        .as_raw()
}

/// Whether this process is root, as `what` needs.
fn root_for(what: &str) -> bool {
    if nix::unistd::geteuid().is_root() {
        return true;
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "CI: this test needs root {what}"
    );
    eprintln!("skipped: needs root {what}");
    false
}

/// A daemon whose `socket.readonly_group` is `daemon`, its socket group-accessible
/// to `daemon`, in a directory others may traverse.
fn readonly_daemon() -> Daemon {
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    Daemon::start_in(
        dir,
        "[socket]\ngroup = \"daemon\"\nreadonly_group = \"daemon\"\n",
    )
}

/// A command run as `nobody` with `daemon` as its only group: a read-only peer.
fn as_readonly_peer(program: impl AsRef<std::ffi::OsStr>) -> Command {
    let mut c = Command::new(program);
    // With a uid set and no groups given, std drops the supplementary groups.
    c.uid(NOBODY).gid(group_daemon());
    c
}

/// The read-only hoarder: this binary again, running `child_readonly_hoarder`.
struct Hoarder {
    child: Child,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
}

impl Hoarder {
    fn start(socket: &Path, count: usize) -> Hoarder {
        let mut child = as_readonly_peer(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "child_readonly_hoarder",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("MSMD_HOARD_SOCKET", socket)
            .env("MSMD_HOARD_COUNT", count.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let lines = BufReader::new(child.stdout.take().unwrap()).lines();
        Hoarder { child, lines }
    }

    /// The next `RESULT {...}` the child prints.
    fn result(&mut self) -> Value {
        for line in self.lines.by_ref() {
            let line = line.unwrap();
            // libtest prints the test name first, on the same line.
            if let Some((_, r)) = line.split_once("RESULT ") {
                return serde_json::from_str(r).unwrap();
            }
        }
        panic!("the hoarder ended without a result");
    }

    /// Ask how many of its held connections were closed with `busy`, waiting
    /// (up to 20 s) for at least `expected`.
    fn evicted(&mut self, expected: usize) -> Value {
        let stdin = self.child.stdin.as_mut().unwrap();
        writeln!(stdin, "evicted {expected}").unwrap();
        stdin.flush().unwrap();
        self.result()
    }
}

impl Drop for Hoarder {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The child half of the hoarding tests, run as a read-only peer: opens
/// `MSMD_HOARD_COUNT` idle subscriptions at the lowest rate, reports how many were
/// admitted and refused, probes the library client on a refused connection, then
/// answers `evicted N` on stdin.
#[test]
fn child_readonly_hoarder() {
    let Ok(socket) = std::env::var("MSMD_HOARD_SOCKET") else {
        return;
    };
    let count: usize = std::env::var("MSMD_HOARD_COUNT").unwrap().parse().unwrap();
    let mut streams = Vec::new();
    for _ in 0..count {
        let mut s = UnixStream::connect(&socket).unwrap();
        // A refused connection may be closed before this is written: that is fine,
        // its refusal is read below.
        let _ = s.write_all(b"{\"cmd\":\"subscribe\",\"rate_hz\":0.01}\n");
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        streams.push(BufReader::new(s));
    }
    let (mut held, mut busy, mut busy_message) = (Vec::new(), 0, String::new());
    for mut r in streams {
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        let v: Value = serde_json::from_str(&line).unwrap();
        if v["ok"] == true {
            held.push(r);
        } else {
            assert_eq!(v["error"]["code"], "busy", "{v}");
            busy += 1;
            busy_message = v["error"]["message"].as_str().unwrap().to_string();
        }
    }
    // The library client on a connection the daemon refused and closed before the
    // request was written: it reports the refusal, not the broken pipe.
    let probe = {
        let mut c = msmd::ipc::Client::connect(&socket).unwrap();
        std::thread::sleep(Duration::from_millis(500));
        match c.request(&json!({"cmd": "status"})) {
            Ok(v) => format!("answered: {v}"),
            Err(e) => e.to_string(),
        }
    };
    println!(
        "RESULT {}",
        json!({"held": held.len(), "busy": busy, "busy_message": busy_message, "probe": probe})
    );
    // Evictions, on request.
    let mut evicted = vec![None::<String>; held.len()];
    for cmd in std::io::stdin().lock().lines() {
        let cmd = cmd.unwrap();
        let Some(n) = cmd.strip_prefix("evicted ") else {
            continue;
        };
        let want: usize = n.parse().unwrap();
        let t0 = Instant::now();
        loop {
            for (r, seen) in held.iter_mut().zip(evicted.iter_mut()) {
                if seen.is_some() {
                    continue;
                }
                r.get_ref().set_nonblocking(true).unwrap();
                let mut line = String::new();
                while let Ok(n) = r.read_line(&mut line) {
                    if n == 0 {
                        break;
                    }
                    let v: Value = serde_json::from_str(&line).unwrap();
                    if v["ok"] == false {
                        let e = &v["error"];
                        *seen = Some(format!(
                            "{}: {}",
                            e["code"].as_str().unwrap_or("?"),
                            e["message"].as_str().unwrap_or("?")
                        ));
                    }
                    line.clear();
                }
            }
            let n = evicted.iter().flatten().count();
            if n >= want || t0.elapsed() > Duration::from_secs(20) {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let messages: Vec<&String> = evicted.iter().flatten().collect();
        println!(
            "RESULT {}",
            json!({"evicted": messages.len(), "messages": messages})
        );
    }
}

/// A connection kept open, returned once the daemon has let go of every earlier
/// one (its `status` counts only itself), so the places are counted from here.
fn sole_client(d: &Daemon) -> Conn {
    let mut c = Conn::connect(&d.socket);
    let t0 = Instant::now();
    while c.req(r#"{"cmd":"status"}"#)["clients"] != 1 {
        assert!(t0.elapsed() < Duration::from_secs(10), "connections linger");
        std::thread::sleep(Duration::from_millis(20));
    }
    c
}

/// A connection that connects and sends nothing.
fn idle(d: &Daemon) -> UnixStream {
    UnixStream::connect(&d.socket).unwrap()
}

/// A raw JSON-lines connection.
struct Conn {
    stream: UnixStream,
    reader: BufReader<UnixStream>,
}

impl Conn {
    fn connect(path: &Path) -> Conn {
        Conn::from(UnixStream::connect(path).unwrap())
    }

    fn from(stream: UnixStream) -> Conn {
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        Conn {
            reader: BufReader::new(stream.try_clone().unwrap()),
            stream,
        }
    }

    fn send_raw(&mut self, bytes: &[u8]) {
        self.stream.write_all(bytes).unwrap();
    }

    /// The next line; `None` at EOF or when the read timeout passes.
    fn read_line(&mut self) -> Option<Value> {
        let mut line = String::new();
        match self.reader.read_line(&mut line) {
            Ok(0) | Err(_) => None,
            Ok(_) => Some(serde_json::from_str(&line).unwrap()),
        }
    }

    fn req(&mut self, line: &str) -> Value {
        self.send_raw(line.as_bytes());
        self.send_raw(b"\n");
        self.read_line().expect("a response line")
    }
}

#[test]
fn stop_is_served_while_hoarders_hold_every_place() {
    if !root_for("to run read-only peers as another user") {
        return;
    }
    let d = readonly_daemon();
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"pi"}"#)["ok"], true);
    assert_eq!(d.req(r#"{"cmd":"step","value":1.5e-4}"#)["ok"], true);
    // Full access, the first to make room below.
    let _ctl = sole_client(&d);

    // 70 idle subscriptions from a read-only peer: it gets the places not kept for
    // full-access peers, the rest are refused with `busy`.
    let mut hoarder = Hoarder::start(&d.socket, 70);
    let r = hoarder.result();
    let readonly_cap = MAX_CLIENTS - RESERVED_FULL;
    assert_eq!(r["held"], readonly_cap, "{r}");
    assert_eq!(r["busy"], 70 - readonly_cap, "{r}");
    let msg = r["busy_message"].as_str().unwrap();
    assert!(
        msg.contains("read-only") && msg.contains("kept for full-access"),
        "{msg}"
    );
    let probe = r["probe"].as_str().unwrap();
    assert!(
        probe.contains("(busy)") && !probe.contains("Broken pipe"),
        "the client hid the refusal: {probe}"
    );
    // `msmctl` as that peer shows the refusal too, however the race between its
    // request and the daemon's close falls.
    for _ in 0..3 {
        let out = as_readonly_peer(env!("CARGO_BIN_EXE_msmctl"))
            .args(["status", "--socket"])
            .arg(&d.socket)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success());
        assert!(
            err.contains("(busy)") && err.contains("read-only") && !err.contains("Broken pipe"),
            "{err}"
        );
    }

    // Full-access hoarders: 20 that connect and send nothing, 30 idle
    // subscriptions, 20 holding half a line. The first 7 take the free reserved
    // places (`_ctl` holds the eighth), the next 56 evict every read-only
    // connection, the last 7 the longest-idle full-access ones: `_ctl`, then the
    // first 6 silent ones.
    let mut silent: Vec<Conn> = (0..20).map(|_| Conn::from(idle(&d))).collect();
    // Let the daemon take them in before the next ones (their order is their
    // idleness).
    std::thread::sleep(Duration::from_millis(200));
    let mut subscribed = Vec::new();
    for _ in 0..30 {
        let mut c = Conn::connect(&d.socket);
        let r = c.req(r#"{"cmd":"subscribe","rate_hz":0.01}"#);
        assert_eq!(r["ok"], true, "a full-access client found no place: {r}");
        subscribed.push(c);
    }
    let mut half = Vec::new();
    for _ in 0..20 {
        let mut s = idle(&d);
        s.write_all(br#"{"cmd":"status","#).unwrap();
        half.push(s);
    }
    let r = hoarder.evicted(readonly_cap);
    assert_eq!(r["evicted"], readonly_cap, "{r}");
    for m in r["messages"].as_array().unwrap() {
        let m = m.as_str().unwrap();
        assert!(m.starts_with("busy: ") && m.contains("make room"), "{m}");
    }
    for c in &mut silent[..6] {
        let r = c.read_line().expect("an evicted client is told why");
        assert_eq!(r["error"]["code"], "busy", "{r}");
        assert!(c.read_line().is_none(), "an evicted client is closed");
    }

    // Every place is held: `msmctl stop` is served all the same, at once.
    let t0 = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["stop", "--socket"])
        .arg(&d.socket)
        .output()
        .unwrap();
    let took = t0.elapsed();
    println!("msmctl stop with every place held: {took:?}");
    assert!(
        out.status.success(),
        "msmctl stop failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(took < Duration::from_secs(3), "msmctl stop took {took:?}");
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "off", "{s}");
    assert_eq!(s["current"], 0.0, "{s}");
    assert!(s["clients"].as_u64().unwrap() <= MAX_CLIENTS as u64, "{s}");
    drop((half, subscribed, silent));
}

/// Full-access peers alone, every place held by half lines and idle
/// subscriptions: a new full-access client takes the longest-idle place.
#[test]
fn full_access_hoarders_cannot_lock_out_stop() {
    let d = Daemon::start("");
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"2dof"}"#)["ok"], true);
    // The longest idle once the hoarders come: the first to make room.
    let _ctl = sole_client(&d);
    let mut hoard = Vec::new();
    for i in 0..MAX_CLIENTS + 16 {
        let mut s = idle(&d);
        if i % 2 == 0 {
            s.write_all(br#"{"cmd":"subscribe","rate_hz":0.01}"#)
                .unwrap();
            s.write_all(b"\n").unwrap();
        } else {
            s.write_all(br#"{"cmd":"mo"#).unwrap();
        }
        hoard.push(s);
    }
    let t0 = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["stop", "--socket"])
        .arg(&d.socket)
        .output()
        .unwrap();
    let took = t0.elapsed();
    println!("msmctl stop among {} hoarders: {took:?}", hoard.len());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(took < Duration::from_secs(3), "msmctl stop took {took:?}");
    let s = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "off", "{s}");
    // `_ctl` and 16 hoarders made room for the last 17, one more hoarder for
    // `msmctl stop` (unless a half line's timeout had freed a place by then); each
    // was told why.
    let t0 = Instant::now();
    let mut told = vec![String::new(); hoard.len()];
    let evicted = loop {
        for (s, text) in hoard.iter_mut().zip(told.iter_mut()) {
            s.set_nonblocking(true).unwrap();
            let mut buf = [0u8; 4096];
            while let Ok(n) = s.read(&mut buf) {
                if n == 0 {
                    break;
                }
                text.push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        }
        let n = told
            .iter()
            .filter(|t| {
                t.lines()
                    .any(|l| l.contains(r#""busy""#) && l.contains("make room"))
            })
            .count();
        if n >= 16 || t0.elapsed() > Duration::from_secs(10) {
            break n;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!((16..=17).contains(&evicted), "{evicted} evicted");
}

#[test]
fn a_line_that_never_ends_is_closed_after_the_line_timeout() {
    let d = Daemon::start("");
    let t0 = Instant::now();
    // Half a line, then nothing.
    let mut half = Conn::connect(&d.socket);
    half.send_raw(br#"{"cmd":"sta"#);
    // A byte every 400 ms: the timeout counts from the line's first byte.
    let socket = d.socket.clone();
    let slow = std::thread::spawn(move || {
        let mut c = Conn::connect(&socket);
        c.stream
            .set_read_timeout(Some(Duration::from_millis(400)))
            .unwrap();
        for &b in br#"{"cmd":"status","id":"very slow"}"#.iter().cycle() {
            if c.stream.write_all(&[b]).is_err() {
                break;
            }
            let mut line = String::new();
            match c.reader.read_line(&mut line) {
                Ok(0) => break,
                Ok(_) => return (Instant::now(), Some(line)),
                Err(_) => {}
            }
            assert!(Instant::now() < t0 + Duration::from_secs(30), "still open");
        }
        (Instant::now(), None)
    });
    // An idle connection with no partial line is left alone.
    let mut quiet = Conn::connect(&d.socket);

    let r = half.read_line().expect("a refusal");
    let took = t0.elapsed();
    println!("half a line closed after {took:?}");
    assert_eq!(r["error"]["code"], "invalid_argument", "{r}");
    let m = r["error"]["message"].as_str().unwrap();
    assert!(
        m.contains("no newline within 5 s") && m.contains("11 bytes"),
        "{m}"
    );
    assert!(half.read_line().is_none(), "closed after the refusal");
    assert!(
        took >= Duration::from_millis(4900) && took < Duration::from_secs(20),
        "{took:?}"
    );
    let (at, line) = slow.join().unwrap();
    let line = line.expect("the slow client is told why");
    assert!(line.contains("no newline within 5 s"), "{line}");
    assert!(at.duration_since(t0) < Duration::from_secs(20));
    assert_eq!(quiet.req(r#"{"cmd":"status"}"#)["ok"], true);
}

#[test]
fn subscribe_rates_below_the_floor_are_refused_and_the_floor_decimates() {
    let d = Daemon::start("");
    let mut c = Conn::connect(&d.socket);
    for rate in ["1e-300", "5e-3", "0.0099", "0", "-1"] {
        let r = c.req(&format!(r#"{{"cmd":"subscribe","rate_hz":{rate}}}"#));
        assert_eq!(r["error"]["code"], "out_of_range", "{rate}: {r}");
        let m = r["error"]["message"].as_str().unwrap();
        assert!(m.contains("rate_hz") && m.contains("0.01"), "{m}");
    }
    // At the floor: the first sample at once, the next one 100 s later.
    let r = c.req(r#"{"cmd":"subscribe","rate_hz":0.01}"#);
    assert_eq!(r["ok"], true, "{r}");
    let first = c.read_line().expect("the first sample");
    assert!(first.get("sample").is_some(), "{first}");
    c.stream
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let next = c.read_line();
    assert!(
        next.is_none(),
        "a second sample within 2 s at 0.01 Hz: {next:?}"
    );
    // The connection still answers.
    c.stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    assert_eq!(c.req(r#"{"cmd":"status"}"#)["ok"], true);
}

#[test]
fn record_actions_are_rate_limited() {
    let d = Daemon::start("[log]\nrecord_at_start = false\n");
    let mut c = Conn::connect(&d.socket);
    let t0 = Instant::now();
    let (mut ok, mut busy, mut message) = (0, 0, String::new());
    for i in 0..200 {
        let action = if i == 0 { "start" } else { "rotate" };
        let r = c.req(&format!(r#"{{"cmd":"record","action":"{action}"}}"#));
        if r["ok"] == true {
            ok += 1;
        } else {
            assert_eq!(r["error"]["code"], "busy", "{r}");
            busy += 1;
            message = r["error"]["message"].as_str().unwrap().to_string();
        }
    }
    let elapsed = t0.elapsed().as_secs_f64();
    println!("{ok} of 200 record actions in {elapsed:.2} s served, {busy} busy");
    // 5 at once, then one a second.
    let bound = 5 + elapsed.ceil() as usize;
    assert!(ok >= 5 && ok <= bound, "{ok} served in {elapsed:.2} s");
    assert!(
        message.contains("one per 1 s") && message.contains("try again in"),
        "{message}"
    );
    let files = d.logs().len();
    assert!(files <= bound, "{files} files from 200 actions");
    // It says when, and then it works.
    let wait: f64 = message
        .rsplit("try again in ")
        .next()
        .and_then(|t| t.trim_end_matches(" s").parse().ok())
        .unwrap_or_else(|| panic!("no retry time in {message}"));
    std::thread::sleep(Duration::from_secs_f64(wait + 0.2));
    let r = c.req(r#"{"cmd":"record","action":"rotate"}"#);
    assert_eq!(r["ok"], true, "{r}");
}

#[test]
fn duplicate_keys_are_refused_naming_the_key() {
    let d = Daemon::start("");
    let mut c = Conn::connect(&d.socket);
    assert_eq!(c.req(r#"{"cmd":"mode","mode":"pi"}"#)["ok"], true);
    for (line, key) in [
        (r#"{"cmd":"status","cmd":"stop"}"#, "cmd"),
        (r#"{"cmd":"mode","mode":"2dof","mode":"off"}"#, "mode"),
        (r#"{"cmd":"status","id":{"n":1,"n":2}}"#, "n"),
        (r#"{"cmd":"stop","id":1,"id":2}"#, "id"),
    ] {
        let r = c.req(line);
        assert_eq!(r["error"]["code"], "parse_error", "{line} → {r}");
        let m = r["error"]["message"].as_str().unwrap();
        assert!(
            m.contains(&format!("duplicate key `{key}` at line 1 column")),
            "{line} → {m}"
        );
    }
    let s = c.req(r#"{"cmd":"status"}"#);
    assert_eq!(s["mode"], "pi", "a duplicate-key request was executed: {s}");
}

fn config_file(dir: &Path, socket: &Path, extra: &str) -> std::path::PathBuf {
    let p = dir.join("msmd.toml");
    std::fs::write(
        &p,
        format!(
            "[socket]\npath = \"{}\"\n{extra}\n[log]\ndir = \"{}\"\n",
            socket.display(),
            dir.join("logs").display()
        ),
    )
    .unwrap();
    p
}

#[test]
fn the_socket_gets_its_mode_and_group_and_a_planted_symlink_is_not_followed() {
    if !root_for("to give the socket to group `daemon`") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let daemon_gid = group_daemon();
    let d = Daemon::start_in(dir, "[socket]\nmode = \"0640\"\ngroup = \"daemon\"\n");
    let meta = std::fs::symlink_metadata(&d.socket).unwrap();
    assert_eq!(meta.mode() & 0o7777, 0o640);
    assert_eq!(meta.gid(), daemon_gid);
    assert!(std::os::unix::fs::FileTypeExt::is_socket(&meta.file_type()));
    let leftovers: Vec<_> = std::fs::read_dir(d.dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".msmd-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    drop(d);

    // A symbolic link where the socket goes, to a file elsewhere.
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim");
    std::fs::write(&victim, "keep me").unwrap();
    std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
    let socket = dir.path().join("run/msmd.sock");
    std::fs::create_dir_all(socket.parent().unwrap()).unwrap();
    std::os::unix::fs::symlink(&victim, &socket).unwrap();
    let cfg = config_file(
        dir.path(),
        &socket,
        "mode = \"0666\"\nallow_world_writable = true\ngroup = \"daemon\"",
    );
    let out = Command::new(env!("CARGO_BIN_EXE_msmd"))
        .arg("--config")
        .arg(&cfg)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "msmd started on a symlink: {err}");
    assert!(
        err.contains("symbolic link") && err.contains(&socket.display().to_string()),
        "{err}"
    );
    let v = std::fs::metadata(&victim).unwrap();
    assert_eq!(
        v.mode() & 0o7777,
        0o600,
        "the symlink's target was chmodded"
    );
    assert_eq!(v.gid(), nix::unistd::getegid().as_raw(), "chowned");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep me");
    assert_eq!(
        std::fs::read_link(&socket).unwrap(),
        victim,
        "the link was replaced"
    );
    let leftovers: Vec<_> = std::fs::read_dir(socket.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, ["msmd.sock"], "{leftovers:?}");
}
