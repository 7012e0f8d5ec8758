//! `msmctl foxglove` against a real `msmd` (mock backend) as processes: a client the
//! project did not write (`@foxglove/ws-protocol`'s FoxgloveClient over `ws`, decoding with
//! `@foxglove/rosmsg`, tests/foxglove/client.js) once per subprotocol, checked against the
//! daemon's MCAP; and WebSocket clients of our own for the handshake, a stuck client and the
//! decimation.
//!
//! The node client needs `node` and `npm ci --prefix tests/foxglove`; without them the two
//! tests that use it say so and pass, unless CI=true, where they fail.

mod common;

use common::daemon::Daemon;
use msmd::log::reader::LogReader;
use msmd::sample::Sample;
use serde_json::{json, Value};
use std::collections::{BTreeSet, HashMap};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::{self, ClientRequestBuilder, Message, WebSocket};

/// The daemon runs at 2 kHz and loses samples for a subscriber that falls behind: one
/// daemon and bridge at a time keeps the machine's two cores for them.
static FULL_RATE: Mutex<()> = Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    FULL_RATE.lock().unwrap_or_else(|e| e.into_inner())
}

/// A running `msmctl foxglove` on a kernel-chosen loopback port.
struct Bridge {
    child: Option<Child>,
    addr: SocketAddr,
    stderr: Arc<Mutex<String>>,
}

impl Bridge {
    fn start(socket: &Path, args: &[&str]) -> Bridge {
        Bridge::spawn(Command::new(env!("CARGO_BIN_EXE_msmctl")), socket, args)
    }

    /// `cmd` runs `msmctl` (itself or through a wrapper like setpriv).
    fn spawn(mut cmd: Command, socket: &Path, args: &[&str]) -> Bridge {
        let mut child = cmd
            .arg("foxglove")
            .arg("--socket")
            .arg(socket)
            .args(["--listen", "127.0.0.1:0"])
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = Arc::new(Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let err = child.stderr.take().unwrap();
        let buf = stderr.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines() {
                let Ok(line) = line else { break };
                if let Some(rest) = line.split("listening on ws://").nth(1) {
                    let addr = rest.split_whitespace().next().unwrap_or("").to_string();
                    let _ = tx.send(addr);
                }
                let mut b = buf.lock().unwrap();
                b.push_str(&line);
                b.push('\n');
            }
        });
        let addr = match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(a) => a.parse().unwrap(),
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                panic!(
                    "msmctl foxglove did not start listening:\n{}",
                    stderr.lock().unwrap()
                );
            }
        };
        Bridge {
            child: Some(child),
            addr,
            stderr,
        }
    }

    fn url(&self) -> String {
        format!("ws://{}/", self.addr)
    }

    /// SIGTERM; the exit code.
    fn stop(&mut self) -> Option<i32> {
        let mut c = self.child.take()?;
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) {
            if let Some(s) = c.try_wait().unwrap() {
                return s.code();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = c.kill();
        c.wait().unwrap().code()
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// tests/foxglove with its node_modules, or `None` (with a notice) outside CI.
fn node_client_dir() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/foxglove");
    let node = Command::new("node")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    let missing: Vec<&str> = [
        "@foxglove/ws-protocol",
        "@foxglove/rosmsg",
        "@foxglove/rosmsg-serialization",
        "ws",
    ]
    .into_iter()
    .filter(|m| {
        !dir.join("node_modules")
            .join(m)
            .join("package.json")
            .exists()
    })
    .collect();
    let why = if !node {
        "node is not installed".to_string()
    } else if !missing.is_empty() {
        format!("tests/foxglove/node_modules lacks {}", missing.join(", "))
    } else {
        return Some(dir);
    };
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{why}: CI must run `npm ci --prefix tests/foxglove` (with node and npm installed)");
    }
    eprintln!("skipped: {why} (outside CI; install node and run `npm ci --prefix tests/foxglove`)");
    None
}

/// Run the node client; its summary.
fn node_client(
    dir: &Path,
    url: &str,
    subprotocol: &str,
    seconds: u32,
    out: &Path,
    set: Option<Value>,
) -> Value {
    let mut cmd = Command::new("node");
    cmd.current_dir(dir)
        .arg("client.js")
        .arg(url)
        .arg(subprotocol)
        .arg(seconds.to_string())
        .arg(out);
    if let Some(set) = set {
        cmd.arg(set.to_string());
    }
    let o = cmd.stderr(Stdio::piped()).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let summary: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
        panic!(
            "node client printed no summary ({e}); status {:?}\nstdout:\n{stdout}\nstderr:\n{}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
        )
    });
    assert!(
        o.status.success() && summary["errors"].as_array().unwrap().is_empty(),
        "node client failed ({:?}): {}\nstderr:\n{}",
        o.status,
        summary["errors"],
        String::from_utf8_lossy(&o.stderr)
    );
    summary
}

/// Every cycle the bridge reported lost between the daemon and itself.
fn lost_upstream(events: &[Value]) -> BTreeSet<u64> {
    let mut lost = BTreeSet::new();
    for e in events.iter().filter(|e| e["event"] == "samples_lost") {
        let a = e["cycles"][0].as_u64().unwrap();
        let b = e["cycles"][1].as_u64().unwrap();
        lost.extend(a..=b);
    }
    lost
}

