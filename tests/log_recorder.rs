//! The recorder thread (docs/mcap.md): drains the queues,
//! streams live, flushes, rotates, obeys `record`, survives write errors.

mod common;

use common::log::{assert_same, meta, realistic_samples};
use msmd::config::Config;
use msmd::control::{Command, Mode};
use msmd::log::{recorder, LogReader, RecordAction, Recorder, RecorderControl};
use msmd::rt::shared::LoopShared;
use msmd::sample::{LoopEvent, Sample};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Rig {
    rec: Recorder,
    samples: rtrb::Producer<Sample>,
    events: rtrb::Producer<LoopEvent>,
    live: tokio::sync::broadcast::Receiver<Sample>,
    shared: Arc<LoopShared>,
}

fn config(dir: &Path, at_start: bool, flush_ms: u64, rotate_mb: f64) -> Config {
    let mut cfg = Config::default();
    cfg.log.dir = dir.to_path_buf();
    cfg.log.record_at_start = at_start;
    cfg.log.flush_ms = flush_ms;
    cfg.log.rotate_mb = rotate_mb;
    cfg
}

fn start(cfg: &Config) -> Rig {
    let (sp, sc) = rtrb::RingBuffer::new(cfg.loop_.queue_samples);
    let (ep, ec) = rtrb::RingBuffer::new(1024);
    let (tx, rx) = tokio::sync::broadcast::channel(1 << 16);
    let shared = Arc::new(LoopShared::new(cfg.loop_.rate_hz, "mock", Mode::Off));
    let book = Arc::new(msmd::model::hysteresis::ModelBook::new(
        msmd::model::HysteresisModel::from_config(&cfg.model),
        msmd::model::ModelSource::Config,
    ));
    let rec = recorder::spawn(cfg, meta(), sc, ec, tx, shared.clone(), book).unwrap();
    Rig {
        rec,
        samples: sp,
        events: ep,
        live: rx,
        shared,
    }
}

fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(20), "timed out: {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn read(path: &Path) -> Vec<Sample> {
    LogReader::open(path)
        .unwrap()
        .samples()
        .collect::<Result<_, _>>()
        .unwrap()
}

fn mcaps(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    v.sort();
    v
}

