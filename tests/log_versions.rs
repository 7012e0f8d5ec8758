//! Logs of other versions (docs/mcap.md, "Old and new logs"): a reader decodes each file
//! by the `msmd/Sample` schema it carries, matching fields by name. The files are written
//! with the mcap crate directly, as an older or a newer msmd would have written them.

mod common;

use common::log::{assert_same, meta, realistic_samples};
use msmd::log::info::LogInfo;
use msmd::log::schema::{self, SAMPLE_SCHEMA};
use msmd::log::{recover, LogError, LogReader};
use msmd::sample::Sample;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

/// Write `samples` to `path` under the sample schema `schema_text`, each payload made by
/// `payload` from this version's encoding; 500 messages a chunk.
fn write_log(
    path: &Path,
    schema_text: &str,
    samples: &[Sample],
    payload: impl Fn(&[u8]) -> Vec<u8>,
) {
    let file = std::fs::File::create(path).unwrap();
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(500 * 60))
        .create(BufWriter::new(file))
        .unwrap();
    let m = meta();
    w.write_metadata(&mcap::records::Metadata {
        name: schema::METADATA_NAME.into(),
        metadata: BTreeMap::from([
            ("config".to_string(), m.config_toml.clone()),
            ("version".to_string(), "0.0.1".to_string()),
            ("backend".to_string(), m.backend.clone()),
            ("rate_hz".to_string(), format!("{}", m.rate_hz)),
        ]),
    })
    .unwrap();
    let sid = w
        .add_schema(
            schema::SAMPLE_SCHEMA_NAME,
            schema::SAMPLE_SCHEMA_ENCODING,
            schema_text.as_bytes(),
        )
        .unwrap();
    let ch = w
        .add_channel(
            sid,
            schema::SAMPLE_TOPIC,
            schema::SAMPLE_MESSAGE_ENCODING,
            &BTreeMap::new(),
        )
        .unwrap();
    let mut buf = Vec::new();
    for s in samples {
        buf.clear();
        schema::encode(s, &mut buf);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: s.seq as u32,
                log_time: s.log_time_ns,
                publish_time: s.log_time_ns,
            },
            &payload(&buf),
        )
        .unwrap();
    }
    w.finish().unwrap();
}

fn read_all(path: &Path) -> Vec<Sample> {
    LogReader::open(path)
        .unwrap()
        .with_workers(2)
        .samples()
        .collect::<Result<_, _>>()
        .unwrap()
}

/// `SAMPLE_SCHEMA` without the line of field `name`.
fn schema_without(name: &str) -> String {
    SAMPLE_SCHEMA
        .lines()
        .filter(|l| l.split_whitespace().nth(1) != Some(name))
        .map(|l| format!("{l}\n"))
        .collect()
}

#[test]
fn a_log_from_before_the_last_field_reads_it_as_nan() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.mcap");
    let samples = realistic_samples(3000, 11);
    // The last wire field, as the field table orders them.
    let last = Sample::FIELDS.iter().rfind(|f| f.wire).unwrap();
    let size = last.ty.size();
    write_log(&path, &schema_without(last.name), &samples, |full| {
        full[..full.len() - size].to_vec()
    });
    let i = Sample::index_of(last.name).unwrap();
    let back = read_all(&path);
    assert_eq!(back.len(), samples.len());
    for (b, s) in back.iter().zip(&samples) {
        assert!(b.get_f64(i).is_nan(), "{} of an old log", last.name);
        let mut b = *b;
        b.set_f64(i, s.get_f64(i)).unwrap();
        assert_same(&b, s);
    }
    // `log info` and `log recover` read it through the same decoder.
    let info = LogInfo::read(&path).unwrap();
    assert_eq!(info.samples, 3000);
    assert_eq!((info.first_seq, info.last_seq), (Some(0), Some(2999)));
    assert_eq!(info.seq_gaps, 0);
    let want_saturated = samples
        .iter()
        .filter(|s| s.flags & msmd::control::flags::SATURATED != 0)
        .count() as u64;
    assert_eq!(info.saturated, want_saturated);
    let out = dir.path().join("old.recovered.mcap");
    let rep = recover(&path, &out).unwrap();
    assert_eq!(rep.samples, 3000);
    assert_eq!((rep.first_seq, rep.last_seq), (Some(0), Some(2999)));
    let again = LogInfo::read(&out).unwrap();
    assert_eq!(again.samples, 3000);
    assert_eq!(again.saturated, want_saturated);
    assert_eq!(read_all(&out).len(), 3000);
}

#[test]
fn a_log_with_a_field_this_version_does_not_know_skips_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("new.mcap");
    let samples = realistic_samples(2000, 12);
    let text = format!("{SAMPLE_SCHEMA}float32 learned_correction  # A, a later version's\n");
    write_log(&path, &text, &samples, |full| {
        let mut p = full.to_vec();
        p.extend_from_slice(&0.125f32.to_le_bytes());
        p
    });
    let back = read_all(&path);
    assert_eq!(back.len(), samples.len());
    for (b, s) in back.iter().zip(&samples) {
        assert_same(b, s);
    }
    let out = dir.path().join("new.recovered.mcap");
    assert_eq!(recover(&path, &out).unwrap().samples, 2000);
}

#[test]
fn a_schema_that_cannot_be_read_is_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let samples = realistic_samples(10, 13);
    let cases = [
        (schema_without("seq"), "lacks field `seq`"),
        (schema_without("t"), "lacks field `t`"),
        (
            SAMPLE_SCHEMA.replace("float32 current", "float64 current"),
            "field `current` is float64",
        ),
        (
            format!("{SAMPLE_SCHEMA}string note\n"),
            "field `note` has type `string`",
        ),
    ];
    for (k, (text, what)) in cases.iter().enumerate() {
        let path = dir.path().join(format!("bad{k}.mcap"));
        write_log(&path, text, &samples, |full| full.to_vec());
        let e = LogReader::open(&path).unwrap_err();
        assert!(matches!(e, LogError::NotMsmd { .. }), "{e}");
        let msg = e.to_string();
        assert!(msg.contains(what), "{what}: {msg}");
    }
}

#[test]
fn a_payload_of_the_wrong_length_for_its_schema_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("short.mcap");
    let samples = realistic_samples(10, 14);
    // The schema is this version's, the payloads a byte short.
    write_log(&path, SAMPLE_SCHEMA, &samples, |full| {
        full[..full.len() - 1].to_vec()
    });
    let first = LogReader::open(&path).unwrap().samples().next().unwrap();
    let msg = first.unwrap_err().to_string();
    assert!(
        msg.contains(&format!(
            "payload of this schema is {} bytes, this one is {}",
            schema::SAMPLE_LEN,
            schema::SAMPLE_LEN - 1
        )),
        "{msg}"
    );
}
