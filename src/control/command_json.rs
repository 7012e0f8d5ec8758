//! Commands in their socket form (docs/protocol.md): `{"cmd": "step", "value": 2e-4}`. One
//! parser for the socket, the event log and the replay.

use super::controller::CommandError;
use super::reference::{kind_spec, MAX_PARAMS};
use super::{AdaptCommand, Command, LearnCommand, Mode, Reference};
use serde_json::{json, Map, Value};

impl Command {
    /// The request object that produces this command.
    pub fn to_request(&self) -> Value {
        match *self {
            Command::Mode(m) => json!({"cmd": "mode", "mode": m.as_str()}),
            Command::Stop => json!({"cmd": "stop"}),
            Command::Gains { kp, ki } => json!({"cmd": "gains", "kp": kp, "ki": ki}),
            Command::Learn(a) => json!({"cmd": "learn", "action": a.as_str()}),
            Command::Adapt(a) => json!({"cmd": "adapt", "action": a.as_str()}),
            Command::Reference(r) => {
                let mut out = Map::new();
                out.insert("cmd".into(), r.kind().into());
                for (p, v) in r.spec().params.iter().zip(r.values()) {
                    if let Some(v) = v {
                        out.insert(p.key.into(), v.into());
                    }
                }
                Value::Object(out)
            }
        }
    }

    /// Parse a request object whose `cmd` names a control command. Returns `None`
    /// when `cmd` is not one (status, record, subscribe are the server's own).
    /// `extra` lists keys allowed besides the command's own (e.g. `id`).
    pub fn from_request(
        obj: &Map<String, Value>,
        extra: &[&str],
    ) -> Option<Result<Command, CommandError>> {
        let cmd = obj.get("cmd")?.as_str()?;
        let fields: Vec<&str> = match cmd {
            "mode" => vec!["mode"],
            "stop" => vec![],
            "gains" => vec!["kp", "ki"],
            "learn" | "adapt" => vec!["action"],
            _ => kind_spec(cmd)?.params.iter().map(|p| p.key).collect(),
        };
        Some(parse(cmd, obj, &fields, extra))
    }
}

fn parse(
    cmd: &str,
    obj: &Map<String, Value>,
    fields: &[&str],
    extra: &[&str],
) -> Result<Command, CommandError> {
    for key in obj.keys() {
        if key != "cmd" && !fields.contains(&key.as_str()) && !extra.contains(&key.as_str()) {
            return Err(CommandError::Invalid(format!(
                "`{cmd}` takes no argument `{key}`"
            )));
        }
    }
    let num = |key: &str| -> Result<f64, CommandError> {
        match obj.get(key) {
            None => Err(CommandError::Invalid(format!("`{cmd}` needs `{key}`"))),
            Some(Value::Number(n)) => {
                let v = n.as_f64().unwrap_or(f64::NAN);
                if v.is_finite() {
                    Ok(v)
                } else {
                    Err(CommandError::Invalid(format!(
                        "`{key}` must be a finite number"
                    )))
                }
            }
            Some(Value::String(s)) => Err(CommandError::Invalid(format!(
                "`{key}` must be a number in SI units, got the string {s:?}"
            ))),
            Some(other) => Err(CommandError::Invalid(format!(
                "`{key}` must be a number, got {}",
                type_name(other)
            ))),
        }
    };
    Ok(match cmd {
        "mode" => match obj.get("mode") {
            Some(Value::String(s)) => Command::Mode(
                s.parse()
                    .map_err(|e: super::UnknownMode| CommandError::Invalid(e.to_string()))?,
            ),
            Some(other) => {
                return Err(CommandError::Invalid(format!(
                    "`mode` must be a string (off, current, pi, ff, 2dof), got {}",
                    type_name(other)
                )))
            }
            None => return Err(CommandError::Invalid("`mode` needs `mode`".into())),
        },
        "stop" => Command::Stop,
        "learn" => match obj.get("action") {
            Some(Value::String(s)) => {
                Command::Learn(s.parse::<LearnCommand>().map_err(CommandError::Invalid)?)
            }
            Some(other) => {
                return Err(CommandError::Invalid(format!(
                    "`action` must be a string (on, off, reset), got {}",
                    type_name(other)
                )))
            }
            None => return Err(CommandError::Invalid("`learn` needs `action`".into())),
        },
        "adapt" => match obj.get("action") {
            Some(Value::String(s)) => {
                Command::Adapt(s.parse::<AdaptCommand>().map_err(CommandError::Invalid)?)
            }
            Some(other) => {
                return Err(CommandError::Invalid(format!(
                    "`action` must be a string (on, off, reset), got {}",
                    type_name(other)
                )))
            }
            None => return Err(CommandError::Invalid("`adapt` needs `action`".into())),
        },
        "gains" => Command::Gains {
            kp: num("kp")?,
            ki: num("ki")?,
        },
        _ => {
            let spec = kind_spec(cmd).expect("filtered by from_request");
            let mut values = [None; MAX_PARAMS];
            for (slot, p) in values.iter_mut().zip(spec.params) {
                *slot = match obj.get(p.key) {
                    None | Some(Value::Null) if !p.required => None,
                    _ => Some(num(p.key)?),
                };
            }
            let r = Reference::from_values(spec, &values)
                .map_err(|e| CommandError::Invalid(e.to_string()))?;
            Command::Reference(r)
        }
    })
}

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

