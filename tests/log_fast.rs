//! The fast paths of the offline tools keep their answers: `log info` from the summary
//! of a finished file gives the counts a full scan of the same data unfinished gives, and
//! chunks decoded on several threads give exactly the samples, events and replay report
//! of a sequential read.

mod common;

use common::log::{assert_same, meta, realistic_samples};
use msmd::analysis::replay::summarize;
use msmd::config::Config;
use msmd::control::{flags, Command, Reference};
use msmd::log::info::LogInfo;
use msmd::log::{LogReader, McapLog};
use msmd::sample::LoopEvent;
use std::path::Path;

/// 30 000 samples in chunks of 700 (the last one open), seq 12 000..12 019 missing,
/// flags on a few, events spread over the run; finished or left as a crash leaves it.
fn write_log(path: &Path, finish: bool) {
    let mut samples = realistic_samples(30_000, 41);
    samples[100].flags |= flags::OVERRUN;
    samples[200].flags |= flags::SAFE_STATE | flags::DAQ_FAULT;
    samples[25_000].flags |= flags::DAQ_FAULT;
    let mut log = McapLog::create(path, &meta()).unwrap();
    log.write_event(&LoopEvent::Started { seq: 0 }, samples[0].log_time_ns)
        .unwrap();
    log.write_event(
        &LoopEvent::Applied {
            seq: 0,
            command: Command::Reference(Reference::Step { value: 1e-4 }),
        },
        samples[0].log_time_ns,
    )
    .unwrap();
    for (i, s) in samples.iter().enumerate() {
        if (12_000..12_020).contains(&i) {
            continue;
        }
        if i == 12_020 {
            log.write_event(
                &LoopEvent::SamplesLost {
                    seq: 12_020,
                    samples: 20,
                },
                s.log_time_ns,
            )
            .unwrap();
        }
        if i == 20_000 {
            log.write_event(
                &LoopEvent::Applied {
                    seq: 20_000,
                    command: Command::Reference(Reference::Step { value: 2e-4 }),
                },
                s.log_time_ns,
            )
            .unwrap();
        }
        log.write_sample(s).unwrap();
        if (i + 1) % 700 == 0 {
            log.flush().unwrap();
        }
    }
    if finish {
        log.finish().unwrap();
    } else {
        log.flush().unwrap();
        std::mem::forget(log); // as if the process died: no summary
    }
}

/// Everything but how it was found.
fn counts(i: &LogInfo) -> serde_json::Value {
    let mut v = serde_json::to_value(i).unwrap();
    let o = v.as_object_mut().unwrap();
    for k in [
        "file",
        "bytes",
        "complete",
        "read_from",
        "cut_at",
        "cut_reason",
    ] {
        o.remove(k);
    }
    v
}

#[test]
fn log_info_from_the_summary_gives_the_counts_of_a_full_scan() {
    let dir = tempfile::tempdir().unwrap();
    let (done, crashed) = (
        dir.path().join("done.mcap"),
        dir.path().join("crashed.mcap"),
    );
    write_log(&done, true);
    write_log(&crashed, false);
    let fast = LogInfo::read(&done).unwrap();
    assert_eq!(fast.read_from, "summary", "{fast}");
    let scanned = LogInfo::scan(&done).unwrap();
    assert!(scanned.read_from.starts_with("scan"), "{scanned}");
    let unfinished = LogInfo::read(&crashed).unwrap();
    assert!(
        unfinished.read_from.starts_with("scan: unfinished"),
        "{unfinished}"
    );
    assert_eq!(counts(&fast), counts(&scanned));
    assert_eq!(counts(&fast), counts(&unfinished));
    // And the counts are the ones written.
    assert_eq!(fast.samples, 29_980);
    assert_eq!((fast.first_seq, fast.last_seq), (Some(0), Some(29_999)));
    assert_eq!((fast.seq_gaps, fast.missing_samples), (1, 20));
    assert_eq!(fast.lost_reported, 20);
    assert_eq!(
        (fast.overrun, fast.safe_state, fast.daq_fault),
        (1, 1, 2),
        "{fast}"
    );
    assert_eq!(fast.events, 4);
    assert_eq!(fast.event_kinds["applied"], 2, "{:?}", fast.event_kinds);
    assert_eq!(fast.duration_s, Some(15.0));

    // Through the binary: the finished file is read from its summary.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(["log", "info", done.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains("read from   summary"), "{text}");
    assert!(text.contains("samples     29980 (seq 0 … 29999)"), "{text}");

    // A recovered copy carries totals of its own: read from its summary, same counts.
    let rec = dir.path().join("crashed.recovered.mcap");
    msmd::log::recover(&crashed, &rec).unwrap();
    let r = LogInfo::read(&rec).unwrap();
    assert_eq!(r.read_from, "summary", "{r}");
    assert_eq!(counts(&r), counts(&fast));
}

