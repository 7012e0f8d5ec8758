//! The seed paper's experiment on the mock rig: a step and a 1 Hz sine, modes pi,
//! ff and 2dof, `filter_reference` off (the seed's structure) and on.

use crate::analysis::metrics::SegmentMetrics;
use crate::config::Config;
use crate::control::reference_text::parse_reference;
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

/// Why a demo case did not produce its two segments.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The simulation itself failed ([`sim::run`]).
    #[error(transparent)]
    Simulation(#[from] sim::SimError),
    #[error("the demo run produced {0} segments, expected 2")]
    Segments(usize),
}

/// Run one case on `base` (its mock rig and gains), writing to `sink`.
pub fn run_case(base: &Config, case: &Case, sink: &mut dyn Sink) -> Result<CaseResult, DemoError> {
    let mut cfg = base.clone();
    cfg.control.filter_reference = case.filter_reference;
    let out = sim::run(&cfg, &plan(case.mode), SETTLE_S, sink)?;
    let mut m = out.metrics.clone().into_iter();
    let (Some(step), Some(sine)) = (m.next(), m.next()) else {
        return Err(DemoError::Segments(out.metrics.len()));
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
    let mut notes = String::new();
    for r in results {
        let (st, si) = (r.step.cells(), r.sine.cells());
        let _ = writeln!(
            s,
            "{:<15} | {:>10} {:>9} {:>9} {:>8} | {:>9} {:>9}",
            r.case.name(),
            st.steady,
            st.rms,
            st.settle,
            st.over,
            si.rms,
            si.max,
        );
        for (what, seg) in [("step", &r.step), ("sine", &r.sine)] {
            for n in seg.notes() {
                notes += &format!("  {} {what}: {n}\n", r.case.name());
            }
        }
    }
    s += &notes;
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::metrics::Settling;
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
        let rms = |name: &str| get(name).sine.rms.unwrap();
        let two = rms("2dof-filtered");
        assert!(two < rms("pi-filtered"));
        assert!(two < rms("pi-seed"));
        assert!(two < rms("ff-seed"));
        // The feedforward alone keeps the model-error bias; the PI modes remove it.
        let steady = |name: &str| get(name).step.steady_state.unwrap().abs();
        let ff_bias = steady("ff-seed");
        for name in ["pi-seed", "pi-filtered", "2dof-seed", "2dof-filtered"] {
            let b = steady(name);
            assert!(b < ff_bias / 3.0, "{name}: {b} vs ff {ff_bias}");
            // ... and settle into the band.
            assert!(
                matches!(get(name).step.settling, Some(Settling::After(t)) if t < 1.0),
                "{name}: {:?}",
                get(name).step.settling
            );
        }
        assert!(ff_bias > 3e-6, "ff bias {ff_bias}");
        // Its bias is more than the 5 µm band: it never settles, and the table says so.
        assert_eq!(get("ff-seed").step.settling, Some(Settling::Never));
        let t = table(&results);
        assert!(!t.contains("NaN"), "{t}");
        assert!(
            t.contains("never") && t.contains("ff-seed step: never settled"),
            "{t}"
        );
    }
}
