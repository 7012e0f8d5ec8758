//! The real control-socket server in-process on a temp socket, with a stand-in
//! control thread: it pops the command queue at each cycle boundary, applies the
//! commands to a real `Controller` driving a `MockRig`, and publishes `LoopShared`
//! at the configured rate (2 kHz), as the daemon's control thread does.
#![allow(dead_code)]

use msmd::config::Config;
use msmd::control::{flags, Command, Controller};
use msmd::ipc::server::{bind, serve, ServerContext};
use msmd::log::{RecordAction, RecorderControl, RecorderStatus};
use msmd::model::MockRig;
use msmd::rt::shared::{CommandSender, LoopShared};
use msmd::sample::Sample;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::*};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A recorder double keeping the state `record` and `status` show.
#[derive(Default)]
pub struct TestRecorder {
    state: Mutex<RecorderStatus>,
    files: AtomicU64,
    dir: PathBuf,
}

impl RecorderControl for TestRecorder {
    fn request(&self, action: RecordAction) -> Result<Option<PathBuf>, String> {
        let mut s = self.state.lock().unwrap();
        match action {
            RecordAction::Start | RecordAction::Rotate => {
                if action == RecordAction::Rotate && !s.recording {
                    return Err("not recording: nothing to rotate".into());
                }
                let n = self.files.fetch_add(1, SeqCst);
                let f = self.dir.join(format!("run-{n}.mcap"));
                s.file = Some(f.clone());
                s.recording = true;
                s.samples = 0;
                Ok(Some(f))
            }
            RecordAction::Stop => {
                s.recording = false;
                s.file = None;
                Ok(None)
            }
        }
    }

    fn status(&self) -> RecorderStatus {
        self.state.lock().unwrap().clone()
    }
}

/// Knobs and counters of the stand-in control thread.
#[derive(Default)]
pub struct LoopControl {
    pub stop: AtomicBool,
    /// While set the loop does not run (no cycles, no pops): a hung loop.
    pub paused: AtomicBool,
    /// Go to the safe state (mode off, 0 A) as a run of DAQ faults would.
    pub fault: AtomicBool,
    /// Commands the controller applied.
    pub applied: AtomicU64,
    /// Commands popped from the queue.
    pub popped: AtomicU64,
}

pub struct Harness {
    pub dir: tempfile::TempDir,
    pub path: PathBuf,
    pub config: Config,
    pub shared: Arc<LoopShared>,
    pub control: Arc<LoopControl>,
    pub recorder: Arc<TestRecorder>,
    pub ctx: Arc<ServerContext>,
    /// Whether the stand-in loop got SCHED_FIFO.
    fifo: Arc<AtomicBool>,
    loop_thread: Option<std::thread::JoinHandle<()>>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    server: Option<std::thread::JoinHandle<std::io::Result<()>>>,
}

pub struct Options {
    pub queue: usize,
    pub live_capacity: usize,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            queue: 64,
            live_capacity: 4096,
        }
    }
}

impl Harness {
    pub fn start() -> Harness {
        Self::with(|_| {}, |_| {}, Options::default())
    }

    pub fn with(
        edit_config: impl FnOnce(&mut Config),
        edit_ctx: impl FnOnce(&mut ServerContext),
        opts: Options,
    ) -> Harness {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run/msmd.sock");
        let mut config = Config::default();
        config.socket.path = path.clone();
        config.daq.mock.noise_m = 0.0;
        edit_config(&mut config);
        let shared = Arc::new(LoopShared::new(
            config.loop_.rate_hz,
            "mock",
            config.control.mode,
        ));
        let (producer, consumer) = rtrb::RingBuffer::<Command>::new(opts.queue);
        let (live, _) = tokio::sync::broadcast::channel::<Sample>(opts.live_capacity);
        let recorder = Arc::new(TestRecorder {
            dir: dir.path().to_path_buf(),
            ..Default::default()
        });
        let control = Arc::new(LoopControl::default());
        let mut ctx = ServerContext::new(
            config.clone(),
            shared.clone(),
            CommandSender::new(producer),
            recorder.clone(),
            live.clone(),
        )
        .unwrap();
        edit_ctx(&mut ctx);
        let ctx = Arc::new(ctx);
        let fifo = Arc::new(AtomicBool::new(false));
        let loop_thread = {
            let (config, shared, control) = (config.clone(), shared.clone(), control.clone());
            let fifo = fifo.clone();
            std::thread::spawn(move || {
                control_thread(config, shared, consumer, live, control, fifo)
            })
        };
        let listener = bind(&config.socket).unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let server = {
            let ctx = ctx.clone();
            std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()
                    .unwrap();
                rt.block_on(async move {
                    let l = tokio::net::UnixListener::from_std(listener)?;
                    serve(ctx, l, rx).await
                })
            })
        };
        let h = Harness {
            dir,
            path,
            config,
            shared,
            control,
            recorder,
            ctx,
            fifo,
            loop_thread: Some(loop_thread),
            shutdown: Some(tx),
            server: Some(server),
        };
        h.wait_cycles(10);
        h
    }

    /// Wait until the loop has run `n` more cycles.
    pub fn wait_cycles(&self, n: u64) {
        let c0 = self.shared.cycles.load(SeqCst);
        let t0 = Instant::now();
        while self.shared.cycles.load(SeqCst) < c0 + n {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the loop does not run"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    pub fn conn(&self) -> Conn {
        Conn::open(&self.path)
    }

    /// The lowest loop rate a test accepts: 95 % of nominal when the stand-in loop
    /// runs SCHED_FIFO like the daemon's, 70 % when it had to share the CPU at normal
    /// priority with everything else on the machine.
    pub fn min_rate(&self) -> f64 {
        let share = if self.fifo.load(SeqCst) { 0.95 } else { 0.7 };
        share * self.config.loop_.rate_hz
    }

    /// Cycles per second over `f`, and what `f` returned.
    pub fn rate_during<T>(&self, f: impl FnOnce() -> T) -> (f64, T) {
        let c0 = self.shared.cycles.load(SeqCst);
        let t0 = Instant::now();
        let out = f();
        let dt = t0.elapsed().as_secs_f64();
        let dc = self.shared.cycles.load(SeqCst) - c0;
        (dc as f64 / dt, out)
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(s) = self.server.take() {
            let _ = s.join();
        }
        self.control.stop.store(true, SeqCst);
        if let Some(t) = self.loop_thread.take() {
            let _ = t.join();
        }
    }
}

