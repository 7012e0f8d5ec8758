//! The bridge's parameters (docs/foxglove.md): the gains, the mode and the limits, read from
//! the daemon's `status`, and a `setParameters` turned into exactly one socket command.

use crate::control::Mode;
use serde_json::{json, Value};

/// PI proportional gain, A/m; writable (socket command `gains`).
pub const KP: &str = "/gains/kp";
/// PI integral gain, A/(m·s); writable (socket command `gains`).
pub const KI: &str = "/gains/ki";
/// The loop's mode (off, current, pi, ff, 2dof); writable (socket command `mode`).
pub const MODE: &str = "/mode";
/// Read-only, from the daemon's limits and loop.
pub const CURRENT_MAX: &str = "/limits/current_max";
pub const POSITION_MIN: &str = "/limits/position_min";
pub const POSITION_MAX: &str = "/limits/position_max";
pub const RATE_HZ: &str = "/loop/rate_hz";
pub const REFERENCE: &str = "/reference";

/// Every parameter, in the order they are listed.
pub const ALL: [&str; 8] = [
    KP,
    KI,
    MODE,
    CURRENT_MAX,
    POSITION_MIN,
    POSITION_MAX,
    RATE_HZ,
    REFERENCE,
];

/// The parameters a client may set (with `--allow-commands`).
pub const WRITABLE: [&str; 3] = [KP, KI, MODE];

/// The value of `name` in a daemon `status` response.
pub fn value(status: &Value, name: &str) -> Option<Value> {
    let v = match name {
        KP => &status["gains"]["kp"],
        KI => &status["gains"]["ki"],
        MODE => &status["mode"],
        CURRENT_MAX => &status["limits"]["current_max"],
        POSITION_MIN => &status["limits"]["position_min"],
        POSITION_MAX => &status["limits"]["position_max"],
        RATE_HZ => &status["loop"]["rate_hz"],
        REFERENCE => &status["reference"],
        _ => return None,
    };
    (!v.is_null()).then(|| v.clone())
}

/// The values of `names` (all when empty) in `status`; unknown names are left out.
pub fn values(status: &Value, names: &[String]) -> Vec<(String, Value)> {
    let wanted: Vec<&str> = if names.is_empty() {
        ALL.to_vec()
    } else {
        names.iter().map(String::as_str).collect()
    };
    wanted
        .into_iter()
        .filter_map(|n| value(status, n).map(|v| (n.to_string(), v)))
        .collect()
}

/// Why a `setParameters` was refused (nothing was sent); each names the parameter.
#[derive(Debug, thiserror::Error)]
pub enum SetParametersError {
    #[error("setParameters with no parameters")]
    Empty,
    /// A gain that is not a finite number.
    #[error("parameter {name} must be a finite number (float64), got {got}")]
    NotFinite { name: String, got: Value },
    #[error("parameter {MODE} must be a string (off, current, pi, ff, 2dof), got {0}")]
    ModeNotAString(Value),
    #[error("parameter {MODE}: unknown mode {0:?} (off, current, pi, ff, 2dof)")]
    UnknownMode(String),
    #[error("parameter {0} is read-only (writable: {writable})", writable = WRITABLE.join(", "))]
    ReadOnly(String),
    #[error("unknown parameter {0:?} (known: {known})", known = ALL.join(", "))]
    Unknown(String),
    /// The mode and a gain in one set: two daemon commands that could not apply as one.
    #[error(
        "set {MODE} apart from {KP}/{KI}: they are two daemon commands and would not apply \
         together"
    )]
    ModeWithGains,
    /// One gain was set and the daemon's status does not give the other.
    #[error("the daemon's status has no {0}; set both gains")]
    NoCurrentGain(&'static str),
}

