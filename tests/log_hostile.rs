//! Logs from elsewhere are untrusted input: crafted MCAP files, written byte by byte
//! here, with absurd lengths (an inner record of 2^60 bytes, chunks declaring 1 GiB and
//! 8 GiB uncompressed, a chunk of 700 000 messages) and metadata rates of 0, NaN, −1 and
//! 1e300. Each goes through the real `msmctl` (`log info`, `log recover`, `replay`) under
//! an address-space limit: it must exit with an error naming the byte offset (or succeed
//! where the file is sound), never die of a signal, and its peak memory stays bounded.

mod common;

use common::log::{meta, realistic_samples};
use msmd::log::{LogMeta, McapLog};
use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};

/// Address space the child may map: the 512 MiB of data the reader may hold at most,
/// plus the binary, thread stacks and allocator arenas. A 1 GiB buffer cannot fit.
const AS_LIMIT: u64 = 1 << 30;
/// Peak resident memory allowed, bytes. wait4's figure is an upper bound: it includes
/// what the child shared with this test process between fork and exec.
const RSS_LIMIT: u64 = 512 << 20;

struct Run {
    code: i32,
    stdout: String,
    stderr: String,
    max_rss: u64,
}

/// Run `msmctl args` under [`AS_LIMIT`]; the exit code (panics if a signal killed it)
/// and its peak RSS from wait4.
fn msmctl(args: &[&str]) -> Run {
    let dir = tempfile::tempdir().unwrap();
    let (out, err) = (dir.path().join("out"), dir.path().join("err"));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_msmctl"));
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(std::fs::File::create(&err).unwrap());
    // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let r = libc::rlimit {
                rlim_cur: AS_LIMIT,
                rlim_max: AS_LIMIT,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let child = cmd.spawn().unwrap();
    let mut status = 0;
    // SAFETY: plain wait4 on our own child, with valid out-pointers.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut usage) };
    assert_eq!(pid, child.id() as i32, "wait4");
    std::mem::forget(child);
    let stdout = std::fs::read_to_string(&out).unwrap();
    let stderr = std::fs::read_to_string(&err).unwrap();
    assert!(
        !libc::WIFSIGNALED(status),
        "msmctl {args:?} was killed by signal {}:\n{stdout}{stderr}",
        libc::WTERMSIG(status)
    );
    assert!(libc::WIFEXITED(status));
    let max_rss = usage.ru_maxrss as u64 * 1024;
    assert!(
        max_rss <= RSS_LIMIT,
        "msmctl {args:?} peaked at {} MiB:\n{stdout}{stderr}",
        max_rss >> 20
    );
    Run {
        code: libc::WEXITSTATUS(status),
        stdout,
        stderr,
        max_rss,
    }
}

// ---- MCAP records, byte by byte (the MCAP format: opcode, u64 length, body) ----

fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
}

fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn map(out: &mut Vec<u8>, pairs: &[(&str, &str)]) {
    let mut m = Vec::new();
    for (k, v) in pairs {
        string(&mut m, k);
        string(&mut m, v);
    }
    out.extend_from_slice(&(m.len() as u32).to_le_bytes());
    out.extend_from_slice(&m);
}

fn header() -> Vec<u8> {
    let mut f = b"\x89MCAP0\r\n".to_vec();
    let mut b = Vec::new();
    string(&mut b, "");
    string(&mut b, "crafted");
    record(&mut f, 0x01, &b);
    f
}

fn metadata(f: &mut Vec<u8>, m: &LogMeta, rate: &str) {
    let mut b = Vec::new();
    string(&mut b, "msmd");
    map(
        &mut b,
        &[
            ("backend", &m.backend),
            ("config", &m.config_toml),
            ("rate_hz", rate),
            ("version", &m.version),
        ],
    );
    record(f, 0x0C, &b);
}

/// The schema (id 1) and channel (id 1) of `/msm/sample`, as records.
fn sample_schema_and_channel() -> Vec<u8> {
    let mut out = Vec::new();
    let mut b = Vec::new();
    b.extend_from_slice(&1u16.to_le_bytes());
    string(&mut b, msmd::log::schema::SAMPLE_SCHEMA_NAME);
    string(&mut b, msmd::log::schema::SAMPLE_SCHEMA_ENCODING);
    string(&mut b, msmd::log::schema::SAMPLE_SCHEMA);
    record(&mut out, 0x03, &b);
    let mut b = Vec::new();
    b.extend_from_slice(&1u16.to_le_bytes());
    b.extend_from_slice(&1u16.to_le_bytes());
    string(&mut b, msmd::log::schema::SAMPLE_TOPIC);
    string(&mut b, msmd::log::schema::SAMPLE_MESSAGE_ENCODING);
    map(&mut b, &[]);
    record(&mut out, 0x04, &b);
    out
}

