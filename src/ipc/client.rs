//! The blocking JSON-lines client of the control socket (docs/protocol.md), used by `msmctl`
//! and the experiment verbs.

use super::protocol::{parse_sample, ErrorCode};
use super::status::{ModelReply, ModelStatus, Status};
use crate::config::{Config, SocketConfig, SYSTEM_CONFIG};
use crate::model::{HysteresisModel, ModelSource};
use crate::sample::Sample;
use serde_json::{Map, Value};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Environment variable overriding the socket path (docs/cli.md).
pub const SOCKET_ENV: &str = "MSMD_SOCKET";

/// One sentence: what failed, and what to do about it.
fn connect_message(path: &std::path::Path, e: &std::io::Error) -> String {
    const START: &str = "start one (`msmd --config FILE`, or `systemctl start msmd`), or name \
                         its socket with --socket PATH or MSMD_SOCKET";
    match e.kind() {
        std::io::ErrorKind::NotFound => {
            format!(
                "no msmd answers at {}: there is no socket there; {START}",
                path.display()
            )
        }
        std::io::ErrorKind::ConnectionRefused => format!(
            "no msmd answers at {}: the socket is left from a daemon that is not running; {START}",
            path.display()
        ),
        std::io::ErrorKind::PermissionDenied => format!(
            "cannot connect to msmd at {}: permission denied (the socket's group, `msmd` by \
             default, may connect: ask to join it)",
            path.display()
        ),
        _ => format!("cannot connect to msmd at {}: {e}", path.display()),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The daemon refused the request.
    #[error("{message} ({code})")]
    Refused { code: ErrorCode, message: String },
    #[error("{}", connect_message(path, error))]
    Connect {
        path: PathBuf,
        /// Why `connect` failed (not a `source`: the message already says it).
        error: std::io::Error,
    },
    #[error("talking to msmd: {0}")]
    Io(#[from] std::io::Error),
    /// The daemon closed the connection.
    #[error("msmd closed the connection")]
    Closed,
    /// A line that is not a valid response.
    #[error("bad response from msmd: {0}")]
    Protocol(String),
}

impl ClientError {
    /// The daemon's error code, if the daemon refused.
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            ClientError::Refused { code, .. } => Some(*code),
            _ => None,
        }
    }
}

/// The socket to talk to: `flag` (`--socket` or `MSMD_SOCKET`), else
/// `socket.path` of `/etc/msmd/msmd.toml` if it exists and loads, else the built-in
/// default `/run/msmd/msmd.sock` (docs/cli.md).
pub fn socket_path(flag: Option<&Path>) -> PathBuf {
    if let Some(p) = flag {
        return p.to_path_buf();
    }
    if let Some(p) = std::env::var_os(SOCKET_ENV).filter(|p| !p.is_empty()) {
        return PathBuf::from(p);
    }
    if Path::new(SYSTEM_CONFIG).exists() {
        if let Ok(cfg) = Config::load(Path::new(SYSTEM_CONFIG)) {
            return cfg.socket.path;
        }
    }
    SocketConfig::default().path
}

/// One connection to `msmd`.
pub struct Client {
    reader: BufReader<UnixStream>,
    writer: UnixStream,
    next_id: u64,
}

impl Client {
    pub fn connect(path: impl AsRef<Path>) -> Result<Client, ClientError> {
        let path = path.as_ref();
        let stream = UnixStream::connect(path).map_err(|error| ClientError::Connect {
            path: path.to_path_buf(),
            error,
        })?;
        let writer = stream.try_clone()?;
        Ok(Client {
            reader: BufReader::new(stream),
            writer,
            next_id: 1,
        })
    }

    /// Bound every read (`None`: wait forever, the default).
    pub fn set_read_timeout(&self, t: Option<Duration>) -> Result<(), ClientError> {
        self.writer.set_read_timeout(t)?;
        Ok(())
    }

    /// Send one request and wait for its response. An `id` is added when the
    /// request has none and must come back. `Err(Refused)` carries the daemon's
    /// code and message.
    pub fn request(&mut self, req: &Value) -> Result<Value, ClientError> {
        let Value::Object(obj) = req else {
            return Err(ClientError::Protocol(
                "a request must be a JSON object".into(),
            ));
        };
        let mut obj: Map<String, Value> = obj.clone();
        let id = obj
            .entry("id")
            .or_insert_with(|| {
                self.next_id += 1;
                Value::from(self.next_id - 1)
            })
            .clone();
        let mut line = Value::Object(obj).to_string();
        line.push('\n');
        if let Err(e) = self.writer.write_all(line.as_bytes()) {
            return Err(self.refusal_behind(e));
        }
        loop {
            let v = self.read_value()?;
            if parse_sample(&v).is_some() {
                // A subscription on this connection: not our answer.
                continue;
            }
            if v.get("id") != Some(&id) && v.get("id").is_some() {
                return Err(ClientError::Protocol(format!(
                    "expected the response to id {id}, got {v}"
                )));
            }
            return into_result(v);
        }
    }

    /// A write failed: a daemon that refused the connection (`busy`: no place for
    /// it) writes why and closes without reading, so the write fails with a broken
    /// pipe or a reset while the reason waits to be read. That reason, if it is
    /// there; else the write's error.
    fn refusal_behind(&mut self, write_error: std::io::Error) -> ClientError {
        use std::io::ErrorKind::{BrokenPipe, ConnectionAborted, ConnectionReset};
        if matches!(
            write_error.kind(),
            BrokenPipe | ConnectionReset | ConnectionAborted
        ) {
            // The peer is gone: this read returns what it sent, or EOF, at once
            // (bounded all the same, the caller's own bound restored after).
            let before = self.writer.read_timeout().ok().flatten();
            let _ = self.writer.set_read_timeout(Some(Duration::from_secs(1)));
            let pending = self.read_value();
            let _ = self.writer.set_read_timeout(before);
            if let Ok(v) = pending {
                if v.get("ok") == Some(&Value::Bool(false)) {
                    if let Err(e @ ClientError::Refused { .. }) = into_result(v) {
                        return e;
                    }
                }
            }
        }
        ClientError::Io(write_error)
    }

