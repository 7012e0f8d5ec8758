//! What the control thread hands to the recorder every cycle (docs/mcap.md), and the
//! events it reports. Plain `Copy` data: pushing one never allocates.
//!
//! [`Sample`]'s fields are listed once, in the `sample_fields!` table below; the log schema
//! and payload, the `subscribe` JSON, the seqlock words, the CSV and Parquet columns all
//! come from it, so a new field is one entry there (plus its docs/mcap.md row).

use crate::control::{Command, Mode, Output};

/// The wire type of a [`Sample`] field: a ros1msg primitive (docs/mcap.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    U8,
    U64,
    F32,
    F64,
}

impl FieldType {
    /// The ros1msg type name.
    pub const fn ros1(self) -> &'static str {
        match self {
            FieldType::U8 => "uint8",
            FieldType::U64 => "uint64",
            FieldType::F32 => "float32",
            FieldType::F64 => "float64",
        }
    }

    /// Bytes in a ros1 payload.
    pub const fn size(self) -> usize {
        match self {
            FieldType::U8 => 1,
            FieldType::U64 | FieldType::F64 => 8,
            FieldType::F32 => 4,
        }
    }

    pub const fn is_float(self) -> bool {
        matches!(self, FieldType::F32 | FieldType::F64)
    }

    /// The value of a field read from a log whose schema lacks it: NaN for floats, 0 for
    /// integers (docs/mcap.md, "Old and new logs"), as a word ([`Sample::word`]).
    pub const fn missing_word(self) -> u64 {
        match self {
            FieldType::U8 | FieldType::U64 => 0,
            FieldType::F32 => f32::NAN.to_bits() as u64,
            FieldType::F64 => f64::NAN.to_bits(),
        }
    }

    /// A word of this type as a number (u64 above 2⁵³ rounds).
    #[inline]
    pub fn word_to_f64(self, w: u64) -> f64 {
        match self {
            FieldType::U8 | FieldType::U64 => w as f64,
            FieldType::F32 => f32::from_bits(w as u32) as f64,
            FieldType::F64 => f64::from_bits(w),
        }
    }

    /// A number as a word of this type (integers saturate, NaN gives 0).
    #[inline]
    pub fn f64_to_word(self, v: f64) -> u64 {
        match self {
            FieldType::U8 => v as u8 as u64,
            FieldType::U64 => v as u64,
            FieldType::F32 => (v as f32).to_bits() as u64,
            FieldType::F64 => v.to_bits(),
        }
    }
}

/// What the field table says about one [`Sample`] field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldInfo {
    /// The name everywhere: Rust field, ros1msg schema, JSON key, CSV and Parquet column.
    pub name: &'static str,
    pub ty: FieldType,
    /// SI unit ("" for counts, enums and bit sets).
    pub unit: &'static str,
    /// Its meaning, the field's doc comment.
    pub doc: &'static str,
    /// Part of the ros1 payload; `false` for `log_time_ns`, which is the MCAP message's
    /// log time (docs/mcap.md).
    pub wire: bool,
    /// The comment after the field in the ros1msg schema text ("" for none).
    pub schema_comment: &'static str,
}

impl FieldInfo {
    /// The meaning without the doc comment's leading space.
    pub fn meaning(&self) -> &'static str {
        self.doc.trim()
    }
}

/// A type a [`Sample`] field can have: how it maps to its wire type and to a word (the
/// little-endian bits, zero-extended to 64; the unit of the seqlock of
/// [`crate::rt::shared::SampleCell`] and of decoding by name).
pub trait FieldValue: Copy {
    const TYPE: FieldType;
    /// [`Default`] of the field.
    const ZERO: Self;
    fn to_word(self) -> u64;
    /// `None` when `w` is not a value of the type (a mode byte outside 0–4).
    fn from_word(w: u64) -> Option<Self>;
    /// Append the ros1 (packed little-endian) form.
    fn put(self, out: &mut Vec<u8>);
    /// Read the ros1 form from the first [`FieldType::size`] bytes of `b`.
    fn get(b: &[u8]) -> Option<Self>;
    /// The value a JSON `null` stands for: NaN for a float (JSON has no NaN, and
    /// serde_json writes a non-finite float as `null`), none for the others.
    fn from_null() -> Option<Self> {
        None
    }
}

