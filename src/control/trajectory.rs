//! A user's own trajectory (docs/control.md §7, "played trajectories"): points
//! (t, value) read from a CSV file, validated whole before anything moves, and resampled
//! once to the loop rate so that the control thread reads it in O(1) with linear
//! interpolation. Repeated, it is periodic with the period of its duration, which
//! need not be a whole number of loop periods.

use super::{Limits, Mode};
use std::fmt;

/// What the values of a trajectory are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrajectoryUnit {
    /// Positions, in the unit the file states, converted to m.
    Position,
    /// Currents, converted to A.
    Current,
}

/// Points read from a file, in SI units (s; m or A), before validation against a rig.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryPoints {
    pub unit: TrajectoryUnit,
    /// (t − t₀, value): the first point is at t = 0.
    pub points: Vec<(f64, f64)>,
    /// The file's line of each point (1-based), for errors.
    pub lines: Vec<usize>,
}

/// Why a trajectory file or table was refused; every variant names where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("line {line}: {what}")]
    Syntax { line: usize, what: String },
    #[error(
        "no unit for the values: name the column (e.g. `t_s,position_um`, `time,current_a`) \
         or pass the unit"
    )]
    NoUnit,
    #[error("{points} point(s): a trajectory needs at least 2")]
    TooFewPoints { points: usize },
    #[error("line {line}: time {t} s does not come after {previous} s (times must increase)")]
    TimeNotIncreasing { line: usize, t: f64, previous: f64 },
    #[error("the trajectory lasts {duration} s; at most {max} s ([learn] max_period_s)")]
    TooLong { duration: f64, max: f64 },
    #[error("the trajectory lasts {duration} s, less than one loop period ({ts} s)")]
    TooShort { duration: f64, ts: f64 },
    #[error("line {line}: {value} {unit} is outside [{min}, {max}] {unit}")]
    OutOfRange {
        line: usize,
        value: f64,
        min: f64,
        max: f64,
        unit: &'static str,
    },
    #[error(
        "line {line}: slope {slope:.4e} {unit}/s exceeds {max:.4e} {unit}/s (the steepest \
         the rig is allowed: {why})"
    )]
    TooSteep {
        line: usize,
        slope: f64,
        max: f64,
        unit: &'static str,
        why: &'static str,
    },
    #[error(
        "repeated, the trajectory jumps from its last value {last} {unit} back to its first \
         {first} {unit} in one loop period ({slope:.4e} {unit}/s, allowed {max:.4e}); end \
         it where it starts, or play it once"
    )]
    WrapStep {
        first: f64,
        last: f64,
        slope: f64,
        max: f64,
        unit: &'static str,
    },
    #[error("{0} is not a valid trajectory table")]
    Table(&'static str),
}

/// What a rig allows of a trajectory (built from the config and the mode).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryBounds {
    pub min: f64,
    pub max: f64,
    /// "m" or "A".
    pub unit: &'static str,
    /// Steepest slope, unit per second.
    pub max_slope: f64,
    /// Where `max_slope` comes from (for the error).
    pub slope_why: &'static str,
    pub rate_hz: f64,
    pub max_duration_s: f64,
}

impl TrajectoryUnit {
    /// "m" or "A".
    pub fn si(self) -> &'static str {
        match self {
            TrajectoryUnit::Position => "m",
            TrajectoryUnit::Current => "A",
        }
    }

    /// The unit named in an upload (`m` or `A`, SI only).
    pub fn from_si(s: &str) -> Option<Self> {
        match s {
            "m" => Some(TrajectoryUnit::Position),
            "A" => Some(TrajectoryUnit::Current),
            _ => None,
        }
    }

    /// Whether `mode` plays trajectories of this unit: positions in pi, ff and 2dof,
    /// currents in `current`.
    pub fn fits(self, mode: Mode) -> bool {
        match self {
            TrajectoryUnit::Position => mode.is_position(),
            TrajectoryUnit::Current => mode == Mode::Current,
        }
    }
}

