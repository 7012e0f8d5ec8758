//! Crash recovery (docs/mcap.md): files cut at random
//! offsets and a writer killed with SIGKILL keep every complete chunk's samples.

mod common;

use common::log::{assert_same, meta, realistic_samples};
use msmd::log::recover::default_output;
use msmd::log::{recover, LogError, LogReader, McapLog};
use msmd::rng::Rng;
use msmd::sample::Sample;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

fn read_all(path: &Path) -> Vec<Sample> {
    LogReader::open(path)
        .unwrap()
        .samples()
        .collect::<Result<_, _>>()
        .unwrap()
}

/// (start, end) of every chunk of a finished file, from its summary.
fn chunk_ends(bytes: &[u8]) -> Vec<(u64, u64)> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("summary");
    summary
        .chunk_indexes
        .iter()
        .map(|c| (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length))
        .collect()
}

#[test]
fn a_file_cut_anywhere_recovers_exactly_its_complete_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    let per_chunk = 250;
    let samples = realistic_samples(40 * per_chunk, 11);
    let mut log = McapLog::create(&full, &meta()).unwrap();
    for (i, s) in samples.iter().enumerate() {
        log.write_sample(s).unwrap();
        if (i + 1) % per_chunk == 0 {
            log.flush().unwrap();
        }
    }
    log.finish().unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let chunks = chunk_ends(&bytes);
    // Chunk 0 holds the schemas and channels; each later one `per_chunk` samples.
    assert_eq!(chunks.len(), 41);
    let data_start = chunks[0].1;
    let data_end = chunks.last().unwrap().1;
    let mut rng = Rng::new(2024);
    let mut offsets: Vec<u64> = (0..18)
        .map(|_| data_start + (rng.uniform() * (data_end - data_start) as f64) as u64)
        .collect();
    // Exactly at a chunk's end, and one byte short of it.
    offsets.push(chunks[7].1);
    offsets.push(chunks[8].1 - 1);
    for (k, cut) in offsets.into_iter().enumerate() {
        let complete = chunks[1..].iter().filter(|(_, end)| *end <= cut).count();
        let expected = &samples[..complete * per_chunk];
        let input = dir.path().join(format!("cut{k}.mcap"));
        std::fs::write(&input, &bytes[..cut as usize]).unwrap();

        // Readable as it is, up to its last complete chunk.
        let direct = LogReader::open(&input).unwrap();
        assert!(!direct.is_complete());
        assert!(direct.warning().unwrap().contains("msmctl log recover"));
        let mut it = direct.samples();
        let mut n = 0;
        for s in it.by_ref() {
            s.unwrap();
            n += 1;
        }
        assert_eq!(n, expected.len(), "cut at {cut}: direct read");
        if chunks.iter().any(|&(start, end)| start < cut && cut < end) {
            let c = it.cut().expect("an offset inside a chunk is reported");
            assert!(c.what.contains("chunk"), "cut at {cut}: {}", c.what);
        }

        let out = default_output(&input);
        let rep = recover(&input, &out).unwrap();
        assert_eq!(rep.samples, expected.len() as u64, "cut at {cut}");
        assert!(!rep.input_complete);
        assert_eq!(
            std::fs::read(&input).unwrap(),
            &bytes[..cut as usize],
            "input untouched"
        );
        let r = LogReader::open(&out).unwrap();
        assert!(r.is_complete(), "cut at {cut}: output has its summary");
        assert_eq!(r.warning(), None);
        assert_eq!(r.meta(), &meta());
        let back = read_all(&out);
        assert_eq!(back.len(), expected.len(), "cut at {cut}");
        for (a, b) in expected.iter().zip(&back) {
            assert_same(a, b);
        }
    }
}

#[test]
fn recover_names_its_output_beside_the_input_and_never_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("msmd-20261213-050000.mcap");
    let mut log = McapLog::create(&input, &meta()).unwrap();
    for s in realistic_samples(100, 1) {
        log.write_sample(&s).unwrap();
    }
    log.flush().unwrap();
    std::mem::forget(log); // as if the process died: no summary
    let out = default_output(&input);
    assert_eq!(out, dir.path().join("msmd-20261213-050000.recovered.mcap"));
    assert_eq!(recover(&input, &out).unwrap().samples, 100);
    let e = recover(&input, &out).unwrap_err();
    assert!(matches!(e, LogError::Exists { .. }), "{e}");
    assert_eq!(read_all(&out).len(), 100);
}

#[test]
fn recover_of_a_file_without_any_chunk_is_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    let mut log = McapLog::create(&full, &meta()).unwrap();
    log.write_sample(&realistic_samples(1, 1)[0]).unwrap();
    log.finish().unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let first_chunk = chunk_ends(&bytes)[0];
    let input = dir.path().join("early.mcap");
    std::fs::write(&input, &bytes[..(first_chunk.1 - 3) as usize]).unwrap();
    let e = recover(&input, &dir.path().join("o.mcap")).unwrap_err();
    assert!(matches!(e, LogError::Truncated { .. }), "{e}");
    assert!(e.to_string().contains("truncated"), "{e}");
    assert!(!dir.path().join("o.mcap").exists());
}

