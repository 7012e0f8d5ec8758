//! The message formats of the MCAP log (docs/mcap.md): the `msmd/Sample` ros1msg schema and
//! its packed little-endian encoding, and the `foxglove.Log` JSON events on `/msm/event`.

use crate::control::Command;
use crate::sample::{self, InvalidValue, LoopEvent, SafeReason, Sample};
use serde_json::{json, Map, Value};

/// Topic of the per-cycle samples (docs/mcap.md).
pub const SAMPLE_TOPIC: &str = "/msm/sample";
/// Topic of the loop and daemon events (docs/mcap.md).
pub const EVENT_TOPIC: &str = "/msm/event";
/// Schema name of [`SAMPLE_TOPIC`].
pub const SAMPLE_SCHEMA_NAME: &str = "msmd/Sample";
/// Schema encoding of [`SAMPLE_TOPIC`].
pub const SAMPLE_SCHEMA_ENCODING: &str = "ros1msg";
/// Message encoding of [`SAMPLE_TOPIC`].
pub const SAMPLE_MESSAGE_ENCODING: &str = "ros1";
/// The hysteresis model in force from a cycle on (docs/mcap.md).
pub const MODEL_TOPIC: &str = "/msm/model";
/// Schema name of [`MODEL_TOPIC`].
pub const MODEL_SCHEMA_NAME: &str = "msmd.Model";
/// Schema encoding of [`MODEL_TOPIC`].
pub const MODEL_SCHEMA_ENCODING: &str = "jsonschema";
/// Message encoding of [`MODEL_TOPIC`].
pub const MODEL_MESSAGE_ENCODING: &str = "json";

/// The JSON schema of a [`MODEL_TOPIC`] message: a [`crate::model::ModelRecord`].
pub fn model_schema() -> String {
    let sources: Vec<Value> = crate::model::ModelSource::ALL
        .iter()
        .map(|s| json!(s.as_str()))
        .collect();
    let numbers = json!({"type": "array", "items": {"type": "number"}});
    json!({
        "title": MODEL_SCHEMA_NAME,
        "description": "msmd: the hysteresis model (KP operators and dc_gain) in force from cycle seq on",
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "minimum": 0, "description": "the first control cycle it ran"},
            "change": {"type": "integer", "minimum": 0, "description": "swaps since the daemon started (0: the start's model)"},
            "source": {"type": "string", "enum": sources, "description": "where it came from"},
            "model": {
                "type": "object",
                "properties": {
                    "dc_gain": {"type": "number", "description": "kappa, m/A"},
                    "alpha": numbers.clone(),
                    "beta": numbers.clone(),
                    "gamma": numbers.clone(),
                    "m": numbers,
                },
                "required": ["dc_gain", "alpha", "beta", "gamma", "m"]
            }
        },
        "required": ["seq", "change", "source", "model"]
    })
    .to_string()
}

/// Schema name of [`EVENT_TOPIC`].
pub const EVENT_SCHEMA_NAME: &str = "foxglove.Log";
/// Schema encoding of [`EVENT_TOPIC`].
pub const EVENT_SCHEMA_ENCODING: &str = "jsonschema";
/// Message encoding of [`EVENT_TOPIC`].
pub const EVENT_MESSAGE_ENCODING: &str = "json";
/// Name of the metadata record holding [`crate::log::LogMeta`] (docs/mcap.md).
pub const METADATA_NAME: &str = "msmd";
/// `name` of every event (the foxglove.Log field).
pub const EVENT_NAME: &str = "msmd";

/// The constants at the head of the `msmd/Sample` schema: the [`crate::control::Mode`] values of the
/// `mode` field (docs/mcap.md).
pub const MODE_CONSTANTS: &str = "\
uint8 MODE_OFF=0
uint8 MODE_CURRENT=1
uint8 MODE_PI=2
uint8 MODE_FF=3
uint8 MODE_2DOF=4
";

const SAMPLE_SCHEMA_LEN: usize = sample::schema_len(MODE_CONSTANTS, Sample::FIELDS);
const SAMPLE_SCHEMA_BYTES: [u8; SAMPLE_SCHEMA_LEN] =
    sample::schema_bytes(MODE_CONSTANTS, Sample::FIELDS);

/// The ros1msg definition of `msmd/Sample` (docs/mcap.md), generated at compile time from
/// the field table of [`Sample`]: the constants, then one `type name  # comment` line per
/// wire field.
pub const SAMPLE_SCHEMA: &str = match std::str::from_utf8(&SAMPLE_SCHEMA_BYTES) {
    Ok(s) => s,
    Err(_) => panic!("the msmd/Sample schema text is not UTF-8"),
};

