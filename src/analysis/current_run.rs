//! The current-mode part of a log (docs/mcap.md): the longest stretch of consecutive
//! `current`-mode samples, the input of `msmctl identify hysteresis|frf` (docs/cli.md).

use crate::control::Mode;
use crate::log::reader::LogReader;
use crate::log::LogError;
use std::path::{Path, PathBuf};

/// The longest stretch of consecutive current-mode samples of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct CurrentRun {
    pub rate_hz: f64,
    /// Commanded current, A.
    pub current: Vec<f64>,
    /// Measured position, m.
    pub position: Vec<f64>,
    /// What the reader noticed about the file (e.g. a crashed, unfinished log).
    pub warning: Option<String>,
}

/// Why a log holds no usable current-mode run.
#[derive(Debug, thiserror::Error)]
pub enum CurrentRunError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{}: no /msm/sample messages", .0.display())]
    NoSamples(PathBuf),
    #[error("{}: no current-mode run ({samples} samples, none in mode `current`)", path.display())]
    NoCurrentRun { path: PathBuf, samples: usize },
    #[error("{}: the log's metadata holds no rate", .0.display())]
    NoRate(PathBuf),
}

/// The longest run of consecutive `seq` in mode `current`, as `start..end` indices.
fn longest_current_run(seq: &[u64], mode: &[Mode]) -> (usize, usize) {
    let current = Mode::Current;
    let (mut best, mut start) = ((0, 0), None::<usize>);
    for i in 0..=seq.len() {
        let ok =
            i < seq.len() && mode[i] == current && start.is_none_or(|_| seq[i] == seq[i - 1] + 1);
        match (ok, start) {
            (true, None) => start = Some(i),
            (true, Some(_)) => {}
            (false, Some(s)) => {
                if i - s > best.1 - best.0 {
                    best = (s, i);
                }
                start = (i < seq.len() && mode[i] == current).then_some(i);
            }
            (false, None) => {}
        }
    }
    best
}

/// The log at `path` (complete or crashed) read to its longest current-mode run.
pub fn read_current_run(path: &Path) -> Result<CurrentRun, CurrentRunError> {
    let log = LogReader::open(path)?;
    let (mut seq, mut mode, mut cur, mut pos) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for s in log.samples() {
        let s = s?;
        seq.push(s.seq);
        mode.push(s.mode);
        pos.push(s.position as f64);
        cur.push(s.current as f64);
    }
    if seq.is_empty() {
        return Err(CurrentRunError::NoSamples(path.to_path_buf()));
    }
    let (a, b) = longest_current_run(&seq, &mode);
    if b - a < 2 {
        return Err(CurrentRunError::NoCurrentRun {
            path: path.to_path_buf(),
            samples: seq.len(),
        });
    }
    let rate_hz = log.meta().rate_hz;
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(CurrentRunError::NoRate(path.to_path_buf()));
    }
    Ok(CurrentRun {
        rate_hz,
        current: cur[a..b].to_vec(),
        position: pos[a..b].to_vec(),
        warning: log.warning(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_longest_consecutive_current_mode_stretch_is_chosen() {
        let c = Mode::Current;
        let p = Mode::Pi;
        // Two current-mode stretches, the second longer; a seq gap splits the first.
        let seq = [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11];
        let mode = [c, c, c, c, p, c, c, c, c, c, p];
        assert_eq!(longest_current_run(&seq, &mode), (5, 10));
        let seq = [0, 1, 3, 4, 5];
        let mode = [c, c, c, c, c];
        assert_eq!(longest_current_run(&seq, &mode), (2, 5));
        assert_eq!(longest_current_run(&[0, 1], &[p, p]), (0, 0));
    }
}
