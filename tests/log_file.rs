//! McapLog → LogReader and the independent Python reader (docs/mcap.md): values, bytes per
//! sample, refusal to overwrite, and clear errors for malformed and foreign files.

mod common;

use common::log::{assert_same, meta, realistic_samples};
use msmd::control::{Command, Mode, Reference};
use msmd::log::schema::{self, parse_event, Level};
use msmd::log::{LogError, LogReader, McapLog};
use msmd::sample::{LoopEvent, SafeReason};
use std::path::Path;

fn events() -> Vec<LoopEvent> {
    vec![
        LoopEvent::Started { seq: 0 },
        LoopEvent::Applied {
            seq: 1,
            command: Command::Mode(Mode::TwoDof),
        },
        LoopEvent::Applied {
            seq: 2,
            command: Command::Reference(Reference::Sine {
                offset: 2e-4,
                amplitude: 1.5e-4,
                frequency: 1.0,
                cycles: None,
            }),
        },
        LoopEvent::DaqFault {
            seq: 500,
            consecutive: 1,
        },
        LoopEvent::SafeState {
            seq: 9000,
            reason: SafeReason::Shutdown,
        },
        LoopEvent::Stopped { seq: 9999 },
    ]
}

/// Write `samples` flushing every `flush_every`, with the test events and a note.
fn write(path: &Path, samples: &[msmd::sample::Sample], flush_every: usize) -> u64 {
    let mut log = McapLog::create(path, &meta()).unwrap();
    let evs = events();
    for (i, s) in samples.iter().enumerate() {
        for ev in evs.iter().filter(|e| schema::event_seq(e) == s.seq) {
            log.write_event(ev, s.log_time_ns).unwrap();
        }
        log.write_sample(s).unwrap();
        if (i + 1) % flush_every == 0 {
            log.flush().unwrap();
        }
    }
    log.write_note(
        Level::Info,
        "uid 1000: stop",
        samples.last().unwrap().log_time_ns,
    )
    .unwrap();
    let summary = log.finish().unwrap();
    assert_eq!(summary.samples, samples.len() as u64);
    assert_eq!(summary.bytes, std::fs::metadata(path).unwrap().len());
    summary.bytes
}

#[test]
fn samples_events_and_metadata_read_back_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let samples = realistic_samples(10_000, 1);
    write(&path, &samples, 2000);
    let r = LogReader::open(&path).unwrap();
    assert!(r.is_complete());
    assert_eq!(r.meta(), &meta());
    let back: Vec<_> = r.samples().collect::<Result<_, _>>().unwrap();
    assert_eq!(back.len(), samples.len());
    for (a, b) in samples.iter().zip(&back) {
        assert_same(a, b);
    }
    let evs = r.events().unwrap();
    assert_eq!(
        evs.len(),
        events().len() + 1,
        "events, the note and nothing else"
    );
    let parsed: Vec<_> = evs.iter().filter_map(|(_, v)| parse_event(v)).collect();
    assert_eq!(parsed, events());
    let note = evs.iter().find(|(_, v)| v["event"] == "note").unwrap();
    assert_eq!(note.1["message"], "uid 1000: stop");
    assert_eq!(note.0, samples.last().unwrap().log_time_ns);
}

#[test]
fn same_samples_give_bit_identical_payloads() {
    let dir = tempfile::tempdir().unwrap();
    let samples = realistic_samples(3000, 2);
    let (a, b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    write(&a, &samples, 700);
    write(&b, &samples, 1000);
    let payloads = |p: &Path| -> Vec<Vec<u8>> {
        LogReader::open(p)
            .unwrap()
            .samples()
            .map(|s| {
                let mut v = Vec::new();
                schema::encode(&s.unwrap(), &mut v);
                v
            })
            .collect()
    };
    let expected: Vec<Vec<u8>> = samples
        .iter()
        .map(|s| {
            let mut v = Vec::new();
            schema::encode(s, &mut v);
            v
        })
        .collect();
    assert_eq!(payloads(&a), expected);
    assert_eq!(payloads(&b), expected);
}

#[test]
fn a_realistic_run_takes_at_most_100_bytes_per_sample() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    // 60 s at 2 kHz, flushed every second (log.flush_ms = 1000) as the daemon does.
    let samples = realistic_samples(120_000, 3);
    let bytes = write(&path, &samples, 2000);
    let per = bytes as f64 / samples.len() as f64;
    println!(
        "{bytes} bytes for {} samples: {per:.1} bytes/sample",
        samples.len()
    );
    assert!(per <= 100.0, "{per:.1} bytes per sample");
}

