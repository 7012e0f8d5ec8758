//! An [`ExcitationPlan`] run on a daemon over its socket (docs/cli.md `experiment`,
//! docs/protocol.md): mode `current`, the excitation recorded in a log file of its own
//! (`record start`, or `rotate` when the daemon was recording), each reference waited for
//! in controller time (the status `seq`, docs/mcap.md: t = seq / rate_hz, never the wall
//! clock), then back to 0 A and mode `off`.
//!
//! Every poll checks that the daemon still runs the reference it was given: a safe state,
//! a stalled loop or recording that stopped end the run; a mode or reference another
//! client set leaves the daemon to that client. On any other failure after the first
//! motion command `stop` is sent (mode off, 0 A) before the error is returned.

use super::excitation::{cycles_of, describe, ExcitationPlan};
use crate::control::{Command, Mode, Reference};
use crate::ipc::client::{Client, ClientError};
use crate::ipc::protocol::ErrorCode;
use crate::ipc::Status;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How often the daemon's `status` is polled while a reference runs.
const POLL: Duration = Duration::from_millis(20);

/// How long a `record` refused as `busy` is tried again (the daemon's default budget
/// refills one action per second, docs/protocol-limits.md).
const RECORD_PATIENCE: Duration = Duration::from_secs(5);

/// A control loop whose `seq` does not advance for this long is not running.
const STALL: Duration = Duration::from_secs(2);

/// What the caller shows of a run, and how it asks the run to end.
pub trait RunObserver {
    /// A step begins; `text` names it in lab units (`1/8 ramp to 2.500 A at 1 A/s`).
    fn note(&mut self, text: &str);
    /// Planned cycles done so far, of the sum of [`ExcitationPlan::cycles`].
    fn progress(&mut self, cycles_done: u64);
    /// The reason to end the run now (e.g. the name of a signal that arrived), checked
    /// before each step and between polls.
    fn interrupted(&self) -> Option<String>;
}

/// A run that completed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExperimentOutcome {
    /// The log file(s) holding the excitation, in order (several if the log rotated by
    /// size).
    pub files: Vec<String>,
    /// Samples lost from the log during the excitation (`log.dropped` or
    /// `log.samples_lost`, whichever grew more).
    pub dropped: u64,
}

/// Why a run ended early.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("interrupted by {0}")]
    Interrupted(String),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("msmd refused {request}: {error}")]
    Refused { request: String, error: ClientError },
    #[error("`record {0}` named no log file for the excitation")]
    NoLogFile(&'static str),
    #[error("{0} never ends")]
    Endless(String),
    #[error("the daemon went to its safe state (mode off, 0 A) during {0}")]
    SafeState(String),
    #[error("the daemon's mode changed to `{mode}` during {step} (another client?)")]
    ModeChanged { mode: Mode, step: String },
    #[error("the daemon's reference changed to `{now}` during {step} (another client?)")]
    ReferenceChanged { now: String, step: String },
    #[error("the daemon stopped recording during the experiment{}", .0.as_deref().map(|e| format!(": {e}")).unwrap_or_default())]
    RecordingStopped(Option<String>),
    #[error("the control loop is not running: seq stuck at {seq} for {} s", STALL.as_secs())]
    Stalled { seq: u64 },
}

/// What a failed run left the daemon in.
#[derive(Debug)]
pub enum DaemonLeft {
    /// Nothing had moved yet.
    Untouched,
    /// `stop` was sent: mode off, 0 A.
    Stopped,
    /// `stop` failed too: the operator must stop the daemon.
    StopFailed(ClientError),
    /// Another client took the daemon over: left as it set it.
    ToTheOtherClient,
}

/// A run that ended early, with what was done about the daemon and the log so far.
#[derive(Debug, thiserror::Error)]
#[error("{error}{}{}", left_text(daemon), partial_text(files))]
pub struct ExperimentFailed {
    pub error: ExperimentError,
    pub daemon: DaemonLeft,
    /// Log files of the part that ran.
    pub files: Vec<String>,
}

fn left_text(d: &DaemonLeft) -> String {
    match d {
        DaemonLeft::Untouched => String::new(),
        DaemonLeft::Stopped => "; msmd stopped (mode off, 0 A)".into(),
        DaemonLeft::StopFailed(e) => {
            format!("; and `stop` failed too ({e}): stop the daemon by hand (msmctl stop)")
        }
        DaemonLeft::ToTheOtherClient => "; the daemon is left as the other client set it".into(),
    }
}

fn partial_text(files: &[String]) -> String {
    if files.is_empty() {
        String::new()
    } else {
        format!("; partial log: {}", files.join(", "))
    }
}

/// Run `plan` on the daemon behind `client` (at `socket`, for a `stop` on a connection
/// of its own should the run fail mid-request); `status` is the daemon's status before
/// the run.
pub fn run_plan(
    socket: &Path,
    client: Client,
    plan: &ExcitationPlan,
    status: &Status,
    observer: &mut dyn RunObserver,
) -> Result<ExperimentOutcome, Box<ExperimentFailed>> {
    run_plan_in(Mode::Current, socket, client, plan, status, observer)
}

