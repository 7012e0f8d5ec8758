//! The wire format of the control socket (docs/protocol.md): error codes, response objects,
//! the `{"sample":{...}}` stream line, and the bounded line reader.

use crate::control::CommandError;
use crate::sample::Sample;
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Number, Value};
use tokio::io::{AsyncBufRead, AsyncBufReadExt};

/// Longest request line accepted, bytes without the newline (docs/protocol.md: at most 64 KiB).
pub const MAX_LINE: usize = 64 * 1024;

/// The error codes of docs/protocol.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    ParseError,
    UnknownCommand,
    InvalidArgument,
    OutOfRange,
    NotAllowed,
    Busy,
    Internal,
}

impl ErrorCode {
    pub const ALL: [ErrorCode; 7] = [
        ErrorCode::ParseError,
        ErrorCode::UnknownCommand,
        ErrorCode::InvalidArgument,
        ErrorCode::OutOfRange,
        ErrorCode::NotAllowed,
        ErrorCode::Busy,
        ErrorCode::Internal,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::ParseError => "parse_error",
            ErrorCode::UnknownCommand => "unknown_command",
            ErrorCode::InvalidArgument => "invalid_argument",
            ErrorCode::OutOfRange => "out_of_range",
            ErrorCode::NotAllowed => "not_allowed",
            ErrorCode::Busy => "busy",
            ErrorCode::Internal => "internal",
        }
    }

    pub fn parse(s: &str) -> Option<ErrorCode> {
        ErrorCode::ALL.iter().copied().find(|c| c.as_str() == s)
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A refused request: its code and a message for the operator.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{code}: {message}")]
pub struct Refusal {
    pub code: ErrorCode,
    pub message: String,
}

impl Refusal {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }
}

impl From<CommandError> for Refusal {
    /// `Invalid` → `invalid_argument`, `OutOfRange` → `out_of_range`,
    /// `NotAllowed` → `not_allowed` (docs/protocol.md).
    fn from(e: CommandError) -> Self {
        match e {
            CommandError::Invalid(m) => Refusal::new(ErrorCode::InvalidArgument, m),
            CommandError::OutOfRange(m) => Refusal::new(ErrorCode::OutOfRange, m),
            CommandError::NotAllowed(m) => Refusal::new(ErrorCode::NotAllowed, m),
        }
    }
}

/// One request line parsed into its object. Refused as `parse_error`: text that is
/// not JSON, JSON that is not an object, and an object — at any depth, `id`
/// included — that names a key twice (`{"cmd":"status","cmd":"stop"}`): a generic
/// JSON parser keeps the last value, so the request would mean something other than
/// what a reader of its first key sees. The message names the key and where the
/// second one ends (line and column, in bytes).
pub fn parse_request(line: &[u8]) -> Result<Map<String, Value>, Refusal> {
    let value = match serde_json::from_slice::<Unique>(line) {
        Ok(Unique(v)) => v,
        Err(e) if e.to_string().starts_with("duplicate key") => {
            return Err(Refusal::new(
                ErrorCode::ParseError,
                format!("{e}; a request names each key once"),
            ))
        }
        Err(e) => {
            return Err(Refusal::new(
                ErrorCode::ParseError,
                format!("not valid JSON: {e}"),
            ))
        }
    };
    match value {
        Value::Object(obj) => Ok(obj),
        _ => Err(Refusal::new(
            ErrorCode::ParseError,
            "a request is one JSON object, like {\"cmd\":\"status\"}",
        )),
    }
}

/// A JSON value whose objects name each key once.
struct Unique(Value);

impl<'de> Deserialize<'de> for Unique {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(UniqueVisitor).map(Unique)
    }
}

struct UniqueVisitor;

impl<'de> Visitor<'de> for UniqueVisitor {
    type Value = Value;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a JSON value")
    }

    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }

    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::from(v))
    }

    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::from(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Value, E> {
        Number::from_f64(v)
            .map(Value::Number)
            .ok_or_else(|| E::custom(format!("{v} is not a finite number")))
    }

    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_owned()))
    }

    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }

    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut items = Vec::new();
        while let Some(Unique(v)) = seq.next_element()? {
            items.push(v);
        }
        Ok(Value::Array(items))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut obj = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            if obj.contains_key(&key) {
                return Err(de::Error::custom(format!("duplicate key `{key}`")));
            }
            let Unique(v) = map.next_value()?;
            obj.insert(key, v);
        }
        Ok(Value::Object(obj))
    }
}

