//! The message formats of the MCAP log (docs/mcap.md): the `msmd/Sample` ros1msg schema and
//! its packed little-endian encoding, and the `foxglove.Log` JSON events on `/msm/event`.

use crate::control::Command;
use crate::sample::{LoopEvent, SafeReason, Sample};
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

/// The ros1msg definition of `msmd/Sample`, verbatim from docs/mcap.md.
pub const SAMPLE_SCHEMA: &str = "\
uint8 MODE_OFF=0
uint8 MODE_CURRENT=1
uint8 MODE_PI=2
uint8 MODE_FF=3
uint8 MODE_2DOF=4
uint64 seq                 # control cycle index since loop start, no gaps
float64 t                  # controller time, s = seq / rate_hz
uint8 mode
float32 reference          # m (A in current mode)
float32 position           # measured, m
float32 position_filtered  # m
float32 error              # m, the error the PI acts on
float32 u_ff               # A
float32 u_pi               # A
float32 current            # A commanded, after limits
uint8 flags                # bit0 saturated, bit1 overrun, bit2 daq_fault, bit3 safe_state
float32 wake_latency_us
float32 cycle_time_us
";

/// The JSON schema of `foxglove.Log`, with msmd's extra fields (`seq`, `event`, `command`)
/// at the end (docs/mcap.md).
pub const EVENT_SCHEMA: &str = r#"{"title":"foxglove.Log","description":"A log message","type":"object","properties":{"timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"description":"Timestamp of the log message"},"level":{"title":"foxglove.LogLevel","description":"Log level","oneOf":[{"title":"UNKNOWN","const":0},{"title":"DEBUG","const":1},{"title":"INFO","const":2},{"title":"WARNING","const":3},{"title":"ERROR","const":4},{"title":"FATAL","const":5}]},"message":{"type":"string","description":"Log message"},"name":{"type":"string","description":"Process or node name"},"file":{"type":"string","description":"Filename"},"line":{"type":"integer","minimum":0,"description":"Line number in the file"},"seq":{"type":"integer","minimum":0,"description":"msmd: control cycle of the event"},"event":{"type":"string","description":"msmd: event kind"},"command":{"type":"object","description":"msmd: the command, as its socket request"}}}"#;

/// Size of one encoded [`Sample`] payload, bytes.
pub const SAMPLE_LEN: usize = 8 + 8 + 1 + 7 * 4 + 1 + 2 * 4;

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

/// A payload that is not an `msmd/Sample`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("an msmd/Sample payload is {SAMPLE_LEN} bytes, this one is {0}")]
pub struct DecodeError(pub usize);

/// Append `s` to `out` in the field order of docs/mcap.md, packed little-endian
/// (`log_time_ns` is the message's log time, not part of the payload).
#[inline]
pub fn encode(s: &Sample, out: &mut Vec<u8>) {
    out.extend_from_slice(&s.seq.to_le_bytes());
    out.extend_from_slice(&s.t.to_le_bytes());
    out.push(s.mode);
    for v in [
        s.reference,
        s.position,
        s.position_filtered,
        s.error,
        s.u_ff,
        s.u_pi,
        s.current,
    ] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.push(s.flags);
    out.extend_from_slice(&s.wake_latency_us.to_le_bytes());
    out.extend_from_slice(&s.cycle_time_us.to_le_bytes());
}

/// The inverse of [`encode`]; `log_time_ns` is left 0 (the caller has the message's log time).
pub fn decode(b: &[u8]) -> Result<Sample, DecodeError> {
    if b.len() != SAMPLE_LEN {
        return Err(DecodeError(b.len()));
    }
    let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().expect("8 bytes"));
    let f32_at = |i: usize| f32::from_le_bytes(b[i..i + 4].try_into().expect("4 bytes"));
    Ok(Sample {
        seq: u64_at(0),
        t: f64::from_bits(u64_at(8)),
        mode: b[16],
        reference: f32_at(17),
        position: f32_at(21),
        position_filtered: f32_at(25),
        error: f32_at(29),
        u_ff: f32_at(33),
        u_pi: f32_at(37),
        current: f32_at(41),
        flags: b[45],
        wake_latency_us: f32_at(46),
        cycle_time_us: f32_at(50),
        log_time_ns: 0,
    })
}

/// Whether `text` is the `msmd/Sample` definition of this version: the same fields and
/// constants in the same order (comments and spacing do not count).
pub fn is_sample_schema(text: &str) -> bool {
    fn fields(t: &str) -> Vec<String> {
        t.lines()
            .map(|l| l.split('#').next().unwrap_or(""))
            .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
            .filter(|l| !l.is_empty())
            .collect()
    }
    fields(text) == fields(SAMPLE_SCHEMA)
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
            mode: (i % 5) as u8,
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
            mode: 4,
            flags: 9,
            current: 1.0,
            ..Default::default()
        };
        encode(&s, &mut buf);
        assert_eq!(&buf[..8], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(buf[16], 4);
        assert_eq!(&buf[41..45], &1.0f32.to_le_bytes());
        assert_eq!(buf[45], 9);
    }

    #[test]
    fn wrong_lengths_are_refused() {
        assert_eq!(decode(&[0; 53]), Err(DecodeError(53)));
        assert_eq!(decode(&[0; 55]), Err(DecodeError(55)));
        assert!(decode(&[]).is_err());
    }

    #[test]
    fn schema_check_ignores_comments_but_not_fields() {
        assert!(is_sample_schema(SAMPLE_SCHEMA));
        let no_comments: String = SAMPLE_SCHEMA
            .lines()
            .map(|l| format!("{}\n", l.split('#').next().unwrap().trim_end()))
            .collect();
        assert!(is_sample_schema(&no_comments));
        assert!(!is_sample_schema(
            &SAMPLE_SCHEMA.replace("float32 u_pi", "float64 u_pi")
        ));
        assert!(!is_sample_schema("string data\n"));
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