/// Where a plan run in `mode` starts from: in `current` the present current (or the
/// current reference), in a position mode the filtered position the mode switch holds
/// (docs/protocol.md, `mode`).
pub fn plan_start(mode: Mode, status: &Status) -> f64 {
    if mode == Mode::Current {
        f64::from(if status.current_mode() {
            status.reference_value
        } else {
            status.current
        })
    } else if status.mode == mode {
        f64::from(status.reference_value)
    } else {
        f64::from(status.position_filtered)
    }
}

/// [`run_plan`] in any mode: the plan's references are in the mode's unit (A in
/// `current`, m in the position modes) and its return ramp goes to 0 of that unit
/// before mode `off`. A closed-loop trial (docs/control.md §9) runs in `2dof`.
pub fn run_plan_in(
    mode: Mode,
    socket: &Path,
    client: Client,
    plan: &ExcitationPlan,
    status: &Status,
    observer: &mut dyn RunObserver,
) -> Result<ExperimentOutcome, Box<ExperimentFailed>> {
    let start = plan_start(mode, status);
    let rate_hz = status.loop_.rate_hz;
    let cycles = plan.cycles(start, rate_hz);
    let mut run = Driver {
        mode,
        client,
        rate_hz,
        observer,
        moved: false,
        taken_over: false,
        files: Vec::new(),
        track_files: false,
        done: 0,
    };
    match run.sequence(plan, &cycles, status.log.recording) {
        Ok(dropped) => Ok(ExperimentOutcome {
            files: run.files,
            dropped,
        }),
        Err(error) => {
            let daemon = if run.taken_over {
                DaemonLeft::ToTheOtherClient
            } else if run.moved {
                match stop(socket) {
                    Ok(()) => DaemonLeft::Stopped,
                    Err(e) => DaemonLeft::StopFailed(e),
                }
            } else {
                DaemonLeft::Untouched
            };
            Err(Box::new(ExperimentFailed {
                error,
                daemon,
                files: run.files,
            }))
        }
    }
}

/// The daemon as a run drives it, and what must be undone if it fails.
struct Driver<'a> {
    /// The mode the plan runs in.
    mode: Mode,
    client: Client,
    rate_hz: f64,
    observer: &'a mut dyn RunObserver,
    /// A motion command was sent: on failure the daemon must be stopped.
    moved: bool,
    /// Another client changed the mode or reference: leave the daemon to it.
    taken_over: bool,
    /// The excitation's log files, in order.
    files: Vec<String>,
    /// Whether `status.log.file` changes are the excitation's (size rotation).
    track_files: bool,
    /// Planned cycles of the steps done, for the progress.
    done: u64,
}

