//! The `status` reply (docs/protocol.md, `status`) as `msmctl status` and `msmctl watch`
//! print it: lab units (docs/cli.md), one line per part of the loop.

use crate::cli::units;
use crate::control::reference::lab_units;
use crate::ipc::status::{LoopStatus, Status};
use crate::rt::shared::LoopClock;
use crate::rt::stats::Percentiles;
use serde_json::Value;

fn percentiles(p: &Percentiles) -> String {
    format!(
        "p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1} us",
        p.p50, p.p99, p.p999, p.max
    )
}

/// The `status` object in lab units.
pub fn format_status(s: &Status) -> String {
    let current_mode = s.current_mode();
    let mut out = String::new();
    let mut line = |t: String| {
        out.push_str(&t);
        out.push('\n');
    };
    line(format!(
        "mode        {}{}",
        s.mode,
        if s.safe_state { " (safe state)" } else { "" }
    ));
    line(format!(
        "reference   {}",
        lab_units(&s.reference, current_mode)
    ));
    let r = f64::from(s.reference_value);
    if !r.is_nan() {
        line(format!(
            "  value     {}",
            if current_mode {
                units::fmt_current(r)
            } else {
                units::fmt_position(r)
            }
        ));
    }
    line(format!(
        "position    {}",
        units::fmt_position(f64::from(s.position))
    ));
    line(format!(
        "  filtered  {}",
        units::fmt_position(f64::from(s.position_filtered))
    ));
    line(format!(
        "current     {}",
        units::fmt_current(f64::from(s.current))
    ));
    out.push_str(&format_stats(s));
    out
}

/// The gains, loop, log, DAQ and real-time lines of `status`.
pub fn format_stats(s: &Status) -> String {
    let (lp, log, rt, daq) = (&s.loop_, &s.log, &s.realtime, &s.daq);
    let mut out = String::new();
    let mut line = |t: String| {
        out.push_str(&t);
        out.push('\n');
    };
    line(format!(
        "gains       kp {:e} A/m  ki {:e} A/(m s)",
        s.gains.kp, s.gains.ki
    ));
    if let Some(m) = &s.model {
        line(format!("model       {}", super::model::status_line(m)));
    }
    line(format!(
        "loop        {}, {} cycles, {} overruns, {} missed periods",
        clock_text(lp),
        lp.cycles,
        lp.overruns,
        lp.missed_periods
    ));
    line(format!("  wake      {}", wake_text(lp)));
    line(format!("  cycle     {}", percentiles(&lp.cycle_time_us)));
    line(format!(
        "log         {} ({}), {} samples, {} dropped{}",
        log.file.as_deref().unwrap_or("-"),
        if log.recording {
            "recording"
        } else {
            "not recording"
        },
        log.samples,
        log.dropped,
        log.error
            .as_deref()
            .map(|e| format!(", error: {e}"))
            .unwrap_or_default()
    ));
    line(format!(
        "daq         {}, {} faults{}",
        daq.backend,
        daq.faults.faults,
        other_faults(&daq.faults)
    ));
    line(format!(
        "realtime    {}, priority {}, {}, cpu {}",
        if rt.fifo {
            "SCHED_FIFO"
        } else {
            "not SCHED_FIFO"
        },
        rt.priority,
        if rt.mlocked {
            "memory locked"
        } else {
            "memory not locked"
        },
        rt.cpu.map_or_else(|| "any".to_string(), |c| c.to_string())
    ));
    out
}

/// The DAQ counters other than `faults` that are not zero, as `, name n`, by their
/// names in `status.daq.faults`.
fn other_faults(f: &crate::daq::DaqCounters) -> String {
    let Ok(Value::Object(m)) = serde_json::to_value(f) else {
        return String::new();
    };
    m.iter()
        .filter(|(k, v)| *k != "faults" && v.as_u64().unwrap_or(0) > 0)
        .map(|(k, v)| format!(", {k} {v}"))
        .collect()
}

