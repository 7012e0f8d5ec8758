//! The reference grammar of the command line and the config (docs/cli.md, References):
//! `KIND:key=value,...` with lab units (`sine:offset=200um,amplitude=150um,frequency=1Hz`)
//! and `for=` for a segment's length. The kinds and their keys come from
//! [`super::reference::KINDS`]; numbers with units are parsed to SI by [`parse_quantity`].

use super::reference::{kind_names, kind_spec, Quantity, Reference, MAX_PARAMS};

/// Why a number with a unit was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UnitError {
    #[error("`{0}` is not a number with a unit")]
    NotANumber(String),
    #[error("`{0}` is not a finite number")]
    NotFinite(String),
    #[error("`{text}`: unit `{unit}` does not fit a {} ({})", quantity_name(*.quantity), expected_units(*.quantity))]
    WrongUnit {
        text: String,
        unit: String,
        quantity: Quantity,
    },
}

/// Why a reference text was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceTextError {
    #[error("`{part}` in `{text}` is not key=value")]
    NotKeyValue { part: String, text: String },
    #[error("`{key}` given twice in `{text}`")]
    Repeated { key: String, text: String },
    #[error("unknown reference kind `{kind}` ({})", kind_names())]
    UnknownKind { kind: String },
    #[error("`{kind}` takes no `{key}` (takes {takes})")]
    UnknownKey {
        kind: &'static str,
        key: String,
        takes: String,
    },
    #[error("`{kind}` needs `{key}=`")]
    Missing {
        kind: &'static str,
        key: &'static str,
    },
    /// (The unit error is part of the message, not a separate source, so that a chain of
    /// causes does not print it twice.)
    #[error("{key}: {error}")]
    Value { key: String, error: UnitError },
    #[error("for={0} s must be positive")]
    NotPositiveFor(f64),
    #[error(
        "a trajectory is played from its file on a daemon (`msmctl play FILE.csv`), \
         not written as a reference"
    )]
    TrajectoryText,
}

/// One segment of a reference chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub reference: Reference,
    /// `for=`: how long the segment lasts; `None` = its own duration, or until the end.
    pub duration: Option<f64>,
}

fn split_number(text: &str) -> Result<(f64, &str), UnitError> {
    let t = text.trim();
    let end = t
        .char_indices()
        .find(|&(i, c)| {
            !(c.is_ascii_digit()
                || c == '.'
                || c == '-'
                || c == '+'
                || ((c == 'e' || c == 'E') && i > 0 && {
                    let rest = &t[i + 1..];
                    rest.starts_with(|d: char| d.is_ascii_digit() || d == '-' || d == '+')
                }))
        })
        .map(|(i, _)| i)
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(end);
    let v: f64 = num
        .parse()
        .map_err(|_| UnitError::NotANumber(text.to_string()))?;
    if !v.is_finite() {
        return Err(UnitError::NotFinite(text.to_string()));
    }
    Ok((v, unit.trim()))
}

/// `text` (a number and a lab unit, docs/cli.md, Units) as the quantity `q`, in SI.
pub fn parse_quantity(text: &str, q: Quantity) -> Result<f64, UnitError> {
    let (v, unit) = split_number(text)?;
    // Each unit as (multiplier, divisor): dividing by an exact power of ten keeps
    // `200um` at the double nearest 2e-4 (multiplying by 1e-6 would not).
    let (mul, div) = match (q, unit) {
        (Quantity::Position | Quantity::Value, "" | "m") => (1.0, 1.0),
        (Quantity::Position | Quantity::Value, "mm") => (1.0, 1e3),
        (Quantity::Position | Quantity::Value, "um" | "µm") => (1.0, 1e6),
        (Quantity::Position | Quantity::Value, "nm") => (1.0, 1e9),
        (Quantity::Current | Quantity::Value, "A") => (1.0, 1.0),
        (Quantity::Current, "") => (1.0, 1.0),
        (Quantity::Current | Quantity::Value, "mA") => (1.0, 1e3),
        (Quantity::Frequency, "" | "Hz") => (1.0, 1.0),
        (Quantity::Frequency, "kHz") => (1e3, 1.0),
        (Quantity::Duration, "" | "s") => (1.0, 1.0),
        (Quantity::Duration, "ms") => (1.0, 1e3),
        (Quantity::Duration, "min") => (60.0, 1.0),
        (Quantity::Rate, "" | "m/s") => (1.0, 1.0),
        (Quantity::Rate, "mm/s") => (1.0, 1e3),
        (Quantity::Rate, "um/s" | "µm/s") => (1.0, 1e6),
        (Quantity::Rate, "A/s") => (1.0, 1.0),
        (Quantity::Rate, "mA/s") => (1.0, 1e3),
        (Quantity::Count, "") => (1.0, 1.0),
        _ => {
            return Err(UnitError::WrongUnit {
                text: text.to_string(),
                unit: unit.to_string(),
                quantity: q,
            })
        }
    };
    Ok(v * mul / div)
}

fn quantity_name(q: Quantity) -> &'static str {
    match q {
        Quantity::Position => "position",
        Quantity::Current => "current",
        Quantity::Value => "position or current",
        Quantity::Frequency => "frequency",
        Quantity::Duration => "duration",
        Quantity::Rate => "rate",
        Quantity::Count => "count",
    }
}