#[test]
fn records_every_sample_and_event_and_streams_them_live() {
    let dir = tempfile::tempdir().unwrap();
    let mut rig = start(&config(dir.path(), true, 1000, 256.0));
    let samples = realistic_samples(30_000, 7);
    rig.events.push(LoopEvent::Started { seq: 0 }).unwrap();
    for s in &samples[..15_000] {
        rig.samples.push(*s).unwrap();
    }
    rig.events
        .push(LoopEvent::Applied {
            seq: 15_000,
            command: Command::Mode(Mode::Pi),
        })
        .unwrap();
    for s in &samples[15_000..] {
        while rig.samples.push(*s).is_err() {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    rig.events.push(LoopEvent::Stopped { seq: 29_999 }).unwrap();
    wait_for("drained", || rig.rec.status().total_samples == 30_000);
    let st = rig.rec.status();
    assert!(st.recording);
    assert_eq!(st.samples, 30_000);
    assert_eq!(st.dropped, 0);
    assert_eq!(st.error, None);
    let file = st.file.clone().unwrap();
    let name = file.file_name().unwrap().to_str().unwrap().to_string();
    assert!(
        name.starts_with("msmd-")
            && name.ends_with(".mcap")
            && name.len() == "msmd-20261213-051400.mcap".len(),
        "{name}"
    );
    let mut live = 0;
    while let Ok(s) = rig.live.try_recv() {
        assert_same(&s, &samples[live]);
        live += 1;
    }
    assert_eq!(live, 30_000, "every sample on the live stream");
    let path = rig.rec.shutdown().unwrap().unwrap();
    assert_eq!(path, file);
    let back = read(&path);
    assert_eq!(back.len(), 30_000);
    for (a, b) in samples.iter().zip(&back) {
        assert_same(a, b);
    }
    let r = LogReader::open(&path).unwrap();
    assert!(r.is_complete());
    let evs: Vec<_> = r.events().unwrap();
    let loop_events: Vec<_> = evs
        .iter()
        .filter_map(|(t, v)| msmd::log::schema::parse_event(v).map(|e| (*t, e)))
        .collect();
    assert_eq!(loop_events.len(), 3);
    assert_eq!(
        loop_events[1].1,
        LoopEvent::Applied {
            seq: 15_000,
            command: Command::Mode(Mode::Pi)
        }
    );
    // Stamped with the wall clock of its cycle's sample (within the sample jitter).
    let t = loop_events[1].0 as i64 - samples[15_000].log_time_ns as i64;
    assert!(t.abs() < 1_000_000, "event stamped {t} ns off its sample");
    assert!(evs.iter().any(|(_, v)| v["event"] == "note"));
}

#[test]
fn samples_reach_the_file_within_flush_ms_while_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut rig = start(&config(dir.path(), true, 100, 256.0));
    let samples = realistic_samples(1500, 8);
    for s in &samples {
        rig.samples.push(*s).unwrap();
    }
    let t = Instant::now();
    let file = rig.rec.status().file.unwrap();
    let mut n = 0;
    while n < 1500 {
        assert!(
            t.elapsed() < Duration::from_millis(600),
            "only {n} after {:?}",
            t.elapsed()
        );
        std::thread::sleep(Duration::from_millis(20));
        n = read(&file).len();
    }
    println!(
        "1500 samples readable after {:?} (flush_ms = 100)",
        t.elapsed()
    );
    assert!(
        !LogReader::open(&file).unwrap().is_complete(),
        "still being written"
    );
    rig.rec.shutdown().unwrap();
}

#[test]
fn rotation_splits_the_run_without_losing_or_repeating_a_sample() {
    let dir = tempfile::tempdir().unwrap();
    // 0.05 MiB: a new file about every 800 samples.
    let mut rig = start(&config(dir.path(), true, 5, 0.05));
    let samples = realistic_samples(12_000, 9);
    for chunk in samples.chunks(500) {
        for s in chunk {
            rig.samples.push(*s).unwrap();
        }
        std::thread::sleep(Duration::from_millis(12));
    }
    wait_for("drained", || rig.rec.status().total_samples == 12_000);
    rig.rec.shutdown().unwrap();
    let files = mcaps(dir.path());
    // About 15 files when the recorder keeps up; rotation is checked at flushes, so a
    // loaded machine makes fewer, larger ones. The point is the split itself.
    assert!(files.len() >= 2, "{} files", files.len());
    let mut all = Vec::new();
    for f in &files {
        let r = LogReader::open(f).unwrap();
        assert!(r.is_complete(), "{}", f.display());
        all.extend(read(f));
    }
    all.sort_by_key(|s| s.seq);
    assert_eq!(all.len(), 12_000);
    for (a, b) in samples.iter().zip(&all) {
        assert_same(a, b);
    }
}

#[test]
fn record_start_stop_rotate_and_queue_losses() {
    let dir = tempfile::tempdir().unwrap();
    let mut rig = start(&config(dir.path(), false, 50, 0.0));
    let samples = realistic_samples(4000, 10);
    let st = rig.rec.status();
    assert!(!st.recording && st.file.is_none());
    assert!(
        rig.rec.request(RecordAction::Rotate).is_err(),
        "rotate while stopped"
    );
    for s in &samples[..1000] {
        rig.samples.push(*s).unwrap();
    }
    let mut live = 0;
    wait_for("live", || {
        while rig.live.try_recv().is_ok() {
            live += 1;
        }
        live == 1000
    });
    assert_eq!(rig.rec.status().dropped, 0, "not recording is not losing");
    let a = rig.rec.request(RecordAction::Start).unwrap().unwrap();
    assert_eq!(
        rig.rec.request(RecordAction::Start).unwrap(),
        Some(a.clone())
    );
    for s in &samples[1000..2000] {
        rig.samples.push(*s).unwrap();
    }
    wait_for("a", || rig.rec.status().samples == 1000);
    let b = rig.rec.request(RecordAction::Rotate).unwrap().unwrap();
    assert_ne!(a, b);
    for s in &samples[2000..3000] {
        rig.samples.push(*s).unwrap();
    }
    wait_for("b", || rig.rec.status().samples == 1000);
    assert_eq!(rig.rec.request(RecordAction::Stop).unwrap(), None);
    for s in &samples[3000..] {
        rig.samples.push(*s).unwrap();
    }
    rig.shared.samples_lost.store(17, Relaxed);
    let st = rig.rec.status();
    assert_eq!(st.dropped, 17, "queue losses of the control thread count");
    assert_eq!(st.total_samples, 2000);
    assert!(!st.recording);
    assert_eq!(rig.rec.shutdown().unwrap(), None);
    let ra = read(&a);
    let rb = read(&b);
    assert_eq!((ra.len(), rb.len()), (1000, 1000));
    assert_eq!(ra[0].seq, 1000);
    assert_eq!(rb[0].seq, 2000);
    assert_eq!(mcaps(dir.path()).len(), 2);
}

#[test]
fn a_log_dir_that_vanishes_stops_recording_and_start_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let logdir = dir.path().join("logs");
    let mut rig = start(&config(&logdir, true, 20, 0.0));
    let samples = realistic_samples(3000, 12);
    for s in &samples[..1000] {
        rig.samples.push(*s).unwrap();
    }
    wait_for("first", || rig.rec.status().samples == 1000);
    let first = rig.rec.status().file.unwrap();
    let saved = dir.path().join("saved.mcap");
    std::fs::rename(&first, &saved).unwrap();
    std::fs::remove_dir(&logdir).unwrap();
    let e = rig.rec.request(RecordAction::Rotate).unwrap_err();
    assert!(e.contains("logs"), "{e}");
    let st = rig.rec.status();
    assert!(!st.recording);
    assert!(
        st.error.as_deref().unwrap().contains("recording stopped"),
        "{st:?}"
    );
    for s in &samples[1000..2000] {
        rig.samples.push(*s).unwrap();
    }
    wait_for("dropped", || rig.rec.status().dropped == 1000);
    std::fs::create_dir(&logdir).unwrap();
    let second = rig.rec.request(RecordAction::Start).unwrap().unwrap();
    assert!(rig.rec.status().error.is_none());
    for s in &samples[2000..] {
        rig.samples.push(*s).unwrap();
    }
    wait_for("second", || rig.rec.status().samples == 1000);
    assert_eq!(rig.rec.shutdown().unwrap(), Some(second.clone()));
    assert_eq!(
        read(&saved).len(),
        1000,
        "the rotated-away file was finished"
    );
    let back = read(&second);
    assert_eq!(back.len(), 1000);
    assert_eq!(back[0].seq, 2000);
    let evs = LogReader::open(&second).unwrap().events().unwrap();
    assert!(
        evs.iter()
            .any(|(_, v)| v["message"].as_str().unwrap().contains("resumed after")),
        "the new file says why it starts late"
    );
}

