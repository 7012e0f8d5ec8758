//! `msmctl play FILE.csv` (docs/cli.md, `play`): a user's own trajectory, validated
//! against the daemon's limits before anything moves, uploaded in chunks and played
//! `--repeat` times (docs/protocol.md, `trajectory`; docs/control.md §7).

use super::daemon::Connection;
use crate::control::reference::lab_units;
use crate::control::trajectory::{
    parse_csv, upload_requests, Trajectory, TrajectoryBounds, TrajectoryUnit,
};
use crate::control::Limits;
use crate::ipc::Status;
use anyhow::{bail, Context};
use serde_json::Value;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Two columns, time in s and the value (docs/cli.md, `play`).
    pub file: PathBuf,
    /// The values' unit (um, mm, m, A, mA), if the header does not name it.
    #[arg(long)]
    pub unit: Option<String>,
    /// Passes to play, then hold the last value.
    #[arg(long, default_value_t = 1)]
    pub repeat: u64,
    #[command(flatten)]
    pub conn: Connection,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    if a.repeat == 0 {
        bail!("--repeat 0: play at least once");
    }
    let text = std::fs::read_to_string(&a.file)
        .with_context(|| format!("reading {}", a.file.display()))?;
    let name = a.file.display().to_string();
    let points = parse_csv(&text, a.unit.as_deref()).with_context(|| name.clone())?;
    let mut c = a.conn.connect()?;
    let status = c.status()?;
    let unit = points.unit;
    if !unit.fits(status.mode) {
        bail!(
            "{name}: a {} trajectory does not fit mode {}: positions play in pi, ff and 2dof, \
             currents in mode current (`msmctl mode ...` first)",
            if unit == TrajectoryUnit::Position {
                "position"
            } else {
                "current"
            },
            status.mode
        );
    }
    let bounds = bounds_of(&status, unit)?;
    if let Some(t) = status.trajectory {
        if points.points.len() > t.max_points {
            bail!(
                "{name}: {} points, the daemon takes at most {} (control.max_trajectory_points)",
                points.points.len(),
                t.max_points
            );
        }
    }
    let tr = Trajectory::new(&points, &bounds, a.repeat > 1).with_context(|| name.clone())?;
    let (lo, hi) = points
        .points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.1), hi.max(p.1))
        });
    let (k, u) = match unit {
        TrajectoryUnit::Position => (1e6, "um"),
        TrajectoryUnit::Current => (1.0, "A"),
    };
    println!(
        "playing {name}: {} points over {} s, {:.3} .. {:.3} {u}, {} time(s) ({} s), starting \
         at {:.3} {u}, then holding {:.3} {u}",
        points.points.len(),
        tr.duration(),
        lo * k,
        hi * k,
        a.repeat,
        tr.duration() * a.repeat as f64,
        tr.first() * k,
        tr.value_at(tr.duration()) * k,
    );
    let mut last = Value::Null;
    for req in upload_requests(&points, a.repeat) {
        last = c.request(&req)?;
    }
    let mode = last.get("mode").and_then(Value::as_str).unwrap_or("?");
    let reference = last.get("reference").and_then(Value::as_str).unwrap_or("?");
    println!(
        "ok: mode {mode}, reference {}",
        lab_units(reference, mode == "current")
    );
    Ok(())
}

/// The daemon's bounds for a trajectory of `unit`, from its typed status.
fn bounds_of(s: &Status, unit: TrajectoryUnit) -> anyhow::Result<TrajectoryBounds> {
    let Some(t) = s.trajectory else {
        bail!("this daemon does not play trajectories (its status has no `trajectory`)");
    };
    let l = &s.limits;
    let limits = Limits {
        position_min: l.position_min,
        position_max: l.position_max,
        current_max: l.current_max,
        rate_hz: s.loop_.rate_hz,
        kp_max: l.kp_max,
        ki_max: l.ki_max,
        ki_over_kp_max: l.ki_over_kp_max,
        max_reference_hz: l.max_reference_hz,
    };
    Ok(TrajectoryBounds::for_rig(
        unit,
        &limits,
        l.slew_a_per_s,
        t.max_duration_s,
    ))
}