/// The JSON schema of `foxglove.Log`, with msmd's extra fields (`seq`, `event`, `command`)
/// at the end (docs/mcap.md).
pub const EVENT_SCHEMA: &str = r#"{"title":"foxglove.Log","description":"A log message","type":"object","properties":{"timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"description":"Timestamp of the log message"},"level":{"title":"foxglove.LogLevel","description":"Log level","oneOf":[{"title":"UNKNOWN","const":0},{"title":"DEBUG","const":1},{"title":"INFO","const":2},{"title":"WARNING","const":3},{"title":"ERROR","const":4},{"title":"FATAL","const":5}]},"message":{"type":"string","description":"Log message"},"name":{"type":"string","description":"Process or node name"},"file":{"type":"string","description":"Filename"},"line":{"type":"integer","minimum":0,"description":"Line number in the file"},"seq":{"type":"integer","minimum":0,"description":"msmd: control cycle of the event"},"event":{"type":"string","description":"msmd: event kind"},"command":{"type":"object","description":"msmd: the command, as its socket request"}}}"#;

/// Size of one encoded [`Sample`] payload of this version, bytes (docs/mcap.md).
pub const SAMPLE_LEN: usize = Sample::WIRE_LEN;

/// foxglove.LogLevel of an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Debug = 1,
    Info = 2,
    Warning = 3,
    Error = 4,
    Fatal = 5,
}

impl Level {
    pub fn from_u8(v: u8) -> Option<Level> {
        Some(match v {
            1 => Level::Debug,
            2 => Level::Info,
            3 => Level::Warning,
            4 => Level::Error,
            5 => Level::Fatal,
            _ => return None,
        })
    }
}

/// A payload that is not an `msmd/Sample` of its file's schema.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("an msmd/Sample payload of this schema is {expected} bytes, this one is {got}")]
    Length { expected: usize, got: usize },
    #[error("an msmd/Sample payload holds an invalid value: {0}")]
    Invalid(#[from] InvalidValue),
}

/// Append `s` to `out` as this version's `msmd/Sample` payload: the wire fields in the
/// order of docs/mcap.md, packed little-endian (`log_time_ns` is the message's log time,
/// not part of the payload).
#[inline]
pub fn encode(s: &Sample, out: &mut Vec<u8>) {
    s.encode(out);
}

/// The inverse of [`encode`] (this version's schema); `log_time_ns` is left 0 (the
/// caller has the message's log time). A file's own schema decodes with [`SampleLayout`].
pub fn decode(b: &[u8]) -> Result<Sample, DecodeError> {
    match Sample::decode_exact(b) {
        Some(r) => Ok(r?),
        None => Err(DecodeError::Length {
            expected: SAMPLE_LEN,
            got: b.len(),
        }),
    }
}

/// An `msmd/Sample` schema text this version cannot read (docs/mcap.md, "Old and new logs").
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchemaError {
    #[error("line {line} `{text}` is not a ros1msg field or constant (`type name`)")]
    Syntax { line: usize, text: String },
    #[error(
        "field `{field}` has type `{ty}`; only fixed-size primitives and fixed arrays of them \
         can be read or skipped"
    )]
    Unsupported { field: String, ty: String },
    #[error("field `{field}` is {found} in the file's schema, {expected} in this version's")]
    Type {
        field: String,
        found: String,
        expected: &'static str,
    },
    #[error("field `{field}` is declared twice")]
    Duplicate { field: String },
    #[error("it lacks field `{field}`, which every msmd/Sample has")]
    Missing { field: &'static str },
}

/// An `msmd/Sample` schema record this version cannot read samples by.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SampleSchemaError {
    #[error("its msmd/Sample schema is encoded as {0:?}, not ros1msg")]
    Encoding(String),
    #[error("its msmd/Sample schema is not UTF-8 text")]
    NotUtf8,
    #[error("its msmd/Sample schema cannot be read (docs/mcap.md): {0}")]
    Schema(#[from] SchemaError),
}

/// Fields a schema must have: without them samples cannot be ordered or timed.
const REQUIRED_FIELDS: [&str; 2] = ["seq", "t"];

/// Size of a ros1msg primitive, bytes (`None`: not a fixed-size primitive).
fn ros1_size(ty: &str) -> Option<usize> {
    Some(match ty {
        "bool" | "int8" | "uint8" | "byte" | "char" => 1,
        "int16" | "uint16" => 2,
        "int32" | "uint32" | "float32" => 4,
        "int64" | "uint64" | "float64" | "time" | "duration" => 8,
        _ => return None,
    })
}

/// Size of a ros1msg field type that can be skipped: a primitive or a fixed array of one.
fn fixed_size(ty: &str) -> Option<usize> {
    match ty.split_once('[') {
        None => ros1_size(ty),
        Some((elem, rest)) => {
            let n: usize = rest.strip_suffix(']')?.trim().parse().ok()?;
            ros1_size(elem)?.checked_mul(n)
        }
    }
}

/// How the payloads of one file's `msmd/Sample` schema map onto this version's [`Sample`]:
/// fields are matched by name, so a log written before a field was added (fewer fields,
/// a shorter payload) reads with that field missing (NaN, or 0 for integers), and a field
/// this version does not know is skipped (docs/mcap.md, "Old and new logs").
#[derive(Debug, Clone, PartialEq)]
pub struct SampleLayout {
    /// Payload bytes.
    len: usize,
    /// The schema has exactly this version's wire fields: [`Sample::decode_exact`].
    exact: bool,
    /// (offset, bytes, index in [`Sample::FIELDS`]) of each field this version knows.
    known: Vec<(usize, usize, usize)>,
    /// This version's wire fields the schema lacks.
    missing: Vec<&'static str>,
    /// The schema's fields this version does not know.
    unknown: Vec<String>,
    /// The sample the known fields are written into: missing fields already NaN or 0.
    template: Sample,
}

