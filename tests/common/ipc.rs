//! The real control-socket server in-process on a temp socket, around the real
//! control loop (`rt::LoopHarness`, started by `rt::control_loop::spawn` as the
//! daemon starts it) on the mock backend behind [`Gate`], a DAQ wrapper whose knobs
//! hang the loop or give it a run of faults. A drain thread stands in for the
//! recorder: it forwards the samples to the live channel and counts the commands
//! the loop popped.

use msmd::config::Config;
use msmd::daq::mock::MockDaq;
use msmd::daq::{Clocking, Daq, DaqCounters, DaqError, DaqFault};
use msmd::ipc::server::{bind, serve, ServerContext};
use msmd::ipc::AccessPolicy;
use msmd::log::{RecordAction, RecorderControl, RecorderError, RecorderStatus};
use msmd::rt::control_loop::{self, RtSettings};
use msmd::rt::shared::{CommandSender, LoopShared};
use msmd::rt::{LoopHarness, PortSizes};
use msmd::sample::{LoopEvent, Sample};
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
    fn request(&self, action: RecordAction) -> Result<Option<PathBuf>, RecorderError> {
        let mut s = self.state.lock().unwrap();
        match action {
            RecordAction::Start | RecordAction::Rotate => {
                if action == RecordAction::Rotate && !s.recording {
                    return Err(RecorderError::NotRecording("nothing to rotate"));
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

/// Knobs of the loop under test, and what the drain thread counted.
#[derive(Default)]
pub struct LoopControl {
    /// Ends the loop (its last cycle at 0 A, as in the daemon).
    pub stop: Arc<AtomicBool>,
    /// While set the loop hangs in its DAQ read: no cycles, no pops.
    pub paused: AtomicBool,
    /// Set: the next reads fail, a run of the backend's `safe_after_faults`
    /// timeouts, which takes the loop to its safe state (mode off, 0 A).
    pub fault: AtomicBool,
    /// Commands the loop applied (`applied` events).
    applied: AtomicU64,
    /// Commands popped from the queue (`applied` and `dropped` events).
    popped: AtomicU64,
    /// Cycles whose samples and events the drain thread has handled.
    drained: AtomicU64,
}

/// The mock backend with [`LoopControl`]'s knobs in its read.
struct Gate {
    inner: MockDaq,
    control: Arc<LoopControl>,
    faults_left: u32,
    /// Timeouts given so far (counted as the backend's own, as a real one does).
    timeouts: u64,
}

impl Daq for Gate {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn clocking(&self) -> Clocking {
        self.inner.clocking()
    }
    fn safe_after_faults(&self) -> u32 {
        self.inner.safe_after_faults()
    }
    fn start(&mut self) -> Result<(), DaqError> {
        self.inner.start()
    }
    fn read(&mut self) -> Result<f64, DaqFault> {
        while self.control.paused.load(SeqCst) && !self.control.stop.load(SeqCst) {
            std::thread::sleep(Duration::from_millis(1));
        }
        if self.control.fault.swap(false, SeqCst) {
            self.faults_left = self.inner.safe_after_faults();
        }
        // The rig runs on through the faults, as a real one would.
        let x = self.inner.read();
        if self.faults_left > 0 {
            self.faults_left -= 1;
            self.timeouts += 1;
            return Err(DaqFault::Timeout);
        }
        x
    }
    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        self.inner.write(current)
    }
    fn safe(&mut self) {
        self.inner.safe()
    }
    fn stop(&mut self) {
        self.inner.stop()
    }
    fn true_position(&self) -> Option<f64> {
        self.inner.true_position()
    }
    fn counters(&self) -> DaqCounters {
        let mut c = self.inner.counters();
        c.faults += self.timeouts;
        c.timeouts += self.timeouts;
        c
    }
}

pub struct Harness {
    pub dir: tempfile::TempDir,
    pub path: PathBuf,
    pub config: Config,
    pub shared: Arc<LoopShared>,
    pub control: Arc<LoopControl>,
    pub recorder: Arc<TestRecorder>,
    pub ctx: Arc<ServerContext>,
    /// Whether the loop got SCHED_FIFO.
    fifo: bool,
    loop_thread: Option<std::thread::JoinHandle<()>>,
    drain_thread: Option<std::thread::JoinHandle<()>>,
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

    /// A harness whose every peer (this process's group) is read-only
    /// (`socket.readonly_group`, docs/protocol.md), with `edit_ctx` applied after.
    pub fn read_only(edit_ctx: impl FnOnce(&mut ServerContext)) -> Harness {
        let me_gid = nix::unistd::getegid().as_raw();
        Harness::with(
            |_| {},
            |ctx| {
                ctx.access = AccessPolicy {
                    readonly_gid: Some(me_gid),
                    exempt_privileged: false,
                    ..AccessPolicy::open()
                };
                edit_ctx(ctx);
            },
            Options::default(),
        )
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
        let control = Arc::new(LoopControl::default());
        let gate = Gate {
            inner: MockDaq::new(&config),
            control: control.clone(),
            faults_left: 0,
            timeouts: 0,
        };
        let sizes = PortSizes {
            commands: opts.queue,
            // Seconds of samples: a drain thread starved on a loaded machine
            // loses none.
            samples: 8192,
            events: 4096,
        };
        let LoopHarness { control: lp, ports } = LoopHarness::new(&config, Box::new(gate), sizes);
        let shared = ports.shared.clone();
        let (live, _) = tokio::sync::broadcast::channel::<Sample>(opts.live_capacity);
        let recorder = Arc::new(TestRecorder {
            dir: dir.path().to_path_buf(),
            ..Default::default()
        });
        let mut ctx = ServerContext::new(
            config.clone(),
            shared.clone(),
            CommandSender::new(ports.commands).with_trajectories(ports.trajectories),
            ports.model,
            recorder.clone(),
            live.clone(),
        )
        .unwrap();
        edit_ctx(&mut ctx);
        let ctx = Arc::new(ctx);
        let rt = RtSettings {
            // Below the daemon's default: the tests share the machine.
            priority: 20,
            cpu: None,
            require_realtime: false,
            mlocked: false,
            dma_latency_held: false,
        };
        let (loop_thread, report) = control_loop::spawn(lp, rt, control.stop.clone()).unwrap();
        let drain_thread = {
            let control = control.clone();
            let (mut samples, mut events) = (ports.samples, ports.events);
            std::thread::spawn(move || loop {
                let stopped = control.stop.load(SeqCst);
                // Samples first: the events of a cycle are queued before its sample.
                let mut last = None;
                while let Ok(s) = samples.pop() {
                    last = Some(s.seq);
                    let _ = live.send(s);
                }
                while let Ok(e) = events.pop() {
                    match e {
                        LoopEvent::Applied { .. } => {
                            control.applied.fetch_add(1, SeqCst);
                            control.popped.fetch_add(1, SeqCst);
                        }
                        LoopEvent::Dropped { .. } => {
                            control.popped.fetch_add(1, SeqCst);
                        }
                        _ => {}
                    }
                }
                if let Some(seq) = last {
                    control.drained.store(seq + 1, SeqCst);
                }
                if stopped {
                    return;
                }
                std::thread::sleep(Duration::from_millis(1));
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
            fifo: report.info.fifo,
            loop_thread: Some(loop_thread),
            drain_thread: Some(drain_thread),
            shutdown: Some(tx),
            server: Some(server),
        };
        h.wait_cycles(10);
        h
    }

    /// Wait until the loop has run `n` more cycles and their samples and events
    /// are drained.
    pub fn wait_cycles(&self, n: u64) {
        let target = self.shared.cycles.load(SeqCst) + n;
        self.wait_drained(target);
    }

    fn wait_drained(&self, cycles: u64) {
        let t0 = Instant::now();
        while self.shared.cycles.load(SeqCst) < cycles || self.control.drained.load(SeqCst) < cycles
        {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the loop does not run"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Commands popped from the queue by the cycles run so far.
    pub fn popped(&self) -> u64 {
        self.wait_drained(self.shared.cycles.load(SeqCst));
        self.control.popped.load(SeqCst)
    }

    /// Commands applied by the cycles run so far.
    pub fn applied(&self) -> u64 {
        self.wait_drained(self.shared.cycles.load(SeqCst));
        self.control.applied.load(SeqCst)
    }

    /// A run of DAQ faults (see [`LoopControl::fault`]), until the loop is in its
    /// safe state.
    pub fn daq_faults_until_safe(&self) {
        self.control.fault.store(true, SeqCst);
        let t0 = Instant::now();
        while !self.shared.safe_state.load(SeqCst) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the faults did not reach the safe state"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    pub fn conn(&self) -> Conn {
        Conn::open(&self.path)
    }

    /// The lowest loop rate a test accepts: 60 % of nominal when the loop runs
    /// SCHED_FIFO like the daemon's, 40 % when it had to share the CPU at normal
    /// priority with everything else on the machine. A server that held the loop up
    /// would stop it, not slow it by a few per cent; the margins are for a loaded 2-core
    /// VM whose host steals whole milliseconds (SCHED_FIFO measured 87 % there). The
    /// tight figures are the benchmarks' (README, Measured figures).
    pub fn min_rate(&self) -> f64 {
        let share = if self.fifo { 0.6 } else { 0.4 };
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
        if let Some(t) = self.drain_thread.take() {
            let _ = t.join();
        }
    }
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
