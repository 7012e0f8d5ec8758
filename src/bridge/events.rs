//! Events the bridge derives from the sample stream. The daemon's socket streams samples,
//! not its `/msm/event` records (those are in the MCAP), so the live `/msm/event` carries
//! what the samples show: mode changes, the safe state entered and left, DAQ fault runs,
//! overruns (summarised once a second) and cycles lost between the daemon and the bridge.

use crate::control::flags;
use crate::log::schema::Level;
use crate::sample::Sample;

/// One derived event.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    pub level: Level,
    /// The `event` field: `mode`, `safe_state`, `safe_state_left`, `daq_fault`,
    /// `daq_recovered`, `overruns`, `samples_lost`.
    pub kind: &'static str,
    pub seq: u64,
    pub message: String,
    /// Cycles concerned (lost samples, overruns, fault cycles), else 0.
    pub count: u64,
    /// First and last cycle concerned, for lost samples and overruns.
    pub cycles: Option<(u64, u64)>,
}

/// Follows the samples one by one.
pub struct EventDeriver {
    /// Expected seq step (loop rate / stream rate).
    every: u64,
    loop_rate_hz: f64,
    last: Option<Sample>,
    fault_since: Option<u64>,
    /// Overruns seen since the last summary: count, first and last cycle.
    overruns: Option<(u64, u64, u64)>,
}

impl EventDeriver {
    pub fn new(every: u64, loop_rate_hz: f64) -> EventDeriver {
        EventDeriver {
            every: every.max(1),
            loop_rate_hz,
            last: None,
            fault_since: None,
            overruns: None,
        }
    }

    /// Forget the previous sample (a new subscription starts anywhere).
    pub fn reset(&mut self) {
        self.last = None;
        self.fault_since = None;
    }

    pub fn observe(&mut self, s: &Sample) -> Vec<Event> {
        let mut out = Vec::new();
        let ev = |level, kind, message: String, count| Event {
            level,
            kind,
            seq: s.seq,
            message,
            count,
            cycles: None,
        };
        if s.flags & flags::OVERRUN != 0 {
            let o = self.overruns.get_or_insert((0, s.seq, s.seq));
            o.0 += 1;
            o.2 = s.seq;
        }
        let Some(prev) = self.last.replace(*s) else {
            if s.flags & flags::SAFE_STATE != 0 {
                out.push(ev(
                    Level::Warning,
                    "safe_state",
                    format!("in the safe state at cycle {}", s.seq),
                    0,
                ));
            }
            if s.flags & flags::DAQ_FAULT != 0 {
                self.fault_since = Some(s.seq);
            }
            return out;
        };
        if s.seq <= prev.seq {
            // The daemon restarted (its cycles count from 0 again).
            out.push(ev(
                Level::Info,
                "restarted",
                format!("msmd's loop restarted: cycle {} after {}", s.seq, prev.seq),
                0,
            ));
        } else if s.seq - prev.seq > self.every {
            let lost = (s.seq - prev.seq) / self.every - 1;
            let (first, last) = (prev.seq + self.every, s.seq - self.every);
            out.push(Event {
                cycles: Some((first, last)),
                ..ev(
                    Level::Warning,
                    "samples_lost",
                    format!(
                        "msmd's socket stream lost {lost} samples before the bridge (cycles \
                         {first}..{last}; the daemon drops for a subscriber that falls behind)"
                    ),
                    lost,
                )
            });
        }
        if s.mode != prev.mode {
            out.push(ev(
                Level::Info,
                "mode",
                format!("mode {} → {} at cycle {}", prev.mode, s.mode, s.seq),
                0,
            ));
        }
        let rose = |f: u8| s.flags & f != 0 && prev.flags & f == 0;
        let fell = |f: u8| s.flags & f == 0 && prev.flags & f != 0;
        if rose(flags::SAFE_STATE) {
            out.push(ev(
                Level::Warning,
                "safe_state",
                format!("safe state entered at cycle {}", s.seq),
                0,
            ));
        }
        if fell(flags::SAFE_STATE) {
            out.push(ev(
                Level::Info,
                "safe_state_left",
                format!("safe state left at cycle {}", s.seq),
                0,
            ));
        }
        if rose(flags::DAQ_FAULT) {
            self.fault_since = Some(s.seq);
            out.push(ev(
                Level::Warning,
                "daq_fault",
                format!("DAQ fault at cycle {}", s.seq),
                0,
            ));
        }
        if fell(flags::DAQ_FAULT) {
            let n = self.fault_since.take().map_or(0, |f| s.seq - f);
            out.push(ev(
                Level::Info,
                "daq_recovered",
                format!(
                    "DAQ delivers again at cycle {} after {n} faulty cycles",
                    s.seq
                ),
                n,
            ));
        }
        out
    }