fn message(out: &mut Vec<u8>, channel: u16, seq: u32, log_time: u64, data: &[u8]) {
    let mut b = Vec::with_capacity(22 + data.len());
    b.extend_from_slice(&channel.to_le_bytes());
    b.extend_from_slice(&seq.to_le_bytes());
    b.extend_from_slice(&log_time.to_le_bytes());
    b.extend_from_slice(&log_time.to_le_bytes());
    b.extend_from_slice(data);
    record(out, 0x05, &b);
}

/// A chunk record holding `records` (zstd-compressed), declaring `uncompressed_size`.
fn chunk(f: &mut Vec<u8>, records: &[u8], uncompressed_size: u64) -> u64 {
    let offset = f.len() as u64;
    let data = zstd::bulk::compress(records, 3).unwrap();
    let mut b = Vec::new();
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&0u64.to_le_bytes());
    b.extend_from_slice(&uncompressed_size.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes()); // no CRC
    string(&mut b, "zstd");
    b.extend_from_slice(&(data.len() as u64).to_le_bytes());
    b.extend_from_slice(&data);
    record(f, 0x06, &b);
    offset
}

/// A file whose first chunk holds the schema, the channel and `inner` after them, as
/// msmd's writer lays out its files; returns the file and the chunk's offset.
fn file_with_chunk(inner: &[u8], declared: Option<u64>) -> (Vec<u8>, u64) {
    let mut f = header();
    metadata(&mut f, &meta(), "2000");
    let mut records = sample_schema_and_channel();
    records.extend_from_slice(inner);
    let size = declared.unwrap_or(records.len() as u64);
    let at = chunk(&mut f, &records, size);
    (f, at)
}

fn sample_bytes(seq: u64) -> Vec<u8> {
    let mut s = realistic_samples(1, 1)[0];
    s.seq = seq;
    let mut out = Vec::new();
    msmd::log::schema::encode(&s, &mut out);
    out
}

/// Every command refuses `bytes` with an error naming `offset`.
fn refused_everywhere(name: &str, bytes: &[u8], offset: u64, what: &str) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("{name}.mcap"));
    std::fs::write(&path, bytes).unwrap();
    refused_everywhere_at(name, &path, offset, what);
}

/// Every command refuses the file at `path` with an error naming `offset`.
fn refused_everywhere_at(name: &str, path: &std::path::Path, offset: u64, what: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = path.to_str().unwrap();
    let out = dir.path().join("out.mcap");
    for args in [
        vec!["log", "info", p],
        vec!["log", "recover", p, "-o", out.to_str().unwrap()],
        vec!["replay", p],
    ] {
        let r = msmctl(&args);
        println!(
            "{name}: msmctl {args:?}: exit {}, peak {} MiB: {}",
            r.code,
            r.max_rss >> 20,
            r.stderr.trim()
        );
        assert_ne!(r.code, 0, "{name}: {args:?} accepted it:\n{}", r.stdout);
        assert!(
            r.stderr.contains(&format!("byte {offset}")),
            "{name}: {args:?} does not name byte {offset}:\n{}",
            r.stderr
        );
        assert!(
            r.stderr.contains(what),
            "{name}: {args:?} does not say {what:?}:\n{}",
            r.stderr
        );
        assert!(!out.exists(), "{name}: recover left a half-written output");
    }
}

#[test]
fn an_inner_record_of_2_pow_60_bytes_is_refused_by_offset() {
    for len in [1u64 << 60, 1 << 30, 8 << 30, u64::MAX] {
        let mut inner = vec![0x05];
        inner.extend_from_slice(&len.to_le_bytes());
        inner.extend_from_slice(&[0u8; 64]);
        let (f, at) = file_with_chunk(&inner, None);
        refused_everywhere(
            &format!("inner-{len}"),
            &f,
            at,
            &format!("declares {len} bytes"),
        );
    }
}

#[test]
fn chunks_declaring_1_gib_8_gib_and_2_pow_60_uncompressed_are_refused() {
    for size in [1u64 << 30, 8 << 30, 1 << 60] {
        let inner = sample_bytes(0);
        let mut m = Vec::new();
        message(&mut m, 1, 0, 1, &inner);
        let (f, at) = file_with_chunk(&m, Some(size));
        refused_everywhere(
            &format!("chunk-{size}"),
            &f,
            at,
            &format!("declares {size} bytes uncompressed"),
        );
    }
}

