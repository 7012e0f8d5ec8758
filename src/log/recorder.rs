//! The daemon's recorder thread (docs/mcap.md): drains the control thread's
//! sample and event queues, feeds the live stream, and writes the MCAP log with
//! flushes every `log.flush_ms` and rotation past `log.rotate_mb`.
//!
//! The loop never waits for the log: the queues are wait-free SPSC rings, and a write
//! error (disk full, …) only stops recording — the thread keeps draining and counts
//! what is lost until a `record start` opens a new file.

use super::journal::Journal;
use super::schema::Level;
use super::writer::McapLog;
use super::{LogError, LogMeta, RecordAction, RecorderControl, RecorderStatus};
use crate::config::Config;
use crate::model::hysteresis::{ModelBook, ModelRecord};
use crate::rt::shared::LoopShared;
use crate::sample::{LoopEvent, Sample};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Samples drained per pass before the thread looks at events and requests.
const BATCH: usize = 8192;
/// Sleep when both queues are empty.
const IDLE: Duration = Duration::from_millis(1);
/// How long [`Recorder::request`] waits for the thread's answer.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

type Reply = std::result::Result<Option<PathBuf>, String>;

enum Msg {
    Request(RecordAction, mpsc::SyncSender<Reply>),
    Note(Level, String, u64),
    Shutdown,
}

struct Ctl {
    status: Mutex<RecorderStatus>,
    tx: Mutex<mpsc::Sender<Msg>>,
    shared: Arc<LoopShared>,
}

/// The recorder thread's handle: [`RecorderControl`] for the socket server, plus
/// [`Recorder::note`] and [`Recorder::shutdown`].
pub struct Recorder {
    ctl: Arc<Ctl>,
    thread: Option<JoinHandle<super::Result<Option<PathBuf>>>>,
}

/// `msmd-YYYYmmdd-HHMMSS` of a time (UTC).
pub fn file_stem(t: SystemTime) -> String {
    let secs = t
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "msmd-{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// Create a new log in `dir` named for now, adding `-1`, `-2`, … rather than
/// overwriting anything.
pub fn create_in(dir: &Path, meta: &LogMeta) -> super::Result<McapLog> {
    let stem = file_stem(SystemTime::now());
    for n in 0..100_000u32 {
        let name = if n == 0 {
            format!("{stem}.mcap")
        } else {
            format!("{stem}-{n}.mcap")
        };
        match McapLog::create(&dir.join(name), meta) {
            Err(LogError::Exists { .. }) => continue,
            other => return other,
        }
    }
    Err(LogError::Exists {
        path: dir.join(format!("{stem}-*.mcap")),
    })
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Start the recorder thread. Creates `log.dir` if needed and, with
/// `log.record_at_start`, the first file (an error here refuses the start with the
/// file's name and the reason). `models` is the book of the loop's model port: every
/// file starts with the model in force on `/msm/model`, and each swap the loop reports
/// is written there too (docs/mcap.md).
pub fn spawn(
    cfg: &Config,
    meta: LogMeta,
    samples: rtrb::Consumer<Sample>,
    events: rtrb::Consumer<LoopEvent>,
    live: tokio::sync::broadcast::Sender<Sample>,
    shared: Arc<LoopShared>,
    models: Arc<ModelBook>,
) -> std::io::Result<Recorder> {
    let dir = cfg.log.dir.clone();
    std::fs::create_dir_all(&dir).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("cannot create log.dir {}: {e}", dir.display()),
        )
    })?;
    let log = if cfg.log.record_at_start {
        Some(create_in(&dir, &meta).map_err(|e| std::io::Error::other(e.to_string()))?)
    } else {
        None
    };
    let (tx, rx) = mpsc::channel();
    let ctl = Arc::new(Ctl {
        status: Mutex::new(RecorderStatus::default()),
        tx: Mutex::new(tx),
        shared: shared.clone(),
    });
    let mut w = Worker {
        dir,
        meta,
        flush_every: Duration::from_millis(cfg.log.flush_ms),
        rotate_bytes: (cfg.log.rotate_mb * 1024.0 * 1024.0) as u64,
        period_ns: 1e9 / cfg.loop_.rate_hz,
        want: log.is_some(),
        log,
        dirty: false,
        last_flush: Instant::now(),
        closed_total: 0,
        dropped: 0,
        error: None,
        last_sample: None,
        ctl: ctl.clone(),
        journal: Journal::default(),
        model: models.start(),
        models,
    };
    if let Some(log) = w.log.as_mut() {
        let msg = format!(
            "recording to {} (msmd {})",
            log.path().display(),
            w.meta.version
        );
        if let Err(e) = log
            .write_note(Level::Info, &msg, now_ns())
            .and_then(|()| log.write_model(&w.model, now_ns()))
        {
            return Err(std::io::Error::other(e.to_string()));
        }
        w.journal.file_opened(log.path(), None);
    }
    w.publish();
    let thread = std::thread::Builder::new()
        .name("msmd-recorder".into())
        .spawn(move || w.run(samples, events, live, rx))?;
    Ok(Recorder {
        ctl,
        thread: Some(thread),
    })
}

