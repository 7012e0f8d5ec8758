//! Shared by the log tests and benches/recorder.rs: realistic samples from the closed
//! loop on the mock rig (2dof, 1 Hz sine), with timing figures and wall-clock stamps
//! as the daemon would log them.

use msmd::config::Config;
use msmd::control::{flags, Command, Controller, Mode, Reference};
use msmd::model::mock_rig::MockRig;
use msmd::rng::Rng;
use msmd::sample::Sample;

/// Wall clock of sample 0 in the generated runs, ns.
pub const T0_NS: u64 = 1_765_600_000_000_000_000;

/// `n` cycles of the default config's loop against the mock rig.
pub fn realistic_samples(n: usize, seed: u64) -> Vec<Sample> {
    let cfg = Config::default();
    let mut ctl = Controller::new(&cfg);
    let mut rig = MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz);
    let mut rng = Rng::new(seed);
    ctl.apply(Command::Mode(Mode::TwoDof));
    ctl.apply(Command::Reference(Reference::Sine {
        offset: 200e-6,
        amplitude: 150e-6,
        frequency: 1.0,
        cycles: None,
    }));
    let period_ns = (1e9 / cfg.loop_.rate_hz) as u64;
    let mut x = 0.0;
    (0..n)
        .map(|i| {
            let mut fl = 0;
            match rig.read() {
                Ok(v) => x = v,
                Err(_) => fl |= flags::DAQ_FAULT,
            }
            let seq = ctl.seq();
            let o = ctl.step(x);
            rig.apply(o.current);
            if o.saturated {
                fl |= flags::SATURATED;
            }
            let wake = (8.0 + 3.0 * rng.gaussian()).abs() as f32;
            let cycle = (4.0 + rng.gaussian()).abs() as f32;
            let jitter = (wake * 1000.0) as u64;
            Sample {
                flags: fl,
                wake_latency_us: wake,
                cycle_time_us: cycle,
                log_time_ns: T0_NS + i as u64 * period_ns + jitter,
                ..Sample::of_output(seq, cfg.loop_.rate_hz, ctl.mode(), &o)
            }
        })
        .collect()
}

/// The metadata of a default-config run.
pub fn meta() -> msmd::log::LogMeta {
    msmd::log::LogMeta::for_config(&Config::default())
}

/// Bitwise equality of two samples, every field of the field table (NaN-safe), with a
/// readable message.
pub fn assert_same(a: &Sample, b: &Sample) {
    assert!(
        a.to_words() == b.to_words(),
        "samples differ:\n{a:?}\n{b:?}"
    );
}
