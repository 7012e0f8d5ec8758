//! The seed paper's experiment on the mock rig: a step and a 1 Hz sine, modes pi,
//! ff and 2dof, `filter_reference` off (the seed's structure) and on.

use crate::analysis::metrics::SegmentMetrics;
use crate::cli::units::parse_reference;
use crate::config::Config;
use crate::control::Mode;
use crate::sim::{self, Plan, Sink};

/// The step of the demo.
pub const STEP: &str = "step:value=200um,for=4s";
/// The 1 Hz sine of the demo (the seed's Fig. 9 reference).
pub const SINE: &str = "sine:offset=200um,amplitude=150um,frequency=1Hz,for=6s";
/// Metrics start this long into each segment, s.
pub const SETTLE_S: f64 = 1.0;

/// One run of the comparison.
#[derive(Debug, Clone)]
pub struct Case {
    pub mode: Mode,
    pub filter_reference: bool,
}

impl Case {
    pub fn name(&self) -> String {
        format!(
            "{}-{}",
            self.mode,
            if self.filter_reference {
                "filtered"
            } else {
                "seed"
            }
        )
    }
}

/// pi, ff, 2dof × filter_reference off/on (ff does not use the error: once).
pub fn cases() -> Vec<Case> {
    let mut v = Vec::new();
    for mode in [Mode::Pi, Mode::Ff, Mode::TwoDof] {
        for filter_reference in [false, true] {
            if mode == Mode::Ff && filter_reference {
                continue;
            }
            v.push(Case {
                mode,
                filter_reference,
            });
        }
    }
    v
}

/// The plan every case runs: the step, then the sine.
pub fn plan(mode: Mode) -> Plan {
    Plan {
        mode,
        segments: vec![
            parse_reference(STEP).expect("demo step parses"),
            parse_reference(SINE).expect("demo sine parses"),
        ],
    }
}

/// Results of one case: step metrics, sine metrics.
#[derive(Debug, Clone)]
pub struct CaseResult {
    pub case: Case,
    pub step: SegmentMetrics,
    pub sine: SegmentMetrics,
    pub speedup: f64,
}

/// Run one case on `base` (its mock rig and gains), writing to `sink`.
pub fn run_case(base: &Config, case: &Case, sink: &mut dyn Sink) -> anyhow::Result<CaseResult> {
    let mut cfg = base.clone();
    cfg.control.filter_reference = case.filter_reference;
    let out = sim::run(&cfg, &plan(case.mode), SETTLE_S, sink)?;
    let mut m = out.metrics.clone().into_iter();
    let (Some(step), Some(sine)) = (m.next(), m.next()) else {
        anyhow::bail!(
            "the demo run produced {} segments, expected 2",
            out.metrics.len()
        );
    };
    Ok(CaseResult {
        case: case.clone(),
        step,
        sine,
        speedup: out.speedup(),
    })
}

/// The comparison table.
pub fn table(results: &[CaseResult]) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<15} | {:>10} {:>9} {:>9} {:>8} | {:>9} {:>9}",
        "", "step 200um", "", "", "", "sine 1 Hz", ""
    );
    let _ = writeln!(
        s,
        "{:<15} | {:>10} {:>9} {:>9} {:>8} | {:>9} {:>9}",
        "mode-structure", "steady um", "rms um", "settle ms", "over %", "rms um", "max um"
    );
    let _ = writeln!(s, "{}", "-".repeat(82));
    for r in results {
        let _ = writeln!(
            s,
            "{:<15} | {:>10.2} {:>9.2} {:>9} {:>8} | {:>9.2} {:>9.2}",
            r.case.name(),
            r.step.steady_state_m * 1e6,
            r.step.rms_m * 1e6,
            r.step
                .settling_s
                .map_or("-".into(), |v| format!("{:.0}", v * 1e3)),
            r.step
                .overshoot_pct
                .map_or("-".into(), |v| format!("{v:.1}")),
            r.sine.rms_m * 1e6,
            r.sine.max_m * 1e6,
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::NullSink;

    #[test]
    fn the_seed_ordering_holds_on_the_default_rig() {
        let cfg = Config::default();
        let results: Vec<CaseResult> = cases()
            .iter()
            .map(|c| run_case(&cfg, c, &mut NullSink).unwrap())
            .collect();
        println!("{}", table(&results));
        let get = |name: &str| results.iter().find(|r| r.case.name() == name).unwrap();
        let two = get("2dof-filtered");
        assert!(two.sine.rms_m < get("pi-filtered").sine.rms_m);
        assert!(two.sine.rms_m < get("pi-seed").sine.rms_m);
        assert!(two.sine.rms_m < get("ff-seed").sine.rms_m);
        // The feedforward alone keeps the model-error bias; the PI modes remove it.
        let ff_bias = get("ff-seed").step.steady_state_m.abs();
        for name in ["pi-seed", "pi-filtered", "2dof-seed", "2dof-filtered"] {
            let b = get(name).step.steady_state_m.abs();
            assert!(b < ff_bias / 3.0, "{name}: {b} vs ff {ff_bias}");
        }
        assert!(ff_bias > 3e-6, "ff bias {ff_bias}");
    }
}