/// SCHED_FIFO for the calling thread, as the daemon's loop has it, when permitted.
fn become_fifo() -> bool {
    let param = libc::sched_param { sched_priority: 20 };
    // SAFETY: sched_setscheduler on the calling thread (pid 0) with a valid param.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
}

fn control_thread(
    cfg: Config,
    shared: Arc<LoopShared>,
    mut commands: rtrb::Consumer<Command>,
    live: tokio::sync::broadcast::Sender<Sample>,
    control: Arc<LoopControl>,
    fifo: Arc<AtomicBool>,
) {
    fifo.store(become_fifo(), SeqCst);
    let mut ctl = Controller::new(&cfg);
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
    let period = Duration::from_secs_f64(1.0 / cfg.loop_.rate_hz);
    let mut next = Instant::now();
    let mut x = 0.0;
    shared.running.store(true, SeqCst);
    while !control.stop.load(Relaxed) {
        next += period;
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        } else if now - next > period {
            let missed = ((now - next).as_secs_f64() / period.as_secs_f64()) as u64;
            shared.overruns.fetch_add(1, Relaxed);
            shared.missed_periods.fetch_add(missed, Relaxed);
            next = now;
        }
        let woke = Instant::now();
        shared
            .wake_latency
            .record(woke.saturating_duration_since(next).as_nanos() as u64);
        if control.paused.load(Relaxed) {
            continue;
        }
        if control.fault.swap(false, SeqCst) {
            ctl.apply(Command::Stop);
            shared.safe_state.store(true, SeqCst);
        }
        while let Ok(cmd) = commands.pop() {
            control.popped.fetch_add(1, SeqCst);
            if ctl.apply(cmd) {
                control.applied.fetch_add(1, SeqCst);
                if ctl.mode() != msmd::control::Mode::Off {
                    shared.safe_state.store(false, SeqCst);
                }
            }
        }
        if let Ok(p) = rig.read() {
            x = p;
        }
        let seq = ctl.seq();
        let o = ctl.step(x);
        rig.apply(o.current);
        let safe = shared.safe_state.load(Relaxed);
        let s = Sample {
            seq,
            t: seq as f64 / cfg.loop_.rate_hz,
            mode: ctl.mode(),
            reference: o.reference as f32,
            position: o.position as f32,
            position_filtered: o.position_filtered as f32,
            error: o.error as f32,
            u_ff: o.u_ff as f32,
            u_pi: o.u_pi as f32,
            current: o.current as f32,
            flags: if o.saturated { flags::SATURATED } else { 0 }
                | if safe { flags::SAFE_STATE } else { 0 },
            wake_latency_us: woke.saturating_duration_since(next).as_nanos() as f32 / 1e3,
            cycle_time_us: woke.elapsed().as_nanos() as f32 / 1e3,
            log_time_ns: 0,
        };
        shared.last.store(&s);
        shared.reference.store(ctl.reference());
        shared.mode.store(ctl.mode() as u8, SeqCst);
        let _ = live.send(s);
        shared.cycle_time.record(woke.elapsed().as_nanos() as u64);
        shared.cycles.fetch_add(1, SeqCst);
    }
    shared.running.store(false, SeqCst);
}

/// A raw JSON-lines connection, to send anything at all.
pub struct Conn {
    pub reader: BufReader<UnixStream>,
    pub writer: UnixStream,
}

impl Conn {
    pub fn open(path: &Path) -> Conn {
        let s = UnixStream::connect(path).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        Conn {
            reader: BufReader::new(s.try_clone().unwrap()),
            writer: s,
        }
    }

    pub fn send_raw(&mut self, line: &str) {
        self.writer.write_all(line.as_bytes()).unwrap();
        self.writer.write_all(b"\n").unwrap();
    }

    /// The next line, `None` at EOF.
    pub fn read(&mut self) -> Option<Value> {
        let mut line = String::new();
        match self.reader.read_line(&mut line) {
            Ok(0) => None,
            Ok(_) => Some(serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line}"))),
            Err(e) => panic!("read: {e}"),
        }
    }

    pub fn raw(&mut self, line: &str) -> Value {
        self.send_raw(line);
        self.read().expect("a response")
    }

    pub fn req(&mut self, v: Value) -> Value {
        self.raw(&v.to_string())
    }

    pub fn ok(&mut self, v: Value) -> Value {
        let r = self.req(v.clone());
        assert_eq!(r["ok"], true, "{v} → {r}");
        r
    }

    pub fn status(&mut self) -> Value {
        self.ok(json!({"cmd": "status"}))
    }
}

/// The error code of a response.
pub fn code(r: &Value) -> &str {
    assert_eq!(r["ok"], false, "expected a refusal, got {r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "no message in {r}"
    );
    r["error"]["code"].as_str().unwrap()
}

/// Resident memory of this process, bytes.
pub fn rss_bytes() -> u64 {
    let text = std::fs::read_to_string("/proc/self/statm").unwrap();
    let pages: u64 = text.split_whitespace().nth(1).unwrap().parse().unwrap();
    pages * 4096
}