fn f32_of(v: &Value, k: &str) -> f32 {
    v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}")) as f32
}

/// The client's decoded samples against the MCAP's of the same seqs; returns (samples,
/// seq span, cycles lost upstream, rate on the samples' own time, rate on the message
/// timestamps).
fn check_against_log(out: &Path, summary: &Value, log: &Path) -> (usize, u64, usize, f64, f64) {
    let lines: Vec<Value> = std::fs::read_to_string(out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() > 1000, "only {} samples", lines.len());
    let seq = |v: &Value| v["seq"].as_str().unwrap().parse::<u64>().unwrap();
    let ts = |v: &Value| v["timestamp_ns"].as_str().unwrap().parse::<u64>().unwrap();
    let (first, last) = (&lines[0], &lines[lines.len() - 1]);
    let span = seq(last) - seq(first);
    // Every missing seq is one the bridge reported lost upstream (the daemon's socket queue
    // drops for a reader that falls behind); the bridge itself dropped none.
    let lost = lost_upstream(summary["events"].as_array().unwrap());
    for w in lines.windows(2) {
        let (p, q) = (seq(&w[0]), seq(&w[1]));
        assert!(q > p, "seq went from {p} to {q}");
        for missing in p + 1..q {
            assert!(
                lost.contains(&missing),
                "seq {missing} is missing between {p} and {q} and the bridge did not report it lost"
            );
        }
    }
    // What the bridge received it delivered, every one. The daemon's socket drops for a
    // subscriber that is not scheduled in time (its queue holds 32 ms at 2 kHz): on a loaded
    // machine some cycles never reach the bridge; they are named on /msm/event and must stay
    // a minority.
    let lost_here = lost.range(seq(first)..=seq(last)).count();
    assert_eq!(
        lines.len() + lost_here,
        (span + 1) as usize,
        "{} samples + {lost_here} lost upstream over {} cycles",
        lines.len(),
        span + 1
    );
    assert!(
        lost_here * 5 < lines.len(),
        "msmd's socket lost {lost_here} of {} samples",
        span + 1
    );
    // 2000/s on the samples' own time (t = seq / rate), every cycle accounted for above.
    let dt = last["t"].as_f64().unwrap() - first["t"].as_f64().unwrap();
    let rate_t = (lines.len() + lost_here - 1) as f64 / dt;
    assert!(
        (rate_t - 2000.0).abs() <= 20.0,
        "{span} cycles in {dt} s of sample time: {rate_t} Hz"
    );
    let rate_wall = (lines.len() - 1) as f64 / ((ts(last) - ts(first)) as f64 * 1e-9);
    let clients = summary["status"]["bridge"]["clients"].as_array().unwrap();
    assert_eq!(clients.len(), 1, "{}", summary["status"]);
    assert_eq!(
        clients[0]["dropped_samples"], 0,
        "the bridge dropped samples for a reading client: {}",
        clients[0]
    );
    // The values are the daemon's, bit for bit.
    let wanted: HashMap<u64, &Value> = lines.iter().map(|v| (seq(v), v)).collect();
    let mut found = 0;
    for s in LogReader::open(log).unwrap().samples() {
        let s: Sample = s.unwrap();
        let Some(v) = wanted.get(&s.seq) else {
            continue;
        };
        found += 1;
        let ctx = format!("seq {}: client {v} vs log {s:?}", s.seq);
        assert_eq!(v["t"].as_f64().unwrap(), s.t, "{ctx}");
        assert_eq!(v["mode"].as_u64().unwrap(), s.mode as u64, "{ctx}");
        assert_eq!(v["flags"].as_u64().unwrap(), s.flags as u64, "{ctx}");
        for (k, x) in [
            ("reference", s.reference),
            ("position", s.position),
            ("position_filtered", s.position_filtered),
            ("error", s.error),
            ("u_ff", s.u_ff),
            ("u_pi", s.u_pi),
            ("current", s.current),
            ("wake_latency_us", s.wake_latency_us),
            ("cycle_time_us", s.cycle_time_us),
        ] {
            assert_eq!(f32_of(v, k).to_bits(), x.to_bits(), "{k}: {ctx}");
        }
        assert_eq!(ts(v), s.log_time_ns, "message timestamp: {ctx}");
    }
    assert_eq!(
        found,
        lines.len(),
        "samples the client got that the log lacks"
    );
    (lines.len(), span, lost_here, rate_t, rate_wall)
}