impl SampleLayout {
    /// Parse a ros1msg `msmd/Sample` definition. Comments, blank lines and constants do
    /// not count; a `===` line ends the definition (what follows describes nested types).
    pub fn parse(text: &str) -> Result<SampleLayout, SchemaError> {
        let mut len = 0usize;
        let mut known = Vec::new();
        let mut unknown = Vec::new();
        let mut seen: Vec<&str> = Vec::new();
        let mut order = Vec::new();
        for (n, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            if line.starts_with("===") {
                break;
            }
            let mut words = line.split_whitespace();
            let (Some(ty), Some(name)) = (words.next(), words.next()) else {
                return Err(SchemaError::Syntax {
                    line: n + 1,
                    text: raw.trim().to_string(),
                });
            };
            if line.contains('=') {
                // A constant (`uint8 MODE_OFF=0`): not serialised.
                continue;
            }
            if words.next().is_some() {
                return Err(SchemaError::Syntax {
                    line: n + 1,
                    text: raw.trim().to_string(),
                });
            }
            if seen.contains(&name) {
                return Err(SchemaError::Duplicate { field: name.into() });
            }
            seen.push(name);
            let Some(size) = fixed_size(ty) else {
                return Err(SchemaError::Unsupported {
                    field: name.into(),
                    ty: ty.into(),
                });
            };
            match Sample::index_of(name).filter(|&i| Sample::FIELDS[i].wire) {
                Some(i) => {
                    let expected = Sample::FIELDS[i].ty.ros1();
                    if ty != expected {
                        return Err(SchemaError::Type {
                            field: name.into(),
                            found: ty.into(),
                            expected,
                        });
                    }
                    known.push((len, size, i));
                    order.push(i);
                }
                None => unknown.push(name.to_string()),
            }
            len = len
                .checked_add(size)
                .ok_or_else(|| SchemaError::Unsupported {
                    field: name.into(),
                    ty: ty.into(),
                })?;
        }
        if let Some(field) = REQUIRED_FIELDS.into_iter().find(|f| !seen.contains(f)) {
            return Err(SchemaError::Missing { field });
        }
        let mut template = Sample::default();
        let mut missing = Vec::new();
        for (i, f) in Sample::FIELDS.iter().enumerate() {
            if f.wire && !order.contains(&i) {
                missing.push(f.name);
                // NaN or 0: valid for every field type.
                let _ = template.set_word(i, f.ty.missing_word());
            }
        }
        let ours: Vec<usize> = (0..Sample::COUNT)
            .filter(|&i| Sample::FIELDS[i].wire)
            .collect();
        Ok(SampleLayout {
            len,
            exact: unknown.is_empty() && order == ours,
            known,
            missing,
            unknown,
            template,
        })
    }

    /// The layout of an `msmd/Sample` schema record: its encoding and text.
    pub fn from_record(encoding: &str, data: &[u8]) -> Result<SampleLayout, SampleSchemaError> {
        if encoding != SAMPLE_SCHEMA_ENCODING {
            return Err(SampleSchemaError::Encoding(encoding.to_string()));
        }
        let text = std::str::from_utf8(data).map_err(|_| SampleSchemaError::NotUtf8)?;
        Ok(SampleLayout::parse(text)?)
    }

    /// The layout of this version's [`SAMPLE_SCHEMA`].
    pub fn current() -> SampleLayout {
        SampleLayout::parse(SAMPLE_SCHEMA).expect("this version's schema parses")
    }

    /// Bytes of one payload of this schema.
    pub fn payload_len(&self) -> usize {
        self.len
    }

    /// The schema is this version's (fields, types and order).
    pub fn is_current(&self) -> bool {
        self.exact
    }

    /// This version's fields the schema lacks (they read as NaN, or 0 for integers).
    pub fn missing(&self) -> &[&'static str] {
        &self.missing
    }

    /// The schema's fields this version does not know (skipped).
    pub fn unknown(&self) -> &[String] {
        &self.unknown
    }

    /// Decode one payload of this schema (`log_time_ns` left 0). Allocation-free.
    #[inline]
    pub fn decode(&self, b: &[u8]) -> Result<Sample, DecodeError> {
        if b.len() != self.len {
            return Err(DecodeError::Length {
                expected: self.len,
                got: b.len(),
            });
        }
        if self.exact {
            return decode(b);
        }
        let mut s = self.template;
        for &(at, size, i) in &self.known {
            let mut w = [0u8; 8];
            w[..size].copy_from_slice(&b[at..at + size]);
            s.set_word(i, u64::from_le_bytes(w))?;
        }
        Ok(s)
    }
}

/// Whether this version can read samples of the `msmd/Sample` schema `text`
/// ([`SampleLayout::parse`] accepts it).
pub fn is_sample_schema(text: &str) -> bool {
    SampleLayout::parse(text).is_ok()
}