#[test]
fn a_chunk_smaller_than_it_decompresses_to_is_refused() {
    let mut m = Vec::new();
    for k in 0..100 {
        message(&mut m, 1, k, 1 + k as u64, &sample_bytes(k as u64));
    }
    // Declares 1000 bytes; its zstd data holds ~9 KB.
    let (f, at) = file_with_chunk(&m, Some(1000));
    refused_everywhere("short-declared", &f, at, "decompress");
}

#[test]
fn a_chunk_length_beyond_its_record_and_a_record_beyond_the_limit_are_refused() {
    // A chunk whose compressed records declare 8 GiB inside a record of a few bytes.
    let mut f = header();
    metadata(&mut f, &meta(), "2000");
    let at = f.len() as u64;
    let mut b = Vec::new();
    b.extend_from_slice(&[0u8; 16]);
    b.extend_from_slice(&100u64.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    string(&mut b, "zstd");
    b.extend_from_slice(&(8u64 << 30).to_le_bytes());
    b.extend_from_slice(&[0u8; 100]);
    record(&mut f, 0x06, &b);
    refused_everywhere("records-len", &f, at, "declare 8589934592 bytes");

    // A metadata record of 100 MiB (the file is sparse: its bytes are never written).
    let dir = tempfile::tempdir().unwrap();
    let mut f = header();
    let at = f.len() as u64;
    f.push(0x0C);
    f.extend_from_slice(&(100u64 << 20).to_le_bytes());
    let path = dir.path().join("big.mcap");
    std::fs::write(&path, &f).unwrap();
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(f.len() as u64 + (100 << 20)).unwrap();
    drop(file);
    refused_everywhere_at("big-metadata", &path, at, "more than the 64 MiB");
}

#[test]
fn a_chunk_of_700_000_messages_reads_in_bounded_memory() {
    // 700 000 samples in one chunk (~60 MB uncompressed, a few MB compressed): read
    // without one allocation per message.
    let n = 700_000u64;
    let one = sample_bytes(0);
    let mut m = Vec::with_capacity(n as usize * (9 + 22 + one.len()));
    let mut payload = one.clone();
    for k in 0..n {
        payload[..8].copy_from_slice(&k.to_le_bytes());
        message(&mut m, 1, k as u32, 1_000 + k * 500_000, &payload);
    }
    let (f, _) = file_with_chunk(&m, None);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("many.mcap");
    std::fs::write(&path, &f).unwrap();
    drop((f, m));
    let p = path.to_str().unwrap();
    let r = msmctl(&["log", "info", "--json", p]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["samples"], n);
    assert_eq!(v["last_seq"], n - 1);
    println!("log info: peak {} MiB", r.max_rss >> 20);
    let r = msmctl(&["replay", "--json", p]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v[0]["replay"]["totals"]["samples"], n);
    println!("replay: peak {} MiB", r.max_rss >> 20);
    let out = dir.path().join("many.recovered.mcap");
    let r = msmctl(&["log", "recover", p]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    assert!(r.stdout.contains(&format!("{n} samples")), "{}", r.stdout);
    println!("log recover: peak {} MiB", r.max_rss >> 20);
    assert!(out.exists());

    // 2 M messages on a topic msmd does not know, with empty payloads (~62 MB).
    let mut m = Vec::with_capacity(2_000_000 * 31);
    for k in 0..2_000_000u32 {
        message(&mut m, 9, k, k as u64, &[]);
    }
    let (f, _) = file_with_chunk(&m, None);
    let path = dir.path().join("other.mcap");
    std::fs::write(&path, &f).unwrap();
    let r = msmctl(&["log", "info", "--json", path.to_str().unwrap()]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["samples"], 0);
    println!(
        "2 M foreign messages, log info: peak {} MiB",
        r.max_rss >> 20
    );
}

#[test]
fn a_metadata_rate_of_0_nan_minus_1_or_1e300_is_unknown_not_a_duration() {
    let dir = tempfile::tempdir().unwrap();
    for (k, rate) in [0.0, f64::NAN, -1.0, 1e300, f64::INFINITY]
        .into_iter()
        .enumerate()
    {
        let path = dir.path().join(format!("rate-{k}.mcap"));
        let m = LogMeta {
            rate_hz: rate,
            ..meta()
        };
        let mut log = McapLog::create(&path, &m).unwrap();
        for s in realistic_samples(4000, 5) {
            log.write_sample(&s).unwrap();
        }
        log.finish().unwrap();
        let p = path.to_str().unwrap();
        let r = msmctl(&["log", "info", p]);
        assert_eq!(r.code, 0, "rate {rate}: {}{}", r.stdout, r.stderr);
        let duration = r
            .stdout
            .lines()
            .find(|l| l.starts_with("duration"))
            .unwrap();
        assert!(
            duration.contains("unknown controller time") && duration.contains("wall clock"),
            "rate {rate}: {duration}"
        );
        for bad in ["inf", "NaN", "-"] {
            assert!(
                !duration.contains(bad),
                "rate {rate}: {bad} in {duration:?}"
            );
        }
        assert!(
            r.stdout.contains("rate unknown") && r.stdout.contains("rate_hz"),
            "rate {rate}: {}",
            r.stdout
        );
        let r = msmctl(&["log", "info", "--json", p]);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert!(v["rate_hz"].is_null() && v["duration_s"].is_null(), "{v}");
        assert_eq!(v["samples"], 4000);
        // The wall clock still says how long the run was: 4000 cycles at 2 kHz.
        let wall = v["wall_s"].as_f64().unwrap();
        assert!((wall - 1.9995).abs() < 1e-3, "{wall}");
    }
    // A sound rate is used as it is.
    let path = dir.path().join("rate-ok.mcap");
    let mut log = McapLog::create(&path, &meta()).unwrap();
    for s in realistic_samples(4000, 5) {
        log.write_sample(&s).unwrap();
    }
    log.finish().unwrap();
    let r = msmctl(&["log", "info", "--json", path.to_str().unwrap()]);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["rate_hz"], 2000.0);
    assert_eq!(v["duration_s"], 2.0);
}

#[test]
fn the_crafted_files_are_valid_mcap_apart_from_their_flaw() {
    // The same builder with honest lengths gives a file every command reads: the
    // refusals above are about the absurd lengths, not the builder.
    let mut m = Vec::new();
    for k in 0..1000u32 {
        message(
            &mut m,
            1,
            k,
            1_000_000 + k as u64 * 500_000,
            &sample_bytes(k as u64),
        );
    }
    let (f, _) = file_with_chunk(&m, None);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("honest.mcap");
    std::fs::write(&path, &f).unwrap();
    let p = path.to_str().unwrap();
    let r = msmctl(&["log", "info", "--json", p]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["samples"], 1000);
    assert_eq!(v["seq_gaps"], 0);
    let r = msmctl(&["replay", p]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    let r = msmctl(&["log", "recover", p]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
}

#[test]
fn absurd_lengths_after_good_chunks_fail_replay_and_recover_keeps_what_precedes_them() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.mcap");
    let mut log = McapLog::create(&good, &meta()).unwrap();
    for s in realistic_samples(3000, 9) {
        log.write_sample(&s).unwrap();
    }
    log.flush().unwrap();
    std::mem::forget(log); // a crash: no summary
    let base = std::fs::read(&good).unwrap();

    // A chunk declaring 8 GiB uncompressed: skipped by recover, an error elsewhere.
    let mut f = base.clone();
    let mut m = Vec::new();
    message(&mut m, 1, 0, 1, &sample_bytes(5000));
    let at = chunk(&mut f, &m, 8 << 30);
    // A chunk whose records declare 2^60 bytes inside a record of a few bytes: the
    // framing is gone from here on.
    let mut f2 = f.clone();
    let stop_at = f2.len() as u64;
    let mut b = Vec::new();
    b.extend_from_slice(&[0u8; 16]);
    b.extend_from_slice(&100u64.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    string(&mut b, "zstd");
    b.extend_from_slice(&(1u64 << 60).to_le_bytes());
    b.extend_from_slice(&[0u8; 100]);
    record(&mut f2, 0x06, &b);

    for (name, bytes) in [("bad-chunk", &f), ("bad-chunk-then-stop", &f2)] {
        let path = dir.path().join(format!("{name}.mcap"));
        std::fs::write(&path, bytes).unwrap();
        let p = path.to_str().unwrap();
        for args in [vec!["replay", p], vec!["log", "info", p]] {
            let r = msmctl(&args);
            assert_ne!(r.code, 0, "{name}: {args:?}: {}", r.stdout);
            assert!(
                r.stderr.contains(&format!("byte {at}")),
                "{name}: {args:?}: {}",
                r.stderr
            );
        }
        let r = msmctl(&["log", "recover", p]);
        assert_eq!(r.code, 0, "{name}: {}{}", r.stdout, r.stderr);
        assert!(r.stdout.contains("3000 samples"), "{name}: {}", r.stdout);
        assert!(
            r.stdout
                .contains(&format!("left out a corrupt chunk at byte {at}")),
            "{name}: {}",
            r.stdout
        );
        if name == "bad-chunk-then-stop" {
            assert!(
                r.stdout
                    .contains(&format!("dropped the rest from byte {stop_at}")),
                "{name}: {}",
                r.stdout
            );
        }
        let out = dir.path().join(format!("{name}.recovered.mcap"));
        let r = msmctl(&["log", "info", "--json", out.to_str().unwrap()]);
        let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
        assert_eq!(v["samples"], 3000);
        assert_eq!(v["read_from"], "summary");
    }
}

#[test]
fn recover_copies_chunks_whole_and_rewrites_those_whose_channel_was_left_out() {
    let dir = tempfile::tempdir().unwrap();
    // Chunk A: the sample schema and channel 1, 200 samples. Chunk B: undecodable (it
    // would have defined channel 2). Chunk C: 300 samples on channel 1 and 50 messages
    // on channel 2, which is defined nowhere now.
    let mut f = header();
    metadata(&mut f, &meta(), "2000");
    let mut a = sample_schema_and_channel();
    for k in 0..200u32 {
        message(&mut a, 1, k, 1_000 + k as u64, &sample_bytes(k as u64));
    }
    chunk(&mut f, &a, a.len() as u64);
    let b_at = f.len() as u64;
    let mut b = Vec::new();
    b.extend_from_slice(&[0u8; 16]);
    b.extend_from_slice(&4096u64.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes());
    string(&mut b, "zstd");
    b.extend_from_slice(&64u64.to_le_bytes());
    b.extend_from_slice(&[0xA5u8; 64]);
    record(&mut f, 0x06, &b);
    let mut c = Vec::new();
    for k in 200..500u32 {
        message(&mut c, 1, k, 1_000 + k as u64, &sample_bytes(k as u64));
        if k % 6 == 0 {
            message(&mut c, 2, k, 1_000 + k as u64, b"other");
        }
    }
    chunk(&mut f, &c, c.len() as u64);
    let input = dir.path().join("holes.mcap");
    std::fs::write(&input, &f).unwrap();
    let r = msmctl(&["log", "recover", input.to_str().unwrap()]);
    assert_eq!(r.code, 0, "{}{}", r.stdout, r.stderr);
    assert!(r.stdout.contains("500 samples"), "{}", r.stdout);
    assert!(
        r.stdout
            .contains(&format!("left out a corrupt chunk at byte {b_at}")),
        "{}",
        r.stdout
    );
    let out = dir.path().join("holes.recovered.mcap");
    let back: Vec<u64> = msmd::log::LogReader::open(&out)
        .unwrap()
        .samples()
        .map(|s| s.unwrap().seq)
        .collect();
    assert_eq!(back, (0..500).collect::<Vec<u64>>());
    if let Some(v) = common::python::check(&out) {
        assert_eq!(v["samples"], 500);
        assert_eq!(v["has_summary"], true);
    }

    // A sound crashed log is copied chunk for chunk: the same compressed bytes.
    let crashed = dir.path().join("crashed.mcap");
    let mut log = McapLog::create(&crashed, &meta()).unwrap();
    for (i, s) in realistic_samples(5000, 4).iter().enumerate() {
        log.write_sample(s).unwrap();
        if (i + 1) % 1000 == 0 {
            log.flush().unwrap();
        }
    }
    std::mem::forget(log);
    let out = dir.path().join("crashed.recovered.mcap");
    msmd::log::recover(&crashed, &out).unwrap();
    let chunks = |p: &std::path::Path| -> Vec<Vec<u8>> {
        let bytes = std::fs::read(p).unwrap();
        // The unfinished input ends in a cut; its chunks are those before.
        mcap::read::LinearReader::new(&bytes)
            .unwrap()
            .map_while(|r| r.ok())
            .filter_map(|r| match r {
                mcap::records::Record::Chunk { data, .. } => Some(data.into_owned()),
                _ => None,
            })
            .collect()
    };
    assert_eq!(chunks(&out).len(), 6);
    assert_eq!(chunks(&crashed), chunks(&out));
    if let Some(v) = common::python::check(&out) {
        assert_eq!(v["samples"], 5000);
        assert_eq!(v["seq_gaps"], 0);
        assert_eq!(v["has_summary"], true);
    }
    let summary = mcap::Summary::read(&std::fs::read(&out).unwrap())
        .unwrap()
        .expect("a summary");
    assert_eq!(summary.chunk_indexes.len(), 6);
    assert_eq!(summary.stats.unwrap().message_count, 5000);
}