fn kp_of(d: &Daemon) -> f64 {
    d.req(r#"{"cmd":"status"}"#)["gains"]["kp"]
        .as_f64()
        .unwrap()
}

fn run_node_case(subprotocol: &str, allow_commands: bool) {
    let Some(dir) = node_client_dir() else {
        return;
    };
    let _one = one_at_a_time();
    let mut d = Daemon::start("");
    for req in [
        r#"{"cmd":"mode","mode":"2dof"}"#,
        r#"{"cmd":"sine","offset":2e-4,"amplitude":1e-4,"frequency":1.0}"#,
    ] {
        let r = d.req(req);
        assert_eq!(r["ok"], true, "{req}: {r}");
    }
    let kp0 = kp_of(&d);
    let args: &[&str] = if allow_commands {
        &["--allow-commands"]
    } else {
        &[]
    };
    let mut bridge = Bridge::start(&d.socket, args);
    let out = d.dir.path().join("client.jsonl");
    let kp1 = kp0 + 1234.5;
    let summary = node_client(
        &dir,
        &bridge.url(),
        subprotocol,
        3,
        &out,
        Some(json!({"name": "/gains/kp", "value": kp1})),
    );
    assert_eq!(summary["subprotocol"], subprotocol, "{}", summary);
    let topics: Vec<&str> = summary["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["topic"].as_str().unwrap())
        .collect();
    assert_eq!(topics, ["/msm/sample", "/msm/event", "/msm/status"]);
    let ch = &summary["channels"][0];
    assert_eq!(ch["encoding"], "ros1");
    assert_eq!(ch["schemaName"], "msmd/Sample");
    assert_eq!(ch["schemaEncoding"], "ros1msg");
    let caps = &summary["serverInfo"]["capabilities"];
    assert!(
        caps.as_array().unwrap().contains(&json!("parameters")),
        "{caps}"
    );

    // The parameter write: refused without --allow-commands, applied with it.
    let reply = summary["parameterReplies"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["id"] == "set-1")
        .unwrap_or_else(|| panic!("no reply to the setParameters: {summary}"));
    let replied_kp = reply["parameters"][0]["value"].as_f64().unwrap();
    let statuses = summary["statusMessages"].as_array().unwrap();
    let kp_now = kp_of(&d);
    if allow_commands {
        assert_eq!(kp_now, kp1, "the daemon's kp after an allowed write");
        assert_eq!(replied_kp, kp1, "{reply}");
        assert!(
            statuses
                .iter()
                .any(|s| s["level"] == 0 && s["message"].as_str().unwrap().contains("applied")),
            "{statuses:?}"
        );
        assert!(
            summary["events"]
                .as_array()
                .unwrap()
                .iter()
                .any(|e| e["event"] == "bridge_command"),
            "no event for the forwarded command"
        );
    } else {
        assert_eq!(kp_now, kp0, "a refused write changed the daemon's kp");
        assert_eq!(replied_kp, kp0, "{reply}");
        let refusal = statuses
            .iter()
            .find(|s| s["level"] == 2)
            .unwrap_or_else(|| panic!("no error status for the refused write: {statuses:?}"));
        let m = refusal["message"].as_str().unwrap();
        assert!(
            m.contains("--allow-commands") && m.contains("/gains/kp"),
            "{m}"
        );
    }

    assert_eq!(bridge.stop(), Some(0), "{}", bridge.stderr.lock().unwrap());
    let (code, err) = d.terminate();
    assert_eq!(code, Some(0), "{err}");
    let logs = d.logs();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let (n, span, lost, rate_t, rate_wall) = check_against_log(&out, &summary, &logs[0]);
    println!(
        "{subprotocol}: {n} samples over {span} cycles ({lost} lost by msmd's socket before the \
         bridge), {rate_t:.1} Hz on the samples' time, {rate_wall:.1} Hz on their timestamps"
    );
}

#[test]
fn a_foxglove_websocket_v1_client_gets_every_sample_and_its_write_is_refused() {
    run_node_case("foxglove.websocket.v1", false);
}

#[test]
fn a_foxglove_sdk_v1_client_gets_every_sample_and_its_write_is_applied() {
    run_node_case("foxglove.sdk.v1", true);
}

/// Our own WebSocket client: the handshake with `subprotocol`, then the advertised
/// channels.
struct Ws {
    ws: WebSocket<TcpStream>,
    channels: HashMap<String, u32>,
    texts: Vec<Value>,
}

impl Ws {
    fn over(stream: TcpStream, addr: SocketAddr, subprotocol: &str) -> Ws {
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        let req = ClientRequestBuilder::new(format!("ws://{addr}/").parse().unwrap())
            .with_sub_protocol(subprotocol);
        let (ws, resp) = tungstenite::client(req, stream).unwrap();
        assert_eq!(
            resp.headers()["sec-websocket-protocol"],
            subprotocol,
            "the answered subprotocol"
        );
        let mut me = Ws {
            ws,
            channels: HashMap::new(),
            texts: Vec::new(),
        };
        while me.channels.is_empty() {
            if let Message::Text(t) = me.ws.read().unwrap() {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "advertise" {
                    for c in v["channels"].as_array().unwrap() {
                        me.channels.insert(
                            c["topic"].as_str().unwrap().to_string(),
                            c["id"].as_u64().unwrap() as u32,
                        );
                    }
                }
                me.texts.push(v);
            }
        }
        me
    }

    fn connect(addr: SocketAddr, subprotocol: &str) -> Ws {
        Ws::over(TcpStream::connect(addr).unwrap(), addr, subprotocol)
    }

    fn subscribe(&mut self, sub: u32, topic: &str) {
        let ch = self.channels[topic];
        let m = json!({"op": "subscribe", "subscriptions": [{"id": sub, "channelId": ch}]});
        self.ws.send(Message::Text(m.to_string().into())).unwrap();
    }

    /// The next message-data frame: (subscription, timestamp, payload).
    fn next_data(&mut self) -> (u32, u64, Vec<u8>) {
        loop {
            match self.ws.read().unwrap() {
                Message::Binary(b) => {
                    assert_eq!(b[0], 1, "opcode");
                    let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                    let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
                    return (sub, t, b[13..].to_vec());
                }
                Message::Text(t) => self.texts.push(serde_json::from_str(t.as_str()).unwrap()),
                _ => {}
            }
        }
    }
}

#[test]
fn a_client_offering_neither_subprotocol_gets_http_400_naming_both() {
    let _one = one_at_a_time();
    let d = Daemon::start("");
    let bridge = Bridge::start(&d.socket, &[]);
    let mut s = TcpStream::connect(bridge.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET / HTTP/1.1\r\nHost: {}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\
         Sec-WebSocket-Protocol: foxglove.sdk.v1.1\r\n\r\n",
        bridge.addr
    )
    .unwrap();
    let mut resp = String::new();
    let _ = s.read_to_string(&mut resp);
    assert!(resp.starts_with("HTTP/1.1 400"), "{resp}");
    assert!(
        resp.contains("foxglove.websocket.v1") && resp.contains("foxglove.sdk.v1"),
        "{resp}"
    );
    // Both subprotocols are answered with the one offered.
    for sp in ["foxglove.websocket.v1", "foxglove.sdk.v1"] {
        let ws = Ws::connect(bridge.addr, sp);
        assert_eq!(ws.texts[0]["op"], "serverInfo", "{:?}", ws.texts);
        assert_eq!(ws.channels.len(), 3);
    }
}

/// A TCP connection with a 4 KiB receive buffer: a client that stops reading fills it fast.
fn small_window_stream(addr: SocketAddr) -> TcpStream {
    use std::os::fd::FromRawFd;
    let SocketAddr::V4(v4) = addr else {
        panic!("{addr} is not IPv4")
    };
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_STREAM | libc::SOCK_CLOEXEC, 0);
        assert!(fd >= 0, "socket: {}", std::io::Error::last_os_error());
        let stream = TcpStream::from_raw_fd(fd);
        let size: libc::c_int = 4096;
        let r = libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            &size as *const libc::c_int as *const libc::c_void,
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
        assert_eq!(r, 0, "SO_RCVBUF: {}", std::io::Error::last_os_error());
        let sa = libc::sockaddr_in {
            sin_family: libc::AF_INET as libc::sa_family_t,
            sin_port: v4.port().to_be(),
            sin_addr: libc::in_addr {
                s_addr: u32::from(*v4.ip()).to_be(),
            },
            sin_zero: [0; 8],
        };
        let r = libc::connect(
            fd,
            &sa as *const libc::sockaddr_in as *const libc::sockaddr,
            std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t,
        );
        assert_eq!(r, 0, "connect: {}", std::io::Error::last_os_error());
        stream
    }
}