    /// The overruns seen since the last call, as one event (called about once a second or
    /// more often; a summary covers at least one second of cycles).
    pub fn flush_overruns(&mut self) -> Option<Event> {
        let (n, first, last) = self.overruns?;
        let now = self.last.map_or(last, |s| s.seq);
        if (now - first) as f64 <= self.loop_rate_hz {
            return None;
        }
        self.overruns = None;
        Some(Event {
            level: Level::Warning,
            kind: "overruns",
            seq: last,
            message: format!("{n} overruns in cycles {first}..{last}"),
            count: n,
            cycles: Some((first, last)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Mode;

    fn s(seq: u64, mode: Mode, fl: u8) -> Sample {
        Sample {
            seq,
            mode,
            flags: fl,
            ..Sample::default()
        }
    }

    #[test]
    fn mode_changes_faults_safe_state_and_gaps_become_events() {
        let mut d = EventDeriver::new(1, 2000.0);
        assert!(d.observe(&s(10, Mode::Pi, 0)).is_empty());
        assert!(d.observe(&s(11, Mode::Pi, 0)).is_empty());
        let e = d.observe(&s(12, Mode::TwoDof, 0));
        assert_eq!(e.len(), 1);
        assert_eq!(e[0].kind, "mode");
        assert!(e[0].message.contains("pi → 2dof"), "{}", e[0].message);
        let e = d.observe(&s(15, Mode::TwoDof, flags::DAQ_FAULT));
        assert_eq!(e[0].kind, "samples_lost");
        assert_eq!(e[0].count, 2);
        assert_eq!(e[0].cycles, Some((13, 14)));
        assert_eq!(e[1].kind, "daq_fault");
        let e = d.observe(&s(16, Mode::Off, flags::SAFE_STATE));
        let kinds: Vec<_> = e.iter().map(|e| e.kind).collect();
        assert_eq!(kinds, ["mode", "safe_state", "daq_recovered"]);
        assert_eq!(e[2].count, 1);
        let e = d.observe(&s(17, Mode::Off, 0));
        assert_eq!(e[0].kind, "safe_state_left");
        let e = d.observe(&s(3, Mode::Off, 0));
        assert_eq!(e[0].kind, "restarted");
    }

    #[test]
    fn decimated_streams_are_not_gaps_and_overruns_are_summarised() {
        let mut d = EventDeriver::new(4, 2000.0);
        for k in 0..1000u64 {
            let fl = if k % 100 == 0 { flags::OVERRUN } else { 0 };
            assert!(
                d.observe(&s(k * 4, Mode::Pi, fl)).is_empty(),
                "cycle {}",
                k * 4
            );
        }
        let e = d.flush_overruns().expect("a summary past one second");
        assert_eq!(e.count, 10);
        assert!(d.flush_overruns().is_none());
        let e = d.observe(&s(4000 + 12, Mode::Pi, 0));
        assert_eq!(e[0].count, 3, "{:?}", e); // 4000, 4004 and 4008
    }
}
