//! The per-cycle path of the serial backend (read + write) does not allocate
//! (src/daq/mod.rs: "No method called per cycle may allocate"), measured with a
//! counting global allocator on the control thread only (the emulator thread is not
//! counted).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use msmd::config::{Backend, Config};
use msmd::daq::emulator::{Emulator, Options};
use msmd::daq::serial::SerialDaq;
use msmd::daq::Daq;

struct Counting;

thread_local! {
    static COUNT: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNT.with(|c| c.get()) {
            ALLOCS.with(|a| a.set(a.get() + 1));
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
fn read_and_write_do_not_allocate() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("tty");
    let mut cfg = Config::default();
    cfg.daq.backend = Backend::Serial;
    cfg.daq.serial.port = link.clone();
    cfg.daq.serial.timeout_ms = 50.0;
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
    COUNT.with(|c| c.set(true));
    let mut ok = 0;
    for k in 0..2000 {
        if d.read().is_ok() {
            ok += 1;
        }
        d.write((k % 50) as f64 * 0.1).unwrap();
    }
    COUNT.with(|c| c.set(false));
    let allocs = ALLOCS.with(|a| a.get());
    d.stop();
    drop(emu);
    assert!(ok > 1900, "{ok} samples");
    assert_eq!(allocs, 0, "{allocs} allocations in 2000 cycles");
}