impl Recorder {
    /// Record a daemon text event (e.g. a client's uid and command) in the current file.
    pub fn note(&self, level: Level, message: impl Into<String>) {
        let tx = self.ctl.tx.lock().unwrap_or_else(|e| e.into_inner());
        let _ = tx.send(Msg::Note(level, message.into(), now_ns()));
    }

    /// Drain both queues to the end, finish the file, join the thread; returns the last
    /// file written, if recording.
    pub fn shutdown(mut self) -> super::Result<Option<PathBuf>> {
        self.stop()
    }

    fn stop(&mut self) -> super::Result<Option<PathBuf>> {
        {
            let tx = self.ctl.tx.lock().unwrap_or_else(|e| e.into_inner());
            let _ = tx.send(Msg::Shutdown);
        }
        let t = self.thread.take().expect("joined once");
        match t.join() {
            Ok(r) => r,
            Err(_) => Err(LogError::Io {
                path: PathBuf::from("msmd-recorder"),
                cause: std::io::Error::other("the recorder thread panicked"),
            }),
        }
    }
}

impl Drop for Recorder {
    /// A recorder dropped without [`Recorder::shutdown`] still drains and finishes its file.
    fn drop(&mut self) {
        if self.thread.is_some() {
            let _ = self.stop();
        }
    }
}

impl RecorderControl for Recorder {
    fn request(&self, action: RecordAction) -> Reply {
        let (reply_tx, reply_rx) = mpsc::sync_channel(1);
        {
            let tx = self.ctl.tx.lock().unwrap_or_else(|e| e.into_inner());
            tx.send(Msg::Request(action, reply_tx))
                .map_err(|_| "the recorder has stopped".to_string())?;
        }
        reply_rx
            .recv_timeout(REQUEST_TIMEOUT)
            .map_err(|_| "the recorder did not answer".to_string())?
    }

    fn note(&self, message: &str) {
        Recorder::note(self, Level::Info, message);
    }

    fn status(&self) -> RecorderStatus {
        let mut s = self
            .ctl
            .status
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        s.dropped += self.ctl.shared.samples_lost.load(Relaxed);
        s
    }
}

struct Worker {
    dir: PathBuf,
    meta: LogMeta,
    flush_every: Duration,
    /// 0 = no rotation.
    rotate_bytes: u64,
    period_ns: f64,
    log: Option<McapLog>,
    /// Recording is wanted (started and not stopped by the user).
    want: bool,
    /// Something was written since the last flush.
    dirty: bool,
    last_flush: Instant,
    /// Samples in files closed so far (finished, or complete chunks of failed ones).
    closed_total: u64,
    /// Samples lost to write failures (queue losses are added from `LoopShared`).
    dropped: u64,
    error: Option<String>,
    /// (seq, log_time) of the latest sample, to stamp events.
    last_sample: Option<(u64, u64)>,
    ctl: Arc<Ctl>,
    /// What reaches the operator's journal.
    journal: Journal,
    /// The models sent to the loop, and the one in force (as far as the events drained
    /// so far tell): the first message on `/msm/model` of every file.
    models: Arc<ModelBook>,
    model: ModelRecord,
}