#[test]
fn a_stuck_client_loses_samples_counted_in_the_status_and_slows_no_one() {
    let _one = one_at_a_time();
    let d = Daemon::start("");
    let bridge = Bridge::start(&d.socket, &["--client-queue", "400"]);
    let mut stuck = Ws::over(
        small_window_stream(bridge.addr),
        bridge.addr,
        "foxglove.sdk.v1",
    );
    stuck.subscribe(1, "/msm/sample");
    // From here on `stuck` never reads.
    let mut ok = Ws::connect(bridge.addr, "foxglove.websocket.v1");
    ok.subscribe(10, "/msm/sample");
    ok.subscribe(11, "/msm/event");
    ok.subscribe(12, "/msm/status");
    let t0 = Instant::now();
    let mut last: Option<u64> = None;
    let mut gaps = Vec::new();
    let mut lost = BTreeSet::new();
    let mut n = 0u64;
    let mut stuck_dropped = 0;
    let mut status = Value::Null;
    // Read until the stuck client has lost samples and 3 s more.
    let mut until: Option<Instant> = None;
    while until.is_none_or(|u| Instant::now() < u) {
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "the stuck client lost nothing in 90 s: {status}"
        );
        let (sub, _, payload) = ok.next_data();
        match sub {
            10 => {
                let s = msmd::log::schema::decode(&payload).unwrap();
                if let Some(p) = last {
                    if s.seq != p + 1 {
                        gaps.push((p, s.seq));
                    }
                }
                last = Some(s.seq);
                n += 1;
            }
            11 => {
                let e: Value = serde_json::from_slice(&payload).unwrap();
                lost.extend(lost_upstream(std::slice::from_ref(&e)));
            }
            12 => {
                status = serde_json::from_slice(&payload).unwrap();
                let clients = status["bridge"]["clients"].as_array().unwrap();
                let of = |sp: &str| {
                    clients
                        .iter()
                        .find(|c| c["subprotocol"] == sp)
                        .unwrap_or_else(|| panic!("no {sp} client in {status}"))
                        .clone()
                };
                stuck_dropped = of("foxglove.sdk.v1")["dropped_samples"].as_u64().unwrap();
                assert_eq!(
                    of("foxglove.websocket.v1")["dropped_samples"],
                    0,
                    "the reading client lost samples: {status}"
                );
                if stuck_dropped > 0 && until.is_none() {
                    until = Some(Instant::now() + Duration::from_secs(3));
                }
            }
            _ => {}
        }
    }
    for (p, q) in &gaps {
        for missing in p + 1..*q {
            assert!(
                lost.contains(&missing),
                "the reading client misses seq {missing} ({p} → {q}), not lost upstream"
            );
        }
    }
    assert!(n > 4000, "the reading client got {n} samples");
    let total = status["bridge"]["samples_dropped"].as_u64().unwrap();
    assert!(total >= stuck_dropped, "{status}");
    println!(
        "stuck client: {stuck_dropped} samples dropped; reading client: {n} samples, {} gaps \
         (all lost upstream)",
        gaps.len()
    );
    drop(stuck);
}

