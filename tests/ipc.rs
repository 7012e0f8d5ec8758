//! The control socket of docs/protocol.md against the real server around the real
//! control loop on the mock rig (tests/common/ipc.rs).

mod common;

use common::ipc::{code, Conn, Harness, Options};
use msmd::config::SocketConfig;
use msmd::control::Mode;
use msmd::ipc::client::{Client, ClientError};
use msmd::ipc::server::bind;
use msmd::ipc::ErrorCode;
use serde_json::{json, Value};
use std::io::Write;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::sync::atomic::Ordering::SeqCst;
use std::time::{Duration, Instant};

/// What a refused request must leave alone.
fn observable(h: &Harness, c: &mut Conn) -> (Value, Value, Value, u64) {
    let s = c.status();
    (
        s["mode"].clone(),
        s["reference"].clone(),
        s["gains"].clone(),
        h.popped(),
    )
}

#[test]
fn every_refusal_has_its_code_and_changes_nothing() {
    let h = Harness::start();
    let mut c = h.conn();
    c.ok(json!({"cmd": "mode", "mode": "2dof"}));
    c.ok(json!({"cmd": "step", "value": 2e-4}));
    let before = observable(&h, &mut c);
    let cases: &[(&str, &str)] = &[
        ("{\"cmd\":\"status\"", "parse_error"),
        ("not json at all", "parse_error"),
        ("[1,2,3]", "parse_error"),
        ("\"status\"", "parse_error"),
        (r#"{"cmd":"step","value":NaN}"#, "parse_error"),
        (r#"{"cmd":"step","value":Infinity}"#, "parse_error"),
        (r#"{"cmd":"step","value":1e999}"#, "parse_error"),
        (r#"{"cmd":"dance"}"#, "unknown_command"),
        (r#"{"value":1}"#, "invalid_argument"),
        (r#"{"cmd":7}"#, "invalid_argument"),
        (r#"{"cmd":"step","value":"200um"}"#, "invalid_argument"),
        (r#"{"cmd":"step","value":null}"#, "invalid_argument"),
        (r#"{"cmd":"step"}"#, "invalid_argument"),
        (
            r#"{"cmd":"step","value":1e-4,"speed":3}"#,
            "invalid_argument",
        ),
        (r#"{"cmd":"step","value":1.0}"#, "out_of_range"),
        (r#"{"cmd":"step","value":-1e-4}"#, "out_of_range"),
        (r#"{"cmd":"ramp","value":1e-4,"rate":-1}"#, "out_of_range"),
        (
            r#"{"cmd":"sine","offset":2e-4,"amplitude":3e-4,"frequency":1}"#,
            "out_of_range",
        ),
        (
            r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":1500}"#,
            "out_of_range",
        ),
        (
            r#"{"cmd":"triangle","offset":2e-4,"amplitude":1e-4,"frequency":true}"#,
            "invalid_argument",
        ),
        (
            r#"{"cmd":"chirp","offset":2e-4,"amplitude":1e-5,"f0":1,"f1":300,"duration":0}"#,
            "out_of_range",
        ),
        (r#"{"cmd":"mode","mode":"fast"}"#, "invalid_argument"),
        (r#"{"cmd":"mode","mode":4}"#, "invalid_argument"),
        (r#"{"cmd":"gains","kp":-1,"ki":1}"#, "out_of_range"),
        (r#"{"cmd":"gains","kp":"big","ki":1}"#, "invalid_argument"),
        (r#"{"cmd":"gains","kp":1e4}"#, "invalid_argument"),
        (r#"{"cmd":"record","action":"pause"}"#, "invalid_argument"),
        (r#"{"cmd":"record"}"#, "invalid_argument"),
        (r#"{"cmd":"subscribe","rate_hz":0}"#, "out_of_range"),
        (r#"{"cmd":"subscribe","rate_hz":1e-300}"#, "out_of_range"),
        (r#"{"cmd":"subscribe","rate_hz":0.005}"#, "out_of_range"),
        (r#"{"cmd":"status","cmd":"stop"}"#, "parse_error"),
        (r#"{"cmd":"step","value":1e-4,"value":1.0}"#, "parse_error"),
        (r#"{"cmd":"subscribe","rate_hz":1e6}"#, "out_of_range"),
        (
            r#"{"cmd":"subscribe","rate_hz":"fast"}"#,
            "invalid_argument",
        ),
        (r#"{"cmd":"subscribe"}"#, "invalid_argument"),
        (r#"{"cmd":"status","verbose":true}"#, "invalid_argument"),
    ];
    let (rate, ()) = h.rate_during(|| {
        for _ in 0..5 {
            for (line, want) in cases {
                let r = c.raw(line);
                assert_eq!(code(&r), *want, "{line} → {r}");
            }
        }
    });
    assert_eq!(
        observable(&h, &mut c),
        before,
        "a refusal changed something"
    );
    assert!(
        rate > h.min_rate(),
        "the loop slowed to {rate} Hz during the refusals"
    );
    // The connection survived all of it.
    assert_eq!(c.status()["mode"], "2dof");
    // In mode off a reference is not allowed.
    c.ok(json!({"cmd": "stop"}));
    let before = observable(&h, &mut c);
    let r = c.req(json!({"cmd": "step", "value": 1e-4}));
    assert_eq!(code(&r), "not_allowed");
    assert_eq!(observable(&h, &mut c), before);
}

#[test]
fn ids_are_echoed_on_success_and_refusal() {
    let h = Harness::start();
    let mut c = h.conn();
    for id in [json!(1), json!("abc"), json!({"n": [1, 2]}), json!(null)] {
        let r = c.req(json!({"cmd": "status", "id": id}));
        assert_eq!(r["ok"], true);
        assert_eq!(r["id"], id);
        let r = c.req(json!({"cmd": "nope", "id": id}));
        assert_eq!(code(&r), "unknown_command");
        assert_eq!(r["id"], id);
        let r = c.req(json!({"cmd": "step", "value": 1e-4, "id": id}));
        assert_eq!(code(&r), "not_allowed");
        assert_eq!(r["id"], id);
        let r = c.req(json!({"cmd": "mode", "mode": "pi", "id": id}));
        assert_eq!(r["ok"], true);
        assert_eq!(r["id"], id);
        c.ok(json!({"cmd": "mode", "mode": "off"}));
    }
    let r = c.req(json!({"cmd": "status"}));
    assert!(r.get("id").is_none(), "no id asked, none given: {r}");
}

#[test]
fn a_mode_change_is_in_force_when_answered() {
    let h = Harness::start();
    for round in 0..20 {
        let mut c = h.conn();
        let r = c.ok(json!({"cmd": "mode", "mode": "2dof"}));
        assert_eq!(r["mode"], "2dof");
        let v = 1e-4 + round as f64 * 5e-6;
        let r = c.ok(json!({"cmd": "step", "value": v}));
        let described: f64 = r["reference"]
            .as_str()
            .and_then(|d| d.strip_prefix("step value="))
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{r}"));
        assert!((described - v).abs() < 1e-15, "{r}");
        assert_eq!(h.shared.mode(), Mode::TwoDof);
        let r = c.ok(json!({"cmd": "mode", "mode": "current"}));
        assert_eq!(r["reference"], "hold");
        c.ok(json!({"cmd": "step", "value": 1.5}));
        c.ok(json!({"cmd": "stop"}));
        assert_eq!(h.shared.mode(), Mode::Off);
        assert_eq!(c.status()["reference"], "off");
    }
    // The loop really follows: the reference reaches the samples.
    let mut c = h.conn();
    c.ok(json!({"cmd": "mode", "mode": "current"}));
    c.ok(json!({"cmd": "step", "value": 2.0}));
    h.wait_cycles(3);
    assert_eq!(h.shared.last.load().reference, 2.0);
    c.ok(json!({"cmd": "mode", "mode": "pi"}));
    c.ok(json!({"cmd": "gains", "kp": 2.0e4, "ki": 1.0e5}));
    let s = c.status();
    assert_eq!(
        s["gains"],
        json!({"kp": 2.0e4, "ki": 1.0e5, "ff_lead_s": 0.0})
    );
    c.ok(json!({"cmd": "sine", "offset": 2e-4, "amplitude": 1e-4, "frequency": 2.0}));
    c.ok(json!({"cmd": "hold"}));
    assert_eq!(c.status()["reference"], "hold");
}

#[test]
fn status_has_the_spec_fields() {
    let h = Harness::start();
    let mut c = h.conn();
    h.wait_cycles(50);
    let s = c.status();
    for key in [
        "mode",
        "reference",
        "position",
        "position_filtered",
        "current",
    ] {
        assert!(s.get(key).is_some(), "status lacks {key}: {s}");
    }
    let lp = &s["loop"];
    assert_eq!(lp["rate_hz"], 2000.0);
    assert!(lp["cycles"].as_u64().unwrap() >= 50);
    for k in ["overruns", "missed_periods"] {
        assert!(lp[k].is_u64(), "{k}: {lp}");
    }
    for h in ["wake_latency_us", "cycle_time_us"] {
        for p in ["p50", "p99", "p999", "max"] {
            assert!(lp[h][p].is_f64(), "loop.{h}.{p}: {lp}");
        }
        assert!(lp[h]["max"].as_f64() >= lp[h]["p50"].as_f64());
    }
    for k in ["file", "samples", "dropped", "recording", "error"] {
        assert!(s["log"].get(k).is_some(), "log.{k}: {s}");
    }
    assert_eq!(s["daq"]["backend"], "mock");
    assert!(s["daq"]["faults"]["timeouts"].is_u64());
    for k in ["fifo", "priority", "mlocked", "cpu"] {
        assert!(s["realtime"].get(k).is_some(), "realtime.{k}: {s}");
    }
}

#[test]
fn the_safe_state_resets_the_reference() {
    let h = Harness::start();
    let mut c = h.conn();
    c.ok(json!({"cmd": "mode", "mode": "pi"}));
    c.ok(json!({"cmd": "step", "value": 2e-4}));
    assert_eq!(c.status()["reference"], "step value=2e-4");
    h.daq_faults_until_safe();
    let s = c.status();
    assert_eq!(s["mode"], "off");
    // The backend counts the run of timeouts its fault rule took.
    let rule = msmd::daq::Daq::safe_after_faults(&msmd::daq::mock::MockDaq::new(&h.config));
    let timeouts = s["daq"]["faults"]["timeouts"].as_u64().unwrap();
    assert!(timeouts >= u64::from(rule), "{rule} in a row: {s}");
    assert_eq!(s["reference"], "off");
    assert_eq!(s["safe_state"], true);
    assert_eq!(
        code(&c.req(json!({"cmd": "step", "value": 2e-4}))),
        "not_allowed"
    );
}

#[test]
fn record_reaches_the_recorder() {
    let h = Harness::start();
    let mut c = h.conn();
    let r = c.ok(json!({"cmd": "record", "action": "start"}));
    let f = r["file"].as_str().unwrap().to_string();
    assert!(f.ends_with("run-0.mcap"), "{r}");
    let s = c.status();
    assert_eq!(s["log"]["recording"], true);
    assert_eq!(s["log"]["file"], f.as_str());
    let r = c.ok(json!({"cmd": "record", "action": "rotate"}));
    assert!(r["file"].as_str().unwrap().ends_with("run-1.mcap"));
    let r = c.ok(json!({"cmd": "record", "action": "stop"}));
    assert_eq!(r["file"], Value::Null);
    // The recorder's own refusal reaches the client with its message.
    let r = c.req(json!({"cmd": "record", "action": "rotate"}));
    assert_eq!(code(&r), "internal");
    assert!(r["error"]["message"]
        .as_str()
        .unwrap()
        .contains("nothing to rotate"));
}

#[test]
fn fifty_clients_at_once() {
    let h = Harness::start();
    h.conn().ok(json!({"cmd": "mode", "mode": "2dof"}));
    let path = h.path.clone();
    let (rate, results) = h.rate_during(|| {
        let threads: Vec<_> = (0..50)
            .map(|i| {
                let path = path.clone();
                std::thread::spawn(move || {
                    let mut c = Conn::open(&path);
                    let v = 1e-4 + i as f64 * 1e-6;
                    for k in 0..5 {
                        let r = c.req(json!({"cmd": "status", "id": [i, k]}));
                        assert_eq!(r["id"], json!([i, k]));
                        let r = c.req(json!({"cmd": "step", "value": v, "id": i}));
                        assert_eq!(r["ok"], true, "{r}");
                        assert_eq!(r["id"], i);
                    }
                    v
                })
            })
            .collect();
        threads
            .into_iter()
            .map(|t| t.join().unwrap())
            .collect::<Vec<f64>>()
    });
    assert_eq!(results.len(), 50);
    assert_eq!(h.applied(), 1 + 250);
    assert!(rate > h.min_rate(), "the loop ran at {rate} Hz");
}

#[test]
fn a_full_access_client_beyond_the_limit_takes_the_longest_idle_place() {
    let h = Harness::with(
        |_| {},
        |ctx| {
            ctx.max_clients = 3;
            ctx.apply_timeout = Duration::from_secs(20);
        },
        Options::default(),
    );
    let mut open: Vec<Conn> = (0..3).map(|_| h.conn()).collect();
    for c in &mut open {
        c.status();
        std::thread::sleep(Duration::from_millis(20));
    }
    open[0].status();
    std::thread::sleep(Duration::from_millis(20));
    open[2].status();
    open[0].status();
    // open[1] has been idle longest: its place goes to the newcomer.
    let mut extra = h.conn();
    assert_eq!(extra.status()["clients"], 3);
    let r = open[1].read().expect("the evicted client is told why");
    assert_eq!(code(&r), "busy");
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("make room"),
        "{r}"
    );
    assert!(open[1].read().is_none(), "the evicted client is closed");
    open[0].status();
    open[2].status();
    // A client whose command is being applied is not evicted, even when it has
    // been idle longest: with the loop paused, open[0]'s command waits for it
    // while the others ask for something and two more clients come.
    h.control.paused.store(true, SeqCst);
    open[0].send_raw(r#"{"cmd":"gains","kp":1.0,"ki":1.0,"id":"applying"}"#);
    // Time for the server to read it and queue it (the loop cannot apply it).
    std::thread::sleep(Duration::from_millis(500));
    open[2].status();
    extra.status();
    let mut more: Vec<Conn> = (0..2).map(|_| h.conn()).collect();
    std::thread::sleep(Duration::from_millis(50));
    h.control.paused.store(false, SeqCst);
    let r = open[0].read().unwrap();
    assert_eq!(r["id"], "applying", "{r}");
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(code(&open[2].read().unwrap()), "busy");
    assert_eq!(code(&extra.read().unwrap()), "busy");
    for c in &mut more {
        assert_eq!(c.status()["clients"], 3);
    }
}

#[test]
fn read_only_clients_beyond_their_share_get_busy_and_the_client_shows_it() {
    let h = Harness::read_only(|ctx| {
        ctx.max_clients = 4;
        ctx.reserved_full = 2;
    });
    let mut open: Vec<Conn> = (0..2).map(|_| h.conn()).collect();
    for c in &mut open {
        c.status();
    }
    let mut extra = h.conn();
    let r = extra.read().expect("a refusal line");
    assert_eq!(code(&r), "busy");
    let m = r["error"]["message"].as_str().unwrap();
    assert!(m.contains("read-only") && m.contains("2 of the 4"), "{m}");
    assert!(extra.read().is_none(), "the extra client is closed");
    // The library client, its request written after the daemon closed: the
    // refusal, not a broken pipe.
    let mut c = Client::connect(&h.path).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let e = c.request(&json!({"cmd": "status"})).unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::Busy), "{e}");
    assert!(e.to_string().contains("read-only"), "{e}");
    // A freed place is taken again.
    drop(open.pop());
    let t0 = Instant::now();
    loop {
        let mut c = h.conn();
        c.send_raw(r#"{"cmd":"status"}"#);
        if c.read().unwrap()["ok"] == true {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the place never freed"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn a_full_queue_is_busy_and_a_hung_loop_is_internal() {
    let h = Harness::with(
        |_| {},
        |ctx| ctx.apply_timeout = Duration::from_millis(200),
        Options {
            queue: 2,
            ..Default::default()
        },
    );
    h.control.paused.store(true, SeqCst);
    std::thread::sleep(Duration::from_millis(5));
    let mut c = h.conn();
    for _ in 0..2 {
        let t0 = Instant::now();
        let r = c.req(json!({"cmd": "gains", "kp": 1.0, "ki": 1.0}));
        assert_eq!(code(&r), "internal", "{r}");
        assert!(t0.elapsed() >= Duration::from_millis(200));
    }
    let r = c.req(json!({"cmd": "gains", "kp": 1.0, "ki": 1.0}));
    assert_eq!(code(&r), "busy", "{r}");
    h.control.paused.store(false, SeqCst);
    h.wait_cycles(3);
    assert_eq!(h.popped(), 2, "the refused command was queued");
}

#[test]
fn subscribe_decimates_to_the_rate() {
    let h = Harness::start();
    let mut c = h.conn();
    let r = c.ok(json!({"cmd": "subscribe", "rate_hz": 100, "id": 9}));
    assert_eq!(r["id"], 9);
    let t0 = Instant::now();
    let c0 = h.shared.cycles.load(SeqCst);
    let mut seqs = Vec::new();
    while t0.elapsed() < Duration::from_secs(1) {
        let v = c.read().unwrap();
        let s = &v["sample"];
        assert!(s["mode"].is_string(), "{v}");
        for k in [
            "seq",
            "t",
            "reference",
            "position",
            "position_filtered",
            "error",
            "u_ff",
            "u_pi",
            "current",
            "flags",
            "wake_latency_us",
            "cycle_time_us",
            "log_time_ns",
        ] {
            assert!(s.get(k).is_some(), "sample lacks {k}: {v}");
        }
        seqs.push(s["seq"].as_u64().unwrap());
    }
    let cycles = h.shared.cycles.load(SeqCst) - c0;
    let gaps: Vec<u64> = seqs.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(gaps.iter().all(|&g| g == 20), "gaps {gaps:?}");
    // One sample per 20 loop cycles (2 kHz / 100 Hz), however fast the loop ran.
    let expected = cycles as f64 / 20.0;
    assert!(
        (seqs.len() as f64 - expected).abs() <= 3.0,
        "{} samples in {cycles} cycles",
        seqs.len()
    );
    // Requests still work on a subscribed connection.
    c.send_raw(r#"{"cmd":"status","id":"s"}"#);
    let t0 = Instant::now();
    loop {
        let v = c.read().unwrap();
        if v.get("sample").is_none() {
            assert_eq!(v["id"], "s");
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(2));
    }
    // The blocking client's iterator sees the same stream.
    let sub = Client::connect(&h.path).unwrap().subscribe(50.0).unwrap();
    let got: Vec<_> = sub.take(5).map(|s| s.unwrap().seq).collect();
    assert!(got.windows(2).all(|w| w[1] - w[0] == 40), "{got:?}");
}

#[test]
fn an_over_long_line_is_refused_and_closes() {
    let h = Harness::start();
    // Exactly the limit is fine.
    let mut c = h.conn();
    let pad = 64 * 1024 - r#"{"cmd":"status","id":""}"#.len();
    let line = format!(r#"{{"cmd":"status","id":"{}"}}"#, "x".repeat(pad));
    assert_eq!(line.len(), 64 * 1024);
    let r = c.raw(&line);
    assert_eq!(r["ok"], true);
    // One byte more is not.
    let line = format!(r#"{{"cmd":"status","id":"{}"}}"#, "x".repeat(pad + 1));
    let r = c.raw(&line);
    assert_eq!(code(&r), "invalid_argument");
    assert!(c.read().is_none(), "the connection stays open");
    // Without a newline at all, too.
    let mut c = h.conn();
    let _ = c.writer.write_all(&vec![b' '; 200 * 1024]);
    let r = c.read().unwrap();
    assert_eq!(code(&r), "invalid_argument");
    assert!(c.read().is_none());
    h.conn().status();
}

#[test]
fn readonly_group_members_get_status_and_subscribe_only() {
    let h = Harness::read_only(|_| {});
    let mut c = h.conn();
    let popped = h.popped();
    for req in [
        json!({"cmd": "mode", "mode": "pi"}),
        json!({"cmd": "stop"}),
        json!({"cmd": "hold"}),
        json!({"cmd": "gains", "kp": 1.0, "ki": 1.0}),
        json!({"cmd": "record", "action": "start"}),
    ] {
        let r = c.req(req.clone());
        assert_eq!(code(&r), "not_allowed", "{req} → {r}");
        assert!(r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("read-only"));
    }
    assert_eq!(h.popped(), popped);
    assert!(!msmd::log::RecorderControl::status(&*h.recorder).recording);
    c.status();
    c.ok(json!({"cmd": "subscribe", "rate_hz": 10}));
    assert!(c.read().unwrap().get("sample").is_some());
}

#[test]
fn the_client_reports_the_daemons_code_and_message() {
    let h = Harness::start();
    let mut c = Client::connect(&h.path).unwrap();
    let e = c
        .request(&json!({"cmd": "step", "value": 1e-4}))
        .unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::NotAllowed));
    assert!(e.to_string().contains("mode is off"), "{e}");
    let s = c.request(&json!({"cmd": "status"})).unwrap();
    assert_eq!(s["mode"], "off");
    let e = Client::connect(h.dir.path().join("nothing.sock"))
        .err()
        .unwrap();
    assert!(matches!(e, ClientError::Connect { .. }), "{e}");
    let text = e.to_string();
    assert!(
        text.contains("nothing.sock") && text.contains("no msmd answers"),
        "{text}"
    );
    assert!(
        text.contains("systemctl start msmd"),
        "says how to start one: {text}"
    );
}

fn socket_cfg(dir: &std::path::Path) -> SocketConfig {
    SocketConfig {
        path: dir.join("sub/dir/msmd.sock"),
        ..SocketConfig::default()
    }
}

#[test]
fn bind_creates_the_directory_and_applies_mode_and_group() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = socket_cfg(dir.path());
    let l = bind(&cfg).unwrap();
    let meta = std::fs::metadata(&cfg.path).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o660);
    drop(l);
    cfg.mode = "0600".into();
    let daemon = nix::unistd::Group::from_name("daemon")
        .unwrap()
        .expect("group daemon");
    cfg.group = "daemon".into();
    let _l = bind(&cfg).unwrap();
    let meta = std::fs::metadata(&cfg.path).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o600);
    assert_eq!(meta.gid(), daemon.gid.as_raw());
}

#[test]
fn bind_refuses_bad_groups_modes_and_foreign_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = socket_cfg(dir.path());
    cfg.group = "no-such-group-msmd".into();
    let e = bind(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("no-such-group-msmd") && e.contains("socket.group"),
        "{e}"
    );
    let mut cfg = socket_cfg(dir.path());
    cfg.mode = "rw-rw----".into();
    let e = bind(&cfg).unwrap_err().to_string();
    assert!(e.contains("socket.mode"), "{e}");
    let cfg = SocketConfig {
        path: dir.path().join("plain-file"),
        ..SocketConfig::default()
    };
    std::fs::write(&cfg.path, "keep me").unwrap();
    let e = bind(&cfg).unwrap_err().to_string();
    assert!(e.contains("not a socket"), "{e}");
    assert_eq!(std::fs::read_to_string(&cfg.path).unwrap(), "keep me");
}

/// The `name` events inotify reported for `dir` since `fd` began watching it.
fn inotify_events(fd: i32, name: &str) -> Vec<u32> {
    let mut buf = [0u8; 64 * 1024];
    let mut masks = Vec::new();
    loop {
        // SAFETY: reading into a buffer of the given length.
        let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
        if n <= 0 {
            return masks;
        }
        let mut at = 0;
        while at + 16 <= n as usize {
            let word = |i: usize| u32::from_ne_bytes(buf[at + i..at + i + 4].try_into().unwrap());
            let (mask, len) = (word(4), word(12) as usize);
            let raw = &buf[at + 16..at + 16 + len];
            let end = raw.iter().position(|&b| b == 0).unwrap_or(len);
            if &raw[..end] == name.as_bytes() {
                masks.push(mask);
            }
            at += 16 + len;
        }
    }
}

#[test]
fn the_socket_appears_at_its_path_only_once_its_mode_and_group_are_set() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = socket_cfg(dir.path());
    cfg.mode = "0640".into();
    cfg.group = "daemon".into();
    let parent = cfg.path.parent().unwrap();
    std::fs::create_dir_all(parent).unwrap();
    let cpath = std::ffi::CString::new(parent.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: plain inotify calls on a descriptor this test owns.
    let fd = unsafe { libc::inotify_init1(libc::IN_NONBLOCK | libc::IN_CLOEXEC) };
    assert!(fd >= 0);
    let wd = unsafe {
        libc::inotify_add_watch(
            fd,
            cpath.as_ptr(),
            libc::IN_CREATE | libc::IN_MOVED_TO | libc::IN_ATTRIB,
        )
    };
    assert!(wd >= 0);
    let _l = bind(&cfg).unwrap();
    let masks = inotify_events(fd, "msmd.sock");
    unsafe { libc::close(fd) };
    // It arrives whole (renamed into place, or linked where renameat2 cannot
    // refuse to replace) and is never changed after: nobody could reach it with
    // the mode the umask gave it.
    assert!(
        matches!(masks.first(), Some(m) if m & (libc::IN_MOVED_TO | libc::IN_CREATE) != 0),
        "{masks:x?}"
    );
    assert!(
        masks.iter().all(|m| m & libc::IN_ATTRIB == 0),
        "mode or group changed after the socket appeared: {masks:x?}"
    );
    let meta = std::fs::metadata(&cfg.path).unwrap();
    assert_eq!(meta.permissions().mode() & 0o7777, 0o640);
    let daemon = nix::unistd::Group::from_name("daemon").unwrap().unwrap();
    assert_eq!(meta.gid(), daemon.gid.as_raw());
    let names: Vec<_> = std::fs::read_dir(parent)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["msmd.sock"], "the private directory is left behind");
}

#[test]
fn bind_never_follows_a_symlink_swapped_in_at_the_path() {
    use std::sync::atomic::AtomicBool;
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim");
    std::fs::write(&victim, "keep me").unwrap();
    std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
    let gid0 = std::fs::metadata(&victim).unwrap().gid();
    let mut cfg = socket_cfg(dir.path());
    cfg.mode = "0666".into();
    cfg.group = "daemon".into();
    let parent = cfg.path.parent().unwrap().to_path_buf();
    std::fs::create_dir_all(&parent).unwrap();
    // Planted before: refused, named, left as it is.
    std::os::unix::fs::symlink(&victim, &cfg.path).unwrap();
    let e = bind(&cfg).unwrap_err().to_string();
    assert!(e.contains("symbolic link") && e.contains("victim"), "{e}");
    assert_eq!(std::fs::read_link(&cfg.path).unwrap(), victim);
    std::fs::remove_file(&cfg.path).unwrap();
    // Swapped in while binding: an attacker that keeps renaming a symlink onto
    // the path and removing it again.
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let attacker = {
        let (stop, victim, path) = (stop.clone(), victim.clone(), cfg.path.clone());
        let tmp = parent.join("planted");
        std::thread::spawn(move || {
            let mut swaps = 0u64;
            while !stop.load(SeqCst) {
                let _ = std::os::unix::fs::symlink(&victim, &tmp);
                if std::fs::rename(&tmp, &path).is_ok() {
                    swaps += 1;
                }
                let _ = std::fs::remove_file(&path);
            }
            swaps
        })
    };
    let (mut bound, mut refused) = (0, 0);
    for _ in 0..300 {
        match bind(&cfg) {
            Ok(l) => {
                bound += 1;
                drop(l);
            }
            Err(_) => refused += 1,
        }
    }
    stop.store(true, SeqCst);
    let swaps = attacker.join().unwrap();
    println!("{bound} bound, {refused} refused, {swaps} symlinks swapped in");
    let meta = std::fs::metadata(&victim).unwrap();
    assert_eq!(
        meta.permissions().mode() & 0o7777,
        0o600,
        "the victim was chmodded"
    );
    assert_eq!(meta.gid(), gid0, "the victim was chowned");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep me");
    let left: Vec<_> = std::fs::read_dir(&parent)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".msmd-"))
        .collect();
    assert!(left.is_empty(), "private directories left behind: {left:?}");
}

#[test]
fn a_stale_socket_is_removed_and_a_live_daemon_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = socket_cfg(dir.path());
    // A daemon that died: its socket file remains, nobody accepts.
    std::fs::create_dir_all(cfg.path.parent().unwrap()).unwrap();
    drop(std::os::unix::net::UnixListener::bind(&cfg.path).unwrap());
    assert!(cfg.path.exists());
    let live = bind(&cfg).expect("the stale socket is replaced");
    // A second daemon on the same path while the first is live.
    let e = bind(&cfg).unwrap_err().to_string();
    assert!(e.contains("another daemon is live"), "{e}");
    // The first one's socket was left alone: it still accepts.
    let _c = std::os::unix::net::UnixStream::connect(&cfg.path).unwrap();
    let (_s, _) = {
        live.set_nonblocking(false).unwrap();
        live.accept().unwrap()
    };
}

#[test]
fn the_server_stops_on_shutdown() {
    let h = Harness::start();
    let mut c = h.conn();
    c.status();
    let path = h.path.clone();
    drop(h);
    assert!(
        c.read().is_none(),
        "open connections are closed at shutdown"
    );
    assert!(!path.exists(), "the socket file is removed at shutdown");
}

/// SO_PEERCRED: the peer's uid and pid are logged with each motion command.
#[test]
fn motion_commands_log_the_peer() {
    #[derive(Clone, Default)]
    struct Buffer(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);
    impl Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buf = Buffer::default();
    let writer = buf.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .finish();
    tracing::subscriber::set_global_default(subscriber).unwrap();
    let h = Harness::start();
    let mut c = h.conn();
    c.ok(json!({"cmd": "mode", "mode": "pi"}));
    let text = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
    let line = text
        .lines()
        .find(|l| l.contains("command queued") && l.contains(r#""mode":"pi""#))
        .unwrap_or_else(|| panic!("no log line for the command in {text}"));
    let uid = nix::unistd::getuid().as_raw();
    let pid = std::process::id();
    assert!(line.contains(&format!("uid={uid}")), "{line}");
    assert!(line.contains(&format!("pid=Some({pid})")), "{line}");
}

/// Round-trip times as a client sees them (printed; bounds are loose sanity
/// checks for a shared machine, not a benchmark).
#[test]
fn request_latency() {
    let h = Harness::start();
    let mut c = Client::connect(&h.path).unwrap();
    c.request(&json!({"cmd": "mode", "mode": "2dof"})).unwrap();
    let mut measure = |req: Value, n: usize| {
        let mut t: Vec<f64> = (0..n)
            .map(|_| {
                let t0 = Instant::now();
                c.request(&req).unwrap();
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        t.sort_by(f64::total_cmp);
        (t[n / 2], t[n * 99 / 100])
    };
    let (s50, s99) = measure(json!({"cmd": "status"}), 500);
    let (m50, m99) = measure(json!({"cmd": "step", "value": 2e-4}), 200);
    println!("status round trip: p50 {s50:.3} ms, p99 {s99:.3} ms");
    println!("step round trip (applied by the loop): p50 {m50:.3} ms, p99 {m99:.3} ms");
    // A motion command waits for two loop cycles (1 ms at 2 kHz) at least.
    assert!(
        m50 >= 1.0,
        "a step was confirmed before the loop could apply it"
    );
    assert!(s99 < 50.0 && m99 < 100.0);
}

#[test]
fn an_unknown_readonly_group_is_named() {
    let mut cfg = msmd::config::Config::default();
    cfg.socket.readonly_group = "no-such-group-msmd".into();
    let daq = Box::new(msmd::daq::mock::MockDaq::new(&cfg));
    let ports = msmd::rt::LoopHarness::new(&cfg, daq, msmd::rt::PortSizes::OFFLINE).ports;
    let (live, _) = tokio::sync::broadcast::channel(4);
    let recorder = std::sync::Arc::new(common::ipc::TestRecorder::default());
    let e = msmd::ipc::ServerContext::new(
        cfg,
        ports.shared,
        msmd::rt::shared::CommandSender::new(ports.commands),
        ports.model,
        recorder,
        live,
    )
    .err()
    .expect("refused");
    let e = e.to_string();
    assert!(
        e.contains("no-such-group-msmd") && e.contains("socket.readonly_group"),
        "{e}"
    );
}