impl TrajectoryBounds {
    /// What the rig of `limits` allows of a trajectory of `unit` (docs/control.md §7):
    /// positions inside `[position_min, position_max]` and no steeper than the
    /// steepest reference the frequency bound accepts, a full-range sine at
    /// `control.max_reference_hz`: π·(position_max − position_min)·max_reference_hz
    /// (the bound of a ramp); currents inside `[0, current_max]` and no steeper than
    /// the slew limit `slew_a_per_s` (none when 0). At most `max_duration_s` long.
    pub fn for_rig(
        unit: TrajectoryUnit,
        limits: &Limits,
        slew_a_per_s: f64,
        max_duration_s: f64,
    ) -> Self {
        match unit {
            TrajectoryUnit::Position => {
                let span = limits.position_max - limits.position_min;
                TrajectoryBounds {
                    min: limits.position_min,
                    max: limits.position_max,
                    unit: "m",
                    max_slope: std::f64::consts::PI * span * limits.max_reference_hz,
                    slope_why: "π × position span × control.max_reference_hz",
                    rate_hz: limits.rate_hz,
                    max_duration_s,
                }
            }
            TrajectoryUnit::Current => TrajectoryBounds {
                min: 0.0,
                max: limits.current_max,
                unit: "A",
                max_slope: if slew_a_per_s > 0.0 {
                    slew_a_per_s
                } else {
                    f64::INFINITY
                },
                slope_why: "control.slew_a_per_s",
                rate_hz: limits.rate_hz,
                max_duration_s,
            },
        }
    }
}

/// A validated trajectory and the table number the reference that plays it names
/// (`Reference::Trajectory { table, .. }`): what travels to the control thread through
/// the loop's `trajectories` port (docs/control.md §7).
#[derive(Debug, Clone, PartialEq)]
pub struct PlayTable {
    pub id: u64,
    pub trajectory: Trajectory,
}

/// What the controller holds: the table last handed in, if any.
pub type TrajectorySlot = Option<PlayTable>;

/// Points per `data` chunk of an upload: at most 25 bytes a number as JSON, 1000
/// points stay below the socket's 64 KiB line (docs/protocol-limits.md).
pub const UPLOAD_CHUNK_POINTS: usize = 1000;

/// The socket requests that upload `p` and play it `repeat` times (docs/protocol.md,
/// `trajectory`): `begin`, `data` chunks of [`UPLOAD_CHUNK_POINTS`], `play`. Sent in
/// order on one connection.
pub fn upload_requests(p: &TrajectoryPoints, repeat: u64) -> Vec<serde_json::Value> {
    use serde_json::json;
    let mut out = vec![json!({
        "cmd": "trajectory",
        "action": "begin",
        "unit": p.unit.si(),
        "points": p.points.len(),
    })];
    for chunk in p.points.chunks(UPLOAD_CHUNK_POINTS) {
        let (t, v): (Vec<f64>, Vec<f64>) = chunk.iter().copied().unzip();
        out.push(json!({"cmd": "trajectory", "action": "data", "t": t, "v": v}));
    }
    out.push(json!({"cmd": "trajectory", "action": "play", "repeat": repeat}));
    out
}