#[test]
fn rate_decimates_and_an_impossible_rate_is_refused_naming_the_flag() {
    let _one = one_at_a_time();
    let d = Daemon::start("");
    let bridge = Bridge::start(&d.socket, &["--rate", "500"]);
    let mut ws = Ws::connect(bridge.addr, "foxglove.websocket.v1");
    ws.subscribe(5, "/msm/sample");
    let mut seqs = Vec::new();
    while seqs.len() < 600 {
        let (sub, _, payload) = ws.next_data();
        assert_eq!(sub, 5);
        seqs.push(msmd::log::schema::decode(&payload).unwrap().seq);
    }
    let steps: Vec<u64> = seqs.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(steps.iter().all(|s| s % 4 == 0), "{steps:?}");
    let fours = steps.iter().filter(|&&s| s == 4).count();
    assert!(fours * 100 >= steps.len() * 95, "{steps:?}");

    let o = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .arg("foxglove")
        .arg("--socket")
        .arg(&d.socket)
        .args(["--listen", "127.0.0.1:0", "--rate", "5000"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("--rate 5000") && err.contains("2000"), "{err}");
}

/// `systemd-analyze`, or `None` (skip, with a notice) when it is missing outside CI.
fn systemd_analyze() -> Option<PathBuf> {
    let found = ["/usr/bin/systemd-analyze", "/bin/systemd-analyze"]
        .into_iter()
        .map(PathBuf::from)
        .find(|p| p.is_file());
    if found.is_none() {
        assert!(
            !std::env::var("CI").is_ok_and(|v| v == "true"),
            "systemd-analyze not found; install Debian's `systemd` package (.ci/run does)"
        );
        eprintln!("skipped: systemd-analyze not found (apt-get install systemd)");
    }
    found
}

#[test]
fn the_bridge_unit_verifies_listens_on_loopback_only_and_has_no_real_time_rights() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(repo.join("systemd/msmd-foxglove.service")).unwrap();
    let has = |line: &str| text.lines().any(|l| l.trim() == line);
    for line in [
        "IPAddressDeny=any",
        "IPAddressAllow=localhost",
        "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6",
        "RestrictRealtime=yes",
        "LimitRTPRIO=0",
        "CapabilityBoundingSet=",
        "AmbientCapabilities=",
        "NoNewPrivileges=yes",
        "DynamicUser=yes",
        "SupplementaryGroups=msmd",
        "ExecStart=/usr/bin/msmctl foxglove --socket /run/msmd/msmd.sock --listen 127.0.0.1:8765",
    ] {
        assert!(has(line), "systemd/msmd-foxglove.service lacks `{line}`");
    }
    for forbidden in [
        "CAP_SYS_NICE",
        "CAP_IPC_LOCK",
        "LimitMEMLOCK",
        "PrivateNetwork=yes",
    ] {
        assert!(
            !text.contains(forbidden),
            "systemd/msmd-foxglove.service has {forbidden}"
        );
    }
    let Some(tool) = systemd_analyze() else {
        return;
    };
    // `verify` checks that the binary exists: point ExecStart at the one just built.
    let dir = tempfile::tempdir().unwrap();
    let unit = dir.path().join("msmd-foxglove.service");
    std::fs::write(
        &unit,
        text.replace(
            "ExecStart=/usr/bin/msmctl ",
            &format!("ExecStart={} ", env!("CARGO_BIN_EXE_msmctl")),
        ),
    )
    .unwrap();
    let o = Command::new(&tool)
        .arg("verify")
        .arg(&unit)
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    let relevant: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("msmd-foxglove"))
        .collect();
    assert!(
        o.status.success() && relevant.is_empty(),
        "systemd-analyze verify: {err}"
    );
    let o = Command::new(&tool)
        .args(["security", "--offline=true"])
        .arg(&unit)
        .current_dir(dir.path())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let exposure: f64 = out
        .lines()
        .find_map(|l| {
            l.split("Overall exposure level for msmd-foxglove.service:")
                .nth(1)
        })
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| {
            panic!(
                "no exposure in:\n{out}\n{}",
                String::from_utf8_lossy(&o.stderr)
            )
        });
    println!("msmd-foxglove.service: exposure {exposure}");
    assert!(exposure <= 2.0, "exposure {exposure}:\n{out}");
}