#[test]
fn create_never_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    std::fs::write(&path, b"precious").unwrap();
    let err = McapLog::create(&path, &meta()).err().unwrap();
    assert!(matches!(err, LogError::Exists { .. }), "{err}");
    assert!(err.to_string().contains("never overwrites"));
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");
}

#[test]
fn the_python_mcap_reader_sees_the_same_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let samples = realistic_samples(5000, 4);
    write(&path, &samples, 2000);
    let Some(v) = common::python::check(&path) else {
        return;
    };
    assert_eq!(v["samples"], 5000);
    assert_eq!(v["seq_gaps"], 0);
    assert_eq!(v["has_summary"], true);
    let written = events()
        .iter()
        .filter(|e| schema::event_seq(e) < 5000)
        .count();
    assert_eq!(v["events"], written as u64 + 1);
    assert_eq!(v["event_kinds"]["applied"], 2);
    assert_eq!(
        v["metadata"]["msmd"],
        serde_json::json!(["backend", "config", "rate_hz", "version"])
    );
    assert_eq!(v["rate_hz"], 2000.0);
    for (key, s) in [("first", &samples[0]), ("last", samples.last().unwrap())] {
        let row = &v[key];
        assert_eq!(row["seq"], s.seq);
        assert_eq!(row["t"].as_f64().unwrap(), s.t);
        assert_eq!(row["mode"], s.mode as u8);
        assert_eq!(row["flags"], s.flags);
        assert_eq!(row["log_time"], s.log_time_ns);
        for (f, want) in [
            ("reference", s.reference),
            ("position", s.position),
            ("position_filtered", s.position_filtered),
            ("error", s.error),
            ("u_ff", s.u_ff),
            ("u_pi", s.u_pi),
            ("current", s.current),
            ("wake_latency_us", s.wake_latency_us),
            ("cycle_time_us", s.cycle_time_us),
        ] {
            assert_eq!(row[f].as_f64().unwrap(), want as f64, "{key}.{f}");
        }
    }
}

fn open_err(bytes: &[u8]) -> LogError {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    std::fs::write(&path, bytes).unwrap();
    LogReader::open(&path).expect_err("refused")
}

