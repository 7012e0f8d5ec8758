//! Every way the real `msmd` process ends leaves the output at 0 A: the catchable
//! terminating signals, panics in any thread, config errors found late, a refused
//! start, `--zero-output` with a broken input side, and a second daemon on a device
//! that another one owns. The output is an IIO DAC in a temporary sysfs-like tree,
//! so "0 A" is the text of `out_voltage0_raw`.

mod common;

use common::daemon::{dac, iio_tree, try_dac, write_config, Daemon};
use msmd::log::reader::LogReader;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The DAC code of 2 A in the test tree: scale 1 mV/LSB, amplifier 5e-4 A/mV.
const CODE_2A: i64 = 4000;

/// IIO backend, mode current, 2 A from the start.
fn energized(dev: &Path) -> String {
    format!(
        "[daq]\nbackend = \"iio\"\n[daq.iio]\ndevice = \"{}\"\nname = \"msm-test\"\n\
         [control]\nmode = \"current\"\nreference = \"step:value=2A\"\n",
        dev.display()
    )
}

fn wait_for_dac(dev: &Path, code: i64) {
    let t = Instant::now();
    while try_dac(dev) != Some(code) {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the DAC never reached {code}: {:?}",
            try_dac(dev)
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn msmd(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_msmd"));
    c.args(args).stdin(Stdio::null());
    c
}

/// Run to completion with a generous bound; (exit code, stderr).
fn run_to_end(mut c: Command) -> (Option<i32>, String) {
    let mut child = c
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let t = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return (s.code(), err);
        }
        assert!(t.elapsed() < Duration::from_secs(30), "msmd did not exit");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn finished_log(d: &Daemon) -> PathBuf {
    let logs = d.logs();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let info = LogReader::open(&logs[0]).unwrap();
    let last = info.samples().last().unwrap().unwrap();
    assert_eq!(last.current, 0.0, "the last logged cycle is at 0 A");
    logs[0].clone()
}

#[test]
fn every_catchable_terminating_signal_takes_the_sigterm_path() {
    let rtmin = libc::SIGRTMIN();
    for (name, sig) in [
        ("SIGHUP", libc::SIGHUP),
        ("SIGQUIT", libc::SIGQUIT),
        ("SIGUSR1", libc::SIGUSR1),
        ("SIGUSR2", libc::SIGUSR2),
        ("SIGALRM", libc::SIGALRM),
        ("SIGPWR", libc::SIGPWR),
        ("SIGXCPU", libc::SIGXCPU),
        ("SIGRTMIN+3", rtmin + 3),
        ("SIGINT", libc::SIGINT),
        ("SIGTERM", libc::SIGTERM),
        // Fault signals sent with kill by another process are requests too.
        ("SIGSEGV", libc::SIGSEGV),
        ("SIGABRT", libc::SIGABRT),
    ] {
        let root = tempfile::tempdir().unwrap();
        let dev = iio_tree(root.path());
        let mut d = Daemon::start(&energized(&dev));
        wait_for_dac(&dev, CODE_2A);
        d.signal(sig);
        let (code, err) = d.wait();
        assert_eq!(code, Some(0), "{name}: {err}");
        assert_eq!(dac(&dev), 0, "{name}: the DAC is not at 0 A\n{err}");
        assert!(
            !d.socket.exists(),
            "{name}: the socket file was left behind"
        );
        assert!(
            err.contains(name),
            "{name}: the journal does not say why\n{err}"
        );
        assert!(
            !err.contains('\x1b'),
            "{name}: ANSI codes in a journal that is not a terminal\n{err}"
        );
        finished_log(&d);
    }
}

/// Run an energized daemon with `MSMD_FAULT_INJECT=inject` to its end, watching the
/// DAC: (stderr, the largest DAC code seen while it ran, the log file).
fn run_until_the_injected_panic(inject: &str) -> (String, i64, PathBuf) {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    let cfg = write_config(root.path(), &energized(&dev));
    let mut c = msmd(&["--config", cfg.to_str().unwrap()]);
    c.env("MSMD_FAULT_INJECT", inject);
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watcher = {
        let (dev, done) = (dev.clone(), done.clone());
        std::thread::spawn(move || {
            let mut max = 0;
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                max = max.max(try_dac(&dev).unwrap_or(0));
                std::thread::sleep(Duration::from_millis(5));
            }
            max
        })
    };
    let (code, err) = run_to_end(c);
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let max = watcher.join().unwrap();
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("panicked"), "{err}");
    assert_eq!(dac(&dev), 0, "{err}");
    assert!(!root.path().join("msmd.sock").exists());
    let logs: Vec<_> = std::fs::read_dir(root.path().join("logs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(logs.len(), 1);
    let kept = std::env::temp_dir().join(format!(
        "msmd-panic-{}-{}.mcap",
        std::process::id(),
        inject.replace(':', "-")
    ));
    std::fs::copy(&logs[0], &kept).unwrap();
    (err, max, kept)
}

#[test]
fn a_panic_in_the_control_thread_ends_at_zero_amps_and_exits_non_zero() {
    // 2000 reads: one second at 2 A, then the control thread panics.
    let (err, max, log) = run_until_the_injected_panic("panic-control:2000");
    assert_eq!(max, CODE_2A, "the output was energized before the panic");
    assert!(err.contains("msmd-control"), "names the thread: {err}");
    // The log of the run is complete up to the panic and readable.
    let n = LogReader::open(&log).unwrap().samples().count();
    let _ = std::fs::remove_file(&log);
    assert!(n > 1000, "{n} samples");
}

#[test]
fn a_panic_in_a_server_task_stops_the_loop_at_zero_amps_and_exits_non_zero() {
    let (_, max, log) = run_until_the_injected_panic("panic-server:800");
    assert_eq!(max, CODE_2A, "the output was energized before the panic");
    let last = LogReader::open(&log)
        .unwrap()
        .samples()
        .last()
        .unwrap()
        .unwrap();
    let _ = std::fs::remove_file(&log);
    assert_eq!(last.current, 0.0, "the orderly last cycle ran");
}

#[test]
fn a_config_error_found_late_is_refused_before_anything_runs_and_leaves_zero_amps() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    // As a killed predecessor would have left it.
    std::fs::write(dev.join("out_voltage0_raw"), format!("{CODE_2A}\n")).unwrap();
    let cfg = write_config(
        root.path(),
        &format!(
            "{}[socket]\nreadonly_group = \"no-such-group\"\n",
            energized(&dev)
        ),
    );
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap(), "--check-config"]));
    assert_eq!(code, Some(1), "--check-config accepts it: {err}");
    assert!(err.contains("no-such-group"), "{err}");
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap()]));
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("no-such-group"), "{err}");
    assert_eq!(dac(&dev), 0, "a refused start leaves 0 A: {err}");
    assert!(!root.path().join("msmd.sock").exists());
}

