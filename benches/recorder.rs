//! Recorder throughput (target: at least 200 000 samples/s on one core) and MCAP size
//! (at most 100 bytes per sample), on realistic samples from the mock loop.
//!
//! `cargo bench --bench recorder`; criterion's median is in
//! target/criterion/<name>/new/estimates.json.

// The tests' sample generator alone (tests/common/mod.rs says why it is shared).
#[path = "../tests/common/log.rs"]
#[allow(dead_code)]
mod log_common;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use msmd::config::Config;
use msmd::control::Mode;
use msmd::log::{recorder, McapLog, RecorderControl};
use msmd::rt::shared::LoopShared;
use msmd::sample::{LoopEvent, Sample};
use std::sync::Arc;
use std::time::{Duration, Instant};

const N: usize = 200_000;

fn samples() -> Vec<Sample> {
    log_common::realistic_samples(N, 5)
}

/// McapLog alone: encode, compress, write, flushed every 2000 samples (1 s at 2 kHz).
fn writer(c: &mut Criterion) {
    let samples = samples();
    let dir = tempfile::tempdir().unwrap();
    let mut g = c.benchmark_group("mcap_writer");
    g.throughput(Throughput::Elements(N as u64));
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(10));
    let mut k = 0;
    let mut reported = false;
    g.bench_function("write_200k_samples", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                k += 1;
                let path = dir.path().join(format!("w{k}.mcap"));
                let t = Instant::now();
                let mut log = McapLog::create(&path, &log_common::meta()).unwrap();
                for (i, s) in samples.iter().enumerate() {
                    log.write_sample(s).unwrap();
                    if (i + 1) % 2000 == 0 {
                        log.flush().unwrap();
                    }
                }
                let sum = log.finish().unwrap();
                total += t.elapsed();
                if !reported {
                    reported = true;
                    eprintln!(
                        "mcap size: {} bytes for {} samples = {:.1} bytes/sample",
                        sum.bytes,
                        sum.samples,
                        sum.bytes as f64 / sum.samples as f64
                    );
                }
                std::fs::remove_file(&path).unwrap();
            }
            total
        })
    });
    g.finish();
}

/// The recorder thread end to end: a full queue of 200 000 samples drained through
/// the live stream (one subscriber that never reads) into the file.
fn recorder_thread(c: &mut Criterion) {
    let samples = samples();
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::default();
    cfg.log.dir = dir.path().to_path_buf();
    cfg.log.record_at_start = true;
    cfg.loop_.queue_samples = N;
    let mut g = c.benchmark_group("recorder");
    g.throughput(Throughput::Elements(N as u64));
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(10));
    g.bench_function("drain_200k_samples", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let (mut sp, sc) = rtrb::RingBuffer::new(N);
                let (_ep, ec) = rtrb::RingBuffer::<LoopEvent>::new(64);
                for s in &samples {
                    sp.push(*s).unwrap();
                }
                let (tx, _rx) = tokio::sync::broadcast::channel(1024);
                let shared = Arc::new(LoopShared::new(2000.0, "mock", Mode::Off));
                let t = Instant::now();
                let book = std::sync::Arc::new(msmd::model::hysteresis::ModelBook::new(
                    msmd::model::HysteresisModel::from_config(&cfg.model),
                    msmd::model::ModelSource::Config,
                ));
                let rec =
                    recorder::spawn(&cfg, log_common::meta(), sc, ec, tx, shared, book).unwrap();
                while rec.status().total_samples < N as u64 {
                    std::thread::sleep(Duration::from_micros(200));
                }
                total += t.elapsed();
                let path = rec.shutdown().unwrap().unwrap();
                std::fs::remove_file(path).unwrap();
            }
            total
        })
    });
    g.finish();
}

criterion_group!(benches, writer, recorder_thread);
criterion_main!(benches);
