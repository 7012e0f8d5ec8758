//! A real `msmd` process on a temporary socket and log directory, spoken to as a
//! client would.

use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Daemon {
    pub child: Option<Child>,
    pub dir: tempfile::TempDir,
    pub socket: PathBuf,
    pub log_dir: PathBuf,
    pub config: PathBuf,
}

impl Daemon {
    /// Start `msmd` with the mock backend and `extra` TOML appended to the test config.
    pub fn start(extra: &str) -> Daemon {
        let dir = tempfile::tempdir().unwrap();
        Self::start_in(dir, extra)
    }

    pub fn start_in(dir: tempfile::TempDir, extra: &str) -> Daemon {
        let socket = dir.path().join("msmd.sock");
        let log_dir = dir.path().join("logs");
        let config = write_config(dir.path(), extra);
        let child = Command::new(env!("CARGO_BIN_EXE_msmd"))
            .arg("--config")
            .arg(&config)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut d = Daemon {
            child: Some(child),
            dir,
            socket,
            log_dir,
            config,
        };
        d.wait_ready();
        d
    }

    fn wait_ready(&mut self) {
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(20) {
            // Connecting succeeds as soon as the socket is bound; the daemon answers
            // only once its loop runs (DAQ started, READY).
            if UnixStream::connect(&self.socket).is_ok()
                && self.req(r#"{"cmd":"status"}"#)["ok"] == true
            {
                return;
            }
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                let mut err = String::new();
                use std::io::Read;
                self.child
                    .as_mut()
                    .unwrap()
                    .stderr
                    .take()
                    .unwrap()
                    .read_to_string(&mut err)
                    .unwrap();
                panic!("msmd exited with {status} before its socket came up:\n{err}");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("msmd socket did not come up");
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    pub fn client(&self) -> Client {
        Client::connect(&self.socket)
    }

    /// One request on a fresh connection.
    pub fn req(&self, line: &str) -> Value {
        self.client().req(line)
    }

    pub fn signal(&self, sig: i32) {
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// SIGTERM and wait; returns the exit code and stderr.
    pub fn terminate(&mut self) -> (Option<i32>, String) {
        self.signal(libc::SIGTERM);
        self.wait()
    }

    pub fn wait(&mut self) -> (Option<i32>, String) {
        let out = self.child.take().unwrap().wait_with_output().unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }

    /// The MCAP files in the log directory, oldest first.
    pub fn logs(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(&self.log_dir)
            .map(|d| d.map(|e| e.unwrap().path()).collect())
            .unwrap_or_default();
        v.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
        v.sort();
        v
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The test config in `dir` (socket `msmd.sock`, logs in `logs/`, 200 ms flushes) with
/// `extra` TOML merged in; returns its path.
pub fn write_config(dir: &Path, extra: &str) -> PathBuf {
    let config = dir.join("msmd.toml");
    let mut text = format!(
        "[socket]\npath = \"{}\"\n[log]\ndir = \"{}\"\nflush_ms = 200\n",
        dir.join("msmd.sock").display(),
        dir.join("logs").display()
    );
    text.push_str(extra);
    std::fs::write(&config, merge_sections(&text)).unwrap();
    config
}

/// An IIO device tree in `dir` like the kernel's sysfs: ADC `in_voltage0_raw` (1000,
/// scale 1 mV/LSB), DAC `out_voltage0_raw` (0, scale 1 mV/LSB), name `msm-test`.
pub fn iio_tree(dir: &Path) -> PathBuf {
    let dev = dir.join("iio:device0");
    std::fs::create_dir_all(&dev).unwrap();
    for (f, v) in [
        ("name", "msm-test\n"),
        ("in_voltage0_raw", "1000\n"),
        ("in_voltage0_scale", "1.0\n"),
        ("out_voltage0_raw", "0\n"),
        ("out_voltage0_scale", "1.0\n"),
    ] {
        std::fs::write(dev.join(f), v).unwrap();
    }
    dev
}

/// The DAC code in the tree's `out_voltage0_raw`.
pub fn dac(dev: &Path) -> i64 {
    let text = std::fs::read_to_string(dev.join("out_voltage0_raw")).unwrap();
    dac_code(&text).unwrap_or_else(|| panic!("the DAC file holds {text:?}"))
}

/// The code in a DAC file's text. On sysfs a write replaces the value at once; the
/// test tree is a regular file, written at offset 0 and then truncated, so a read
/// between the two sees the new code on the first line and the old tail after it.
pub fn dac_code(text: &str) -> Option<i64> {
    text.lines().next()?.trim().parse().ok()
}

/// [`dac`] for a reader racing the daemon's writes: `None` for a torn read.
pub fn try_dac(dev: &Path) -> Option<i64> {
    dac_code(&std::fs::read_to_string(dev.join("out_voltage0_raw")).ok()?)
}

/// Join repeated `[section]` headers and keys so tests can append overrides.
fn merge_sections(text: &str) -> String {
    let mut sections: Vec<(String, Vec<String>)> = vec![(String::new(), vec![])];
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with('[') {
            if let Some(i) = sections.iter().position(|(h, _)| h == t) {
                let s = sections.remove(i);
                sections.push(s);
            } else {
                sections.push((t.to_string(), vec![]));
            }
        } else if !t.is_empty() {
            // A later `key = value` replaces an earlier one in the same section.
            let key = t.split('=').next().unwrap_or("").trim().to_string();
            let lines = &mut sections.last_mut().unwrap().1;
            lines.retain(|l| l.split('=').next().unwrap_or("").trim() != key);
            lines.push(line.to_string());
        }
    }
    let mut out = String::new();
    for (h, lines) in sections {
        if !h.is_empty() {
            out.push_str(&h);
            out.push('\n');
        }
        for l in lines {
            out.push_str(&l);
            out.push('\n');
        }
    }
    out
}

pub struct Client {
    stream: UnixStream,
    reader: BufReader<UnixStream>,
}

impl Client {
    pub fn connect(path: &Path) -> Client {
        let stream = UnixStream::connect(path).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        let reader = BufReader::new(stream.try_clone().unwrap());
        Client { stream, reader }
    }

    pub fn send_raw(&mut self, bytes: &[u8]) {
        self.stream.write_all(bytes).unwrap();
    }

    pub fn read_line(&mut self) -> Option<Value> {
        let mut line = String::new();
        match self.reader.read_line(&mut line) {
            Ok(0) | Err(_) => None,
            Ok(_) => Some(
                serde_json::from_str(&line)
                    .unwrap_or_else(|e| panic!("bad response {line:?}: {e}")),
            ),
        }
    }

    pub fn req(&mut self, line: &str) -> Value {
        self.send_raw(line.as_bytes());
        self.send_raw(b"\n");
        self.read_line().expect("a response line")
    }
}

/// The independent reader's summary (`None`: not installed, outside CI).
pub fn python_check(file: &Path) -> Option<Value> {
    super::python::check(file)
}

pub fn msmctl(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(args)
        .output()
        .unwrap()
}

/// `msmctl commission` arguments for short training and validation runs and a small
/// candidate set.
pub const SHORT_COMMISSION: &[&str] = &[
    "--rate",
    "5A/s",
    "--nested",
    "2",
    "--curves",
    "2",
    "--random",
    "6",
    "--candidates",
    "6,8:1e-4,12:1e-4",
];

/// `msmctl commission` against `d` with `extra` arguments, stdin closed.
pub fn commission(d: &Daemon, extra: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_msmctl"));
    c.arg("commission")
        .arg("--socket")
        .arg(&d.socket)
        .arg("--config")
        .arg(&d.config)
        .args(extra)
        .stdin(Stdio::null());
    c
}