#[test]
fn a_refused_start_with_a_broken_adc_leaves_zero_amps() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    std::fs::write(dev.join("out_voltage0_raw"), format!("{CODE_2A}\n")).unwrap();
    std::fs::write(dev.join("in_voltage0_raw"), "garbage\n").unwrap();
    let cfg = write_config(root.path(), &energized(&dev));
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap()]));
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("garbage"), "{err}");
    assert_eq!(dac(&dev), 0, "{err}");
}

#[test]
fn zero_output_needs_only_the_output_channel() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    // Everything but the output is broken, and the config has an unknown key.
    std::fs::write(dev.join("in_voltage0_raw"), "garbage\n").unwrap();
    std::fs::remove_file(dev.join("in_voltage0_scale")).unwrap();
    std::fs::remove_file(dev.join("out_voltage0_scale")).unwrap();
    std::fs::write(dev.join("name"), "another-name\n").unwrap();
    std::fs::write(dev.join("out_voltage0_offset"), "-12\n").unwrap();
    let cfg = write_config(
        root.path(),
        &format!("{}[control]\nno_such_key = 1\n", energized(&dev)),
    );
    std::fs::write(dev.join("out_voltage0_raw"), format!("{CODE_2A}\n")).unwrap();
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap(), "--zero-output"]));
    assert_eq!(code, Some(0), "{err}");
    // 0 A is the code −offset.
    assert_eq!(dac(&dev), 12, "{err}");
    assert!(
        err.contains("no_such_key"),
        "reports the config error: {err}"
    );
    assert!(
        err.contains("wrote code 12 (0 A)") && err.contains("out_voltage0_raw"),
        "says what it did: {err}"
    );
}