/// serde's `deserialize_with` of every field: a value, or `null` where the type has a
/// value for it ([`FieldValue::from_null`]) — `position_true` of a real rig is NaN, and a
/// `subscribe` line carries it as `null` (docs/protocol.md).
pub fn json_field<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: FieldValue + serde::Deserialize<'de>,
{
    use serde::{de::Error, Deserialize};
    match Option::<T>::deserialize(d)? {
        Some(v) => Ok(v),
        None => T::from_null().ok_or_else(|| D::Error::custom("null is not a value of this field")),
    }
}

macro_rules! field_value {
    ($t:ty, $ft:ident, $n:literal, |$w:ident| $from:expr, |$v:ident| $to:expr, null $null:expr) => {
        impl FieldValue for $t {
            const TYPE: FieldType = FieldType::$ft;
            const ZERO: Self = 0 as $t;
            #[inline]
            fn to_word(self) -> u64 {
                let $v = self;
                $to
            }
            #[inline]
            fn from_word($w: u64) -> Option<Self> {
                Some($from)
            }
            #[inline]
            fn put(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            #[inline]
            fn get(b: &[u8]) -> Option<Self> {
                Some(<$t>::from_le_bytes(b.get(..$n)?.try_into().ok()?))
            }
            #[inline]
            fn from_null() -> Option<Self> {
                $null
            }
        }
    };
}

field_value!(u8, U8, 1, |w| w as u8, |v| v as u64, null None);
field_value!(u64, U64, 8, |w| w, |v| v, null None);
field_value!(f32, F32, 4, |w| f32::from_bits(w as u32), |v| v.to_bits() as u64, null Some(f32::NAN));
field_value!(f64, F64, 8, |w| f64::from_bits(w), |v| v.to_bits(), null Some(f64::NAN));

impl FieldValue for Mode {
    const TYPE: FieldType = FieldType::U8;
    const ZERO: Self = Mode::Off;
    #[inline]
    fn to_word(self) -> u64 {
        self as u64
    }
    #[inline]
    fn from_word(w: u64) -> Option<Self> {
        u8::try_from(w).ok().and_then(Mode::from_u8)
    }
    #[inline]
    fn put(self, out: &mut Vec<u8>) {
        out.push(self as u8);
    }
    #[inline]
    fn get(b: &[u8]) -> Option<Self> {
        Mode::from_u8(*b.first()?)
    }
}

/// A word that is not a value of the field's type (a mode byte outside 0–4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("field `{field}` = {value} is not a valid {kind}", kind = .ty.ros1())]
pub struct InvalidValue {
    pub field: &'static str,
    pub ty: FieldType,
    pub value: u64,
}

/// Defines [`Sample`] and everything derived from its field list: the [`FieldInfo`] table
/// (`Sample::FIELDS`), the words of the seqlock, get/set by index, the packed ros1
/// encoding and decoding, and serde (the `subscribe` JSON of docs/protocol.md).
///
/// One entry per field, in wire order:
/// `/// meaning` `name: Type, "unit", wire "schema comment";` — or `log_time` instead of
/// `wire` for a field that is not in the payload (`log_time_ns`). A new field is one
/// entry appended at the end; its schema line then comes last, so payloads of older logs
/// are a prefix of the new ones (docs/mcap.md, "Old and new logs").
macro_rules! sample_fields {
    (
        $(#[$smeta:meta])*
        pub struct $S:ident {
            $(
                $(#[doc = $doc:literal])+
                $name:ident : $ty:ty, $unit:literal, $place:ident $($comment:literal)?;
            )+
        }
    ) => {
        $(#[$smeta])*
        #[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
        pub struct $S {
            $(
                $(#[doc = $doc])+
                #[serde(deserialize_with = "crate::sample::json_field")]
                pub $name: $ty,
            )+
        }

        impl Default for $S {
            fn default() -> Self {
                Self { $( $name: <$ty as $crate::sample::FieldValue>::ZERO, )+ }
            }
        }

        const _: () = {
            #[allow(non_camel_case_types, dead_code)]
            enum Index { $($name,)+ }

            impl $S {
                /// The field table: every field in order, with its wire type, unit and meaning.
                pub const FIELDS: &'static [$crate::sample::FieldInfo] = &[$(
                    $crate::sample::FieldInfo {
                        name: stringify!($name),
                        ty: <$ty as $crate::sample::FieldValue>::TYPE,
                        unit: $unit,
                        doc: concat!($($doc),+),
                        wire: $crate::sample::sample_fields!(@wire $place),
                        schema_comment: concat!("" $(, $comment)?),
                    },
                )+];

                /// Number of fields (the words of the seqlock).
                pub const COUNT: usize = $S::FIELDS.len();

                /// Bytes of one ros1 payload.
                pub const WIRE_LEN: usize = $crate::sample::wire_len($S::FIELDS);

                /// Every field as a word (`FieldValue::to_word`), in order.
                #[inline]
                pub fn to_words(self) -> [u64; $S::COUNT] {
                    [$( $crate::sample::FieldValue::to_word(self.$name), )+]
                }

                /// The inverse of [`Self::to_words`]; a word that is no value of its field
                /// (only possible for words not made by `to_words`) reads as the field's zero.
                #[inline]
                pub fn from_words(w: &[u64; $S::COUNT]) -> Self {
                    Self { $(
                        $name: $crate::sample::FieldValue::from_word(w[Index::$name as usize])
                            .unwrap_or(<$ty as $crate::sample::FieldValue>::ZERO),
                    )+ }
                }

                /// Field `i` of [`Self::FIELDS`] as a word (0 past the end).
                #[inline]
                pub fn word(&self, i: usize) -> u64 {
                    $( if i == Index::$name as usize {
                        return $crate::sample::FieldValue::to_word(self.$name);
                    } )+
                    0
                }

                /// Set field `i` of [`Self::FIELDS`] from a word (nothing past the end).
                #[inline]
                pub fn set_word(&mut self, i: usize, w: u64) -> Result<(), $crate::sample::InvalidValue> {
                    $( if i == Index::$name as usize {
                        self.$name = $crate::sample::FieldValue::from_word(w).ok_or(
                            $crate::sample::InvalidValue {
                                field: stringify!($name),
                                ty: <$ty as $crate::sample::FieldValue>::TYPE,
                                value: w,
                            },
                        )?;
                        return Ok(());
                    } )+
                    Ok(())
                }

                /// Append the ros1 payload: the wire fields in order, packed little-endian
                /// (docs/mcap.md).
                #[inline]
                pub fn encode(&self, out: &mut Vec<u8>) {
                    $( $crate::sample::sample_fields!(@put $place, self.$name, out); )+
                }

                /// The inverse of [`Self::encode`] for a payload of exactly this field list;
                /// the fields not on the wire are left at their zero. `Err` names the first
                /// field that is not a valid value; `None` if `b` is not [`Self::WIRE_LEN`] long.
                #[inline]
                pub fn decode_exact(b: &[u8]) -> Option<Result<Self, $crate::sample::InvalidValue>> {
                    if b.len() != Self::WIRE_LEN {
                        return None;
                    }
                    let mut s = Self::default();
                    let mut at = 0usize;
                    $( $crate::sample::sample_fields!(@get $place, s, $name, $ty, b, at); )+
                    let _ = at;
                    Some(Ok(s))
                }
            }
        };
    };
    (@wire wire) => { true };
    (@wire log_time) => { false };
    (@put wire, $v:expr, $out:ident) => { $crate::sample::FieldValue::put($v, $out) };
    (@put log_time, $v:expr, $out:ident) => {};
    (@get wire, $s:ident, $name:ident, $ty:ty, $b:ident, $at:ident) => {
        match <$ty as $crate::sample::FieldValue>::get(&$b[$at..]) {
            Some(v) => $s.$name = v,
            None => {
                return Some(Err($crate::sample::InvalidValue {
                    field: stringify!($name),
                    ty: <$ty as $crate::sample::FieldValue>::TYPE,
                    value: u64::from($b[$at]),
                }))
            }
        }
        $at += <$ty as $crate::sample::FieldValue>::TYPE.size();
    };
    (@get log_time, $s:ident, $name:ident, $ty:ty, $b:ident, $at:ident) => {};
}
pub(crate) use sample_fields;

/// Bytes of a ros1 payload of `fields` (the wire ones).
pub const fn wire_len(fields: &[FieldInfo]) -> usize {
    let mut n = 0;
    let mut i = 0;
    while i < fields.len() {
        if fields[i].wire {
            n += fields[i].ty.size();
        }
        i += 1;
    }
    n
}

/// Column at which the schema text's comments start (the layout of docs/mcap.md).
const COMMENT_COLUMN: usize = 27;

/// Visit the bytes of the ros1msg schema text of `fields` after `prefix` (the constants):
/// `type name`, padded to [`COMMENT_COLUMN`] and `# comment` where there is one, one line
/// each. `out = None` only counts.
const fn schema_text(prefix: &str, fields: &[FieldInfo], mut out: Option<&mut [u8]>) -> usize {
    const fn put(out: &mut Option<&mut [u8]>, at: usize, s: &[u8]) -> usize {
        if let Some(o) = out {
            let mut i = 0;
            while i < s.len() {
                o[at + i] = s[i];
                i += 1;
            }
        }
        at + s.len()
    }
    let mut at = put(&mut out, 0, prefix.as_bytes());
    let mut i = 0;
    while i < fields.len() {
        let f = &fields[i];
        i += 1;
        if !f.wire {
            continue;
        }
        let line = at;
        at = put(&mut out, at, f.ty.ros1().as_bytes());
        at = put(&mut out, at, b" ");
        at = put(&mut out, at, f.name.as_bytes());
        if !f.schema_comment.is_empty() {
            at = put(&mut out, at, b" ");
            while at - line < COMMENT_COLUMN {
                at = put(&mut out, at, b" ");
            }
            at = put(&mut out, at, b"# ");
            at = put(&mut out, at, f.schema_comment.as_bytes());
        }
        at = put(&mut out, at, b"\n");
    }
    at
}

/// Length of [`schema_bytes`] for `prefix` and `fields`.
pub const fn schema_len(prefix: &str, fields: &[FieldInfo]) -> usize {
    schema_text(prefix, fields, None)
}

/// The ros1msg schema text of `fields` after `prefix`, built at compile time
/// (`N` = [`schema_len`]).
pub const fn schema_bytes<const N: usize>(prefix: &str, fields: &[FieldInfo]) -> [u8; N] {
    let mut out = [0u8; N];
    let n = schema_text(prefix, fields, Some(&mut out));
    assert!(n == N, "schema_bytes: N is not schema_len");
    out
}

/// The one list of the sample's fields, in wire order (docs/mcap.md). A new field is
/// one entry appended here — `/// meaning` and `name: Type, "unit", wire "schema comment";`
/// — and a row of docs/mcap.md's table; everything else is derived by [`sample_fields!`].
/// Invoked with a struct name and, for tests, extra entries to append.
macro_rules! with_sample_fields {
    ($(#[$smeta:meta])* pub struct $S:ident { $($extra:tt)* }) => {
        $crate::sample::sample_fields! {
            $(#[$smeta])*
            pub struct $S {
                /// Control cycle index since the loop started, 0, 1, 2, … without gaps.
                seq: u64, "", wire "control cycle index since loop start, no gaps";
                /// Controller time seq / rate_hz.
                t: f64, "s", wire "controller time, s = seq / rate_hz";
                /// The controller's mode; on the wire its `MODE_*` constant (0 off, 1 current, 2 pi,
                /// 3 ff, 4 2dof).
                mode: Mode, "", wire;
                /// The reference of this cycle: m, or A in mode `current`.
                reference: f32, "m", wire "m (A in current mode)";
                /// Measured position (on a failed reading: the last good one, which the
                /// controller used).
                position: f32, "m", wire "measured, m";
                /// The filtered position F·x (docs/control.md §4).
                position_filtered: f32, "m", wire "m";
                /// The error the PI acts on (docs/control.md §4).
                error: f32, "m", wire "m, the error the PI acts on";
                /// Feedforward command (docs/control.md §3).
                u_ff: f32, "A", wire "A";
                /// PI command (in mode `ff`, the fading difference of a bumpless transfer).
                u_pi: f32, "A", wire "A";
                /// Current commanded to the DAQ, after the limits.
                current: f32, "A", wire "A commanded, after limits";
                /// [`crate::control::flags`]: bit 0 saturated, bit 1 overrun, bit 2 daq_fault,
                /// bit 3 safe_state.
                flags: u8, "", wire "bit0 saturated, bit1 overrun, bit2 daq_fault, bit3 safe_state";
                /// How late the control thread woke after its deadline (0 when device-clocked).
                wake_latency_us: f32, "µs", wire;
                /// Time from the wake-up to the end of the cycle's work.
                cycle_time_us: f32, "µs", wire;
                /// The mock rig's true position at this cycle's reading (the reading is this
                /// plus the sensor noise); NaN on a backend that cannot know it (a real rig).
                position_true: f32, "m", wire "m, mock rig only (NaN elsewhere)";
                /// The learned correction of this cycle (docs/control.md §8): m added to the
                /// feedforward's target with `learn.acts_on = "target"`, A added to the command
                /// with `"current"`; 0 while learning is off.
                u_learn: f32, "m", wire "m on the target, A on the current (learn.acts_on)";
                /// Wall clock when the sample was taken, ns since the Unix epoch: the MCAP
                /// message's log time, not part of the payload.
                log_time_ns: u64, "ns", log_time;
                $($extra)*
            }
        }
    };
}
// Tests build a longer sample from the same list (log::schema's `later`).
#[cfg(test)]
pub(crate) use with_sample_fields;

with_sample_fields! {
    /// One control cycle, the payload of `/msm/sample` and a line of `subscribe`: the one
    /// list of its fields, from which the log schema and encoding, the JSON, the seqlock,
    /// the CSV and Parquet columns are derived (docs/mcap.md).
    pub struct Sample {}
}

impl Sample {
    /// The controller's part of cycle `seq`'s sample: what [`crate::control::Controller::step`]
    /// returned, in the log's float32, at controller time seq / rate_hz. The loop adds
    /// the rest (flags, timings, the truth, the wall clock); the fields it does not set
    /// keep their defaults.
    pub fn of_output(seq: u64, rate_hz: f64, mode: Mode, out: &Output) -> Sample {
        Sample {
            seq,
            t: seq as f64 / rate_hz,
            mode,
            reference: out.reference as f32,
            position: out.position as f32,
            position_filtered: out.position_filtered as f32,
            error: out.error as f32,
            u_ff: out.u_ff as f32,
            u_pi: out.u_pi as f32,
            current: out.current as f32,
            u_learn: out.u_learn as f32,
            ..Sample::default()
        }
    }

    /// A sample whose every field reads as missing: NaN floats, zero integers and mode off
    /// (what a log without the field gives, docs/mcap.md).
    pub fn missing() -> Sample {
        let mut s = Sample::default();
        for (i, f) in Sample::FIELDS.iter().enumerate() {
            // A missing word is 0 or NaN, valid for every type.
            let _ = s.set_word(i, f.ty.missing_word());
        }
        s
    }

    /// Index in [`Sample::FIELDS`] of the field called `name`.
    pub fn index_of(name: &str) -> Option<usize> {
        Sample::FIELDS.iter().position(|f| f.name == name)
    }

    /// Field `i` as a number (integers exact up to 2⁵³, mode as its constant).
    #[inline]
    pub fn get_f64(&self, i: usize) -> f64 {
        Sample::FIELDS
            .get(i)
            .map_or(f64::NAN, |f| f.ty.word_to_f64(self.word(i)))
    }

    /// Set field `i` from a number (integers saturate; a mode must be one of 0–4).
    pub fn set_f64(&mut self, i: usize, v: f64) -> Result<(), InvalidValue> {
        match Sample::FIELDS.get(i) {
            Some(f) => self.set_word(i, f.ty.f64_to_word(v)),
            None => Ok(()),
        }
    }
}

/// Why the loop went to its safe state (mode off, 0 A).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeReason {
    /// The operator's `stop`.
    Stop,
    /// The DAQ failed this many cycles in a row.
    DaqFaults(u32),
    /// The DAQ link lost too many of its recent frames ([`crate::daq::DaqFault::FrameLoss`]).
    FrameLoss,
    /// Shutdown (SIGTERM/SIGINT).
    Shutdown,
}

/// Something the control thread reports besides samples, stamped with the cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopEvent {
    /// The loop started (first cycle).
    Started {
        seq: u64,
    },
    /// A command took effect at the start of cycle `seq`.
    Applied {
        seq: u64,
        command: Command,
    },
    /// A validated command no longer fitted the mode when it arrived and was dropped.
    Dropped {
        seq: u64,
        command: Command,
    },
    /// The DAQ failed at cycle `seq` (ridden through with the last reading).
    DaqFault {
        seq: u64,
        consecutive: u32,
    },
    /// The DAQ delivers again after `faults` failed cycles.
    DaqRecovered {
        seq: u64,
        faults: u32,
    },
    SafeState {
        seq: u64,
        reason: SafeReason,
    },
    /// Overruns since the last report (rate-limited to one event per second).
    Overruns {
        seq: u64,
        overruns: u64,
        missed_periods: u64,
    },
    /// The sample queue was full: samples lost (the recorder fell behind).
    SamplesLost {
        seq: u64,
        samples: u64,
    },
    /// The divergence monitor switched learning off at the end of the period ending at
    /// cycle `seq` (docs/control.md §8.4): the period RMS of the filtered error grew from
    /// `from` to `to`, m, over `periods` periods; the correction fades out.
    LearningOff {
        seq: u64,
        from: f64,
        to: f64,
        periods: u32,
    },
    /// The loop stopped after cycle `seq`.
    Stopped {
        seq: u64,
    },
    /// A new hysteresis model runs from cycle `seq` on: swap number `change`, from
    /// `source`, of `operators` KP operators (docs/mcap.md `/msm/model` has the model).
    Model {
        seq: u64,
        change: u64,
        source: crate::model::ModelSource,
        operators: u32,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Sample {
        Sample {
            seq: u64::MAX - 3,
            t: 12.5,
            mode: Mode::TwoDof,
            reference: 2e-4,
            position: -0.0,
            position_filtered: f32::NAN,
            error: f32::MIN_POSITIVE,
            u_ff: 4.75,
            u_pi: -0.25,
            current: 4.5,
            flags: 0b1001,
            wake_latency_us: f32::INFINITY,
            cycle_time_us: 3.0,
            log_time_ns: 1_765_600_000_123_456_789,
            // Fields added later keep their defaults here.
            ..Sample::default()
        }
    }

    #[test]
    fn the_table_lists_every_field_once_in_struct_order() {
        let names: Vec<&str> = Sample::FIELDS.iter().map(|f| f.name).collect();
        let json = serde_json::to_value(sample()).unwrap();
        let keys: Vec<&str> = json
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        let mut sorted = names.clone();
        sorted.sort_unstable();
        assert_eq!(keys, sorted, "serde_json sorts its keys");
        sorted.dedup();
        assert_eq!(sorted.len(), Sample::COUNT);
        let sizes: usize = Sample::FIELDS
            .iter()
            .filter(|f| f.wire)
            .map(|f| f.ty.size())
            .sum();
        assert_eq!(Sample::WIRE_LEN, sizes);
        assert_eq!(
            Sample::FIELDS
                .iter()
                .filter(|f| !f.wire)
                .map(|f| f.name)
                .collect::<Vec<_>>(),
            ["log_time_ns"]
        );
        for f in Sample::FIELDS {
            assert!(!f.meaning().is_empty(), "{} has no meaning", f.name);
        }
        assert_eq!(json["mode"], "2dof");
    }

    #[test]
    fn words_get_and_set_round_trip_bit_for_bit() {
        let s = sample();
        let w = s.to_words();
        let back = Sample::from_words(&w);
        assert_eq!(back.to_words(), w);
        let mut rebuilt = Sample::default();
        for (i, &wi) in w.iter().enumerate() {
            assert_eq!(s.word(i), wi);
            rebuilt.set_word(i, wi).unwrap();
        }
        assert_eq!(rebuilt.to_words(), w);
        let i = Sample::index_of("current").unwrap();
        assert_eq!(s.get_f64(i), 4.5);
        let mut t = s;
        t.set_f64(i, 1.25).unwrap();
        assert_eq!(t.current, 1.25);
        let m = Sample::index_of("mode").unwrap();
        assert_eq!(s.get_f64(m), 4.0);
        let e = t.set_f64(m, 7.0).unwrap_err();
        assert_eq!(e.to_string(), "field `mode` = 7 is not a valid uint8");
        assert_eq!(t.mode, Mode::TwoDof, "a refused value leaves the field");
        assert!(Sample::index_of("positon").is_none());
    }

    #[test]
    fn missing_fields_are_nan_or_zero() {
        let m = Sample::missing();
        assert_eq!(
            (m.seq, m.flags, m.log_time_ns, m.mode),
            (0, 0, 0, Mode::Off)
        );
        assert!(m.t.is_nan() && m.position.is_nan() && m.cycle_time_us.is_nan());
    }

    #[test]
    fn subscribe_json_round_trips() {
        let mut s = sample();
        s.position_filtered = 1e-5;
        s.wake_latency_us = 12.0;
        let text = serde_json::to_string(&s).unwrap();
        let back: Sample = serde_json::from_str(&text).unwrap();
        assert_eq!(back.to_words(), s.to_words());
    }
}
