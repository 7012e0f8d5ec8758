//! `msmctl log info` and `msmctl log recover` (docs/cli.md) through the real binary.

mod common;

use common::log::{meta, realistic_samples};
use msmd::control::flags;
use msmd::log::McapLog;
use msmd::sample::LoopEvent;
use std::path::Path;
use std::process::{Command, Output};

fn msmctl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// 6000 samples with seq 3000..3009 missing, flags on a few, a samples_lost event;
/// flushed every 1000; left unfinished.
fn crashed_log(path: &Path) {
    let mut samples = realistic_samples(6000, 31);
    samples[100].flags |= flags::OVERRUN;
    samples[200].flags |= flags::SAFE_STATE | flags::DAQ_FAULT;
    let mut log = McapLog::create(path, &meta()).unwrap();
    for (i, s) in samples.iter().enumerate() {
        if (3000..3010).contains(&i) {
            continue;
        }
        if i == 3010 {
            log.write_event(
                &LoopEvent::SamplesLost {
                    seq: 3010,
                    samples: 10,
                },
                s.log_time_ns,
            )
            .unwrap();
        }
        log.write_sample(s).unwrap();
        if (i + 1) % 1000 == 0 {
            log.flush().unwrap();
        }
    }
    log.write_sample(&samples[0]).unwrap(); // unflushed: lost in the "crash"
    std::mem::forget(log);
}

#[test]
fn info_and_recover_on_a_crashed_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    crashed_log(&path);
    let p = path.to_str().unwrap();
    let o = msmctl(&["log", "info", p]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("complete    no"), "{t}");
    assert!(t.contains("samples     5990 (seq 0 … 5999)"), "{t}");
    assert!(
        t.contains("seq gaps    1 (10 samples missing; 10 reported lost"),
        "{t}"
    );
    assert!(t.contains("overrun 1 · daq_fault 1 · safe_state 1"), "{t}");
    assert!(t.contains("[loop]"), "the config is printed: {t}");

    let o = msmctl(&["log", "recover", p]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("5990 samples"), "{t}");
    let out = dir.path().join("run.recovered.mcap");
    let o = msmctl(&["log", "info", "--json", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["complete"], true);
    assert_eq!(v["samples"], 5990);
    assert_eq!(v["seq_gaps"], 1);
    assert_eq!(v["missing_samples"], 10);
    assert_eq!(v["event_kinds"]["samples_lost"], 1);
    assert_eq!(v["rate_hz"], 2000.0);
    assert!((v["duration_s"].as_f64().unwrap() - 3.0).abs() < 1e-12);

    let again = msmctl(&["log", "recover", p]);
    assert!(!again.status.success());
    assert!(
        text(&again).contains("never overwrites"),
        "{}",
        text(&again)
    );

    let custom = dir.path().join("elsewhere.mcap");
    let o = msmctl(&["log", "recover", p, "-o", custom.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(custom.exists());
}

#[test]
fn info_on_a_non_log_names_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("notes.txt");
    std::fs::write(&p, "hello").unwrap();
    let o = msmctl(&["log", "info", p.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o).contains("is not an MCAP file"), "{}", text(&o));
    let o = msmctl(&[
        "log",
        "info",
        dir.path().join("missing.mcap").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("missing.mcap"), "{}", text(&o));
}