    fn read_value(&mut self) -> Result<Value, ClientError> {
        let mut line = String::new();
        if self.reader.read_line(&mut line)? == 0 {
            return Err(ClientError::Closed);
        }
        serde_json::from_str(&line)
            .map_err(|e| ClientError::Protocol(format!("{e}: {}", line.trim_end())))
    }

    /// `status`, read as the typed [`Status`] (docs/protocol.md, `status`).
    pub fn status(&mut self) -> Result<Status, ClientError> {
        let v = self.request(&serde_json::json!({"cmd": "status"}))?;
        Status::from_reply(&v).map_err(|e| ClientError::Protocol(e.to_string()))
    }

    /// `gains`: new PI gains, kp in A/m and ki in A/(m·s) (docs/protocol.md, `gains`);
    /// refused by the daemon outside its gain limits or for a read-only peer.
    pub fn set_gains(&mut self, kp: f64, ki: f64) -> Result<Value, ClientError> {
        self.request(&crate::control::Command::Gains { kp, ki }.to_request())
    }

    /// `model load`: swap the daemon's hysteresis model and κ for `model`, bumplessly at a
    /// cycle boundary (docs/protocol.md, `model`); answered once the loop runs it.
    pub fn load_model(&mut self, model: &HysteresisModel) -> Result<ModelStatus, ClientError> {
        self.load_model_from(model, ModelSource::Socket)
    }

    /// [`Self::load_model`] with the source the log and the status name: `socket` or
    /// `adapt` (an adaptation's weight set); the daemon sets the others itself.
    pub fn load_model_from(
        &mut self,
        model: &HysteresisModel,
        source: ModelSource,
    ) -> Result<ModelStatus, ClientError> {
        let req = serde_json::json!({
            "cmd": "model",
            "action": "load",
            "source": source.as_str(),
            "model": model,
        });
        Ok(self.model_request(&req)?.model_status)
    }

    /// `model show`: the model in force and its status.
    pub fn show_model(&mut self) -> Result<ModelReply, ClientError> {
        self.model_request(&serde_json::json!({"cmd": "model", "action": "show"}))
    }

    /// `model revert`: back to the model the daemon started with.
    pub fn revert_model(&mut self) -> Result<ModelStatus, ClientError> {
        Ok(self
            .model_request(&serde_json::json!({"cmd": "model", "action": "revert"}))?
            .model_status)
    }

    fn model_request(&mut self, req: &Value) -> Result<ModelReply, ClientError> {
        let v = self.request(req)?;
        ModelReply::from_reply(&v).map_err(|e| ClientError::Protocol(e.to_string()))
    }

    /// Start streaming samples at `rate_hz`; the connection is then the stream's.
    pub fn subscribe(mut self, rate_hz: f64) -> Result<Subscription, ClientError> {
        self.request(&serde_json::json!({"cmd": "subscribe", "rate_hz": rate_hz}))?;
        Ok(Subscription { client: self })
    }
}

fn into_result(v: Value) -> Result<Value, ClientError> {
    match v.get("ok") {
        Some(Value::Bool(true)) => Ok(v),
        Some(Value::Bool(false)) => {
            let e = v.get("error");
            let code = e
                .and_then(|e| e.get("code"))
                .and_then(Value::as_str)
                .and_then(ErrorCode::parse)
                .ok_or_else(|| ClientError::Protocol(format!("no valid error code in {v}")))?;
            let message = e
                .and_then(|e| e.get("message"))
                .and_then(Value::as_str)
                .unwrap_or_default()
                .to_string();
            Err(ClientError::Refused { code, message })
        }
        _ => Err(ClientError::Protocol(format!("no `ok` in {v}"))),
    }
}

/// The samples of a `subscribe`, in order, until the daemon closes.
pub struct Subscription {
    client: Client,
}

impl Subscription {
    /// Bound the wait for the next sample.
    pub fn set_read_timeout(&self, t: Option<Duration>) -> Result<(), ClientError> {
        self.client.set_read_timeout(t)
    }
}

impl Iterator for Subscription {
    type Item = Result<Sample, ClientError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let v = match self.client.read_value() {
                Ok(v) => v,
                Err(ClientError::Closed) => return None,
                Err(e) => return Some(Err(e)),
            };
            match parse_sample(&v) {
                Some(r) => return Some(r.map_err(|e| ClientError::Protocol(e.to_string()))),
                None if v.get("ok") == Some(&Value::Bool(false)) => {
                    return into_result(v).err().map(Err);
                }
                None => continue,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn refusals_carry_code_and_message() {
        let e = into_result(
            json!({"ok":false,"id":3,"error":{"code":"out_of_range","message":"too far"}}),
        )
        .unwrap_err();
        assert_eq!(e.code(), Some(ErrorCode::OutOfRange));
        assert_eq!(e.to_string(), "too far (out_of_range)");
        assert!(into_result(json!({"ok":true,"x":1})).is_ok());
        assert!(matches!(
            into_result(json!({"ok":false,"error":{"code":"nope"}})),
            Err(ClientError::Protocol(_))
        ));
    }

    #[test]
    fn the_flag_wins_over_everything() {
        assert_eq!(
            socket_path(Some(Path::new("/tmp/x.sock"))),
            PathBuf::from("/tmp/x.sock")
        );
    }
}