/// The one socket command a `setParameters` asks for, checked whole before anything is
/// sent: unknown and read-only names, wrong types, and the gains and the mode together
/// (two daemon commands that could not apply as one) are refused naming the parameter.
pub fn command_for(
    params: &[(String, Value)],
    status: &Value,
) -> Result<Value, SetParametersError> {
    if params.is_empty() {
        return Err(SetParametersError::Empty);
    }
    let mut kp = None;
    let mut ki = None;
    let mut mode = None;
    for (name, v) in params {
        match name.as_str() {
            KP | KI => {
                let x = v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                    SetParametersError::NotFinite {
                        name: name.clone(),
                        got: v.clone(),
                    }
                })?;
                if name == KP {
                    kp = Some(x);
                } else {
                    ki = Some(x);
                }
            }
            MODE => {
                let s = v
                    .as_str()
                    .ok_or_else(|| SetParametersError::ModeNotAString(v.clone()))?;
                let m: Mode = s
                    .parse()
                    .map_err(|_| SetParametersError::UnknownMode(s.to_string()))?;
                mode = Some(m);
            }
            n if ALL.contains(&n) => return Err(SetParametersError::ReadOnly(n.to_string())),
            n => return Err(SetParametersError::Unknown(n.to_string())),
        }
    }
    match (mode, kp.is_some() || ki.is_some()) {
        (Some(_), true) => Err(SetParametersError::ModeWithGains),
        (Some(m), false) => Ok(json!({"cmd": "mode", "mode": m.as_str()})),
        (None, _) => {
            let current = |n: &'static str| {
                value(status, n)
                    .and_then(|v| v.as_f64())
                    .ok_or(SetParametersError::NoCurrentGain(n))
            };
            let kp = match kp {
                Some(x) => x,
                None => current(KP)?,
            };
            let ki = match ki {
                Some(x) => x,
                None => current(KI)?,
            };
            Ok(json!({"cmd": "gains", "kp": kp, "ki": ki}))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status() -> Value {
        json!({"mode": "2dof", "reference": "hold", "gains": {"kp": 1.0e4, "ki": 3.0e5},
               "limits": {"current_max": 5.0, "position_min": 0.0, "position_max": 4.5e-4},
               "loop": {"rate_hz": 2000.0}})
    }

    #[test]
    fn parameters_come_from_the_status() {
        let v = values(&status(), &[]);
        assert_eq!(v.len(), ALL.len());
        assert_eq!(v[0], (KP.to_string(), json!(1.0e4)));
        assert_eq!(v[2], (MODE.to_string(), json!("2dof")));
        let v = values(&status(), &[KI.to_string(), "/nope".to_string()]);
        assert_eq!(v, vec![(KI.to_string(), json!(3.0e5))]);
    }

    #[test]
    fn a_set_is_one_command_or_a_refusal_naming_the_parameter() {
        let s = status();
        let p = |n: &str, v: Value| vec![(n.to_string(), v)];
        assert_eq!(
            command_for(&p(KP, json!(2.0e4)), &s).unwrap(),
            json!({"cmd": "gains", "kp": 2.0e4, "ki": 3.0e5})
        );
        assert_eq!(
            command_for(&p(MODE, json!("pi")), &s).unwrap(),
            json!({"cmd": "mode", "mode": "pi"})
        );
        let refusal = |params: &[(String, Value)], status: &Value| {
            command_for(params, status).unwrap_err().to_string()
        };
        assert_eq!(
            refusal(&p(CURRENT_MAX, json!(6.0)), &s),
            "parameter /limits/current_max is read-only (writable: /gains/kp, /gains/ki, /mode)"
        );
        assert_eq!(
            refusal(&p("/gains/kd", json!(1)), &s),
            "unknown parameter \"/gains/kd\" (known: /gains/kp, /gains/ki, /mode, \
             /limits/current_max, /limits/position_min, /limits/position_max, /loop/rate_hz, \
             /reference)"
        );
        assert_eq!(
            refusal(&p(KI, json!("fast")), &s),
            "parameter /gains/ki must be a finite number (float64), got \"fast\""
        );
        assert_eq!(
            refusal(&p(MODE, json!("turbo")), &s),
            "parameter /mode: unknown mode \"turbo\" (off, current, pi, ff, 2dof)"
        );
        assert_eq!(
            refusal(&p(MODE, json!(1)), &s),
            "parameter /mode must be a string (off, current, pi, ff, 2dof), got 1"
        );
        assert_eq!(
            refusal(&p(KP, json!(1.0)), &json!({})),
            "the daemon's status has no /gains/ki; set both gains"
        );
        let both = vec![
            (KP.to_string(), json!(1.0)),
            (MODE.to_string(), json!("pi")),
        ];
        assert_eq!(
            refusal(&both, &s),
            "set /mode apart from /gains/kp//gains/ki: they are two daemon commands and would \
             not apply together"
        );
        assert_eq!(refusal(&[], &s), "setParameters with no parameters");
    }
}
