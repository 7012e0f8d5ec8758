//! What the real `msmd` writes to its journal (stderr, as systemd captures it): the
//! episodes an operator needs to know why the rig stopped, once each, at their level.

mod common;

use common::daemon::{iio_tree, Daemon};
use std::time::{Duration, Instant};

fn wait_for(d: &Daemon, what: &str, pred: impl Fn(&serde_json::Value) -> bool) {
    let t = Instant::now();
    loop {
        let s = d.req(r#"{"cmd":"status"}"#);
        if pred(&s) {
            return;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "{what}: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The lines of `journal` that contain every one of `words`.
fn lines_with<'a>(journal: &'a str, words: &[&str]) -> Vec<&'a str> {
    journal
        .lines()
        .filter(|l| words.iter().all(|w| l.contains(w)))
        .collect()
}

#[test]
fn the_journal_says_why_the_rig_stopped_once_per_episode() {
    let root = tempfile::tempdir().unwrap();
    let dev = iio_tree(root.path());
    let mut d = Daemon::start(&format!(
        "[daq]\nbackend = \"iio\"\n[daq.iio]\ndevice = \"{}\"\n\
         [control]\nmode = \"current\"\nreference = \"step:value=1A\"\n",
        dev.display()
    ));
    // A short run of unreadable values: one episode, ridden through.
    std::fs::write(dev.join("in_voltage0_raw"), "garbage\n").unwrap();
    wait_for(&d, "faults counted", |s| {
        s["daq"]["faults"]["parse_errors"].as_u64() > Some(0)
    });
    std::fs::write(dev.join("in_voltage0_raw"), "1000\n").unwrap();
    wait_for(&d, "readings back", |s| s["daq"]["consecutive_faults"] == 0);
    // A log rotation.
    assert_eq!(d.req(r#"{"cmd":"record","action":"rotate"}"#)["ok"], true);
    // The ADC stays unreadable: the safe state.
    std::fs::write(dev.join("in_voltage0_raw"), "garbage\n").unwrap();
    wait_for(&d, "safe state", |s| s["safe_state"] == true);
    // A mode command leaves it (and the next failed cycle takes the loop back).
    std::fs::write(dev.join("in_voltage0_raw"), "1000\n").unwrap();
    wait_for(&d, "readings back", |s| s["daq"]["consecutive_faults"] == 0);
    assert_eq!(d.req(r#"{"cmd":"mode","mode":"current"}"#)["ok"], true);
    let (code, journal) = d.terminate();
    assert_eq!(code, Some(0), "{journal}");

    // Count the episodes in the log (both files): the journal says each once. The
    // first run of faults is short, but on a loaded machine it may last the 10 ms
    // that end in the safe state too; the log says which.
    let mut events = Vec::new();
    for f in d.logs() {
        events.extend(
            msmd::log::reader::LogReader::open(&f)
                .unwrap()
                .events()
                .unwrap(),
        );
    }
    let count = |kind: &str| events.iter().filter(|(_, e)| e["event"] == kind).count();
    let safe_entries = events
        .iter()
        .filter(|(_, e)| e["event"] == "safe_state" && e["reason"] == "daq_faults")
        .count();
    assert!(safe_entries >= 1, "{events:?}");
    let starts = lines_with(&journal, &["WARN", "DAQ fault at cycle"]);
    assert_eq!(
        starts.len(),
        count("daq_fault"),
        "one line per fault episode:\n{journal}"
    );
    assert!(starts.len() >= 2, "{journal}");
    let back = lines_with(&journal, &["WARN", "DAQ delivers again", "failed cycles"]);
    assert_eq!(
        back.len(),
        count("daq_recovered"),
        "each episode's end:\n{journal}"
    );
    let safe = lines_with(&journal, &["ERROR", "safe state entered", "daq_faults"]);
    assert_eq!(
        safe.len(),
        safe_entries,
        "the safe state, with its reason:\n{journal}"
    );
    assert!(
        safe[0].contains("failed DAQ cycles in a row"),
        "{}",
        safe[0]
    );
    let left = lines_with(&journal, &["WARN", "safe state left", "mode current"]);
    assert_eq!(left.len(), 1, "{journal}");
    let rotated = lines_with(&journal, &["INFO", "log rotated"]);
    assert_eq!(rotated.len(), 1, "{journal}");
    assert!(
        lines_with(&journal, &["INFO", "control loop stopped at 0 A"]).len() == 1,
        "{journal}"
    );
    assert!(!journal.contains('\x1b'), "no ANSI colours off a terminal");
}