/// Not a test: the child half of
/// `a_write_error_mid_run_stops_recording_counts_losses_and_start_resumes`, which runs it
/// with `--ignored --exact`. A file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored) makes
/// writes fail with EFBIG mid-run, like a full disk.
#[test]
#[ignore = "a helper process of the write-error test, not a test"]
fn child_fsize_limit() {
    let Ok(dir) = std::env::var("MSMD_LOG_TEST_FSIZE") else {
        eprintln!("child_fsize_limit runs only as the child of a_write_error_mid_run_...");
        return;
    };
    let dir = PathBuf::from(dir);
    let limit = |bytes: libc::rlim_t| unsafe {
        let mut r: libc::rlimit = std::mem::zeroed();
        libc::getrlimit(libc::RLIMIT_FSIZE, &mut r);
        r.rlim_cur = bytes;
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &r), 0);
    };
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    limit(200_000);
    let mut rig = start(&config(&dir, true, 10, 0.0));
    let samples = realistic_samples(20_000, 13);
    let mut pushed = 0;
    while rig.rec.status().error.is_none() {
        assert!(pushed < 18_000, "the limit never hit");
        for s in &samples[pushed..pushed + 200] {
            rig.samples.push(*s).unwrap();
        }
        pushed += 200;
        std::thread::sleep(Duration::from_millis(3));
    }
    let st = rig.rec.status();
    assert!(!st.recording);
    assert!(st.file.is_none());
    let error = st.error.clone();
    let failed_at = pushed;
    for s in &samples[pushed..pushed + 1000] {
        rig.samples.push(*s).unwrap();
    }
    pushed += 1000;
    wait_for("lost counted", || {
        let st = rig.rec.status();
        st.total_samples + st.dropped == pushed as u64
    });
    let dropped_while_failed = rig.rec.status().dropped;
    limit(libc::RLIM_INFINITY);
    let second = rig.rec.request(RecordAction::Start).unwrap().unwrap();
    for s in &samples[pushed..pushed + 500] {
        rig.samples.push(*s).unwrap();
    }
    pushed += 500;
    wait_for("second", || rig.rec.status().samples == 500);
    let st = rig.rec.status();
    let last = rig.rec.shutdown().unwrap().unwrap();
    assert_eq!(last, second);
    println!(
        "RESULT {}",
        serde_json::json!({
            "error": error, "after_start": st.error, "pushed": pushed, "failed_at": failed_at,
            "dropped": st.dropped, "dropped_while_failed": dropped_while_failed,
            "total": st.total_samples, "second": second,
        })
    );
}

