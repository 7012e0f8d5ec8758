//! `msmctl replay --parquet OUT FILE...` through the real binary, read back by an
//! independent reader (Python `pyarrow`): one row per sample, the same seq, reference,
//! position and current bit for bit as the MCAP, the segment number and label, and a
//! `run` column when several logs (or a directory) go to one file. With `CI` set a
//! missing pyarrow fails the test; elsewhere it is skipped with a notice (`.ci/run`
//! installs it).

use msmd::log::LogReader;
use msmd::sample::Sample;
use std::path::Path;
use std::process::Command;

fn msmctl(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_msmctl"))
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A run of the project's own recorder: `msmctl simulate --out`, a step then a sine.
fn simulate(path: &Path, seed: &str) {
    let o = msmctl(&[
        "simulate",
        "--mode",
        "2dof",
        "-r",
        "step:value=200um,for=1s",
        "-r",
        "sine:offset=200um,amplitude=100um,frequency=2Hz,for=1.5s",
        "--seed",
        seed,
        "--out",
        path.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
}

fn samples(path: &Path) -> Vec<Sample> {
    LogReader::open(path)
        .unwrap()
        .samples()
        .collect::<Result<_, _>>()
        .unwrap()
}

const READER: &str = r#"
import json, sys
import pyarrow.parquet as pq
t = pq.read_table(sys.argv[1])
out = {"rows": t.num_rows, "columns": t.column_names,
       "types": {f.name: str(f.type) for f in t.schema}}
for c in t.column_names:
    out[c] = t.column(c).to_pylist()
json.dump(out, sys.stdout)
"#;

/// The table as pyarrow reads it, or `None` when pyarrow is missing outside CI.
fn read_parquet(path: &Path) -> Option<serde_json::Value> {
    let available = Command::new("python3")
        .args(["-c", "import pyarrow.parquet"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !available {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: the independent Parquet reader is missing (pip install pyarrow)"
        );
        eprintln!("skipped: the independent Parquet reader is not installed (pip install pyarrow)");
        return None;
    }
    let o = Command::new("python3")
        .args(["-c", READER])
        .arg(path)
        .output()
        .unwrap();
    assert!(o.status.success(), "pyarrow: {}", text(&o));
    Some(serde_json::from_slice(&o.stdout).unwrap())
}

/// Rows `from..from + s.len()` of `t` hold `s`, bit for bit.
fn assert_rows(t: &serde_json::Value, from: usize, s: &[Sample]) {
    let f32_at = |c: &str, i: usize| t[c][i].as_f64().unwrap() as f32;
    for (k, x) in s.iter().enumerate() {
        let i = from + k;
        assert_eq!(t["seq"][i].as_u64().unwrap(), x.seq, "row {i}");
        assert_eq!(
            f32_at("reference", i).to_bits(),
            x.reference.to_bits(),
            "row {i}"
        );
        assert_eq!(
            f32_at("position", i).to_bits(),
            x.position.to_bits(),
            "row {i}"
        );
        assert_eq!(
            f32_at("current", i).to_bits(),
            x.current.to_bits(),
            "row {i}"
        );
        assert_eq!(
            t["t"][i].as_f64().unwrap().to_bits(),
            x.t.to_bits(),
            "row {i}"
        );
        assert_eq!(
            t["flags"][i].as_u64().unwrap(),
            u64::from(x.flags),
            "row {i}"
        );
        assert_eq!(t["mode"][i].as_u64().unwrap(), x.mode as u64, "row {i}");
        assert_eq!(
            t["log_time_ns"][i].as_u64().unwrap(),
            x.log_time_ns,
            "row {i}"
        );
    }
}

#[test]
fn parquet_export_matches_the_log_sample_for_sample() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("run.mcap");
    simulate(&log, "3");
    let expected = samples(&log);
    let out = dir.path().join("run.parquet");
    let o = msmctl(&[
        "replay",
        log.to_str().unwrap(),
        "--parquet",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("parquet: "), "{}", text(&o));
    // Never overwritten.
    let again = msmctl(&[
        "replay",
        log.to_str().unwrap(),
        "--parquet",
        out.to_str().unwrap(),
    ]);
    assert!(!again.status.success());
    assert!(text(&again).contains("must not exist"), "{}", text(&again));

    let Some(t) = read_parquet(&out) else { return };
    assert_eq!(t["rows"].as_u64().unwrap(), expected.len() as u64);
    let cols: Vec<&str> = t["columns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    // The segment and its label, then every field of the one field table.
    let mut want = vec!["segment", "label"];
    want.extend(msmd::sample::Sample::FIELDS.iter().map(|f| f.name));
    assert_eq!(cols, want);
    assert_eq!(t["types"]["seq"], "uint64");
    assert_eq!(t["types"]["reference"], "float");
    assert_rows(&t, 0, &expected);
    // Two segments, numbered as in the metrics table, labelled by their reference.
    let seg: Vec<u64> = t["segment"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(seg[0], 1);
    assert_eq!(*seg.last().unwrap(), 2);
    assert!(seg.windows(2).all(|w| w[0] <= w[1]));
    let first_of_2 = seg.iter().position(|&s| s == 2).unwrap();
    assert_eq!(first_of_2, 2000, "the sine starts after 1 s at 2 kHz");
    let label = |i: usize| t["label"][i].as_str().unwrap().to_string();
    assert!(label(0).contains("step"), "{}", label(0));
    assert!(label(first_of_2).contains("sine"), "{}", label(first_of_2));
}

#[test]
fn several_logs_or_a_directory_go_to_one_file_with_a_run_column() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir(&logs).unwrap();
    let (a, b) = (logs.join("a.mcap"), logs.join("b.mcap"));
    simulate(&a, "1");
    simulate(&b, "2");
    let (sa, sb) = (samples(&a), samples(&b));
    let out = dir.path().join("both.parquet");
    let o = msmctl(&[
        "replay",
        logs.to_str().unwrap(),
        "--parquet",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    // A bad input among several leaves no half-written export behind.
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not a log").unwrap();
    let failed = dir.path().join("failed.parquet");
    let o = msmctl(&[
        "replay",
        a.to_str().unwrap(),
        junk.to_str().unwrap(),
        "--parquet",
        failed.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("junk.mcap"), "{}", text(&o));
    assert!(!failed.exists(), "the failed export was removed");

    let Some(t) = read_parquet(&out) else { return };
    assert_eq!(t["rows"].as_u64().unwrap(), (sa.len() + sb.len()) as u64);
    assert_eq!(t["columns"][0], "run");
    let runs: Vec<&str> = t["run"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(runs[..sa.len()].iter().all(|r| r.ends_with("a.mcap")));
    assert!(runs[sa.len()..].iter().all(|r| r.ends_with("b.mcap")));
    assert_rows(&t, 0, &sa);
    assert_rows(&t, sa.len(), &sb);
    assert_eq!(t["segment"][sa.len()], 1, "segments count per run");
}