impl Driver<'_> {
    /// The whole plan; returns the samples dropped from the log meanwhile.
    fn sequence(
        &mut self,
        plan: &ExcitationPlan,
        cycles: &[u64],
        was_recording: bool,
    ) -> Result<u64, ExperimentError> {
        self.interrupted()?;
        self.moved = true;
        self.command(Command::Mode(self.mode))?;
        let action = if was_recording { "rotate" } else { "start" };
        let file = self
            .record(action)?
            .ok_or(ExperimentError::NoLogFile(action))?;
        self.observer.note(&format!("recording to {file}"));
        self.files.push(file);
        let before = self.client.status()?.log;
        self.track_files = true;
        let n = plan.steps.len();
        for (i, (r, &c)) in plan.steps.iter().zip(cycles).enumerate() {
            self.observer
                .note(&format!("{}/{n} {}", i + 1, self.describe(r)));
            self.reference(*r, c)?;
        }
        self.track_files = false;
        let after = self.client.status()?.log;
        // The recorder may already count the queue's losses in `dropped`: the larger
        // change, so that nothing is counted twice.
        let dropped = after
            .dropped
            .saturating_sub(before.dropped)
            .max(after.samples_lost.saturating_sub(before.samples_lost));
        self.record(if was_recording { "rotate" } else { "stop" })?;
        let back = plan.return_ramp();
        self.observer
            .note(&format!("back: {}", self.describe(&back)));
        self.reference(back, cycles[n])?;
        self.command(Command::Mode(Mode::Off))?;
        Ok(dropped)
    }

    /// A step in lab units: amperes in `current`, SI text in a position mode.
    fn describe(&self, r: &Reference) -> String {
        if self.mode == Mode::Current {
            describe(r)
        } else {
            crate::control::reference::lab_units(&r.describe(), false)
        }
    }

    fn interrupted(&self) -> Result<(), ExperimentError> {
        match self.observer.interrupted() {
            Some(why) => Err(ExperimentError::Interrupted(why)),
            None => Ok(()),
        }
    }

    /// Send a motion command; a refusal is an error carrying the daemon's message.
    fn command(&mut self, cmd: Command) -> Result<(), ExperimentError> {
        let req = cmd.to_request();
        self.client
            .request(&req)
            .map_err(|error| ExperimentError::Refused {
                request: req.to_string(),
                error,
            })?;
        Ok(())
    }

    /// A `record` action. One refused as `busy` — the daemon's budget of record actions,
    /// 5 at once then one per second (docs/protocol-limits.md) — is tried again every
    /// [`POLL`] for up to [`RECORD_PATIENCE`]: runs shorter than the budget's interval
    /// (a device in lockstep runs faster than real time, `msmctl commission` runs six in
    /// a row) must wait for it, not fail.
    fn record(&mut self, action: &'static str) -> Result<Option<String>, ExperimentError> {
        let req = json!({"cmd": "record", "action": action});
        let t = Instant::now();
        loop {
            match self.client.request(&req) {
                Ok(r) => return Ok(r["file"].as_str().map(str::to_string)),
                Err(e) if e.code() == Some(ErrorCode::Busy) && t.elapsed() < RECORD_PATIENCE => {
                    self.interrupted()?;
                    std::thread::sleep(POLL);
                }
                Err(error) => {
                    return Err(ExperimentError::Refused {
                        request: format!("`record {action}`"),
                        error,
                    })
                }
            }
        }
    }

    /// Set `r` and wait, in controller time, the cycles it takes from the reference in
    /// force (a ramp's length depends on it; `planned` is the plan's estimate, for the
    /// progress). Every poll checks that the daemon still runs it.
    fn reference(&mut self, r: Reference, planned: u64) -> Result<(), ExperimentError> {
        self.interrupted()?;
        let start = f64::from(self.client.status()?.reference_value);
        let duration = r
            .duration(start)
            .ok_or_else(|| ExperimentError::Endless(self.describe(&r)))?;
        let cycles = cycles_of(duration, self.rate_hz);
        self.command(Command::Reference(r))?;
        let expected = r.describe();
        let mut seq0 = None;
        let mut last = (0u64, Instant::now());
        loop {
            let s = self.client.status()?;
            if s.safe_state {
                return Err(ExperimentError::SafeState(self.describe(&r)));
            }
            if s.mode != self.mode {
                self.taken_over = true;
                return Err(ExperimentError::ModeChanged {
                    mode: s.mode,
                    step: self.describe(&r),
                });
            }
            if s.reference != expected {
                self.taken_over = true;
                return Err(ExperimentError::ReferenceChanged {
                    now: s.reference,
                    step: self.describe(&r),
                });
            }
            if self.track_files {
                if !s.log.recording {
                    return Err(ExperimentError::RecordingStopped(s.log.error));
                }
                if let Some(f) = s.log.file {
                    if !self.files.contains(&f) {
                        self.files.push(f);
                    }
                }
            }
            let seq = s.seq;
            let seq0 = *seq0.get_or_insert(seq);
            let ran = seq - seq0;
            self.observer.progress(self.done + ran.min(planned));
            if ran >= cycles {
                break;
            }
            if seq != last.0 {
                last = (seq, Instant::now());
            } else if last.1.elapsed() > STALL {
                return Err(ExperimentError::Stalled { seq });
            }
            self.interrupted()?;
            std::thread::sleep(POLL);
        }
        self.done += planned;
        Ok(())
    }
}

/// `stop` on a connection of its own (the run's may be mid-request).
fn stop(socket: &Path) -> Result<(), ClientError> {
    let mut c = Client::connect(PathBuf::from(socket))?;
    c.set_read_timeout(Some(Duration::from_secs(5)))?;
    c.request(&json!({"cmd": "stop"}))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failure_says_what_was_done_about_the_daemon_and_the_log() {
        let e = ExperimentFailed {
            error: ExperimentError::Interrupted("SIGINT".into()),
            daemon: DaemonLeft::Stopped,
            files: vec!["a.mcap".into(), "b.mcap".into()],
        };
        assert_eq!(
            e.to_string(),
            "interrupted by SIGINT; msmd stopped (mode off, 0 A); partial log: a.mcap, b.mcap"
        );
        let e = ExperimentFailed {
            error: ExperimentError::ReferenceChanged {
                now: "step value=3e-1".into(),
                step: "ramp to 1.000 A at 1 A/s".into(),
            },
            daemon: DaemonLeft::ToTheOtherClient,
            files: vec![],
        };
        let t = e.to_string();
        assert!(t.contains("reference changed to `step value=3e-1`"), "{t}");
        assert!(
            t.ends_with("; the daemon is left as the other client set it"),
            "{t}"
        );
        let e = ExperimentFailed {
            error: ExperimentError::RecordingStopped(Some("recording stopped: disk full".into())),
            daemon: DaemonLeft::Untouched,
            files: vec![],
        };
        assert_eq!(
            e.to_string(),
            "the daemon stopped recording during the experiment: recording stopped: disk full"
        );
    }
}
