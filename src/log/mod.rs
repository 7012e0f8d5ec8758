//! The MCAP log of docs/mcap.md: the recorder, the reader, recovery.
//!
//! [`schema`] holds the message formats, [`writer::McapLog`] writes a file,
//! [`recorder`] is the daemon's recorder thread, [`reader::LogReader`] streams a file
//! (finished or not) chunk by chunk, and [`recover::recover`] completes a crashed file.

pub mod info;
pub mod journal;
pub mod open;
pub mod reader;
pub mod recorder;
mod records;
pub mod recover;
pub mod schema;
pub mod writer;

pub use reader::LogReader;
pub use recorder::Recorder;

pub use recover::{recover, RecoverReport};
pub use schema::Level;
pub use writer::{LogSummary, McapLog};

use std::path::{Path, PathBuf};

/// What the `msmd` metadata record holds (docs/mcap.md).
#[derive(Debug, Clone, PartialEq)]
pub struct LogMeta {
    /// The effective config as TOML text (key `config`).
    pub config_toml: String,
    /// The daemon's version (key `version`).
    pub version: String,
    /// The DAQ backend (key `backend`).
    pub backend: String,
    /// The control rate, Hz (key `rate_hz`).
    pub rate_hz: f64,
}

impl LogMeta {
    /// The metadata of a run of `cfg` by this build.
    pub fn for_config(cfg: &crate::config::Config) -> Self {
        Self {
            config_toml: cfg.to_toml(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            backend: cfg.daq.backend.as_str().to_string(),
            rate_hz: cfg.loop_.rate_hz,
        }
    }
}

/// Everything that can go wrong writing or reading a log; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{}: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{} already exists; msmd never overwrites a log", path.display())]
    Exists { path: PathBuf },
    #[error("{}: MCAP write failed: {}", path.display(), chain(cause))]
    Write {
        path: PathBuf,
        cause: mcap::McapError,
    },
    #[error("{} is empty (0 bytes): not an MCAP log", path.display())]
    Empty { path: PathBuf },
    #[error("{} is not an MCAP file: {reason}", path.display())]
    NotMcap { path: PathBuf, reason: String },
    #[error("{} is truncated at byte {offset} ({what}){hint}", path.display(), hint = if *recoverable { "; `msmctl log recover` writes a complete copy of what it holds" } else { "" })]
    Truncated {
        path: PathBuf,
        offset: u64,
        what: String,
        recoverable: bool,
    },
    #[error("{} is not an msmd log: {reason}", path.display())]
    NotMsmd { path: PathBuf, reason: String },
    #[error("{} is corrupt at byte {offset}: {reason}", path.display())]
    Corrupt {
        path: PathBuf,
        offset: u64,
        reason: String,
    },
}

/// An error and its sources, `a: b: c`.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

impl LogError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        LogError::Io {
            path: path.to_path_buf(),
            cause: source,
        }
    }
}

/// Result of the log module.
pub type Result<T> = std::result::Result<T, LogError>;

/// `record {action}` of docs/protocol.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordAction {
    Start,
    Stop,
    Rotate,
}

/// What `status.log` shows.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct RecorderStatus {
    /// The file being written, if recording.
    pub file: Option<PathBuf>,
    pub recording: bool,
    /// Samples written to the current file.
    pub samples: u64,
    /// Samples written since the daemon started, all files.
    pub total_samples: u64,
    /// Samples lost (queue full or write failures while recording).
    pub dropped: u64,
    /// Why recording stopped by itself (e.g. disk full), if it did.
    pub error: Option<String>,
}

/// Why the recorder could not start, stop or rotate (the socket's `record` refusal).
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// The recorder thread has ended.
    #[error("the recorder has stopped")]
    Stopped,
    /// The recorder thread did not answer in time.
    #[error("the recorder did not answer")]
    NoAnswer,
    /// `rotate` with no file open; the text says what to do instead.
    #[error("not recording: {0}")]
    NotRecording(&'static str),
    /// Opening a file, writing its first note, or finishing it failed (recording stopped).
    #[error(transparent)]
    Log(#[from] LogError),
}

/// The daemon's recorder as the socket server sees it.
pub trait RecorderControl: Send + Sync {
    /// Start, stop or rotate; returns the file now being written (if any) or why it
    /// could not.
    fn request(&self, action: RecordAction) -> std::result::Result<Option<PathBuf>, RecorderError>;
    fn status(&self) -> RecorderStatus;
    /// A text event for the log's `/msm/event` (e.g. who sent which command).
    fn note(&self, _message: &str) {}
    /// A trajectory table about to be played, for the log's `/msm/event`
    /// (docs/mcap.md, `trajectory`).
    fn trajectory(&self, _table: u64, _points: &crate::control::trajectory::TrajectoryPoints) {}
}
