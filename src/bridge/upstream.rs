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

/// Why a connection to the daemon failed; each says what was being done.
#[derive(Debug, thiserror::Error)]
pub enum UpstreamError {
    #[error("cannot connect to msmd at {path}: {source}")]
    Connect {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("reading from msmd: {0}")]
    Read(std::io::Error),
    #[error("writing to msmd: {0}")]
    Write(std::io::Error),
    #[error("msmd closed the connection")]
    Closed,
    #[error("a line from msmd is longer than {MAX_LINE} bytes")]
    TooLong,
    #[error("bad line from msmd: {0}")]
    BadLine(serde_json::Error),
    /// A line that is a `{"sample":...}` but not a valid sample (docs/protocol.md).
    #[error("{0}")]
    BadSample(String),
    #[error("a request is a JSON object")]
    NotAnObject,
    #[error("msmd did not answer within {} s", REQUEST_TIMEOUT.as_secs())]
    Timeout,
    #[error("msmd refused the subscription: {0}")]
    Refused(Value),
}

type Result<T, E = UpstreamError> = std::result::Result<T, E>;

struct Conn {
    reader: BufReader<OwnedReadHalf>,
    writer: OwnedWriteHalf,
    next_id: u64,
    buf: Vec<u8>,
}

impl Conn {
    async fn connect(path: &Path) -> Result<Conn> {
        let s = UnixStream::connect(path)
            .await
            .map_err(|source| UpstreamError::Connect {
                path: path.to_path_buf(),
                source,
            })?;
        let (r, w) = s.into_split();
        Ok(Conn {
            reader: BufReader::new(r),
            writer: w,
            next_id: 1,
            buf: Vec::new(),
        })
    }

    async fn read_line(&mut self) -> Result<()> {
        match read_line_bounded(&mut self.reader, &mut self.buf, MAX_LINE)
            .await
            .map_err(UpstreamError::Read)?
        {
            Line::Complete => Ok(()),
            Line::Eof => Err(UpstreamError::Closed),
            Line::TooLong => Err(UpstreamError::TooLong),
        }
    }

    fn line_value(&self) -> Result<Value> {
        serde_json::from_slice(&self.buf).map_err(UpstreamError::BadLine)
    }

    async fn read_value(&mut self) -> Result<Value> {
        self.read_line().await?;
        self.line_value()
    }

    async fn request(&mut self, req: &Value) -> Result<Value> {
        let mut obj = req.as_object().cloned().ok_or(UpstreamError::NotAnObject)?;
        let id = Value::from(self.next_id);
        self.next_id += 1;
        obj.insert("id".into(), id.clone());
        let mut line = Value::Object(obj).to_string();
        line.push('\n');
        self.writer
            .write_all(line.as_bytes())
            .await
            .map_err(UpstreamError::Write)?;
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
    pub async fn request(&self, req: &Value) -> Result<Value> {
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
                Err(UpstreamError::Timeout)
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
pub async fn stream(path: &Path, rate_hz: f64, tx: &mpsc::Sender<Upstream>) -> Result<()> {
    let mut conn = Conn::connect(path).await?;
    let resp = conn
        .request(&serde_json::json!({"cmd": "subscribe", "rate_hz": rate_hz}))
        .await?;
    if resp.get("ok") != Some(&Value::Bool(true)) {
        return Err(UpstreamError::Refused(resp["error"].clone()));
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
                Some(Err(e)) => return Err(UpstreamError::BadSample(e.to_string())),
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
            // Fields added later keep their defaults here.
            ..Sample::default()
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