/// `{"ok":true, ...fields}` with the request's `id` echoed (docs/protocol.md).
pub fn ok_response(id: Option<&Value>, fields: Map<String, Value>) -> Value {
    let mut out = Map::new();
    out.insert("ok".into(), Value::Bool(true));
    if let Some(id) = id {
        out.insert("id".into(), id.clone());
    }
    out.extend(fields);
    Value::Object(out)
}

/// `{"ok":false,"error":{"code":C,"message":M}}` with the request's `id` echoed (docs/protocol.md).
pub fn error_response(id: Option<&Value>, refusal: &Refusal) -> Value {
    let mut out = Map::new();
    out.insert("ok".into(), Value::Bool(false));
    if let Some(id) = id {
        out.insert("id".into(), id.clone());
    }
    out.insert(
        "error".into(),
        json!({"code": refusal.code.as_str(), "message": refusal.message}),
    );
    Value::Object(out)
}

#[derive(Serialize)]
struct SampleLine<'a> {
    sample: &'a Sample,
}

/// The `{"sample":{...}}` line for `s`, newline included: every field of the [`Sample`]
/// field table by name, `mode` as its name (docs/protocol.md). Serialized straight to text
/// so `f32`s print in their shortest form.
pub fn sample_line(s: &Sample) -> String {
    let mut text = serde_json::to_string(&SampleLine { sample: s }).expect("a sample serializes");
    text.push('\n');
    text
}