/// The kind of a [`LoopEvent`], the `event` field of its JSON.
pub fn event_kind(ev: &LoopEvent) -> &'static str {
    match ev {
        LoopEvent::Started { .. } => "started",
        LoopEvent::Applied { .. } => "applied",
        LoopEvent::Dropped { .. } => "dropped",
        LoopEvent::DaqFault { .. } => "daq_fault",
        LoopEvent::DaqRecovered { .. } => "daq_recovered",
        LoopEvent::SafeState { .. } => "safe_state",
        LoopEvent::Overruns { .. } => "overruns",
        LoopEvent::SamplesLost { .. } => "samples_lost",
        LoopEvent::Stopped { .. } => "stopped",
        LoopEvent::Model { .. } => "model",
    }
}

/// The cycle an event is stamped with.
pub fn event_seq(ev: &LoopEvent) -> u64 {
    match *ev {
        LoopEvent::Started { seq }
        | LoopEvent::Applied { seq, .. }
        | LoopEvent::Dropped { seq, .. }
        | LoopEvent::DaqFault { seq, .. }
        | LoopEvent::DaqRecovered { seq, .. }
        | LoopEvent::SafeState { seq, .. }
        | LoopEvent::Overruns { seq, .. }
        | LoopEvent::SamplesLost { seq, .. }
        | LoopEvent::Model { seq, .. }
        | LoopEvent::Stopped { seq } => seq,
    }
}

fn describe(cmd: &Command) -> String {
    let req = cmd.to_request();
    let mut s = req
        .get("cmd")
        .and_then(Value::as_str)
        .unwrap_or("command")
        .to_string();
    if let Some(obj) = req.as_object() {
        for (k, v) in obj.iter().filter(|(k, _)| k.as_str() != "cmd") {
            if !v.is_null() {
                s.push_str(&format!(" {k}={v}"));
            }
        }
    }
    s
}