impl Mode {
    /// For messages and the event log.
    pub fn to_json(self) -> Value {
        Value::String(self.as_str().into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(c: Command) {
        let v = c.to_request();
        let back = Command::from_request(v.as_object().unwrap(), &[])
            .unwrap()
            .unwrap();
        assert_eq!(back, c, "{v}");
    }

    #[test]
    fn every_command_round_trips() {
        round_trip(Command::Mode(Mode::TwoDof));
        round_trip(Command::Stop);
        round_trip(Command::Gains { kp: 1.0, ki: 2.0 });
        for a in [LearnCommand::On, LearnCommand::Off, LearnCommand::Reset] {
            round_trip(Command::Learn(a));
        }
        for a in [AdaptCommand::On, AdaptCommand::Off, AdaptCommand::Reset] {
            round_trip(Command::Adapt(a));
        }
        round_trip(Command::Reference(Reference::Hold));
        round_trip(Command::Reference(Reference::Step { value: 2e-4 }));
        round_trip(Command::Reference(Reference::Ramp {
            value: 2e-4,
            rate: 1e-3,
        }));
        round_trip(Command::Reference(Reference::Sine {
            offset: 2e-4,
            amplitude: 1e-4,
            frequency: 1.0,
            cycles: Some(3.0),
        }));
        round_trip(Command::Reference(Reference::Triangle {
            offset: 2.5,
            amplitude: 2.5,
            frequency: 0.1,
            cycles: None,
        }));
        round_trip(Command::Reference(Reference::Chirp {
            offset: 2e-4,
            amplitude: 1e-5,
            f0: 1.0,
            f1: 300.0,
            duration: 10.0,
        }));
        round_trip(Command::Reference(Reference::Trajectory {
            table: 3.0,
            duration: 2.5,
            repeat: 4.0,
        }));
    }

    #[test]
    fn wrong_types_and_unknown_arguments_are_refused() {
        let parse = |s: &str| {
            let v: Value = serde_json::from_str(s).unwrap();
            Command::from_request(v.as_object().unwrap(), &["id"])
        };
        assert!(parse(r#"{"cmd":"status"}"#).is_none());
        assert!(matches!(
            parse(r#"{"cmd":"step","value":"200um"}"#),
            Some(Err(_))
        ));
        assert!(matches!(parse(r#"{"cmd":"step"}"#), Some(Err(_))));
        assert!(matches!(
            parse(r#"{"cmd":"step","value":1,"speed":2}"#),
            Some(Err(_))
        ));
        assert!(matches!(
            parse(r#"{"cmd":"mode","mode":"fast"}"#),
            Some(Err(_))
        ));
        assert!(matches!(parse(r#"{"cmd":"mode","mode":2}"#), Some(Err(_))));
        for bad in [
            r#"{"cmd":"learn"}"#,
            r#"{"cmd":"learn","action":"faster"}"#,
            r#"{"cmd":"learn","action":1}"#,
            r#"{"cmd":"learn","action":"on","gain":2}"#,
        ] {
            assert!(matches!(parse(bad), Some(Err(_))), "{bad}");
        }
        match parse(r#"{"cmd":"learn","action":"faster"}"#) {
            Some(Err(CommandError::Invalid(m))) => assert!(m.contains("on, off, reset"), "{m}"),
            other => panic!("{other:?}"),
        }
        for bad in [
            r#"{"cmd":"adapt"}"#,
            r#"{"cmd":"adapt","action":"faster"}"#,
            r#"{"cmd":"adapt","action":true}"#,
            r#"{"cmd":"adapt","action":"on","rate":2}"#,
        ] {
            assert!(matches!(parse(bad), Some(Err(_))), "{bad}");
        }
        match parse(r#"{"cmd":"adapt","action":"sometimes"}"#) {
            Some(Err(CommandError::Invalid(m))) => {
                assert!(m.contains("adapt action `sometimes`"), "{m}")
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            parse(r#"{"cmd":"adapt","action":"off","id":4}"#),
            Some(Ok(Command::Adapt(AdaptCommand::Off)))
        );
        assert_eq!(
            parse(r#"{"cmd":"learn","action":"reset","id":3}"#),
            Some(Ok(Command::Learn(LearnCommand::Reset)))
        );
        assert!(matches!(
            parse(r#"{"cmd":"step","value":1e-4,"id":7}"#),
            Some(Ok(_))
        ));
    }
}