/// A `{"sample":{...}}` line whose sample does not read (a field missing, of the wrong
/// type, or unknown).
#[derive(Debug, thiserror::Error)]
#[error("malformed sample line: {0}")]
pub struct MalformedSample(#[from] serde_json::Error);

/// The sample in a `{"sample":{...}}` line, or `None` when the object is not one.
pub fn parse_sample(v: &Value) -> Option<Result<Sample, MalformedSample>> {
    let inner = v.as_object()?.get("sample")?;
    Some(Sample::deserialize(inner).map_err(MalformedSample))
}

/// What [`read_line_bounded`] found.
#[derive(Debug, PartialEq, Eq)]
pub enum Line {
    /// A complete line (without its newline) is in the buffer.
    Complete,
    /// The peer closed; a final unterminated line, if any, is in the buffer.
    Eof,
    /// More than `max` bytes without a newline; the rest of the line is unread.
    TooLong,
}

/// Read one `\n`-terminated line into `buf` (cleared first), never buffering more
/// than `max` bytes of it: the bound that keeps a client's memory finite.
pub async fn read_line_bounded<R: AsyncBufRead + Unpin>(
    reader: &mut R,
    buf: &mut Vec<u8>,
    max: usize,
) -> std::io::Result<Line> {
    buf.clear();
    loop {
        let chunk = reader.fill_buf().await?;
        if chunk.is_empty() {
            return Ok(Line::Eof);
        }
        match chunk.iter().position(|&b| b == b'\n') {
            Some(i) => {
                if buf.len() + i > max {
                    return Ok(Line::TooLong);
                }
                buf.extend_from_slice(&chunk[..i]);
                reader.consume(i + 1);
                if buf.last() == Some(&b'\r') {
                    buf.pop();
                }
                return Ok(Line::Complete);
            }
            None => {
                let n = chunk.len();
                if buf.len() + n > max {
                    return Ok(Line::TooLong);
                }
                buf.extend_from_slice(chunk);
                reader.consume(n);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_responses_echo_the_id() {
        for c in ErrorCode::ALL {
            assert_eq!(ErrorCode::parse(c.as_str()), Some(c));
        }
        let id = json!("abc");
        let r = error_response(Some(&id), &Refusal::new(ErrorCode::Busy, "full"));
        assert_eq!(
            r,
            json!({"ok":false,"id":"abc","error":{"code":"busy","message":"full"}})
        );
        let r = ok_response(None, Map::new());
        assert_eq!(r, json!({"ok":true}));
    }

    #[test]
    fn command_errors_map_onto_codes() {
        let r: Refusal = CommandError::OutOfRange("x".into()).into();
        assert_eq!(r.code, ErrorCode::OutOfRange);
        let r: Refusal = CommandError::NotAllowed("x".into()).into();
        assert_eq!(r.code, ErrorCode::NotAllowed);
        let r: Refusal = CommandError::Invalid("x".into()).into();
        assert_eq!(r.code, ErrorCode::InvalidArgument);
    }

    #[test]
    fn a_nan_field_travels_as_null_and_reads_back_as_nan() {
        // A real rig's sample has no true position.
        let s = Sample {
            seq: 3,
            position_true: f32::NAN,
            ..Sample::default()
        };
        let line = sample_line(&s);
        assert!(line.contains(r#""position_true":null"#), "{line}");
        let back = parse_sample(&serde_json::from_str(&line).unwrap())
            .unwrap()
            .unwrap();
        assert!(back.position_true.is_nan());
        assert_eq!(back.seq, 3);
        // An integer field has no null.
        let bad = line.replace(r#""seq":3"#, r#""seq":null"#);
        assert!(parse_sample(&serde_json::from_str(&bad).unwrap())
            .unwrap()
            .is_err());
    }

    #[test]
    fn sample_lines_round_trip_with_the_mode_by_name() {
        let s = Sample {
            seq: 42,
            t: 0.021,
            mode: crate::control::Mode::TwoDof,
            reference: 2e-4,
            position: 1.9e-4,
            position_filtered: 1.95e-4,
            error: 5e-6,
            u_ff: 2.5,
            u_pi: 0.1,
            current: 2.6,
            flags: 1,
            wake_latency_us: 12.5,
            cycle_time_us: 3.25,
            log_time_ns: 1_700_000_000_000_000_000,
            // Fields added later keep their defaults here.
            ..Sample::default()
        };
        let line = sample_line(&s);
        assert!(line.ends_with('\n'));
        let v: Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v["sample"]["mode"], "2dof");
        assert_eq!(
            v["sample"]["reference"].as_f64().unwrap().to_string(),
            "0.0002"
        );
        assert_eq!(parse_sample(&v).unwrap().unwrap(), s);
        assert!(parse_sample(&json!({"ok":true})).is_none());
    }

    #[test]
    fn requests_with_a_repeated_key_are_refused_naming_it() {
        let line = br#"{"cmd":"status","cmd":"stop"}"#;
        let r = parse_request(line).unwrap_err();
        assert_eq!(r.code, ErrorCode::ParseError);
        assert!(
            r.message
                .contains("duplicate key `cmd` at line 1 column 21"),
            "{}",
            r.message
        );
        // Nested objects too (an `id` is echoed whole).
        let r = parse_request(br#"{"cmd":"status","id":[{"a":1,"b":{"x":1,"x":2}}]}"#).unwrap_err();
        assert!(r.message.contains("duplicate key `x`"), "{}", r.message);
        // Escapes do not hide a repeat: "c\u006dd" is "cmd".
        let r = parse_request(br#"{"cmd":"status","c\u006dd":"stop"}"#).unwrap_err();
        assert!(r.message.contains("duplicate key `cmd`"), "{}", r.message);
        // Everything else parses as serde_json would.
        let ok = br#"{"cmd":"step","value":-2.5e-4,"id":{"n":[1,-2,null,true,"s"]},"x":{}}"#;
        assert_eq!(
            Value::Object(parse_request(ok).unwrap()),
            serde_json::from_slice::<Value>(ok).unwrap()
        );
        for (bad, what) in [
            (&b"[1]"[..], "one JSON object"),
            (b"{\"cmd\":", "not valid JSON"),
            (b"{\"v\":1e999}", "not valid JSON"),
            (b"{\"v\":NaN}", "not valid JSON"),
        ] {
            let r = parse_request(bad).unwrap_err();
            assert_eq!(r.code, ErrorCode::ParseError);
            assert!(r.message.contains(what), "{}", r.message);
        }
        let deep = format!("{}{}", "[".repeat(5000), "]".repeat(5000));
        let r = parse_request(deep.as_bytes()).unwrap_err();
        assert!(r.message.contains("recursion limit"), "{}", r.message);
    }

    #[tokio::test]
    async fn bounded_lines() {
        let data = b"abc\r\n{\"x\":1}\nxxxxxxxxxxx\nlast".to_vec();
        let mut r = tokio::io::BufReader::with_capacity(4, &data[..]);
        let mut buf = Vec::new();
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 10).await.unwrap(),
            Line::Complete
        );
        assert_eq!(buf, b"abc");
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 10).await.unwrap(),
            Line::Complete
        );
        assert_eq!(buf, b"{\"x\":1}");
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 10).await.unwrap(),
            Line::TooLong
        );
        let data = b"0123456789\n".to_vec();
        let mut r = tokio::io::BufReader::with_capacity(3, &data[..]);
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 10).await.unwrap(),
            Line::Complete
        );
        assert_eq!(buf.len(), 10);
        assert_eq!(
            read_line_bounded(&mut r, &mut buf, 10).await.unwrap(),
            Line::Eof
        );
    }
}
