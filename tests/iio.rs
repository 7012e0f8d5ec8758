//! The iio backend (docs/daq.md, IIO) against IIO device trees laid out in temp dirs like
//! the kernel's sysfs-bus-iio ABI.

use std::fs;
use std::path::{Path, PathBuf};

use msmd::config::{Backend, Config};
use msmd::daq::iio::IioDaq;
use msmd::daq::{self, Daq, DaqFault};

struct Tree {
    _dir: tempfile::TempDir,
    dev: PathBuf,
}

impl Tree {
    /// A device with a 16-bit style ADC (shared `in_voltage_scale`, own offset) and a
    /// DAC with its own scale.
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let dev = dir.path().join("iio:device0");
        fs::create_dir(&dev).unwrap();
        let t = Tree { _dir: dir, dev };
        t.put("name", "ad5592r\n");
        t.put("in_voltage0_raw", "1234\n");
        t.put("in_voltage_scale", "0.25\n");
        t.put("in_voltage0_offset", "-34\n");
        t.put("out_voltage0_raw", "777\n");
        t.put("out_voltage0_scale", "2.5\n");
        t
    }

    fn put(&self, file: &str, text: &str) {
        fs::write(self.dev.join(file), text).unwrap();
    }

    fn get(&self, file: &str) -> String {
        fs::read_to_string(self.dev.join(file)).unwrap()
    }

    fn path(&self, file: &str) -> PathBuf {
        self.dev.join(file)
    }

    fn config(&self) -> Config {
        let mut cfg = Config::default();
        cfg.daq.backend = Backend::Iio;
        cfg.daq.iio.device = self.dev.clone();
        cfg.daq.iio.sensor_m_per_mv = 1e-7;
        cfg.daq.iio.sensor_offset_m = 1e-6;
        cfg.daq.iio.amplifier_a_per_mv = 5e-4;
        cfg
    }

    fn started(&self) -> IioDaq {
        let mut d = IioDaq::new(&self.config());
        d.start().unwrap();
        d
    }
}

fn start_err(cfg: &Config) -> String {
    IioDaq::new(cfg).start().unwrap_err().to_string()
}

fn contains_path(msg: &str, p: &Path) -> bool {
    msg.contains(&p.display().to_string())
}

#[test]
fn position_is_exact_in_metres() {
    let t = Tree::new();
    let mut d = t.started();
    // mv = (1234 − 34) · 0.25 = 300 mV; 300 mV · 1e-7 m/mV + 1 µm = 31 µm.
    assert_eq!(d.read().unwrap(), 300.0 * 1e-7 + 1e-6);
    t.put("in_voltage0_raw", "-766\n");
    // (−766 − 34) · 0.25 = −200 mV → −20 µm + 1 µm.
    assert_eq!(d.read().unwrap(), -200.0 * 1e-7 + 1e-6);
}

#[test]
fn the_channel_s_own_scale_wins_over_the_shared_one() {
    let t = Tree::new();
    t.put("in_voltage0_scale", "0.5\n");
    let mut d = t.started();
    assert_eq!(d.read().unwrap(), 600.0 * 1e-7 + 1e-6);
    let (adc, dac) = d.scales().unwrap();
    assert_eq!((adc.scale, adc.offset), (0.5, -34.0));
    assert_eq!((dac.scale, dac.offset), (2.5, 0.0));
}

#[test]
fn dac_file_holds_the_code_for_0_2_5_and_5_amperes() {
    let t = Tree::new();
    let mut d = t.started();
    assert_eq!(t.get("out_voltage0_raw"), "0\n", "start writes 0 A");
    // 5 A / 5e-4 A/mV = 10000 mV; / 2.5 mV per LSB = 4000.
    for (amps, code) in [(5.0, "4000\n"), (2.5, "2000\n"), (0.0, "0\n")] {
        d.write(amps).unwrap();
        assert_eq!(t.get("out_voltage0_raw"), code, "{amps} A");
    }
    // With an offset: raw = round(mv / scale − offset).
    t.put("out_voltage0_offset", "100\n");
    drop(d);
    let mut d = t.started();
    d.write(2.5).unwrap();
    assert_eq!(t.get("out_voltage0_raw"), "1900\n");
}

