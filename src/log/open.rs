//! A log opened for analysis (docs/mcap.md): the config it was recorded with, its events in
//! the order they were written and its samples streaming in constant memory — what
//! `msmctl replay`, its figures and the re-simulation read.

use super::reader::{LogReader, Samples};
use super::LogError;
use crate::config::{Config, ConfigError};
use crate::sample::LoopEvent;
use std::path::{Path, PathBuf};

/// An opened log.
pub struct OpenedLog {
    /// The config of the `msmd` metadata's `config` TOML.
    pub config: Config,
    /// The `/msm/event` events as [`LoopEvent`]s, in the order they were written: several
    /// events of one cycle (a mode and a reference applied together) share a log time, and
    /// applying them swapped changes the run.
    pub events: Vec<LoopEvent>,
    /// The `/msm/model` messages: which hysteresis model ran from which cycle on
    /// (empty for a log older than the topic).
    pub models: Vec<crate::model::ModelRecord>,
    /// The `/msm/sample` samples, streaming (the iterator owns what it reads from).
    pub samples: Samples,
    /// What the reader noticed about the file (e.g. a crashed, unfinished log).
    pub warning: Option<String>,
}

/// Why a log could not be opened for analysis.
#[derive(Debug, thiserror::Error)]
pub enum OpenLogError {
    #[error(transparent)]
    Log(#[from] LogError),
    /// (The config's error is part of the message, not a separate source, so that a
    /// chain of causes does not print it twice.)
    #[error("{}: the config in its metadata: {error}", path.display())]
    Config { path: PathBuf, error: ConfigError },
}

/// Open the MCAP log at `path` (complete or crashed).
pub fn open_log(path: &Path) -> Result<OpenedLog, OpenLogError> {
    let log = LogReader::open(path)?;
    let config =
        Config::from_toml(&log.meta().config_toml).map_err(|error| OpenLogError::Config {
            path: path.to_path_buf(),
            error,
        })?;
    let events = log
        .events()?
        .iter()
        .filter_map(|(_, v)| super::schema::parse_event(v))
        .collect();
    let models = log.models()?;
    Ok(OpenedLog {
        config,
        events,
        models,
        warning: log.warning(),
        samples: log.samples(),
    })
}