/// Parse a CSV trajectory: two columns, time in seconds and the value. Lines that are
/// empty or start with `#` are skipped; fields are separated by commas, semicolons, tabs
/// or spaces. An optional header names the value's unit in its second column
/// (`position_um`, `position [mm]`, `x_m`, `current_a`, `i [mA]`, ...); `unit` (from the
/// command line: `um`, `mm`, `m`, `A`, `mA`) overrides or stands in for it.
pub fn parse_csv(text: &str, unit: Option<&str>) -> Result<TrajectoryPoints, TrajectoryError> {
    let mut header_unit = None;
    let mut raw = Vec::new();
    let mut lines = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        let line = line.trim().trim_start_matches('\u{feff}');
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        // Commas, semicolons or tabs separate fields where the line has any (a header's
        // `position [um]` keeps its space); otherwise white space does.
        let delimited = line.contains([',', ';', '\t']);
        let fields: Vec<&str> = line
            .split(|c: char| {
                if delimited {
                    c == ',' || c == ';' || c == '\t'
                } else {
                    c.is_whitespace()
                }
            })
            .map(str::trim)
            .filter(|f| !f.is_empty())
            .collect();
        if raw.is_empty()
            && header_unit.is_none()
            && fields.first().is_some_and(|f| f.parse::<f64>().is_err())
        {
            if fields.len() != 2 {
                return Err(syntax(
                    n,
                    format!(
                        "a header of 2 columns (time, value), found {}",
                        fields.len()
                    ),
                ));
            }
            header_unit = Some(unit_of_header(fields[1]).ok_or_else(|| {
                syntax(
                    n,
                    format!(
                        "no unit in the column name `{}` (e.g. position_um, current_a)",
                        fields[1]
                    ),
                )
            })?);
            continue;
        }
        if fields.len() != 2 {
            return Err(syntax(
                n,
                format!("2 columns (time, value) expected, found {}", fields.len()),
            ));
        }
        let num = |f: &str, what: &str| -> Result<f64, TrajectoryError> {
            let v: f64 = f
                .parse()
                .map_err(|_| syntax(n, format!("{what} `{f}` is not a number")))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(syntax(n, format!("{what} `{f}` is not finite")))
            }
        };
        raw.push((num(fields[0], "time")?, num(fields[1], "value")?));
        lines.push(n);
    }
    let (unit, scale) = match unit {
        Some(u) => parse_unit(u)
            .ok_or_else(|| syntax(0, format!("unknown unit `{u}` (um, mm, m, A, mA)")))?,
        None => header_unit.ok_or(TrajectoryError::NoUnit)?,
    };
    if raw.len() < 2 {
        return Err(TrajectoryError::TooFewPoints { points: raw.len() });
    }
    let t0 = raw[0].0;
    for w in 1..raw.len() {
        if raw[w].0 <= raw[w - 1].0 {
            return Err(TrajectoryError::TimeNotIncreasing {
                line: lines[w],
                t: raw[w].0,
                previous: raw[w - 1].0,
            });
        }
    }
    let points = raw.iter().map(|&(t, v)| (t - t0, v / scale)).collect();
    Ok(TrajectoryPoints {
        unit,
        points,
        lines,
    })
}

fn syntax(line: usize, what: String) -> TrajectoryError {
    TrajectoryError::Syntax { line, what }
}

/// (unit, divisor to SI) of a unit name (dividing keeps 100 um exactly 1e-4 m).
fn parse_unit(u: &str) -> Option<(TrajectoryUnit, f64)> {
    Some(match u.trim() {
        "um" | "µm" | "μm" => (TrajectoryUnit::Position, 1e6),
        "mm" => (TrajectoryUnit::Position, 1e3),
        "m" => (TrajectoryUnit::Position, 1.0),
        "A" | "a" => (TrajectoryUnit::Current, 1.0),
        "mA" | "ma" => (TrajectoryUnit::Current, 1e3),
        _ => return None,
    })
}

/// The unit in a column name: a suffix after `_`, or in brackets or parentheses.
fn unit_of_header(name: &str) -> Option<(TrajectoryUnit, f64)> {
    let name = name.trim();
    if let Some(open) = name.find(['[', '(']) {
        let inner = name[open + 1..].trim_end_matches([']', ')']);
        return parse_unit(inner);
    }
    name.rsplit_once('_')
        .and_then(|(_, suffix)| parse_unit(suffix))
}

/// A validated trajectory resampled at the loop period: what the control thread reads.
#[derive(Clone, PartialEq)]
pub struct Trajectory {
    /// Values at k·Ts, k = 0..=floor(duration/Ts).
    values: Box<[f64]>,
    /// Value at `duration` (the end may fall between two loop periods).
    end: f64,
    ts: f64,
    duration: f64,
    unit: TrajectoryUnit,
}

