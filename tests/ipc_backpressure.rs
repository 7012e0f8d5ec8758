//! A subscriber that never reads (docs/protocol.md `subscribe`): others are not slowed and
//! memory stays bounded. A test binary of its own so the process's resident memory
//! is this test's alone.

mod common;

use common::ipc::{rss_bytes, Harness};
use serde_json::{json, Value};
use std::io::Read;
use std::sync::atomic::Ordering::SeqCst;
use std::time::{Duration, Instant};

#[test]
fn a_subscriber_that_never_reads_blocks_no_one() {
    let h = Harness::start();
    let mut stalled = Vec::new();
    for _ in 0..8 {
        let mut c = h.conn();
        c.send_raw(r#"{"cmd":"subscribe","rate_hz":2000}"#);
        stalled.push(c);
    }
    // Let the stalled clients' socket buffers and queues fill.
    std::thread::sleep(Duration::from_secs(1));
    let rss0 = rss_bytes();
    let mut c = h.conn();
    let mut reader = h.conn();
    reader.ok(json!({"cmd": "subscribe", "rate_hz": 200}));
    let (rate, worst) = h.rate_during(|| {
        let mut worst = Duration::ZERO;
        let t0 = Instant::now();
        let mut last_seq = None;
        while t0.elapsed() < Duration::from_secs(3) {
            let t = Instant::now();
            c.status();
            worst = worst.max(t.elapsed());
            for _ in 0..10 {
                let v = reader.read().unwrap();
                let seq = v["sample"]["seq"].as_u64().unwrap();
                if let Some(p) = last_seq {
                    assert_eq!(seq - p, 10, "the reading subscriber lost samples");
                }
                last_seq = Some(seq);
            }
        }
        worst
    });
    let grown = rss_bytes().saturating_sub(rss0);
    println!(
        "8 stalled subscribers: loop {rate:.0} Hz, worst status {worst:?}, RSS grew {grown} B in 3 s"
    );
    assert!(rate > h.min_rate(), "the loop ran at {rate} Hz");
    assert!(
        worst < Duration::from_millis(250),
        "a status took {worst:?}"
    );
    assert!(grown < 8 << 20, "memory grew by {grown} bytes in 3 s");
    // The stalled ones are still connected and get fresh samples once they read.
    let c0 = h.shared.cycles.load(SeqCst);
    let s = &mut stalled[0];
    let mut buf = vec![0u8; 1 << 20];
    let t0 = Instant::now();
    let mut fresh = false;
    while t0.elapsed() < Duration::from_secs(5) && !fresh {
        let n = s.reader.get_mut().read(&mut buf).unwrap();
        assert!(n > 0);
        let text = String::from_utf8_lossy(&buf[..n]);
        fresh = text
            .lines()
            .rev()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .any(|v| v["sample"]["seq"].as_u64().is_some_and(|q| q >= c0));
    }
    assert!(fresh, "a drained subscriber never saw a fresh sample");
}