impl Worker {
    fn run(
        mut self,
        mut samples: rtrb::Consumer<Sample>,
        mut events: rtrb::Consumer<LoopEvent>,
        live: tokio::sync::broadcast::Sender<Sample>,
        rx: mpsc::Receiver<Msg>,
    ) -> super::Result<Option<PathBuf>> {
        let mut shutting = false;
        loop {
            let mut work = 0usize;
            while work < BATCH {
                let Ok(s) = samples.pop() else { break };
                work += 1;
                let _ = live.send(s);
                self.sample(&s);
            }
            while let Ok(ev) = events.pop() {
                work += 1;
                self.event(&ev);
            }
            while let Ok(msg) = rx.try_recv() {
                match msg {
                    Msg::Request(action, reply) => {
                        let _ = reply.send(self.request(action));
                    }
                    Msg::Note(level, text, t) => {
                        if let Some(log) = self.log.as_mut() {
                            let r = log.write_note(level, &text, t);
                            self.dirty = true;
                            self.check(r);
                        }
                    }
                    Msg::Shutdown => shutting = true,
                }
            }
            if self.dirty && self.last_flush.elapsed() >= self.flush_every {
                self.flush();
                if self.rotate_bytes > 0
                    && self
                        .log
                        .as_ref()
                        .is_some_and(|l| l.bytes_written() >= self.rotate_bytes)
                {
                    let _ = self.rotate();
                }
            }
            self.publish();
            if shutting && work == 0 {
                break;
            }
            if work == 0 {
                std::thread::sleep(IDLE);
            }
        }
        let result = match self.log.take() {
            Some(log) => {
                let path = log.path().to_path_buf();
                let n = log.samples();
                log.finish().map(|_| {
                    self.closed_total += n;
                    Some(path)
                })
            }
            None => Ok(None),
        };
        self.publish();
        result
    }

    #[inline]
    fn sample(&mut self, s: &Sample) {
        self.last_sample = Some((s.seq, s.log_time_ns));
        match self.log.as_mut() {
            Some(log) => match log.write_sample(s) {
                Ok(()) => self.dirty = true,
                Err(e) => self.fail(e),
            },
            None if self.want => self.dropped += 1,
            None => {}
        }
    }

    fn event(&mut self, ev: &LoopEvent) {
        self.journal.event(ev);
        let swapped = match *ev {
            LoopEvent::Model { seq, change, .. } => match self.models.ran(change, seq) {
                Some(r) => {
                    self.model = r;
                    true
                }
                None => {
                    tracing::error!(change, seq, "the loop runs a model swap the book lacks");
                    false
                }
            },
            _ => false,
        };
        let Some(log) = self.log.as_mut() else { return };
        let seq = crate::log::schema::event_seq(ev);
        let t = match self.last_sample {
            Some((s0, t0)) => {
                let dt = (seq as f64 - s0 as f64) * self.period_ns;
                (t0 as f64 + dt).max(0.0) as u64
            }
            None => now_ns(),
        };
        let mut r = log.write_event(ev, t);
        if swapped && r.is_ok() {
            r = log.write_model(&self.model, t);
        }
        self.dirty = true;
        self.check(r);
    }

    fn check(&mut self, r: super::Result<()>) {
        if let Err(e) = r {
            self.fail(e);
        }
    }

    /// A write failed: stop recording, count the samples not known to be on disk.
    fn fail(&mut self, e: LogError) {
        let msg = format!("recording stopped: {e}");
        self.journal.recorder_failed(&msg);
        self.error = Some(msg);
        self.dirty = false;
        if let Some(log) = self.log.take() {
            let a = log.abandon();
            self.closed_total += a.on_disk;
            self.dropped += a.samples - a.on_disk;
        }
    }

    fn flush(&mut self) {
        if let Some(log) = self.log.as_mut() {
            match log.flush() {
                Ok(()) => self.dirty = false,
                Err(e) => self.fail(e),
            }
        }
        self.last_flush = Instant::now();
    }

    fn open(&mut self, note: String, previous: Option<&std::path::Path>) -> Reply {
        match create_in(&self.dir, &self.meta) {
            Ok(mut log) => {
                let path = log.path().to_path_buf();
                if let Err(e) = log
                    .write_note(Level::Info, &note, now_ns())
                    .and_then(|()| log.write_model(&self.model, now_ns()))
                {
                    let msg = e.to_string();
                    self.error = Some(format!("recording stopped: {msg}"));
                    self.journal
                        .recorder_failed(&format!("recording stopped: {msg}"));
                    return Err(msg);
                }
                self.journal.file_opened(&path, previous);
                self.log = Some(log);
                self.dirty = true;
                self.error = None;
                self.last_flush = Instant::now();
                Ok(Some(path))
            }
            Err(e) => {
                let msg = e.to_string();
                self.error = Some(format!("recording stopped: {msg}"));
                self.journal
                    .recorder_failed(&format!("recording stopped: {msg}"));
                Err(msg)
            }
        }
    }