fn layout_leaves(node: &Value, out: &mut Vec<String>) {
    match node {
        Value::String(s) => out.push(s.clone()),
        Value::Object(o) => {
            layout_leaves(&o["first"], out);
            layout_leaves(&o["second"], out);
        }
        other => panic!("a layout node is a panel id or a split, got {other}"),
    }
}

#[test]
fn the_layout_plots_fields_the_sample_schema_has_and_shows_the_events() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(repo.join("docs/foxglove-layout.json")).unwrap();
    let layout: Value = serde_json::from_str(&text).unwrap();
    let configs = layout["configById"].as_object().unwrap();
    let mut leaves = Vec::new();
    layout_leaves(&layout["layout"], &mut leaves);
    let mut ids: Vec<&String> = configs.keys().collect();
    ids.sort();
    let mut placed: Vec<&String> = leaves.iter().collect();
    placed.sort();
    assert_eq!(ids, placed, "every configured panel is placed, once");
    let fields: BTreeSet<String> = msmd::log::schema::SAMPLE_SCHEMA
        .lines()
        .map(|l| l.split('#').next().unwrap().trim())
        .filter(|l| !l.is_empty() && !l.contains('='))
        .map(|l| l.split_whitespace().nth(1).unwrap().to_string())
        .collect();
    let script_output = layout["userNodes"]
        .as_object()
        .unwrap()
        .values()
        .map(|n| {
            let src = n["sourceCode"].as_str().unwrap();
            let line = src
                .lines()
                .find(|l| l.starts_with("export const output"))
                .unwrap();
            line.split('"').nth(1).unwrap().to_string()
        })
        .collect::<Vec<_>>();
    let mut plotted = BTreeSet::new();
    for (id, cfg) in configs.iter().filter(|(id, _)| id.starts_with("Plot!")) {
        for p in cfg["paths"].as_array().unwrap() {
            let path = p["value"].as_str().unwrap();
            if let Some(f) = path.strip_prefix("/msm/sample.") {
                assert!(
                    fields.contains(f),
                    "{id} plots {path}: msmd/Sample has no {f}"
                );
                plotted.insert(f.to_string());
            } else {
                let topic = path.split('.').next().unwrap();
                assert!(
                    script_output.iter().any(|o| o == topic),
                    "{id} plots {path}, a topic neither the bridge nor a layout script has"
                );
            }
        }
    }
    for f in [
        "reference",
        "position",
        "error",
        "current",
        "u_ff",
        "u_pi",
        "wake_latency_us",
        "cycle_time_us",
    ] {
        assert!(plotted.contains(f), "the layout plots no {f}");
    }
    assert!(
        configs
            .iter()
            .any(|(id, c)| id.starts_with("RawMessages!") && c["topicPath"] == "/msm/event"),
        "no raw-messages panel on /msm/event"
    );
}

impl Ws {
    fn send_json(&mut self, v: Value) {
        self.ws.send(Message::Text(v.to_string().into())).unwrap();
    }

    /// The next text message with `op` == `op`, or panic after 30 s.
    fn next_op(&mut self, op: &str) -> Value {
        if let Some(i) = self.texts.iter().position(|t| t["op"] == op) {
            return self.texts.remove(i);
        }
        let t = Instant::now();
        loop {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "no {op} within 30 s; got {:?}",
                self.texts
            );
            if let Message::Text(t) = self.ws.read().unwrap() {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == op {
                    return v;
                }
                self.texts.push(v);
            }
        }
    }

    /// A service call to /msm/command; the response JSON or the failure message.
    fn call(&mut self, call_id: u32, req: &Value) -> Result<Value, String> {
        let mut b = vec![2u8];
        b.extend_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&call_id.to_le_bytes());
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(b"json");
        b.extend_from_slice(req.to_string().as_bytes());
        self.ws.send(Message::Binary(b.into())).unwrap();
        let t = Instant::now();
        loop {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "no answer to call {call_id}"
            );
            match self.ws.read().unwrap() {
                Message::Binary(b) if b[0] == 3 => {
                    assert_eq!(u32::from_le_bytes(b[5..9].try_into().unwrap()), call_id);
                    let n = u32::from_le_bytes(b[9..13].try_into().unwrap()) as usize;
                    assert_eq!(&b[13..13 + n], b"json");
                    return Ok(serde_json::from_slice(&b[13 + n..]).unwrap());
                }
                Message::Text(t) => {
                    let v: Value = serde_json::from_str(t.as_str()).unwrap();
                    if v["op"] == "serviceCallFailure" && v["callId"] == call_id {
                        return Err(v["message"].as_str().unwrap().to_string());
                    }
                    self.texts.push(v);
                }
                _ => {}
            }
        }
    }
}