#[test]
fn zero_output_on_serial_sends_stop_and_the_board_acknowledges() {
    let root = tempfile::tempdir().unwrap();
    let link = root.path().join("board");
    let mut emu = Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["emulate", "serial", "--link"])
        .arg(&link)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(emu.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("/dev/pts/"), "{line:?}");
    let cfg = write_config(
        root.path(),
        &format!(
            "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = \"{}\"\n",
            link.display()
        ),
    );
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap(), "--zero-output"]));
    let _ = emu.kill();
    let _ = emu.wait();
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("STOP") && err.contains("acknowledged"),
        "{err}"
    );
}

#[test]
fn a_second_daemon_on_the_same_device_is_refused_and_leaves_the_first_ones_output_alone() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    let mut first = Daemon::start(&energized(&dev));
    wait_for_dac(&dev, CODE_2A);
    // Freeze the first daemon (it keeps its claim) so that any write by the second
    // one would stay visible in the DAC file.
    first.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(dac(&dev), CODE_2A);
    let other = tempfile::tempdir().unwrap();
    let cfg = write_config(other.path(), &energized(&dev));
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap()]));
    assert_eq!(code, Some(1), "a second daemon ran: {err}");
    assert!(err.contains("in use by another process"), "{err}");
    assert!(err.contains("left the output alone"), "{err}");
    assert_eq!(dac(&dev), CODE_2A, "the refused daemon touched the output");
    // Its ExecStopPost does not zero the running daemon's output either.
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap(), "--zero-output"]));
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("left the output alone"), "{err}");
    assert_eq!(dac(&dev), CODE_2A);
    first.signal(libc::SIGCONT);
    let (code, err) = first.terminate();
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(dac(&dev), 0);
    // Once the owner is gone, the safety net does its job.
    std::fs::write(dev.join("out_voltage0_raw"), format!("{CODE_2A}\n")).unwrap();
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap(), "--zero-output"]));
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(dac(&dev), 0, "{err}");
}

#[test]
fn status_shows_the_reference_the_loop_runs_also_from_the_config() {
    let d = Daemon::start(
        "[control]\nmode = \"2dof\"\nreference = \"sine:offset=200um,amplitude=100um,frequency=1Hz\"\n",
    );
    let s = d.req(r#"{"cmd":"status"}"#);
    let r = s["reference"].as_str().unwrap();
    assert!(r.starts_with("sine"), "{s}");
}

#[test]
fn a_config_whose_loop_is_unstable_is_refused_and_leaves_zero_amps() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    std::fs::write(dev.join("out_voltage0_raw"), format!("{CODE_2A}\n")).unwrap();
    // A KP table with a very steep flank: at the seed's gains the loop is unstable there.
    let steep = "[model]\nalpha = [1.8, 2.6, 3.4]\nbeta = [0.8, 1.4, 2.0]\n\
                 gamma = [1.0, 2000.0, 1.07]\nm = [0.72, 0.72, 0.72]\n";
    let cfg = write_config(root.path(), &format!("{}{steep}", energized(&dev)));
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap(), "--check-config"]));
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("unstable"), "{err}");
    let (code, err) = run_to_end(msmd(&["--config", cfg.to_str().unwrap()]));
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("unstable"), "{err}");
    assert_eq!(dac(&dev), 0, "{err}");
}