#[test]
fn zero_amperes_on_safe_stop_and_drop() {
    let t = Tree::new();
    let mut d = t.started();
    d.write(5.0).unwrap();
    d.safe();
    assert_eq!(t.get("out_voltage0_raw"), "0\n");
    d.write(5.0).unwrap();
    d.stop();
    assert_eq!(t.get("out_voltage0_raw"), "0\n");
    let mut d = t.started();
    d.write(5.0).unwrap();
    drop(d);
    assert_eq!(t.get("out_voltage0_raw"), "0\n");
    // Through the factory, as the daemon builds it.
    let mut d = daq::open(&t.config()).unwrap();
    assert_eq!(d.name(), "iio");
    d.start().unwrap();
    d.write(2.5).unwrap();
    drop(d);
    assert_eq!(t.get("out_voltage0_raw"), "0\n");
}

#[test]
fn missing_files_are_errors_naming_the_path() {
    for file in ["in_voltage0_raw", "out_voltage0_raw"] {
        let t = Tree::new();
        fs::remove_file(t.path(file)).unwrap();
        let e = start_err(&t.config());
        assert!(contains_path(&e, &t.path(file)), "{e}");
    }
    let t = Tree::new();
    fs::remove_file(t.path("in_voltage_scale")).unwrap();
    let e = start_err(&t.config());
    assert!(
        contains_path(&e, &t.path("in_voltage0_scale"))
            && contains_path(&e, &t.path("in_voltage_scale")),
        "{e}"
    );
    let t = Tree::new();
    let mut cfg = t.config();
    cfg.daq.iio.device = t.dev.join("nope");
    let e = start_err(&cfg);
    assert!(contains_path(&e, &cfg.daq.iio.device), "{e}");
}

#[test]
fn unparsable_files_are_errors_naming_the_path() {
    for (file, text) in [
        ("in_voltage_scale", "fast\n"),
        ("in_voltage0_offset", "\n"),
        ("out_voltage0_scale", "0\n"),
        ("in_voltage0_raw", "12x\n"),
    ] {
        let t = Tree::new();
        t.put(file, text);
        let e = start_err(&t.config());
        assert!(contains_path(&e, &t.path(file)), "{file}: {e}");
    }
}

#[test]
fn the_name_is_checked_when_set() {
    let t = Tree::new();
    let mut cfg = t.config();
    cfg.daq.iio.name = Some("ad5592r".into());
    IioDaq::new(&cfg).start().unwrap();
    cfg.daq.iio.name = Some("ads1256".into());
    let e = start_err(&cfg);
    assert!(
        e.contains("ad5592r") && e.contains("ads1256") && contains_path(&e, &t.path("name")),
        "{e}"
    );
}

#[test]
fn garbage_mid_run_is_a_counted_fault_never_a_zero() {
    let t = Tree::new();
    let mut d = t.started();
    let good = d.read().unwrap();
    for junk in ["garbage\n", "", "\n", "1.5\n", "99999999999999999999999\n"] {
        t.put("in_voltage0_raw", junk);
        assert_eq!(d.read(), Err(DaqFault::Parse), "{junk:?}");
    }
    let c = d.counters();
    assert_eq!((c.parse_errors, c.faults), (5, 5));
    t.put("in_voltage0_raw", "1234\n");
    assert_eq!(
        d.read().unwrap(),
        good,
        "recovers when the value parses again"
    );
}

#[test]
fn a_vanished_file_is_a_fault() {
    let t = Tree::new();
    let mut d = t.started();
    fs::remove_file(t.path("in_voltage0_raw")).unwrap();
    assert_eq!(d.read(), Err(DaqFault::Disconnected));
    fs::remove_file(t.path("out_voltage0_raw")).unwrap();
    assert_eq!(d.write(1.0), Err(DaqFault::Disconnected));
    assert_eq!(d.counters().faults, 2);
}