impl fmt::Debug for Trajectory {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Trajectory")
            .field("samples", &self.values.len())
            .field("duration", &self.duration)
            .field("unit", &self.unit)
            .finish()
    }
}

impl Trajectory {
    /// Validate `p` against `b` (all of it: times, range, slopes and, if it is to be
    /// repeated, the step from its end back to its start) and resample it.
    pub fn new(
        p: &TrajectoryPoints,
        b: &TrajectoryBounds,
        repeated: bool,
    ) -> Result<Self, TrajectoryError> {
        let pts = &p.points;
        if pts.len() < 2 {
            return Err(TrajectoryError::TooFewPoints { points: pts.len() });
        }
        let ts = 1.0 / b.rate_hz;
        let line = |i: usize| p.lines.get(i).copied().unwrap_or(i + 1);
        for i in 1..pts.len() {
            // NaN times fail this too.
            if pts[i].0.partial_cmp(&pts[i - 1].0) != Some(std::cmp::Ordering::Greater) {
                return Err(TrajectoryError::TimeNotIncreasing {
                    line: line(i),
                    t: pts[i].0,
                    previous: pts[i - 1].0,
                });
            }
        }
        let duration = pts[pts.len() - 1].0 - pts[0].0;
        if duration > b.max_duration_s {
            return Err(TrajectoryError::TooLong {
                duration,
                max: b.max_duration_s,
            });
        }
        if duration < ts {
            return Err(TrajectoryError::TooShort { duration, ts });
        }
        for (i, &(_, v)) in pts.iter().enumerate() {
            if !v.is_finite() || v < b.min || v > b.max {
                return Err(TrajectoryError::OutOfRange {
                    line: line(i),
                    value: v,
                    min: b.min,
                    max: b.max,
                    unit: b.unit,
                });
            }
        }
        for i in 1..pts.len() {
            // A step faster than the loop can follow counts over one loop period.
            let dt = (pts[i].0 - pts[i - 1].0).max(ts);
            let slope = (pts[i].1 - pts[i - 1].1).abs() / dt;
            if slope > b.max_slope {
                return Err(TrajectoryError::TooSteep {
                    line: line(i),
                    slope,
                    max: b.max_slope,
                    unit: b.unit,
                    why: b.slope_why,
                });
            }
        }
        let (first, last) = (pts[0].1, pts[pts.len() - 1].1);
        let wrap_slope = (last - first).abs() / ts;
        if repeated && wrap_slope > b.max_slope {
            return Err(TrajectoryError::WrapStep {
                first,
                last,
                slope: wrap_slope,
                max: b.max_slope,
                unit: b.unit,
            });
        }
        let t0 = pts[0].0;
        let n = (duration / ts).floor() as usize;
        let mut values = Vec::with_capacity(n + 1);
        let mut j = 0;
        for k in 0..=n {
            let t = t0 + k as f64 * ts;
            while j + 2 < pts.len() && pts[j + 1].0 <= t {
                j += 1;
            }
            values.push(interpolate(pts[j], pts[j + 1], t));
        }
        Ok(Self {
            values: values.into_boxed_slice(),
            end: last,
            ts,
            duration,
            unit: p.unit,
        })
    }

    /// Duration of one pass, s (the period when repeated).
    pub fn duration(&self) -> f64 {
        self.duration
    }

    pub fn unit(&self) -> TrajectoryUnit {
        self.unit
    }

    /// Samples held (one per loop period).
    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    pub fn first(&self) -> f64 {
        self.values[0]
    }

