//! A 1-hour log at 2 kHz (7.2 M samples) streams in constant memory (docs/mcap.md).
//! Long: `cargo test --release --test log_large -- --ignored --nocapture`.

use msmd::log::{LogMeta, LogReader, McapLog};
use msmd::sample::Sample;
use std::time::Instant;

fn rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("VmRSS")
}

fn synthetic(i: u64) -> Sample {
    let t = i as f64 / 2000.0;
    let x = (t * std::f64::consts::TAU).sin();
    Sample {
        seq: i,
        t,
        mode: msmd::control::Mode::TwoDof,
        reference: (2e-4 + 1.5e-4 * x) as f32,
        position: (2e-4 + 1.5e-4 * x + 8e-6 * ((i * 7919 % 1000) as f64 / 1000.0 - 0.5)) as f32,
        position_filtered: (2e-4 + 1.49e-4 * x) as f32,
        error: (1e-6 * x) as f32,
        u_ff: (2.5 + 2.0 * x) as f32,
        u_pi: (0.01 * x) as f32,
        current: (2.51 + 2.0 * x) as f32,
        flags: 0,
        wake_latency_us: (5 + i % 17) as f32,
        cycle_time_us: (3 + i % 5) as f32,
        log_time_ns: 1_765_600_000_000_000_000 + i * 500_000,
        // Fields added later keep their defaults here.
        ..Sample::default()
    }
}

#[test]
#[ignore = "writes and reads 7.2 M samples (~0.4 GB); run with --release --ignored"]
fn seven_million_samples_stream_in_constant_memory() {
    const N: u64 = 7_200_000;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("hour.mcap");
    let meta = LogMeta {
        config_toml: String::new(),
        version: "test".into(),
        backend: "mock".into(),
        rate_hz: 2000.0,
    };
    let t = Instant::now();
    let mut log = McapLog::create(&path, &meta).unwrap();
    for i in 0..N {
        log.write_sample(&synthetic(i)).unwrap();
        if (i + 1) % 2000 == 0 {
            log.flush().unwrap();
        }
    }
    let sum = log.finish().unwrap();
    println!(
        "wrote {N} samples, {} bytes ({:.1} B/sample) in {:?}",
        sum.bytes,
        sum.bytes as f64 / N as f64,
        t.elapsed()
    );
    let before = rss_kib();
    let mut peak = before;
    let t = Instant::now();
    let r = LogReader::open(&path).unwrap();
    let mut n = 0u64;
    for s in r.samples() {
        let s = s.unwrap();
        assert_eq!(s.seq, n);
        n += 1;
        if n % 100_000 == 0 {
            peak = peak.max(rss_kib());
        }
    }
    assert_eq!(n, N);
    println!(
        "read {n} samples in {:?}; RSS {before} KiB before, peak {peak} KiB while reading",
        t.elapsed()
    );
    assert!(
        peak - before < 64 * 1024,
        "reading grew RSS by {} KiB",
        peak - before
    );
}
