//! Lab units on the command line (docs/README.md, Names and units; docs/cli.md): positions `um`, `mm`, `m` (bare =
//! metres), currents `mA`, `A`, frequencies `Hz`/`kHz`, durations `ms`/`s`, rates
//! `um/s`, `mm/s`, `m/s`, `A/s`. And references as `KIND:key=value,...`.

use crate::control::Reference;

/// The physical quantity a number is expected to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    Position,
    Current,
    /// Position or current: the unit decides (bare = SI of the mode).
    Value,
    Frequency,
    Duration,
    Rate,
    Count,
}

fn split_number(text: &str) -> Result<(f64, &str), String> {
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
        .map_err(|_| format!("`{text}` is not a number with a unit"))?;
    if !v.is_finite() {
        return Err(format!("`{text}` is not a finite number"));
    }
    Ok((v, unit.trim()))
}

/// Parse `text` as `q`, returning SI.
pub fn parse(text: &str, q: Quantity) -> Result<f64, String> {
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
            return Err(format!(
                "`{text}`: unit `{unit}` does not fit a {} ({})",
                name(q),
                expected(q)
            ))
        }
    };
    Ok(v * mul / div)
}

fn name(q: Quantity) -> &'static str {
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

fn expected(q: Quantity) -> &'static str {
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

/// A position in lab units: `123.4 um`.
pub fn fmt_position(m: f64) -> String {
    format!("{:.1} um", m * 1e6)
}

/// A current in lab units: `2.345 A`.
pub fn fmt_current(a: f64) -> String {
    format!("{a:.3} A")
}

/// One segment of a command-line reference chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub reference: Reference,
    /// `for=`: how long the segment lasts; `None` = its own duration, or until the end.
    pub duration: Option<f64>,
}

/// `KIND:key=value,...` (docs/cli.md), e.g. `sine:offset=200um,amplitude=150um,frequency=1Hz,for=5s`.
pub fn parse_reference(text: &str) -> Result<Segment, String> {
    let (kind, rest) = text.split_once(':').unwrap_or((text, ""));
    let mut pairs: Vec<(String, String)> = Vec::new();
    for part in rest.split(',').filter(|p| !p.trim().is_empty()) {
        let (k, v) = part
            .split_once('=')
            .ok_or_else(|| format!("`{part}` in `{text}` is not key=value"))?;
        let k = k.trim().to_string();
        if pairs.iter().any(|(p, _)| *p == k) {
            return Err(format!("`{k}` given twice in `{text}`"));
        }
        pairs.push((k, v.trim().to_string()));
    }
    let allowed: &[&str] = match kind {
        "step" => &["value"],
        "ramp" => &["value", "rate"],
        "sine" | "triangle" => &["offset", "amplitude", "frequency", "cycles"],
        "chirp" => &["offset", "amplitude", "f0", "f1", "duration"],
        "hold" => &[],
        _ => {
            return Err(format!(
                "unknown reference kind `{kind}` (step, ramp, sine, triangle, chirp, hold)"
            ))
        }
    };
    for (k, _) in &pairs {
        if k != "for" && !allowed.contains(&k.as_str()) {
            return Err(format!(
                "`{kind}` takes no `{k}` (takes {}, for)",
                allowed.join(", ")
            ));
        }
    }
    let get = |k: &str, q: Quantity| -> Result<f64, String> {
        let v = pairs
            .iter()
            .find(|(p, _)| p == k)
            .ok_or_else(|| format!("`{kind}` needs `{k}=`"))?;
        parse(&v.1, q).map_err(|e| format!("{k}: {e}"))
    };
    let opt = |k: &str, q: Quantity| -> Result<Option<f64>, String> {
        if pairs.iter().any(|(p, _)| p == k) {
            get(k, q).map(Some)
        } else {
            Ok(None)
        }
    };
    let reference = match kind {
        "step" => Reference::Step {
            value: get("value", Quantity::Value)?,
        },
        "ramp" => Reference::Ramp {
            value: get("value", Quantity::Value)?,
            rate: get("rate", Quantity::Rate)?,
        },
        "sine" => Reference::Sine {
            offset: get("offset", Quantity::Value)?,
            amplitude: get("amplitude", Quantity::Value)?,
            frequency: get("frequency", Quantity::Frequency)?,
            cycles: opt("cycles", Quantity::Count)?,
        },
        "triangle" => Reference::Triangle {
            offset: get("offset", Quantity::Value)?,
            amplitude: get("amplitude", Quantity::Value)?,
            frequency: get("frequency", Quantity::Frequency)?,
            cycles: opt("cycles", Quantity::Count)?,
        },
        "chirp" => Reference::Chirp {
            offset: get("offset", Quantity::Value)?,
            amplitude: get("amplitude", Quantity::Value)?,
            f0: get("f0", Quantity::Frequency)?,
            f1: get("f1", Quantity::Frequency)?,
            duration: get("duration", Quantity::Duration)?,
        },
        _ => Reference::Hold,
    };
    let duration = opt("for", Quantity::Duration)?;
    if let Some(d) = duration {
        if d <= 0.0 {
            return Err(format!("for={d} s must be positive"));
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
        assert_eq!(parse("200um", Quantity::Position).unwrap(), 2e-4);
        assert_eq!(parse("150um", Quantity::Position).unwrap(), 1.5e-4);
        assert_eq!(parse("0.2mm", Quantity::Position).unwrap(), 0.2e-3);
        assert_eq!(parse("2e-4", Quantity::Position).unwrap(), 2e-4);
        assert_eq!(parse("1.5 A", Quantity::Current).unwrap(), 1.5);
        assert_eq!(parse("500mA", Quantity::Current).unwrap(), 0.5);
        assert_eq!(parse("2kHz", Quantity::Frequency).unwrap(), 2000.0);
        assert_eq!(parse("250ms", Quantity::Duration).unwrap(), 0.25);
        assert!(parse("200uA", Quantity::Current).is_err());
        assert!(parse("fast", Quantity::Frequency).is_err());
        assert!(parse("nan", Quantity::Position).is_err());
        assert!(parse("5 A", Quantity::Position).is_err());
    }

    #[test]
    fn references() {
        let s = parse_reference("sine:offset=200um,amplitude=150um,frequency=1Hz,for=2s").unwrap();
        assert_eq!(s.duration, Some(2.0));
        assert!(matches!(s.reference, Reference::Sine { frequency, .. } if frequency == 1.0));
        let s = parse_reference("step:value=200um").unwrap();
        assert!(matches!(s.reference, Reference::Step { value } if (value - 2e-4).abs() < 1e-18));
        assert!(parse_reference("step:value=200um,speed=3").is_err());
        assert!(parse_reference("square:value=1").is_err());
        assert!(parse_reference("sine:offset=1").is_err());
        assert!(parse_reference("step:value=1,for=-1s").is_err());
    }
}
