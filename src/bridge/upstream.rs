//! The bridge's two connections to the daemon's socket, as a client like `msmctl`: one
//! `subscribe` stream of samples, one for requests (`status`, forwarded commands).

use crate::ipc::protocol::{parse_sample, read_line_bounded, Line, MAX_LINE};
use crate::sample::Sample;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::io::{AsyncWriteExt, BufReader};
use tokio::net::unix::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::UnixStream;
use tokio::sync::mpsc;

/// How long one request may wait for its response (a motion command is answered once the
/// control thread applied it, within the daemon's own apply timeout).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);

struct Conn {
    reader: BufReader<OwnedReadHalf>,
    writer: OwnedWriteHalf,
    next_id: u64,
    buf: Vec<u8>,
}

impl Conn {
    async fn connect(path: &Path) -> Result<Conn, String> {
        let s = UnixStream::connect(path)
            .await
            .map_err(|e| format!("cannot connect to msmd at {}: {e}", path.display()))?;
        let (r, w) = s.into_split();
        Ok(Conn {
            reader: BufReader::new(r),
            writer: w,
            next_id: 1,
            buf: Vec::new(),
        })
    }

    async fn read_line(&mut self) -> Result<(), String> {
        match read_line_bounded(&mut self.reader, &mut self.buf, MAX_LINE)
            .await
            .map_err(|e| format!("reading from msmd: {e}"))?
        {
            Line::Complete => Ok(()),
            Line::Eof => Err("msmd closed the connection".into()),
            Line::TooLong => Err(format!("a line from msmd is longer than {MAX_LINE} bytes")),
        }
    }

    fn line_value(&self) -> Result<Value, String> {
        serde_json::from_slice(&self.buf).map_err(|e| format!("bad line from msmd: {e}"))
    }

    async fn read_value(&mut self) -> Result<Value, String> {
        self.read_line().await?;
        self.line_value()
    }

    async fn request(&mut self, req: &Value) -> Result<Value, String> {
        let mut obj = req
            .as_object()
            .cloned()
            .ok_or("a request is a JSON object")?;
        let id = Value::from(self.next_id);
        self.next_id += 1;
        obj.insert("id".into(), id.clone());
        let mut line = Value::Object(obj).to_string();
        line.push('\n');
        self.writer
            .write_all(line.as_bytes())
            .await
            .map_err(|e| format!("writing to msmd: {e}"))?;
        loop {
            let v = self.read_value().await?;
            if v.get("id") == Some(&id) || (v.get("id").is_none() && v.get("ok").is_some()) {
                return Ok(v);
            }
        }
    }
}

/// The request connection: one request at a time, reconnected after a failure.
pub struct Requests {
    path: PathBuf,
    conn: tokio::sync::Mutex<Option<Conn>>,
}

impl Requests {
    pub fn new(path: PathBuf) -> Requests {
        Requests {
            path,
            conn: tokio::sync::Mutex::new(None),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Send `req` and return the daemon's response object (`ok` true or false); `Err` when
    /// the daemon cannot be reached or answered nothing valid.
    pub async fn request(&self, req: &Value) -> Result<Value, String> {
        let mut guard = self.conn.lock().await;
        if guard.is_none() {
            *guard = Some(Conn::connect(&self.path).await?);
        }
        let conn = guard.as_mut().expect("connected above");
        match tokio::time::timeout(REQUEST_TIMEOUT, conn.request(req)).await {
            Ok(Ok(v)) => Ok(v),
            Ok(Err(e)) => {
                *guard = None;
                Err(e)
            }
            Err(_) => {
                *guard = None;
                Err(format!(
                    "msmd did not answer within {} s",
                    REQUEST_TIMEOUT.as_secs()
                ))
            }
        }
    }
}

/// What the sample stream reports besides samples.
#[derive(Debug)]
pub enum Upstream {
    Sample(Sample),
    /// The stream (re)started at `rate_hz`.
    Connected {
        rate_hz: f64,
    },
    /// The stream ended; the bridge retries.
    Lost(String),
}

/// Subscribe at `rate_hz` and forward every sample to `tx` until the daemon closes or
/// `tx` is dropped. A full `tx` waits: the daemon's own bounded queue then drops for us,
/// never its loop.
pub async fn stream(path: &Path, rate_hz: f64, tx: &mpsc::Sender<Upstream>) -> Result<(), String> {
    let mut conn = Conn::connect(path).await?;
    let resp = conn
        .request(&serde_json::json!({"cmd": "subscribe", "rate_hz": rate_hz}))
        .await?;
    if resp.get("ok") != Some(&Value::Bool(true)) {
        return Err(format!("msmd refused the subscription: {}", resp["error"]));
    }
    if tx.send(Upstream::Connected { rate_hz }).await.is_err() {
        return Ok(());
    }
    loop {
        conn.read_line().await?;
        // The stream's lines straight into a sample (2000 a second); anything else through
        // the protocol's own parser, for its error.
        let s = match serde_json::from_slice::<SampleLine>(&conn.buf) {
            Ok(line) => line.sample,
            Err(_) => match parse_sample(&conn.line_value()?) {
                Some(Ok(s)) => s,
                Some(Err(e)) => return Err(e),
                None => continue,
            },
        };
        if tx.send(Upstream::Sample(s)).await.is_err() {
            return Ok(());
        }
    }
}

#[derive(serde::Deserialize)]
struct SampleLine {
    sample: Sample,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::protocol::sample_line;

    #[test]
    fn stream_lines_parse_straight_into_the_same_sample() {
        let s = Sample {
            seq: 7,
            t: 0.0035,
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
        };
        let line = sample_line(&s);
        let fast: SampleLine = serde_json::from_str(&line).unwrap();
        assert_eq!(fast.sample, s);
        let slow = parse_sample(&serde_json::from_str(&line).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(slow, s);
    }
}