    /// Value at `t` ∈ [0, duration] into a pass: linear interpolation between the loop
    /// samples, and between the last one and the end point. O(1), no allocation.
    #[inline]
    pub fn value_at(&self, t: f64) -> f64 {
        // Before the start, and NaN, read the first value.
        if t.is_nan() || t <= 0.0 {
            return self.values[0];
        }
        if t >= self.duration {
            return self.end;
        }
        let x = t / self.ts;
        let k = x.floor() as usize;
        let n = self.values.len();
        if k + 1 < n {
            let f = x - k as f64;
            self.values[k] + f * (self.values[k + 1] - self.values[k])
        } else {
            let tk = (n - 1) as f64 * self.ts;
            let span = self.duration - tk;
            let f = if span > 0.0 { (t - tk) / span } else { 1.0 };
            self.values[n - 1] + f * (self.end - self.values[n - 1])
        }
    }
}

fn interpolate(a: (f64, f64), b: (f64, f64), t: f64) -> f64 {
    if t <= a.0 {
        return a.1;
    }
    if t >= b.0 {
        return b.1;
    }
    a.1 + (b.1 - a.1) * (t - a.0) / (b.0 - a.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds() -> TrajectoryBounds {
        TrajectoryBounds {
            min: 0.0,
            max: 500e-6,
            unit: "m",
            max_slope: 0.1,
            slope_why: "test",
            rate_hz: 2000.0,
            max_duration_s: 10.0,
        }
    }

    #[test]
    fn a_header_names_the_unit_and_times_start_at_zero() {
        let p = parse_csv(
            "# my run\ntime_s,position_um\n1.0,100\n1.5,200\n2.0,100\n",
            None,
        )
        .unwrap();
        assert_eq!(p.unit, TrajectoryUnit::Position);
        assert_eq!(p.points, vec![(0.0, 100e-6), (0.5, 200e-6), (1.0, 100e-6)]);
        assert_eq!(p.lines, vec![3, 4, 5]);
        let q = parse_csv("t;i [mA]\n0;100\n1;200\n", None).unwrap();
        assert_eq!(q.unit, TrajectoryUnit::Current);
        assert!((q.points[1].1 - 0.2).abs() < 1e-12);
    }

    #[test]
    fn malformed_files_are_refused_naming_the_line() {
        let e = parse_csv("t_s,position_um\n0,100\n0.5,abc\n", None).unwrap_err();
        assert_eq!(e.to_string(), "line 3: value `abc` is not a number");
        let e = parse_csv("t_s,position_um\n0,100\n0.5,200\n0.5,300\n", None).unwrap_err();
        assert!(
            matches!(e, TrajectoryError::TimeNotIncreasing { line: 4, .. }),
            "{e}"
        );
        let e = parse_csv("0,100\n1,200\n", None).unwrap_err();
        assert_eq!(e, TrajectoryError::NoUnit);
        assert!(parse_csv("0,100\n1,200\n", Some("um")).is_ok());
        let e = parse_csv("t_s,position_um\n0,100,3\n", None).unwrap_err();
        assert!(e.to_string().contains("line 2: 2 columns"), "{e}");
        let e = parse_csv("t_s,position_um\n0,nan\n", None).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
        assert!(matches!(
            parse_csv("t_s,position_um\n0,1\n", None),
            Err(TrajectoryError::TooFewPoints { points: 1 })
        ));
    }

    #[test]
    fn limits_are_checked_before_anything_moves() {
        let p = parse_csv("t_s,position_um\n0,100\n1,600\n", None).unwrap();
        let e = Trajectory::new(&p, &bounds(), false).unwrap_err();
        assert!(
            matches!(e, TrajectoryError::OutOfRange { line: 3, .. }),
            "{e}"
        );
        let p = parse_csv("t_s,position_um\n0,100\n1,100\n1.0001,400\n", None).unwrap();
        let e = Trajectory::new(&p, &bounds(), false).unwrap_err();
        assert!(
            matches!(e, TrajectoryError::TooSteep { line: 4, .. }),
            "{e}"
        );
        let p = parse_csv("t_s,position_um\n0,100\n1,300\n", None).unwrap();
        assert!(Trajectory::new(&p, &bounds(), false).is_ok());
        let e = Trajectory::new(&p, &bounds(), true).unwrap_err();
        assert!(matches!(e, TrajectoryError::WrapStep { .. }), "{e}");
        let mut long = bounds();
        long.max_duration_s = 0.5;
        assert!(matches!(
            Trajectory::new(&p, &long, false),
            Err(TrajectoryError::TooLong { .. })
        ));
    }

    #[test]
    fn upload_lines_fit_the_socket_line_limit() {
        // The longest a number can print as JSON, in every field.
        let n = 2 * UPLOAD_CHUNK_POINTS + 7;
        let p = TrajectoryPoints {
            unit: TrajectoryUnit::Position,
            points: (0..n)
                .map(|i| {
                    (
                        -1.234_567_890_123_456_7e-300 - i as f64,
                        -2.345_678_901_234_567e-300,
                    )
                })
                .collect(),
            lines: (1..=n).collect(),
        };
        let reqs = upload_requests(&p, 3);
        assert_eq!(reqs.len(), 2 + 3);
        let mut sent = 0;
        for r in &reqs {
            let line = r.to_string();
            assert!(
                line.len() < crate::ipc::protocol::MAX_LINE,
                "{} bytes",
                line.len()
            );
            if r["action"] == "data" {
                sent += r["t"].as_array().unwrap().len();
                assert_eq!(
                    r["t"].as_array().unwrap().len(),
                    r["v"].as_array().unwrap().len()
                );
            }
        }
        assert_eq!(sent, n);
        assert_eq!(reqs[0]["points"], n);
        assert_eq!(reqs[4]["repeat"], 3);
    }

    #[test]
    fn bounds_for_the_rig_follow_the_limits() {
        let cfg = crate::config::Config::default();
        let l = Limits::from_config(&cfg);
        let b = TrajectoryBounds::for_rig(TrajectoryUnit::Position, &l, 1000.0, 10.0);
        let span = cfg.control.position_max - cfg.control.position_min;
        assert_eq!(
            b.max_slope,
            std::f64::consts::PI * span * cfg.control.max_reference_hz
        );
        assert_eq!((b.min, b.max, b.unit), (0.0, cfg.control.position_max, "m"));
        let c = TrajectoryBounds::for_rig(TrajectoryUnit::Current, &l, 1000.0, 10.0);
        assert_eq!(
            (c.max, c.max_slope, c.unit),
            (cfg.control.current_max, 1000.0, "A")
        );
        let free = TrajectoryBounds::for_rig(TrajectoryUnit::Current, &l, 0.0, 10.0);
        assert_eq!(free.max_slope, f64::INFINITY);
        assert!(TrajectoryUnit::Position.fits(Mode::TwoDof));
        assert!(!TrajectoryUnit::Position.fits(Mode::Current));
        assert!(TrajectoryUnit::Current.fits(Mode::Current));
        assert!(!TrajectoryUnit::Current.fits(Mode::Off));
    }

    #[test]
    fn values_interpolate_and_a_fractional_end_is_kept() {
        // 0.10025 s is 200.5 loop periods at 2 kHz.
        let p = TrajectoryPoints {
            unit: TrajectoryUnit::Position,
            points: vec![(0.0, 100e-6), (0.05, 200e-6), (0.10025, 100e-6)],
            lines: vec![1, 2, 3],
        };
        let tr = Trajectory::new(&p, &bounds(), true).unwrap();
        assert_eq!(tr.len(), 201);
        assert!((tr.value_at(0.025) - 150e-6).abs() < 1e-12);
        assert!((tr.value_at(0.05) - 200e-6).abs() < 1e-12);
        assert_eq!(tr.value_at(0.10025), 100e-6);
        let just_before = tr.value_at(0.1002);
        let exact = 200e-6 - 100e-6 * (0.1002 - 0.05) / 0.05025;
        assert!(
            (just_before - exact).abs() < 1e-12,
            "{just_before} vs {exact}"
        );
        assert_eq!(tr.value_at(-1.0), 100e-6);
    }
}