#[test]
fn a_finished_file_whose_totals_disagree_with_its_statistics_is_scanned() {
    // A file msmd finished, then recovered with its last chunks cut: the recovered copy
    // is new and consistent, but a totals record copied from elsewhere would not be.
    // Here: the totals record claims one sample more than the MCAP statistics count.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lying.mcap");
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .create(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
    let m = meta();
    w.write_metadata(&mcap::records::Metadata {
        name: "msmd".into(),
        metadata: [
            ("config".to_string(), m.config_toml.clone()),
            ("version".to_string(), m.version.clone()),
            ("backend".to_string(), m.backend.clone()),
            ("rate_hz".to_string(), m.rate_hz.to_string()),
        ]
        .into(),
    })
    .unwrap();
    let schema = w
        .add_schema(
            msmd::log::schema::SAMPLE_SCHEMA_NAME,
            msmd::log::schema::SAMPLE_SCHEMA_ENCODING,
            msmd::log::schema::SAMPLE_SCHEMA.as_bytes(),
        )
        .unwrap();
    let ch = w
        .add_channel(
            schema,
            msmd::log::schema::SAMPLE_TOPIC,
            msmd::log::schema::SAMPLE_MESSAGE_ENCODING,
            &Default::default(),
        )
        .unwrap();
    let mut totals = msmd::log::info::SampleTotals::default();
    for s in realistic_samples(500, 3) {
        let mut buf = Vec::new();
        msmd::log::schema::encode(&s, &mut buf);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: s.seq as u32,
                log_time: s.log_time_ns,
                publish_time: s.log_time_ns,
            },
            &buf,
        )
        .unwrap();
        totals.push(s.seq, s.flags, s.log_time_ns);
    }
    totals.samples += 1;
    w.write_metadata(&totals.to_metadata()).unwrap();
    w.finish().unwrap();
    drop(w);
    let i = LogInfo::read(&path).unwrap();
    assert!(
        i.read_from
            .contains("statistics count 500 samples, its totals 501"),
        "{}",
        i.read_from
    );
    assert_eq!(i.samples, 500);
}

#[test]
fn chunks_decoded_in_parallel_give_exactly_the_sequential_samples_events_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    write_log(&path, true);
    let seq = LogReader::open(&path).unwrap().with_workers(1);
    let cfg = Config::from_toml(&seq.meta().config_toml).unwrap();
    let a: Vec<_> = seq.samples().collect::<Result<_, _>>().unwrap();
    let ev_a = seq.events().unwrap();
    for workers in [2, 3, 4] {
        let par = LogReader::open(&path).unwrap().with_workers(workers);
        let b: Vec<_> = par.samples().collect::<Result<_, _>>().unwrap();
        assert_eq!(a.len(), b.len(), "{workers} workers");
        for (x, y) in a.iter().zip(&b) {
            assert_same(x, y);
        }
        assert_eq!(par.events().unwrap(), ev_a, "{workers} workers");
        assert_eq!(par.events_walked().unwrap(), ev_a, "{workers} workers");
    }
    // Events from the summary's chunk indexes are those of a walk over every chunk.
    assert_eq!(seq.events_walked().unwrap(), ev_a);
    assert_eq!(ev_a.len(), 4);
    let loop_events = |r: &LogReader| -> Vec<LoopEvent> {
        r.events()
            .unwrap()
            .iter()
            .filter_map(|(_, v)| msmd::log::schema::parse_event(v))
            .collect()
    };
    let report = |r: LogReader| {
        let ev = loop_events(&r);
        let rep = summarize(
            r.samples().map(|s| s.map_err(anyhow::Error::from)),
            &ev,
            &cfg,
            0.5,
        )
        .unwrap();
        serde_json::to_string(&rep).unwrap()
    };
    let one = report(LogReader::open(&path).unwrap().with_workers(1));
    let four = report(LogReader::open(&path).unwrap().with_workers(4));
    assert_eq!(one, four);
    assert!(one.contains("\"samples\":29980"), "{one}");

    // A corrupt chunk is reported at the same place, after the same samples.
    let mut bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let c = &summary.chunk_indexes[20];
    let mid = (c.chunk_start_offset + c.chunk_length / 2) as usize;
    bytes[mid] ^= 0x5a;
    let bad = dir.path().join("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let upto = |workers| {
        let r = LogReader::open(&bad).unwrap().with_workers(workers);
        let mut n = 0;
        for s in r.samples() {
            match s {
                Ok(_) => n += 1,
                Err(e) => return (n, e.to_string()),
            }
        }
        panic!("the corrupt chunk was not reported");
    };
    let (n1, e1) = upto(1);
    let (n4, e4) = upto(4);
    assert_eq!((n1, &e1), (n4, &e4));
    assert!(
        e1.contains(&format!("byte {}", c.chunk_start_offset)),
        "{e1}"
    );
}