/// Not a test: the child half of `a_writer_killed_with_sigkill_keeps_every_flushed_sample`,
/// which runs it with `--ignored --exact`. Writes and flushes, reports each flush on
/// stdout, then writes more without flushing and waits to be killed.
#[test]
#[ignore = "a helper process of the SIGKILL test, not a test"]
fn child_writer() {
    let Ok(path) = std::env::var("MSMD_LOG_TEST_CHILD") else {
        eprintln!("child_writer runs only as the child of a_writer_killed_with_sigkill_...");
        return;
    };
    let samples = realistic_samples(12_000, 21);
    let mut log = McapLog::create(Path::new(&path), &meta()).unwrap();
    for (i, s) in samples.iter().enumerate() {
        log.write_sample(s).unwrap();
        if (i + 1) % 2000 == 0 && i < 10_000 {
            log.flush().unwrap();
            println!("flushed {}", i + 1);
        }
    }
    println!("waiting");
    loop {
        std::thread::sleep(std::time::Duration::from_secs(1));
    }
}

#[test]
fn a_writer_killed_with_sigkill_keeps_every_flushed_sample() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.mcap");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            "child_writer",
            "--nocapture",
            "--test-threads=1",
        ])
        .env("MSMD_LOG_TEST_CHILD", &path)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut flushed = 0;
    for line in BufReader::new(child.stdout.take().unwrap()).lines() {
        let line = line.unwrap();
        if let Some((_, n)) = line.split_once("flushed ") {
            flushed = n.trim().parse().unwrap();
        }
        if line.trim().ends_with("waiting") {
            break;
        }
    }
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    child.wait().unwrap();
    assert_eq!(flushed, 10_000);
    let expected = &realistic_samples(12_000, 21)[..flushed];
    let r = LogReader::open(&path).unwrap();
    assert!(!r.is_complete());
    let out = dir.path().join("killed.recovered.mcap");
    let rep = recover(&path, &out).unwrap();
    assert_eq!(rep.samples, flushed as u64);
    assert_eq!(rep.first_seq, Some(0));
    assert_eq!(rep.last_seq, Some(flushed as u64 - 1));
    let back = read_all(&out);
    assert_eq!(back.len(), flushed);
    for (a, b) in expected.iter().zip(&back) {
        assert_same(a, b);
    }
    // The independent reader agrees on the recovered file.
    let Some(v) = common::python::check(&out) else {
        return;
    };
    assert_eq!(v["samples"], flushed as u64);
    assert_eq!(v["seq_gaps"], 0);
    assert_eq!(v["has_summary"], true);
    assert_eq!(v["last"]["seq"], flushed as u64 - 1);
}

fn chunked_file(dir: &Path, per_chunk: usize, chunks: usize) -> (Vec<u8>, Vec<Sample>) {
    let full = dir.join("full.mcap");
    let samples = realistic_samples(per_chunk * chunks, 17);
    let mut log = McapLog::create(&full, &meta()).unwrap();
    for (i, s) in samples.iter().enumerate() {
        log.write_sample(s).unwrap();
        if (i + 1) % per_chunk == 0 {
            log.flush().unwrap();
        }
    }
    log.finish().unwrap();
    (std::fs::read(&full).unwrap(), samples)
}

#[test]
fn a_corrupt_chunk_is_an_error_to_read_and_left_out_by_recover() {
    let dir = tempfile::tempdir().unwrap();
    let (mut bytes, samples) = chunked_file(dir.path(), 500, 10);
    let chunks = chunk_ends(&bytes);
    let (start, end) = chunks[4]; // samples 1500..2000
    let mid = ((start + end) / 2) as usize;
    bytes[mid] ^= 0x5a;
    let input = dir.path().join("rot.mcap");
    std::fs::write(&input, &bytes).unwrap();

    let r = LogReader::open(&input).unwrap();
    let mut ok = 0;
    let mut err = None;
    for s in r.samples() {
        match s {
            Ok(_) => ok += 1,
            Err(e) => {
                err = Some(e);
                break;
            }
        }
    }
    assert_eq!(ok, 1500, "samples before the bad chunk");
    let e = err.expect("the bad chunk is reported").to_string();
    assert!(
        e.contains("corrupt") && e.contains("msmctl log recover"),
        "{e}"
    );

    let out = dir.path().join("rot.recovered.mcap");
    let rep = recover(&input, &out).unwrap();
    assert_eq!(rep.corrupt_chunks.len(), 1);
    assert_eq!(rep.corrupt_chunks[0].offset, start);
    let back = read_all(&out);
    let expected: Vec<&Sample> = samples[..1500].iter().chain(&samples[2000..]).collect();
    assert_eq!(back.len(), expected.len());
    for (a, b) in expected.iter().zip(&back) {
        assert_same(a, b);
    }
}

#[test]
fn a_zero_filled_tail_after_power_loss_stops_reading_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let (bytes, samples) = chunked_file(dir.path(), 400, 6);
    let chunks = chunk_ends(&bytes);
    // The file as the disk may hold it after a power cut: data up to chunk 3, then
    // blocks the file system allocated but never wrote.
    let mut cut = bytes[..chunks[3].1 as usize].to_vec();
    cut.extend(std::iter::repeat_n(0u8, 8192));
    let input = dir.path().join("zeros.mcap");
    std::fs::write(&input, &cut).unwrap();
    let r = LogReader::open(&input).unwrap();
    let mut it = r.samples();
    let n = it.by_ref().filter(|s| s.is_ok()).count();
    assert_eq!(n, 1200);
    assert!(it.cut().unwrap().what.contains("opcode 0x00"));
    let out = dir.path().join("zeros.recovered.mcap");
    assert_eq!(recover(&input, &out).unwrap().samples, 1200);
    for (a, b) in samples.iter().zip(&read_all(&out)) {
        assert_same(a, b);
    }
}
