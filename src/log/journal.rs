//! The operator's record: what the loop reports, written to the journal (stderr under
//! systemd) by the recorder thread — never by the control thread, which only
//! publishes events on its wait-free queue.
//!
//! One line per episode, at the level that matches what happened
//! (docs/service.md, "What the journal says"): the safe state's entry (error, with
//! its reason) and exit (warning, with the mode that left it), a run of DAQ faults
//! (warning at its start, one line with the count when readings come back), lost
//! samples and recorder failures (error), log files opened and rotated (info), and
//! overruns (a warning for the first, then at most one summary a minute). Each line
//! carries structured fields (`event`, `seq`, `reason`, …) for `journalctl -o json`.

use std::time::{Duration, Instant};

use crate::control::{Command, Mode};
use crate::sample::{LoopEvent, SafeReason};

/// Overrun lines after the first of an episode: at most one per this interval.
const OVERRUN_SUMMARY_EVERY: Duration = Duration::from_secs(60);

/// What the journal has already said, so that each episode is told once.
#[derive(Debug, Default)]
pub struct Journal {
    in_safe_state: bool,
    recorder_failed: bool,
    overruns: Option<OverrunEpisode>,
}

#[derive(Debug)]
struct OverrunEpisode {
    since: Instant,
    overruns: u64,
    missed_periods: u64,
}

fn reason_text(reason: SafeReason) -> (&'static str, String) {
    match reason {
        SafeReason::Stop => ("stop", "the operator's stop".into()),
        SafeReason::Shutdown => ("shutdown", "the daemon is stopping".into()),
        SafeReason::DaqFaults(n) => ("daq_faults", format!("{n} failed DAQ cycles in a row")),
        SafeReason::FrameLoss => (
            "frame_loss",
            "the DAQ link lost too many of its recent frames (daq.serial.max_frame_loss)".into(),
        ),
    }
}

impl Journal {
    /// One event from the control thread.
    pub fn event(&mut self, ev: &LoopEvent) {
        match *ev {
            LoopEvent::Started { seq } => {
                tracing::info!(event = "started", seq, "control loop started")
            }
            LoopEvent::Stopped { seq } => {
                tracing::info!(event = "stopped", seq, "control loop stopped at 0 A")
            }
            LoopEvent::SafeState { seq, reason } => {
                let (kind, why) = reason_text(reason);
                match reason {
                    SafeReason::DaqFaults(_) | SafeReason::FrameLoss => {
                        self.in_safe_state = true;
                        tracing::error!(
                            event = "safe_state",
                            seq,
                            reason = kind,
                            "safe state entered (mode off, 0 A) at cycle {seq}: {why}; \
                             a mode command resumes control"
                        );
                    }
                    SafeReason::Stop | SafeReason::Shutdown => {
                        tracing::info!(
                            event = "safe_state",
                            seq,
                            reason = kind,
                            "mode off, 0 A at cycle {seq}: {why}"
                        );
                    }
                }
            }
            LoopEvent::Applied {
                seq,
                command: Command::Mode(m),
            } if m != Mode::Off && self.in_safe_state => {
                self.in_safe_state = false;
                tracing::warn!(
                    event = "safe_state_left",
                    seq,
                    mode = m.as_str(),
                    "safe state left at cycle {seq}: mode {m} by a command"
                );
            }
            LoopEvent::Applied { .. } => {}
            LoopEvent::Dropped { seq, command } => tracing::warn!(
                event = "dropped",
                seq,
                "a command no longer fitted the mode when it arrived and was dropped: {}",
                command.to_request()
            ),
            LoopEvent::DaqFault { seq, consecutive } => tracing::warn!(
                event = "daq_fault",
                seq,
                consecutive,
                "DAQ fault at cycle {seq}: riding through on the last reading"
            ),
            LoopEvent::DaqRecovered { seq, faults } => tracing::warn!(
                event = "daq_recovered",
                seq,
                faults,
                "DAQ delivers again at cycle {seq} after {faults} failed cycles"
            ),
            LoopEvent::Overruns {
                seq,
                overruns,
                missed_periods,
            } => self.overruns(seq, overruns, missed_periods),
            LoopEvent::SamplesLost { seq, samples } => tracing::error!(
                event = "samples_lost",
                seq,
                samples,
                "{samples} samples lost up to cycle {seq}: the recorder queue was full \
                 (loop.queue_samples)"
            ),
            LoopEvent::Model {
                seq,
                change,
                source,
                operators,
            } => tracing::info!(
                event = "model",
                seq,
                change,
                source = source.as_str(),
                operators,
                "hysteresis model {change} ({source}, {operators} operators) runs from cycle {seq}"
            ),
        }
    }

    fn overruns(&mut self, seq: u64, overruns: u64, missed_periods: u64) {
        match &mut self.overruns {
            Some(ep) if ep.since.elapsed() < OVERRUN_SUMMARY_EVERY => {
                ep.overruns += overruns;
                ep.missed_periods += missed_periods;
            }
            Some(ep) => {
                let (n, m) = (ep.overruns + overruns, ep.missed_periods + missed_periods);
                tracing::warn!(
                    event = "overruns",
                    seq,
                    overruns = n,
                    missed_periods = m,
                    "{n} overruns ({m} missed periods) in the last {} s, up to cycle {seq}",
                    ep.since.elapsed().as_secs()
                );
                *ep = OverrunEpisode {
                    since: Instant::now(),
                    overruns: 0,
                    missed_periods: 0,
                };
            }
            None => {
                tracing::warn!(
                    event = "overruns",
                    seq,
                    overruns,
                    missed_periods,
                    "the loop overran at cycle {seq} ({overruns} overruns, {missed_periods} \
                     missed periods); further overruns are summed here once a minute"
                );
                self.overruns = Some(OverrunEpisode {
                    since: Instant::now(),
                    overruns: 0,
                    missed_periods: 0,
                });
            }
        }
    }

    /// Recording failed (a full disk, an I/O error): told once until it works again.
    pub fn recorder_failed(&mut self, why: &str) {
        if !self.recorder_failed {
            self.recorder_failed = true;
            tracing::error!(
                event = "recorder_error",
                "{why}; the loop runs on, samples are counted as dropped until `record start`"
            );
        }
    }

    /// A log file was opened (at start, `record start`, or a rotation from `previous`).
    pub fn file_opened(&mut self, file: &std::path::Path, previous: Option<&std::path::Path>) {
        self.recorder_failed = false;
        match previous {
            Some(p) => tracing::info!(
                event = "log_rotated",
                file = %file.display(),
                previous = %p.display(),
                "log rotated: {} finished, recording to {}",
                p.display(),
                file.display()
            ),
            None => tracing::info!(
                event = "log_opened",
                file = %file.display(),
                "recording to {}",
                file.display()
            ),
        }
    }

    /// Recording stopped by `record stop`.
    pub fn stopped_recording(&mut self, file: Option<&std::path::Path>) {
        if let Some(f) = file {
            tracing::info!(event = "log_closed", file = %f.display(), "recording stopped: {} finished", f.display());
        }
    }
}