/// One line of loop and log figures, for `watch` without a terminal.
pub fn loop_text(s: &Status) -> String {
    let lp = &s.loop_;
    let wake = match &lp.wake_latency_us {
        Some(w) => format!("wake p99 {:.1} us max {:.1} us", w.p99, w.max),
        None => "wake n/a".to_string(),
    };
    format!(
        "loop {} | {} cycles, {} overruns | {wake} | cycle p99 {:.1} us | log {} samples, {} dropped",
        clock_text(lp),
        lp.cycles,
        lp.overruns,
        lp.cycle_time_us.p99,
        s.log.samples,
        s.log.dropped,
    )
}

/// Which clock drives the loop and the rate it really runs at.
fn clock_text(lp: &LoopStatus) -> String {
    let nominal = lp.rate_hz;
    let measured = match lp.measured_rate_hz {
        Some(r) => format!("{r:.0} Hz measured"),
        None => "rate not measured yet".to_string(),
    };
    match lp.clock {
        LoopClock::Device => format!("device-clocked ({nominal} Hz nominal, {measured})"),
        LoopClock::Lockstep => format!(
            "lockstep with the device: as fast as it answers, {measured} ({nominal} Hz nominal)"
        ),
        LoopClock::Timer => format!("own timer at {nominal} Hz ({measured})"),
    }
}

/// Wake latency, or why there is none: a device-clocked loop waits on the device.
fn wake_text(lp: &LoopStatus) -> String {
    match &lp.wake_latency_us {
        Some(w) => percentiles(w),
        None => {
            "n/a (device-clocked: the loop waits for the device's sample, not a timer)".to_string()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn status_reads_in_lab_units() {
        let v = json!({
            "mode": "2dof", "reference": "step value=2e-4", "seq": 9, "reference_value": 2e-4,
            "position": 1.995e-4, "position_filtered": 2e-4, "current": 2.5, "error": 0.0,
            "safe_state": false, "gains": {"kp": 1.13e4, "ki": 3.06e5},
            "limits": {"current_max": 5.0, "position_min": 0.0, "position_max": 4.5e-4,
                "kp_max": 1e5, "ki_max": 1e7, "ki_over_kp_max": 100.0,
                "max_reference_hz": 50.0, "slew_a_per_s": 1000.0},
            "loop": {"rate_hz": 2000.0, "clock": "timer", "measured_rate_hz": null,
                "cycles": 10, "overruns": 0, "missed_periods": 0,
                "wake_latency_us": {"p50": 5.0, "p99": 20.0, "p999": 30.0, "max": 40.0},
                "cycle_time_us": {"p50": 1.0, "p99": 2.0, "p999": 3.0, "max": 4.0},
                "running": true},
            "log": {"file": null, "samples": 0, "dropped": 0, "recording": false, "error": null,
                "total_samples": 0, "samples_lost": 0},
            "daq": {"backend": "mock", "consecutive_faults": 0, "faults": {"faults": 0,
                "timeouts": 2, "parse_errors": 0, "crc_errors": 0, "seq_gaps": 0, "late": 0,
                "watchdog": 0, "over_range": 0, "reconnects": 0, "frame_loss": 0,
                "non_finite": 0}},
            "realtime": {"fifo": false, "priority": 0, "mlocked": false, "cpu": null,
                "dma_latency_held": false},
            "clients": 1
        });
        let t = format_status(&Status::from_reply(&v).unwrap());
        assert!(t.contains("position    199.5 um"), "{t}");
        assert!(t.contains("value     200.0 um"), "{t}");
        assert!(t.contains("current     2.500 A"), "{t}");
        assert!(t.contains("p99 20.0"), "{t}");
        assert!(t.contains("timeouts 2"), "{t}");
        assert!(!t.contains("late"), "{t}");
        assert!(t.contains("cpu any"), "{t}");
        assert!(
            t.contains("own timer at 2000 Hz (rate not measured yet)"),
            "{t}"
        );
    }
}