fn expected_units(q: Quantity) -> &'static str {
    match q {
        Quantity::Position => "m, mm, um, nm",
        Quantity::Current => "A, mA",
        Quantity::Value => "m, mm, um, nm, A, mA",
        Quantity::Frequency => "Hz, kHz",
        Quantity::Duration => "s, ms, min",
        Quantity::Rate => "m/s, mm/s, um/s, A/s, mA/s",
        Quantity::Count => "a plain number",
    }
}

/// `KIND:key=value,...` (docs/cli.md), e.g. `sine:offset=200um,amplitude=150um,frequency=1Hz,for=5s`.
pub fn parse_reference(text: &str) -> Result<Segment, ReferenceTextError> {
    let (kind, rest) = text.split_once(':').unwrap_or((text, ""));
    let spec = kind_spec(kind).ok_or_else(|| ReferenceTextError::UnknownKind {
        kind: kind.to_string(),
    })?;
    if spec.kind == "trajectory" {
        // Its values live in a table only an upload provides (docs/control.md §7).
        return Err(ReferenceTextError::TrajectoryText);
    }
    let mut values = [None; MAX_PARAMS];
    let mut duration = None;
    let mut seen: Vec<&str> = Vec::new();
    for part in rest.split(',').filter(|p| !p.trim().is_empty()) {
        let (k, v) = part
            .split_once('=')
            .ok_or_else(|| ReferenceTextError::NotKeyValue {
                part: part.to_string(),
                text: text.to_string(),
            })?;
        let k = k.trim();
        if seen.contains(&k) {
            return Err(ReferenceTextError::Repeated {
                key: k.to_string(),
                text: text.to_string(),
            });
        }
        seen.push(k);
        let value = |q| {
            parse_quantity(v.trim(), q).map_err(|error| ReferenceTextError::Value {
                key: k.to_string(),
                error,
            })
        };
        if k == "for" {
            duration = Some(value(Quantity::Duration)?);
            continue;
        }
        let i = spec.params.iter().position(|p| p.key == k).ok_or_else(|| {
            let mut takes = spec.keys();
            takes.push_str(if takes.is_empty() { "for" } else { ", for" });
            ReferenceTextError::UnknownKey {
                kind: spec.kind,
                key: k.to_string(),
                takes,
            }
        })?;
        values[i] = Some(value(spec.params[i].quantity)?);
    }
    let reference =
        Reference::from_values(spec, &values).map_err(|m| ReferenceTextError::Missing {
            kind: m.kind,
            key: m.key,
        })?;
    if let Some(d) = duration {
        if d <= 0.0 {
            return Err(ReferenceTextError::NotPositiveFor(d));
        }
    }
    Ok(Segment {
        reference,
        duration,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units() {
        let parse = parse_quantity;
        assert_eq!(parse("200um", Quantity::Position).unwrap(), 2e-4);
        assert_eq!(parse("150um", Quantity::Position).unwrap(), 1.5e-4);
        assert_eq!(parse("0.2mm", Quantity::Position).unwrap(), 0.2e-3);
        assert_eq!(parse("2e-4", Quantity::Position).unwrap(), 2e-4);
        assert_eq!(parse("1.5 A", Quantity::Current).unwrap(), 1.5);
        assert_eq!(parse("500mA", Quantity::Current).unwrap(), 0.5);
        assert_eq!(parse("2kHz", Quantity::Frequency).unwrap(), 2000.0);
        assert_eq!(parse("250ms", Quantity::Duration).unwrap(), 0.25);
        assert!(matches!(
            parse("200uA", Quantity::Current),
            Err(UnitError::WrongUnit { .. })
        ));
        assert!(matches!(
            parse("fast", Quantity::Frequency),
            Err(UnitError::NotANumber(_))
        ));
        assert!(parse("nan", Quantity::Position).is_err());
        assert_eq!(
            parse("5 A", Quantity::Position).unwrap_err().to_string(),
            "`5 A`: unit `A` does not fit a position (m, mm, um, nm)"
        );
    }

    #[test]
    fn references() {
        let s = parse_reference("sine:offset=200um,amplitude=150um,frequency=1Hz,for=2s").unwrap();
        assert_eq!(s.duration, Some(2.0));
        assert!(matches!(s.reference, Reference::Sine { frequency, .. } if frequency == 1.0));
        let s = parse_reference("step:value=200um").unwrap();
        assert!(matches!(s.reference, Reference::Step { value } if (value - 2e-4).abs() < 1e-18));
        assert_eq!(parse_reference("hold").unwrap().reference, Reference::Hold);
        assert_eq!(
            parse_reference("trajectory:table=1,duration=1s,repeat=2"),
            Err(ReferenceTextError::TrajectoryText)
        );
        let err = |t: &str| parse_reference(t).unwrap_err();
        assert_eq!(
            err("step:value=200um,speed=3").to_string(),
            "`step` takes no `speed` (takes value, for)"
        );
        assert_eq!(
            err("square:value=1").to_string(),
            "unknown reference kind `square` (step, ramp, sine, triangle, chirp, hold, trajectory)"
        );
        assert_eq!(
            err("sine:offset=1").to_string(),
            "`sine` needs `amplitude=`"
        );
        assert!(matches!(
            err("step:value=1,for=-1s"),
            ReferenceTextError::NotPositiveFor(_)
        ));
        assert!(matches!(
            err("step:value=1,value=2"),
            ReferenceTextError::Repeated { .. }
        ));
        assert!(matches!(
            err("step:value=5Hz"),
            ReferenceTextError::Value { .. }
        ));
    }
}