/// An event as ordered (key, value) pairs: the foxglove.Log fields first, msmd's after.
pub type Fields = Vec<(&'static str, Value)>;

fn base(level: Level, message: String, log_time_ns: u64) -> Fields {
    vec![
        (
            "timestamp",
            json!({"sec": log_time_ns / 1_000_000_000, "nsec": log_time_ns % 1_000_000_000}),
        ),
        ("level", json!(level as u8)),
        ("message", Value::String(message)),
        ("name", json!(EVENT_NAME)),
        ("file", json!("")),
        ("line", json!(0)),
    ]
}

/// The fields of a loop event's foxglove.Log JSON (docs/mcap.md), in order: the foxglove
/// fields, then `seq`, `event` and the event's own fields (`command` as its socket
/// request for Applied/Dropped), enough for [`parse_event`] to rebuild it exactly.
pub fn event_fields(ev: &LoopEvent, log_time_ns: u64) -> Fields {
    let seq = event_seq(ev);
    let (level, message, extra): (Level, String, Fields) = match *ev {
        LoopEvent::Started { .. } => (Level::Info, format!("loop started at cycle {seq}"), vec![]),
        LoopEvent::Stopped { .. } => (
            Level::Info,
            format!("loop stopped after cycle {seq}"),
            vec![],
        ),
        LoopEvent::Applied { command, .. } => (
            Level::Info,
            format!("applied {} at cycle {seq}", describe(&command)),
            vec![("command", command.to_request())],
        ),
        LoopEvent::Dropped { command, .. } => (
            Level::Warning,
            format!(
                "dropped {} at cycle {seq}: it no longer fitted the mode",
                describe(&command)
            ),
            vec![("command", command.to_request())],
        ),
        LoopEvent::DaqFault { consecutive, .. } => (
            Level::Warning,
            format!("DAQ fault at cycle {seq} ({consecutive} in a row)"),
            vec![("consecutive", json!(consecutive))],
        ),
        LoopEvent::DaqRecovered { faults, .. } => (
            Level::Info,
            format!("DAQ delivers again at cycle {seq} after {faults} failed cycles"),
            vec![("faults", json!(faults))],
        ),
        LoopEvent::SafeState { reason, .. } => {
            let (level, kind, why, faults) = match reason {
                SafeReason::Stop => (Level::Info, "stop", "the operator's stop".to_string(), None),
                SafeReason::Shutdown => (Level::Info, "shutdown", "shutdown".to_string(), None),
                SafeReason::DaqFaults(n) => (
                    Level::Error,
                    "daq_faults",
                    format!("{n} DAQ faults in a row"),
                    Some(n),
                ),
                SafeReason::FrameLoss => (
                    Level::Error,
                    "frame_loss",
                    "the DAQ link lost too many frames (daq.serial.max_frame_loss)".to_string(),
                    None,
                ),
            };
            let mut fields = vec![("reason", json!(kind))];
            if let Some(n) = faults {
                fields.push(("faults", json!(n)));
            }
            (
                level,
                format!("safe state (mode off, 0 A) at cycle {seq}: {why}"),
                fields,
            )
        }
        LoopEvent::Overruns {
            overruns,
            missed_periods,
            ..
        } => (
            Level::Warning,
            format!("{overruns} overruns ({missed_periods} missed periods) up to cycle {seq}"),
            vec![
                ("overruns", json!(overruns)),
                ("missed_periods", json!(missed_periods)),
            ],
        ),
        LoopEvent::SamplesLost { samples, .. } => (
            Level::Error,
            format!("{samples} samples lost up to cycle {seq}: the recorder queue was full"),
            vec![("samples", json!(samples))],
        ),
        LoopEvent::Model {
            change,
            source,
            operators,
            ..
        } => (
            Level::Info,
            format!(
                "hysteresis model {change} ({source}, {operators} operators) runs from cycle {seq}"
            ),
            vec![
                ("change", json!(change)),
                ("source", json!(source.as_str())),
                ("operators", json!(operators)),
            ],
        ),
    };
    let mut f = base(level, message, log_time_ns);
    f.push(("seq", json!(seq)));
    f.push(("event", json!(event_kind(ev))));
    f.extend(extra);
    f
}

/// The fields of a daemon text event (e.g. a client's uid and command): `event` is `"note"`.
pub fn note_fields(level: Level, message: &str, log_time_ns: u64) -> Fields {
    let mut f = base(level, message.to_string(), log_time_ns);
    f.push(("event", json!("note")));
    f
}

/// Append `fields` to `out` as one JSON object, keys in their order.
pub fn write_fields(fields: &Fields, out: &mut Vec<u8>) {
    out.push(b'{');
    for (i, (k, v)) in fields.iter().enumerate() {
        if i > 0 {
            out.push(b',');
        }
        serde_json::to_writer(&mut *out, k).expect("JSON to memory");
        out.push(b':');
        serde_json::to_writer(&mut *out, v).expect("JSON to memory");
    }
    out.push(b'}');
}

/// [`event_fields`] as a JSON value.
pub fn event_json(ev: &LoopEvent, log_time_ns: u64) -> Value {
    to_value(event_fields(ev, log_time_ns))
}

/// [`note_fields`] as a JSON value.
pub fn note_json(level: Level, message: &str, log_time_ns: u64) -> Value {
    to_value(note_fields(level, message, log_time_ns))
}

fn to_value(f: Fields) -> Value {
    Value::Object(
        f.into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect::<Map<_, _>>(),
    )
}

/// Rebuild the [`LoopEvent`] from its [`event_json`]; `None` for notes, foreign or
/// malformed events.
pub fn parse_event(v: &Value) -> Option<LoopEvent> {
    let o = v.as_object()?;
    let seq = o.get("seq")?.as_u64()?;
    let u64_of = |k: &str| o.get(k).and_then(Value::as_u64);
    let u32_of = |k: &str| u64_of(k).and_then(|n| u32::try_from(n).ok());
    let command = || -> Option<Command> {
        let c = o.get("command")?.as_object()?;
        Command::from_request(c, &[])?.ok()
    };
    Some(match o.get("event")?.as_str()? {
        "started" => LoopEvent::Started { seq },
        "stopped" => LoopEvent::Stopped { seq },
        "applied" => LoopEvent::Applied {
            seq,
            command: command()?,
        },
        "dropped" => LoopEvent::Dropped {
            seq,
            command: command()?,
        },
        "daq_fault" => LoopEvent::DaqFault {
            seq,
            consecutive: u32_of("consecutive")?,
        },
        "daq_recovered" => LoopEvent::DaqRecovered {
            seq,
            faults: u32_of("faults")?,
        },
        "safe_state" => LoopEvent::SafeState {
            seq,
            reason: match o.get("reason")?.as_str()? {
                "stop" => SafeReason::Stop,
                "shutdown" => SafeReason::Shutdown,
                "daq_faults" => SafeReason::DaqFaults(u32_of("faults")?),
                "frame_loss" => SafeReason::FrameLoss,
                _ => return None,
            },
        },
        "overruns" => LoopEvent::Overruns {
            seq,
            overruns: u64_of("overruns")?,
            missed_periods: u64_of("missed_periods")?,
        },
        "samples_lost" => LoopEvent::SamplesLost {
            seq,
            samples: u64_of("samples")?,
        },
        "model" => LoopEvent::Model {
            seq,
            change: u64_of("change")?,
            source: crate::model::ModelSource::parse(o.get("source")?.as_str()?)?,
            operators: u32_of("operators")?,
        },
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Mode, Reference};
    use crate::rng::Rng;

    fn sample(i: u64) -> Sample {
        Sample {
            seq: i,
            t: i as f64 / 2000.0,
            mode: Mode::ALL[(i % 5) as usize],
            reference: 1e-4 + i as f32 * 1e-9,
            position: -3.5e-5,
            position_filtered: f32::MIN_POSITIVE,
            error: -0.0,
            u_ff: 4.99,
            u_pi: f32::MAX,
            current: 1.25,
            flags: 0b1010,
            wake_latency_us: 12.5,
            cycle_time_us: f32::INFINITY,
            log_time_ns: 0,
            // Fields added later keep their defaults here.
            ..Sample::default()
        }
    }

    #[test]
    fn encode_decode_round_trips_bit_for_bit() {
        let mut buf = Vec::new();
        for i in [0, 1, 77, u64::MAX] {
            buf.clear();
            let s = sample(i);
            encode(&s, &mut buf);
            assert_eq!(buf.len(), SAMPLE_LEN);
            let back = decode(&buf).unwrap();
            assert_eq!(back.seq, s.seq);
            assert_eq!(back.t.to_bits(), s.t.to_bits());
            assert_eq!(back.error.to_bits(), s.error.to_bits());
            assert_eq!(back, s);
            assert_eq!(SampleLayout::current().decode(&buf).unwrap(), s);
        }
        let mut nan = sample(3);
        nan.position = f32::NAN;
        buf.clear();
        encode(&nan, &mut buf);
        assert!(decode(&buf).unwrap().position.is_nan());
    }

    #[test]
    fn layout_is_packed_little_endian_in_spec_order() {
        let mut buf = Vec::new();
        let s = Sample {
            seq: 0x0102030405060708,
            mode: Mode::TwoDof,
            flags: 9,
            current: 1.0,
            ..Default::default()
        };
        encode(&s, &mut buf);
        // Packed: the payload is the sum of its fields' sizes.
        let sizes: usize = Sample::FIELDS
            .iter()
            .filter(|f| f.wire)
            .map(|f| f.ty.size())
            .sum();
        assert_eq!(SAMPLE_LEN, sizes);
        assert_eq!(&buf[..8], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(buf[16], 4);
        assert_eq!(&buf[41..45], &1.0f32.to_le_bytes());
        assert_eq!(buf[45], 9);
    }

    #[test]
    fn wrong_lengths_and_modes_are_refused() {
        let e = |got| DecodeError::Length {
            expected: SAMPLE_LEN,
            got,
        };
        assert_eq!(decode(&[0; SAMPLE_LEN - 1]), Err(e(SAMPLE_LEN - 1)));
        assert_eq!(decode(&[0; SAMPLE_LEN + 1]), Err(e(SAMPLE_LEN + 1)));
        assert_eq!(
            SampleLayout::current().decode(&[0; SAMPLE_LEN - 1]),
            Err(e(SAMPLE_LEN - 1))
        );
        assert!(decode(&[]).is_err());
        let mut buf = Vec::new();
        encode(&sample(1), &mut buf);
        buf[16] = 9;
        let err = decode(&buf).unwrap_err().to_string();
        assert!(err.contains("`mode` = 9"), "{err}");
    }

    #[test]
    fn schema_check_ignores_comments_but_not_types() {
        assert!(is_sample_schema(SAMPLE_SCHEMA));
        assert!(SampleLayout::current().is_current());
        let no_comments: String = SAMPLE_SCHEMA
            .lines()
            .map(|l| format!("{}\n", l.split('#').next().unwrap().trim_end()))
            .collect();
        assert!(SampleLayout::parse(&no_comments).unwrap().is_current());
        let e = SampleLayout::parse(&SAMPLE_SCHEMA.replace("float32 u_pi", "float64 u_pi"));
        assert_eq!(
            e.unwrap_err().to_string(),
            "field `u_pi` is float64 in the file's schema, float32 in this version's"
        );
        let e = SampleLayout::parse("string data\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`data`") && e.contains("`string`"), "{e}");
    }

    /// The schema of docs/mcap.md is the one generated from the field table, and the
    /// page's byte-layout table and Python `struct` format agree with it.
    #[test]
    fn docs_mcap_md_matches_the_generated_schema() {
        let doc = include_str!("../../docs/mcap.md");
        let at = doc
            .find("The schema text, exactly as stored")
            .expect("docs/mcap.md has the schema block");
        let block = &doc[at..];
        let start = block.find("```\n").unwrap() + 4;
        let end = start + block[start..].find("```").unwrap();
        assert_eq!(&block[start..end], SAMPLE_SCHEMA);
        let mut offset = 0;
        for f in Sample::FIELDS.iter().filter(|f| f.wire) {
            let row = format!(
                "| {offset} | {} | `{}` | {} |",
                f.ty.size(),
                f.name,
                f.ty.ros1()
            );
            assert!(doc.contains(&row), "docs/mcap.md lacks the row {row}");
            offset += f.ty.size();
        }
        assert!(doc.contains(&format!("**{offset} bytes**")));
        // struct's format: one letter per field, a run of n alike as `n` and the letter.
        let letters: Vec<char> = Sample::FIELDS
            .iter()
            .filter(|f| f.wire)
            .map(|f| match f.ty {
                crate::sample::FieldType::U8 => 'B',
                crate::sample::FieldType::U64 => 'Q',
                crate::sample::FieldType::F32 => 'f',
                crate::sample::FieldType::F64 => 'd',
            })
            .collect();
        let mut fmt = String::from("<");
        for run in letters.chunk_by(|a, b| a == b) {
            if run.len() > 1 {
                fmt.push_str(&run.len().to_string());
            }
            fmt.push(run[0]);
        }
        assert!(
            doc.contains(&format!("struct.unpack(\"{fmt}\", payload)")),
            "docs/mcap.md's Python example should unpack {fmt}"
        );
        for m in Mode::ALL {
            let constant = format!("uint8 MODE_{}={}\n", m.as_str().to_uppercase(), m as u8);
            assert!(MODE_CONSTANTS.contains(&constant), "{constant}");
        }
    }

    /// The schema of a log written before `name` existed: this version's without its line.
    fn schema_without(name: &str) -> String {
        SAMPLE_SCHEMA
            .lines()
            .filter(|l| l.split_whitespace().nth(1) != Some(name))
            .map(|l| format!("{l}\n"))
            .collect()
    }

    #[test]
    fn an_older_schema_reads_its_missing_fields_as_nan_or_zero() {
        let s = sample(7);
        let mut full = Vec::new();
        encode(&s, &mut full);
        // Without the last field: the payload is a prefix.
        let last = Sample::FIELDS.iter().rposition(|f| f.wire).unwrap();
        let (name, size) = (Sample::FIELDS[last].name, Sample::FIELDS[last].ty.size());
        let old = SampleLayout::parse(&schema_without(name)).unwrap();
        assert!(!old.is_current());
        assert_eq!(old.missing(), [name]);
        assert_eq!(old.payload_len(), SAMPLE_LEN - size);
        let mut back = old.decode(&full[..SAMPLE_LEN - size]).unwrap();
        let missing = back.get_f64(last);
        assert!(
            missing.is_nan() || missing == 0.0,
            "{name} read as {missing}"
        );
        back.set_f64(last, s.get_f64(last)).unwrap();
        assert_eq!(back.to_words(), s.to_words());
        // Without a middle field: the fields after it move up.
        let old = SampleLayout::parse(&schema_without("flags")).unwrap();
        let mut payload = full.clone();
        payload.remove(45);
        let back = old.decode(&payload).unwrap();
        assert_eq!(back.flags, 0);
        assert_eq!(
            Sample {
                flags: s.flags,
                ..back
            },
            s
        );
        assert!(old.decode(&full).is_err());
        // seq and t are required.
        for name in ["seq", "t"] {
            let e = SampleLayout::parse(&schema_without(name)).unwrap_err();
            assert_eq!(e, SchemaError::Missing { field: name }, "{e}");
            assert!(e.to_string().contains(&format!("`{name}`")));
        }
    }

    #[test]
    fn unknown_fields_are_skipped() {
        let s = sample(9);
        let text = SAMPLE_SCHEMA.replace(
            "uint8 flags",
            "float64[2] calibration  # a later version's\nint16 spare\nuint8 flags",
        ) + "uint32 extra\n";
        let l = SampleLayout::parse(&text).unwrap();
        assert_eq!(l.unknown(), ["calibration", "spare", "extra"]);
        assert!(l.missing().is_empty());
        let mut full = Vec::new();
        encode(&s, &mut full);
        let mut payload = full[..45].to_vec();
        payload.extend_from_slice(&[0xAA; 16 + 2]);
        payload.extend_from_slice(&full[45..]);
        payload.extend_from_slice(&7u32.to_le_bytes());
        assert_eq!(l.payload_len(), payload.len());
        assert_eq!(l.decode(&payload).unwrap(), s);
    }

    #[test]
    fn unreadable_schemas_name_what_is_wrong() {
        // An appended line is the line after the schema's own.
        let line_after = |l: &str| format!("line {} `{l}`", SAMPLE_SCHEMA.lines().count() + 1);
        let (bare, extra) = (line_after("float32"), line_after("float32 a b"));
        let cases = [
            (format!("{SAMPLE_SCHEMA}string note\n"), "`note`"),
            (format!("{SAMPLE_SCHEMA}float32[] trace\n"), "`trace`"),
            (format!("{SAMPLE_SCHEMA}geometry_msgs/Point p\n"), "`p`"),
            (
                format!("{SAMPLE_SCHEMA}uint8 mode\n"),
                "`mode` is declared twice",
            ),
            (format!("{SAMPLE_SCHEMA}float32\n"), bare.as_str()),
            (format!("{SAMPLE_SCHEMA}float32 a b\n"), extra.as_str()),
            (
                SAMPLE_SCHEMA.replace("uint8 mode", "uint16 mode"),
                "`mode` is uint16",
            ),
        ];
        for (text, what) in cases {
            let e = SampleLayout::parse(&text).unwrap_err().to_string();
            assert!(e.contains(what), "{what}: {e}");
        }
    }

    /// A later version with one field appended: one entry at the end of the table.
    mod later {
        #![allow(dead_code)]
        use crate::control::Mode;

        crate::sample::with_sample_fields! {
            /// This version's sample plus one field.
            pub struct Extended {
                /// The added field.
                correction: f32, "A", wire "A, the learned correction";
            }
        }
    }
    use later::Extended;

    #[test]
    fn a_field_appended_to_the_table_is_derived_everywhere() {
        const N: usize = sample::schema_len(MODE_CONSTANTS, Extended::FIELDS);
        const TEXT: [u8; N] = sample::schema_bytes(MODE_CONSTANTS, Extended::FIELDS);
        let text = std::str::from_utf8(&TEXT).unwrap();
        assert_eq!(
            text,
            format!("{SAMPLE_SCHEMA}float32 correction         # A, the learned correction\n")
        );
        assert_eq!(Extended::COUNT, Sample::COUNT + 1);
        assert_eq!(Extended::WIRE_LEN, SAMPLE_LEN + 4);
        let e = Extended {
            seq: 3,
            t: 0.25,
            mode: Mode::Ff,
            current: 2.0,
            correction: -0.125,
            ..Default::default()
        };
        let mut payload = Vec::new();
        e.encode(&mut payload);
        assert_eq!(Extended::decode_exact(&payload), Some(Ok(e)));
        assert_eq!(
            Extended::from_words(&e.to_words()),
            e,
            "the seqlock words round-trip"
        );
        let json = serde_json::to_value(e).unwrap();
        assert_eq!(json["correction"], -0.125);
        // This version reads the newer log, skipping the field it does not know.
        let l = SampleLayout::parse(text).unwrap();
        assert_eq!(l.unknown(), ["correction"]);
        let s = l.decode(&payload).unwrap();
        assert_eq!((s.seq, s.mode, s.current), (3, Mode::Ff, 2.0));
    }

    fn all_events(rng: &mut Rng) -> Vec<LoopEvent> {
        let mut f = || rng.uniform() * 1e-3 - 2e-4;
        let cmds = [
            Command::Mode(Mode::TwoDof),
            Command::Stop,
            Command::Gains { kp: f(), ki: f() },
            Command::Reference(Reference::Hold),
            Command::Reference(Reference::Step { value: f() }),
            Command::Reference(Reference::Ramp {
                value: f(),
                rate: f(),
            }),
            Command::Reference(Reference::Sine {
                offset: f(),
                amplitude: f(),
                frequency: f(),
                cycles: Some(f()),
            }),
            Command::Reference(Reference::Triangle {
                offset: f(),
                amplitude: f(),
                frequency: f(),
                cycles: None,
            }),
            Command::Reference(Reference::Chirp {
                offset: f(),
                amplitude: f(),
                f0: f(),
                f1: f(),
                duration: f(),
            }),
        ];
        let mut evs = vec![
            LoopEvent::Started { seq: 0 },
            LoopEvent::Stopped { seq: u64::MAX },
            LoopEvent::DaqFault {
                seq: 5,
                consecutive: u32::MAX,
            },
            LoopEvent::DaqRecovered { seq: 6, faults: 3 },
            LoopEvent::SafeState {
                seq: 7,
                reason: SafeReason::Stop,
            },
            LoopEvent::SafeState {
                seq: 8,
                reason: SafeReason::Shutdown,
            },
            LoopEvent::SafeState {
                seq: 9,
                reason: SafeReason::DaqFaults(10),
            },
            LoopEvent::SafeState {
                seq: 9,
                reason: SafeReason::FrameLoss,
            },
            LoopEvent::Overruns {
                seq: 10,
                overruns: 4,
                missed_periods: 12,
            },
            LoopEvent::SamplesLost {
                seq: 11,
                samples: 1 << 40,
            },
        ];
        for (i, source) in crate::model::ModelSource::ALL.into_iter().enumerate() {
            evs.push(LoopEvent::Model {
                seq: 12 + i as u64,
                change: u64::MAX - i as u64,
                source,
                operators: u32::MAX - i as u32,
            });
        }
        for (i, c) in cmds.into_iter().enumerate() {
            evs.push(LoopEvent::Applied {
                seq: 100 + i as u64,
                command: c,
            });
            evs.push(LoopEvent::Dropped {
                seq: 200 + i as u64,
                command: c,
            });
        }
        evs
    }

    #[test]
    fn every_event_round_trips_through_its_json_text() {
        let mut rng = Rng::new(42);
        for _ in 0..200 {
            for ev in all_events(&mut rng) {
                let t = 1_765_000_000_123_456_789;
                let mut buf = Vec::new();
                write_fields(&event_fields(&ev, t), &mut buf);
                let text = String::from_utf8(buf).unwrap();
                assert!(text.starts_with(r#"{"timestamp":{"#), "{text}");
                assert!(text.contains(r#""line":0,"seq":"#), "{text}");
                let back: Value = serde_json::from_str(&text).unwrap();
                assert_eq!(parse_event(&back), Some(ev), "{text}");
                assert_eq!(back["timestamp"]["sec"], 1_765_000_000u64);
                assert_eq!(back["timestamp"]["nsec"], 123_456_789u64);
                assert_eq!(back["name"], "msmd");
                assert_eq!(back["event"], event_kind(&ev));
            }
        }
    }

    #[test]
    fn notes_and_foreign_logs_are_not_loop_events() {
        let n = note_json(Level::Info, "uid 1000: step value=0.0002", 5);
        assert_eq!(n["event"], "note");
        assert_eq!(n["level"], 2);
        assert_eq!(parse_event(&n), None);
        assert_eq!(
            parse_event(&json!({"seq": 1, "event": "applied", "command": {"cmd": "warp"}})),
            None
        );
        assert_eq!(parse_event(&json!({"seq": -1, "event": "started"})), None);
    }
}