#[test]
fn a_write_error_mid_run_stops_recording_counts_losses_and_start_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            "child_fsize_limit",
            "--nocapture",
            "--test-threads=1",
        ])
        .env("MSMD_LOG_TEST_FSIZE", dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "child failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout
        .lines()
        .find_map(|l| l.split_once("RESULT ").map(|(_, r)| r))
        .expect("child reports");
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    println!("{v}");
    assert!(
        v["error"].as_str().unwrap().contains("File too large")
            || v["error"].as_str().unwrap().contains("file too large"),
        "{v}"
    );
    let files = mcaps(dir.path());
    assert_eq!(files.len(), 2, "{files:?}");
    let second = PathBuf::from(v["second"].as_str().unwrap());
    let first = files.iter().find(|f| **f != second).unwrap();
    // The failed file is readable up to its last complete chunk; every sample pushed
    // is either in a file or counted as dropped.
    let in_first = read(first).len() as u64;
    let in_second = read(&second).len() as u64;
    assert_eq!(in_second, 500);
    assert!(in_first > 0);
    assert_eq!(
        in_first + in_second + v["dropped"].as_u64().unwrap(),
        v["pushed"].as_u64().unwrap(),
        "{v}, {in_first} in the failed file"
    );
    assert_eq!(v["total"].as_u64().unwrap(), in_first + in_second);
    assert!(v["dropped_while_failed"].as_u64().unwrap() >= 1000);
    assert!(v["after_start"].is_null(), "record start clears the error");
}

#[test]
fn a_recorder_dropped_without_shutdown_still_finishes_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut rig = start(&config(dir.path(), true, 1000, 0.0));
    for s in &realistic_samples(500, 14) {
        rig.samples.push(*s).unwrap();
    }
    let file = rig.rec.status().file.unwrap();
    drop(rig);
    assert!(LogReader::open(&file).unwrap().is_complete());
    assert_eq!(read(&file).len(), 500);
}