#[test]
fn malformed_files_give_clear_errors() {
    let e = open_err(b"");
    assert!(matches!(e, LogError::Empty { .. }), "{e}");
    assert!(e.to_string().contains("empty"), "{e}");

    let mut rng = msmd::rng::Rng::new(9);
    let random: Vec<u8> = (0..4096).map(|_| rng.next_u64() as u8).collect();
    let e = open_err(&random);
    assert!(matches!(e, LogError::NotMcap { .. }), "{e}");
    assert!(e.to_string().contains("not an MCAP file"), "{e}");

    let e = open_err(b"PK\x03\x04 a zip file");
    assert!(matches!(e, LogError::NotMcap { .. }), "{e}");

    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.mcap");
    write(&good, &realistic_samples(100, 5), 50);
    let bytes = std::fs::read(&good).unwrap();
    for cut in [4, 8, 12, 20] {
        let e = open_err(&bytes[..cut]);
        assert!(matches!(e, LogError::Truncated { .. }), "cut {cut}: {e}");
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}

/// A file from another program: valid MCAP, other schema.
fn foreign(path: &Path, schema_name: &str, schema_text: &str) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = mcap::Writer::new(std::io::BufWriter::new(f)).unwrap();
    let sid = w
        .add_schema(schema_name, "ros1msg", schema_text.as_bytes())
        .unwrap();
    let cid = w
        .add_channel(sid, "/chatter", "ros1", &Default::default())
        .unwrap();
    for i in 0..10u32 {
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: cid,
                sequence: i,
                log_time: i as u64,
                publish_time: i as u64,
            },
            &[4, 0, 0, 0, b'h', b'e', b'y', b'!'],
        )
        .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn foreign_mcap_files_are_not_msmd_logs() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ros.mcap");
    foreign(&p, "std_msgs/String", "string data\n");
    let e = LogReader::open(&p).err().unwrap();
    assert!(matches!(e, LogError::NotMsmd { .. }), "{e}");
    assert!(e.to_string().contains("not an msmd log"), "{e}");
    assert!(e.to_string().contains("std_msgs/String"), "{e}");

    // An msmd/Sample schema is read by field name (docs/mcap.md), but `t` must be a float64.
    let p = dir.path().join("impostor.mcap");
    foreign(&p, schema::SAMPLE_SCHEMA_NAME, "uint64 seq\nstring t\n");
    let e = LogReader::open(&p).err().unwrap();
    assert!(matches!(e, LogError::NotMsmd { .. }), "{e}");
    assert!(e.to_string().contains("cannot be read"), "{e}");
    assert!(e.to_string().contains("`t`"), "{e}");
    // A readable schema without the metadata record is still no msmd log.
    foreign(&p, schema::SAMPLE_SCHEMA_NAME, "uint64 seq\nfloat64 t\n");
    let e = LogReader::open(&p).err().unwrap();
    assert!(e.to_string().contains("no `msmd` metadata record"), "{e}");
}

#[test]
fn abandon_counts_exactly_the_samples_on_disk() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.mcap");
    let samples = realistic_samples(1500, 6);
    let mut log = McapLog::create(&path, &meta()).unwrap();
    for s in &samples[..1000] {
        log.write_sample(s).unwrap();
    }
    log.flush().unwrap();
    assert_eq!(log.durable_samples(), 1000);
    for s in &samples[1000..] {
        log.write_sample(s).unwrap();
    }
    assert_eq!(log.durable_samples(), 1000);
    // Without a write error the writer's drop still gets the open chunk out; the
    // count comes from the file, not from what was flushed.
    let a = log.abandon();
    assert_eq!((a.samples, a.on_disk), (1500, 1500));
    let back: Vec<_> = LogReader::open(&path)
        .unwrap()
        .samples()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(back.len(), 1500);
}

/// `/msm/model` reads back the same from a finished file (through its summary) and from
/// one cut short (by a walk), where only the models in complete chunks remain.
#[test]
fn models_read_back_from_the_summary_and_from_an_unfinished_file() {
    use msmd::model::{HysteresisModel, ModelRecord, ModelSource};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("models.mcap");
    let samples = realistic_samples(20_000, 1);
    let model = HysteresisModel::from_config(&msmd::config::ModelConfig::default());
    let mut written = Vec::new();
    let mut log = McapLog::create(&path, &meta()).unwrap();
    for (i, s) in samples.iter().enumerate() {
        if i % 5_000 == 0 {
            let r = ModelRecord {
                seq: s.seq,
                change: written.len() as u64,
                source: if i == 0 {
                    ModelSource::Config
                } else {
                    ModelSource::Adapt
                },
                model: model.clone(),
            };
            log.write_model(&r, s.log_time_ns).unwrap();
            written.push(r);
        }
        log.write_sample(s).unwrap();
        if (i + 1) % 1_000 == 0 {
            log.flush().unwrap();
        }
    }
    log.finish().unwrap();
    assert_eq!(LogReader::open(&path).unwrap().models().unwrap(), written);

    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 7 / 10]).unwrap();
    let read = LogReader::open(&cut).unwrap().models().unwrap();
    assert!(
        !read.is_empty() && read.len() < written.len(),
        "{} of {} models in the cut file",
        read.len(),
        written.len()
    );
    assert_eq!(read[..], written[..read.len()]);
}
