//! Replay of a 1-hour log (target: 7.2 M samples at 2 kHz in at most
//! 10 s and 100 MB): synthetic samples generated lazily, so the numbers are the
//! replay's own. Phases: `summarize` alone (the requirement), then the full
//! `msmctl replay` pass with the plot data and a CSV export to nowhere, and
//! `--resim` (the controller re-run on every sample). Peak RSS is reset between
//! phases through /proc/self/clear_refs where the kernel allows it.
//!
//!   cargo bench --bench replay            (REPLAY_BENCH_SECONDS=600 for a shorter log)

use msmd::analysis::plot::PlotData;
use msmd::analysis::replay::{self, CsvWriter, Field, Summarizer};
use msmd::analysis::resim::{self, Resimulator};
use msmd::config::Config;
use msmd::control::reference_text::Segment;
use msmd::control::{flags, Command, Mode, Reference};
use msmd::sample::{LoopEvent, Sample};
use msmd::sim::{self, Plan, Sink, SinkError};
use std::time::Instant;

const RATE_HZ: f64 = 2000.0;
const SEGMENT_S: f64 = 10.0;

fn reference(k: u64) -> Reference {
    if k % 2 == 0 {
        Reference::Step {
            value: 1e-4 + 2e-5 * (k % 7) as f64,
        }
    } else {
        Reference::Sine {
            offset: 2e-4,
            amplitude: 1.5e-4,
            frequency: 1.0,
            cycles: None,
        }
    }
}

/// A 2dof run of `n` cycles: a step or a 1 Hz sine every 10 s, the position
/// tracking it with a lag and 8 µm of noise, occasional saturation and faults.
struct Synthetic {
    seq: u64,
    n: u64,
    rng: u64,
    x: f64,
    xf: f64,
}

impl Synthetic {
    fn new(n: u64) -> Self {
        Self {
            seq: 0,
            n,
            rng: 0x9E37_79B9_7F4A_7C15,
            x: 0.0,
            xf: 0.0,
        }
    }

    fn noise(&mut self) -> f64 {
        // xorshift64*, two uniforms summed: roughly normal, σ ≈ 8 µm.
        let mut u = || {
            self.rng ^= self.rng >> 12;
            self.rng ^= self.rng << 25;
            self.rng ^= self.rng >> 27;
            (self.rng.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        };
        (u() + u() - 1.0) * 1.96e-5
    }
}

impl Iterator for Synthetic {
    type Item = anyhow::Result<Sample>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.seq >= self.n {
            return None;
        }
        let seq = self.seq;
        self.seq += 1;
        let t = seq as f64 / RATE_HZ;
        let per = (SEGMENT_S * RATE_HZ) as u64;
        let k = seq / per;
        let since = (seq % per) as f64 / RATE_HZ;
        let r = match reference(k) {
            Reference::Step { value } => value,
            Reference::Sine {
                offset,
                amplitude,
                frequency,
                ..
            } => offset + amplitude * (2.0 * std::f64::consts::PI * frequency * since).sin(),
            _ => unreachable!("only steps and sines are generated"),
        };
        self.x += 0.02 * (r - self.x);
        self.xf += 0.03 * (self.x - self.xf);
        let position = self.x + self.noise();
        let current = (r / 8.378e-5).clamp(0.0, 5.0);
        let mut f = 0;
        if seq % 9973 == 0 {
            f |= flags::SATURATED;
        }
        if seq % 100_003 == 0 {
            f |= flags::DAQ_FAULT;
        }
        Some(Ok(Sample {
            seq,
            t,
            mode: Mode::TwoDof,
            reference: r as f32,
            position: position as f32,
            position_filtered: self.xf as f32,
            error: (r - self.xf) as f32,
            u_ff: current as f32,
            u_pi: (1e4 * (r - self.xf)) as f32,
            current: current as f32,
            flags: f,
            wake_latency_us: 3.0,
            cycle_time_us: 2.0,
            log_time_ns: 1_700_000_000_000_000_000 + seq * 500_000,
            // Fields added later keep their defaults here.
            ..Sample::default()
        }))
    }
}

fn events(n: u64) -> Vec<LoopEvent> {
    let per = (SEGMENT_S * RATE_HZ) as u64;
    let mut v = vec![
        LoopEvent::Started { seq: 0 },
        LoopEvent::Applied {
            seq: 0,
            command: Command::Mode(Mode::TwoDof),
        },
    ];
    for k in 0..n.div_ceil(per) {
        v.push(LoopEvent::Applied {
            seq: k * per,
            command: Command::Reference(reference(k)),
        });
    }
    v.push(LoopEvent::Stopped { seq: n - 1 });
    v
}

/// Keeps the events of a simulated run (its samples are not stored).
struct Events(Vec<LoopEvent>);

impl Sink for Events {
    fn sample(&mut self, _: &Sample) -> Result<(), SinkError> {
        Ok(())
    }
    fn event(&mut self, e: &LoopEvent, _: u64) -> Result<(), SinkError> {
        self.0.push(*e);
        Ok(())
    }
}

/// Streams a simulated run's samples into the re-simulation.
struct ToResim<'a>(Resimulator<'a>);

impl Sink for ToResim<'_> {
    fn sample(&mut self, s: &Sample) -> Result<(), SinkError> {
        Ok(self.0.push(s)?)
    }
    fn event(&mut self, _: &LoopEvent, _: u64) -> Result<(), SinkError> {
        Ok(())
    }
}

