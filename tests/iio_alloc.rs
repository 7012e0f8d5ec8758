//! The per-cycle path of the iio backend (read + write) does not allocate
//! (src/daq/mod.rs), measured with a counting global allocator on this test's own
//! thread (the test harness's threads allocate when they like).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use msmd::config::{Backend, Config};
use msmd::daq::iio::IioDaq;
use msmd::daq::{Daq, DaqFault};

struct Counting;
thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}
static ALLOCS: AtomicU64 = AtomicU64::new(0);

/// Count this thread's allocations from now on (or stop).
fn count(on: bool) {
    COUNTING.with(|c| c.set(on));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.try_with(|c| c.get()).unwrap_or(false) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn read_and_write_do_not_allocate_even_on_garbage() {
    let dir = tempfile::tempdir().unwrap();
    let dev = dir.path().join("iio:device0");
    std::fs::create_dir(&dev).unwrap();
    for (f, v) in [
        ("in_voltage0_raw", "1234\n"),
        ("in_voltage_scale", "0.25\n"),
        ("out_voltage0_raw", "0\n"),
        ("out_voltage_scale", "2.5\n"),
    ] {
        std::fs::write(dev.join(f), v).unwrap();
    }
    let mut cfg = Config::default();
    cfg.daq.backend = Backend::Iio;
    cfg.daq.iio.device = dev.clone();
    let mut d = IioDaq::new(&cfg);
    d.start().unwrap();
    count(true);
    for k in 0..1000 {
        d.read().unwrap();
        d.write((k % 50) as f64 * 0.1).unwrap();
    }
    count(false);
    std::fs::write(dev.join("in_voltage0_raw"), "junk\n").unwrap();
    count(true);
    let r = d.read();
    count(false);
    assert_eq!(r, Err(DaqFault::Parse));
    assert_eq!(ALLOCS.load(Ordering::Relaxed), 0);
}
