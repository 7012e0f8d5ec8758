//! The MCAP log of SPEC §5: the recorder, the reader, recovery.

use std::path::PathBuf;

/// `record {action}` of SPEC §3.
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

/// The daemon's recorder as the socket server sees it.
pub trait RecorderControl: Send + Sync {
    /// Start, stop or rotate; returns the file now being written (if any) or a message
    /// saying why it could not.
    fn request(&self, action: RecordAction) -> Result<Option<PathBuf>, String>;
    fn status(&self) -> RecorderStatus;
}
