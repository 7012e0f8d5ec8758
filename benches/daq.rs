//! DAQ backend benchmarks (docs/daq.md): per-cycle cost of the iio backend on a
//! tmpfs tree (target: ≤ 5 µs median for one read + one write) and the throughput
//! of the serial backend in lockstep with the emulator over a pty, controller
//! included (target: ≥ 5000 cycles/s).
//!
//! `cargo bench --bench daq` prints median, p99 and max per cycle and cycles/s.

use std::path::Path;
use std::time::{Duration, Instant};

use msmd::config::{Backend, Config};
use msmd::control::{Command, Controller, Mode, Reference};
use msmd::daq::emulator::{Emulator, Options};
use msmd::daq::iio::IioDaq;
use msmd::daq::serial::SerialDaq;
use msmd::daq::Daq;

fn report(name: &str, mut per_cycle: Vec<Duration>, total: Duration) {
    per_cycle.sort();
    let n = per_cycle.len();
    let q = |p: f64| per_cycle[((n as f64 * p) as usize).min(n - 1)].as_secs_f64() * 1e6;
    println!(
        "{name}: {n} cycles, median {:.2} us, p99 {:.2} us, max {:.1} us, {:.0} cycles/s",
        q(0.5),
        q(0.99),
        per_cycle[n - 1].as_secs_f64() * 1e6,
        n as f64 / total.as_secs_f64()
    );
}

fn iio_tree(dev: &Path) {
    std::fs::create_dir_all(dev).unwrap();
    for (f, v) in [
        ("name", "bench"),
        ("in_voltage0_raw", "31415"),
        ("in_voltage_scale", "0.0762939"),
        ("out_voltage0_raw", "0"),
        ("out_voltage0_scale", "0.0762939"),
    ] {
        std::fs::write(dev.join(f), format!("{v}\n")).unwrap();
    }
}

fn bench_iio(n: usize) {
    let base = if Path::new("/dev/shm").is_dir() {
        tempfile::tempdir_in("/dev/shm").unwrap()
    } else {
        tempfile::tempdir().unwrap()
    };
    let dev = base.path().join("iio:device0");
    iio_tree(&dev);
    let mut cfg = Config::default();
    cfg.daq.backend = Backend::Iio;
    cfg.daq.iio.device = dev;
    let mut d = IioDaq::new(&cfg);
    d.start().unwrap();
    let mut times = Vec::with_capacity(n);
    let mut sink = 0.0;
    let t0 = Instant::now();
    for k in 0..n {
        // Codes of varying length, so the tmpfs file is also truncated sometimes.
        let current = (k % 5000) as f64 * 1e-3;
        let t = Instant::now();
        sink += d.read().unwrap();
        d.write(current).unwrap();
        times.push(t.elapsed());
    }
    let total = t0.elapsed();
    std::hint::black_box(sink);
    report("iio read+write (tmpfs)", times, total);
}

fn bench_serial(n: usize) {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let mut cfg = Config::default();
    cfg.daq.backend = Backend::Serial;
    cfg.daq.serial.port = link.clone();
    cfg.control.mode = Mode::TwoDof;
    let emu = Emulator::new(
        &cfg,
        Options {
            lockstep: true,
            link: Some(link),
            ..Options::default()
        },
    )
    .unwrap()
    .spawn();
    let mut d = SerialDaq::new(&cfg);
    d.start().unwrap();
    let mut ctl = Controller::new(&cfg);
    ctl.apply(Command::Reference(Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 1.0,
        cycles: None,
    }));
    let mut times = Vec::with_capacity(n);
    let t0 = Instant::now();
    for _ in 0..n {
        let t = Instant::now();
        // A timeout (a busy machine) is counted below, not fatal.
        if let Ok(x) = d.read() {
            let out = ctl.step(x);
            d.write(out.current).unwrap();
        }
        times.push(t.elapsed());
    }
    let total = t0.elapsed();
    let c = d.counters();
    d.stop();
    drop(emu);
    report(
        "serial lockstep cycle over a pty (read + Controller::step + write)",
        times,
        total,
    );
    println!("  counters: {c:?}");
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    bench_iio(200_000);
    bench_serial(50_000);
}