/// A CSV destination that only counts the bytes (no disk in the measurement).
struct Counting(u64);

impl std::io::Write for Counting {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0 += buf.len() as u64;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Peak and current RSS, MiB (VmHWM, VmRSS).
fn memory() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let kib = |key: &str| {
        status
            .lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (kib("VmHWM:") / 1024.0, kib("VmRSS:") / 1024.0)
}

/// Reset the peak RSS to the current one; false where the kernel refuses.
fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn main() -> anyhow::Result<()> {
    // `cargo bench` passes --bench; `cargo test --all-targets` runs this as a
    // quick smoke test on a 10 s log.
    let benching = std::env::args().any(|a| a == "--bench");
    let seconds: f64 = std::env::var("REPLAY_BENCH_SECONDS")
        .ok()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(if benching { 3600.0 } else { 10.0 });
    let n = (seconds * RATE_HZ) as u64;
    let mut cfg = Config::default();
    cfg.control.mode = Mode::TwoDof;
    let ev = events(n);
    let (_, base) = memory();
    println!(
        "replay bench: {n} synthetic samples ({seconds} s at {RATE_HZ} Hz), {} events, RSS before {base:.1} MiB",
        ev.len()
    );
    let mut failed = false;

    let resets = reset_peak();
    let t0 = Instant::now();
    let rep = replay::summarize(Synthetic::new(n), &ev, &cfg, 1.0)?;
    let dt = t0.elapsed().as_secs_f64();
    let (peak, _) = memory();
    assert_eq!(rep.totals.samples, n);
    println!(
        "summarize:          {dt:7.3} s  {:6.1} M samples/s  peak RSS {peak:6.1} MiB  ({} segments)",
        n as f64 / dt / 1e6,
        rep.segments.len()
    );
    if dt > 10.0 || peak > 100.0 {
        println!("  FAILS the requirement (at most 10 s and 100 MB)");
        failed = true;
    }

    reset_peak();
    let t0 = Instant::now();
    let mut s = Summarizer::new(&ev, &cfg, 1.0)?;
    let mut plot = PlotData::new(&cfg, 1200)?;
    for sample in Synthetic::new(n) {
        let sample = sample?;
        s.push(&sample)?;
        plot.push(&sample);
    }
    let rep2 = s.finish();
    let dt = t0.elapsed().as_secs_f64();
    let (peak, _) = memory();
    assert_eq!(rep2.segments.len(), rep.segments.len());
    println!(
        "summarize+plot:     {dt:7.3} s  {:6.1} M samples/s  peak RSS {peak:6.1} MiB  ({} plot buckets)",
        n as f64 / dt / 1e6,
        plot.buckets()
    );

    reset_peak();
    let t0 = Instant::now();
    let mut csv = CsvWriter::new(Counting(0), Field::defaults())?;
    for sample in Synthetic::new(n) {
        csv.push(&sample?)?;
    }
    let csv_bytes = csv.finish()?.0;
    let dt = t0.elapsed().as_secs_f64();
    let (peak, _) = memory();
    println!(
        "csv (11 fields):    {dt:7.3} s  {:6.1} M samples/s  peak RSS {peak:6.1} MiB  ({:.0} MB of CSV, not written to disk)",
        n as f64 / dt / 1e6,
        csv_bytes as f64 / 1e6
    );

    reset_peak();
    let t0 = Instant::now();
    let r = resim::resimulate(Synthetic::new(n).map(|s| s.map_err(Into::into)), &ev, &cfg)?;
    let dt = t0.elapsed().as_secs_f64();
    let (peak, _) = memory();
    assert_eq!(r.cycles, n);
    println!(
        "resim:              {dt:7.3} s  {:6.1} M samples/s  peak RSS {peak:6.1} MiB  (synthetic currents: mismatches expected)",
        n as f64 / dt / 1e6
    );
    // A real closed-loop hour: simulated once for its events, then again (the
    // simulator is deterministic) streaming every sample into the re-simulation.
    let plan = Plan {
        mode: Mode::TwoDof,
        segments: (0..(seconds / SEGMENT_S).ceil() as u64)
            .map(|k| Segment {
                reference: reference(k),
                duration: Some(SEGMENT_S),
            })
            .collect(),
    };
    let mut events = Events(Vec::new());
    let t0 = Instant::now();
    let out = sim::run(&cfg, &plan, 1.0, &mut events)?;
    let sim_s = t0.elapsed().as_secs_f64();
    reset_peak();
    let t0 = Instant::now();
    let mut sink = ToResim(Resimulator::new(&events.0, &cfg)?);
    sim::run(&cfg, &plan, 1.0, &mut sink)?;
    let dt = t0.elapsed().as_secs_f64();
    let (peak, _) = memory();
    let r = sink.0.finish();
    println!(
        "simulated run:      {sim_s:7.3} s to simulate {} s ({} samples); simulate again + resim {dt:.3} s, peak RSS {peak:.1} MiB: {}",
        seconds,
        out.samples,
        r.text()
    );
    if !r.is_exact() || r.cycles != out.samples {
        println!("  FAILS: the re-simulation is not bit-identical");
        failed = true;
    }
    if !resets {
        println!("(the kernel refused to reset the peak RSS: each peak is the maximum so far)");
    }
    if failed {
        std::process::exit(1);
    }
    Ok(())
}