#[test]
fn bad_client_messages_get_an_error_status_naming_the_field_and_the_connection_goes_on() {
    let _one = one_at_a_time();
    let d = Daemon::start("");
    let bridge = Bridge::start(&d.socket, &[]);
    let mut ws = Ws::connect(bridge.addr, "foxglove.websocket.v1");
    ws.send_json(json!({"op": "subscribe", "subscriptions": [{"id": 1}]}));
    let s = ws.next_op("status");
    assert_eq!(s["level"], 2);
    assert!(s["message"].as_str().unwrap().contains("channelId"), "{s}");
    ws.ws.send(Message::Text("{not json".into())).unwrap();
    let s = ws.next_op("status");
    assert!(
        s["message"].as_str().unwrap().contains("not valid JSON"),
        "{s}"
    );
    ws.ws
        .send(Message::Binary(vec![2u8, 1, 0, 0, 0, 9].into()))
        .unwrap();
    let s = ws.next_op("status");
    let m = s["message"].as_str().unwrap();
    assert!(m.contains("byte 6") && m.contains("call id"), "{s}");
    ws.send_json(json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 9}]}));
    let s = ws.next_op("status");
    assert!(
        s["message"].as_str().unwrap().contains("no channel 9"),
        "{s}"
    );
    // Commands are refused without --allow-commands, the service too.
    let e = ws
        .call(5, &json!({"cmd": "mode", "mode": "pi"}))
        .unwrap_err();
    assert!(e.contains("--allow-commands"), "{e}");
    assert_eq!(d.req(r#"{"cmd":"status"}"#)["mode"], "off");
    // The connection still works.
    ws.subscribe(2, "/msm/sample");
    let (sub, _, payload) = ws.next_data();
    assert_eq!(sub, 2);
    assert_eq!(payload.len(), msmd::log::schema::SAMPLE_LEN);
}

#[test]
fn commands_through_the_bridge_are_checked_whole_and_the_daemons_refusals_come_back() {
    let _one = one_at_a_time();
    let d = Daemon::start("");
    let bridge = Bridge::start(&d.socket, &["--allow-commands"]);
    let mut ws = Ws::connect(bridge.addr, "foxglove.sdk.v1");
    let before = d.req(r#"{"cmd":"status"}"#);
    ws.send_json(json!({"op": "getParameters", "parameterNames": [], "id": "all"}));
    let p = ws.next_op("parameterValues");
    assert_eq!(p["id"], "all");
    let names: Vec<&str> = p["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["name"].as_str().unwrap())
        .collect();
    for n in ["/gains/kp", "/gains/ki", "/mode", "/limits/current_max"] {
        assert!(names.contains(&n), "{names:?}");
    }
    // Read-only, unknown, and the mode with a gain: refused naming it, nothing sent.
    for (params, word) in [
        (
            json!([{"name": "/limits/current_max", "value": 9.0}]),
            "read-only",
        ),
        (json!([{"name": "/gains/kd", "value": 1.0}]), "/gains/kd"),
        (
            json!([{"name": "/mode", "value": "pi"}, {"name": "/gains/kp", "value": 1.0}]),
            "apart",
        ),
        (json!([{"name": "/mode", "value": "turbo"}]), "turbo"),
    ] {
        ws.send_json(json!({"op": "setParameters", "parameters": params, "id": "x"}));
        let s = ws.next_op("status");
        assert_eq!(s["level"], 2, "{s}");
        assert!(s["message"].as_str().unwrap().contains(word), "{s}");
        ws.next_op("parameterValues");
    }
    let after = d.req(r#"{"cmd":"status"}"#);
    assert_eq!(after["gains"], before["gains"]);
    assert_eq!(after["mode"], before["mode"]);
    // A mode through the parameters, then motion through the service.
    ws.send_json(json!({"op": "setParameters", "parameters": [{"name": "/mode", "value": "2dof"}], "id": "m"}));
    let p = ws.next_op("parameterValues");
    assert_eq!(p["parameters"][0]["value"], "2dof", "{p}");
    assert_eq!(d.req(r#"{"cmd":"status"}"#)["mode"], "2dof");
    let r = ws.call(7, &json!({"cmd": "step", "value": 2e-4})).unwrap();
    assert_eq!(r["ok"], true, "{r}");
    assert!(d.req(r#"{"cmd":"status"}"#)["reference"]
        .as_str()
        .unwrap()
        .contains("step"));
    // The daemon's refusal, with its code, comes back as the call's failure.
    let e = ws
        .call(8, &json!({"cmd": "step", "value": 1.0}))
        .unwrap_err();
    assert!(e.contains("out_of_range"), "{e}");
    let e = ws
        .call(9, &json!({"cmd": "record", "action": "stop"}))
        .unwrap_err();
    assert!(e.contains("`cmd` one of"), "{e}");
}

#[test]
fn a_bridge_in_the_read_only_group_cannot_command_whatever_its_flags_say() {
    // The bridge as user and group nobody, without supplementary groups; the daemon (root)
    // gives group nogroup read-only access.
    let ok = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            !std::env::var("CI").is_ok_and(|v| v == "true"),
            "CI: setpriv cannot change the user (not root, or no util-linux)"
        );
        eprintln!("skipped: setpriv cannot change the user here (needs root)");
        return;
    }
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let d = Daemon::start_in(
        dir,
        "[socket]\nmode = \"0666\"\nallow_world_writable = true\nreadonly_group = \"nogroup\"\n",
    );
    let mut setpriv = Command::new("setpriv");
    setpriv
        .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(env!("CARGO_BIN_EXE_msmctl"));
    let bridge = Bridge::spawn(setpriv, &d.socket, &["--allow-commands"]);
    let mut ws = Ws::connect(bridge.addr, "foxglove.websocket.v1");
    ws.send_json(
        json!({"op": "setParameters", "parameters": [{"name": "/mode", "value": "pi"}], "id": "m"}),
    );
    let s = ws.next_op("status");
    assert_eq!(s["level"], 2, "{s}");
    assert!(
        s["message"].as_str().unwrap().contains("not_allowed"),
        "the daemon's refusal: {s}"
    );
    let e = ws.call(3, &json!({"cmd": "stop"})).unwrap_err();
    assert!(e.contains("not_allowed"), "{e}");
    assert_eq!(d.req(r#"{"cmd":"status"}"#)["mode"], "off");
    // Reading is what the group may do: samples flow.
    ws.subscribe(4, "/msm/sample");
    assert_eq!(ws.next_data().0, 4);
}

/// The clients in a `/msm/status`, by subprotocol.
fn status_clients(status: &Value, subprotocol: &str) -> Vec<Value> {
    status["bridge"]["clients"]
        .as_array()
        .unwrap_or_else(|| panic!("no bridge.clients in {status}"))
        .iter()
        .filter(|c| c["subprotocol"] == subprotocol)
        .cloned()
        .collect()
}

#[test]
fn a_client_that_takes_nothing_for_the_stuck_timeout_is_disconnected() {
    let _one = one_at_a_time();
    let d = Daemon::start("");
    let bridge = Bridge::start(
        &d.socket,
        &["--client-queue", "100", "--stuck-timeout", "2"],
    );
    let mut stuck = Ws::over(
        small_window_stream(bridge.addr),
        bridge.addr,
        "foxglove.sdk.v1",
    );
    stuck.subscribe(1, "/msm/sample");
    let mut watch = Ws::connect(bridge.addr, "foxglove.websocket.v1");
    watch.subscribe(2, "/msm/status");
    let t0 = Instant::now();
    let mut seen_dropping = false;
    loop {
        let (_, _, payload) = watch.next_data();
        let status: Value = serde_json::from_slice(&payload).unwrap();
        let stuck_now = status_clients(&status, "foxglove.sdk.v1");
        if let Some(c) = stuck_now.first() {
            seen_dropping |= c["dropped_samples"].as_u64().unwrap() > 0;
        } else {
            assert!(
                seen_dropping,
                "the stuck client left before it lost anything: {status}"
            );
            println!("stuck client disconnected after {:?}", t0.elapsed());
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the stuck client is still connected after 60 s: {status}"
        );
    }
    drop(stuck);
}

#[test]
fn the_bridge_survives_a_daemon_restart_and_says_so_on_the_event_topic() {
    let _one = one_at_a_time();
    let mut d1 = Daemon::start("");
    let bridge = Bridge::start(&d1.socket, &[]);
    let mut ws = Ws::connect(bridge.addr, "foxglove.websocket.v1");
    ws.subscribe(1, "/msm/sample");
    ws.subscribe(2, "/msm/event");
    let mut got = 0;
    while got < 200 {
        if ws.next_data().0 == 1 {
            got += 1;
        }
    }
    let (code, err) = d1.terminate();
    assert_eq!(code, Some(0), "{err}");
    // The same socket path, a new daemon.
    let dir = std::mem::replace(&mut d1.dir, tempfile::tempdir().unwrap());
    let d2 = Daemon::start_in(dir, "");
    let t0 = Instant::now();
    let mut events = Vec::new();
    let mut after: Vec<u64> = Vec::new();
    while after.len() < 200 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{} samples after the reconnection within 60 s; events {events:?}",
            after.len()
        );
        let (sub, _, p) = ws.next_data();
        match sub {
            1 if events.iter().any(|e| e == "bridge_connected") => {
                after.push(msmd::log::schema::decode(&p).unwrap().seq);
            }
            2 => {
                let e: Value = serde_json::from_slice(&p).unwrap();
                events.push(e["event"].as_str().unwrap().to_string());
            }
            _ => {}
        }
    }
    assert!(after.windows(2).all(|w| w[1] > w[0]), "{after:?}");
    let lost = events.iter().position(|e| e == "bridge_disconnected");
    let back = events.iter().position(|e| e == "bridge_connected");
    assert!(
        lost.is_some() && back.is_some() && lost < back,
        "events: {events:?}"
    );
    assert_eq!(d2.req(r#"{"cmd":"status"}"#)["ok"], true);
}