    /// Finish the current file; `Err` if finishing failed (the samples since the last
    /// flush are then counted as dropped).
    fn close(&mut self) -> std::result::Result<Option<PathBuf>, String> {
        let Some(log) = self.log.take() else {
            return Ok(None);
        };
        let path = log.path().to_path_buf();
        let (samples, durable) = (log.samples(), log.durable_samples());
        self.dirty = false;
        match log.finish() {
            Ok(_) => {
                self.closed_total += samples;
                Ok(Some(path))
            }
            Err(e) => {
                self.closed_total += durable;
                self.dropped += samples - durable;
                let msg = e.to_string();
                self.error = Some(format!("recording stopped: {msg}"));
                self.journal
                    .recorder_failed(&format!("recording stopped: {msg}"));
                Err(msg)
            }
        }
    }

    fn rotate(&mut self) -> Reply {
        let prev = self.close()?;
        let note = match &prev {
            Some(p) => format!("recording continues from {}", p.display()),
            None => "recording".into(),
        };
        self.open(note, prev.as_deref())
    }

    fn request(&mut self, action: RecordAction) -> Reply {
        let r = match action {
            RecordAction::Start => {
                if let Some(log) = &self.log {
                    Ok(Some(log.path().to_path_buf()))
                } else {
                    let note = match self.error.take() {
                        Some(e) => format!("recording resumed after: {e}"),
                        None => "recording started".into(),
                    };
                    self.want = true;
                    self.open(note, None)
                }
            }
            RecordAction::Stop => {
                self.want = false;
                self.close().map(|closed| {
                    self.journal.stopped_recording(closed.as_deref());
                    None
                })
            }
            RecordAction::Rotate => {
                if self.log.is_some() {
                    self.rotate()
                } else {
                    Err("not recording: `record start` first".into())
                }
            }
        };
        self.publish();
        r
    }

    fn publish(&self) {
        let mut s = self.ctl.status.lock().unwrap_or_else(|e| e.into_inner());
        s.file = self.log.as_ref().map(|l| l.path().to_path_buf());
        s.recording = self.log.is_some();
        s.samples = self.log.as_ref().map_or(0, |l| l.samples());
        s.total_samples = self.closed_total + s.samples;
        s.dropped = self.dropped;
        s.error.clone_from(&self.error);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_are_utc_civil_time() {
        let at = |s: u64| file_stem(UNIX_EPOCH + Duration::from_secs(s));
        // Expected names from Python's datetime.strftime in UTC.
        assert_eq!(at(1_797_138_840), "msmd-20261213-051400");
        assert_eq!(at(1_709_251_199), "msmd-20240229-235959");
        assert_eq!(at(0), "msmd-19700101-000000");
        assert_eq!(at(4_107_585_607), "msmd-21000301-120007");
    }

    #[test]
    fn create_in_never_reuses_a_name() {
        let dir = tempfile::tempdir().unwrap();
        let meta = LogMeta {
            config_toml: String::new(),
            version: "t".into(),
            backend: "mock".into(),
            rate_hz: 2000.0,
        };
        let now = SystemTime::now();
        let mut precious = Vec::new();
        for t in [now, now + Duration::from_secs(1)] {
            for name in [
                format!("{}.mcap", file_stem(t)),
                format!("{}-1.mcap", file_stem(t)),
            ] {
                let p = dir.path().join(name);
                std::fs::write(&p, b"earlier run").unwrap();
                precious.push(p);
            }
        }
        let logs: Vec<McapLog> = (0..3)
            .map(|_| create_in(dir.path(), &meta).unwrap())
            .collect();
        let mut paths: Vec<_> = logs.iter().map(|l| l.path().to_path_buf()).collect();
        for p in &precious {
            assert!(!paths.contains(p), "{} reused", p.display());
            assert_eq!(std::fs::read(p).unwrap(), b"earlier run");
        }
        paths.sort();
        paths.dedup();
        assert_eq!(paths.len(), 3);
        for l in logs {
            l.finish().unwrap();
        }
    }
}
