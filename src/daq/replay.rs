//! The replay backend: a recorded run's readings handed back to the control loop
//! cycle by cycle, so `replay --resim` (docs/cli.md) runs the daemon's own
//! [`crate::rt::ControlLoop`] on a log instead of re-implementing it. It stands in
//! for the backend the log was recorded with: that backend's clocking and its
//! fault rule ([`Daq::safe_after_faults`], docs/daq.md "Faults and the safe state").
//! The driver pushes each cycle's [`Recorded`] through a [`ReplayFeed`] before it
//! runs the cycle.

use super::{Clocking, Daq, DaqCounters, DaqError, DaqFault};
use crate::config::Config;

/// One cycle of the recording, as the loop saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recorded {
    /// The reading, m, or the fault that took its place.
    pub read: Result<f64, DaqFault>,
    /// The cycle's write failed (a flagged cycle that was no read fault).
    pub write_fault: bool,
}

/// The driver's end: the readings the loop will read, in cycle order.
pub struct ReplayFeed(rtrb::Producer<Recorded>);

/// Why a reading could not be queued.
#[derive(Debug, thiserror::Error)]
#[error("the replay backend still holds {0} unread cycles: feed one cycle, then run it")]
pub struct FeedFull(usize);

impl ReplayFeed {
    /// Queue the next cycle's reading.
    pub fn push(&mut self, r: Recorded) -> Result<(), FeedFull> {
        let queued = self.0.buffer().capacity() - self.0.slots();
        self.0.push(r).map_err(|_| FeedFull(queued))
    }
}

/// How many cycles may be fed ahead of the loop.
const FEED_AHEAD: usize = 4;

pub struct ReplayDaq {
    feed: rtrb::Consumer<Recorded>,
    write_fault: bool,
    clocking: Clocking,
    safe_after: u32,
    counters: DaqCounters,
}

impl ReplayDaq {
    /// The stand-in for the backend `cfg.daq.backend` names (built, never started:
    /// only its clocking and fault rule are taken), and its feed.
    pub fn new(cfg: &Config) -> Result<(Self, ReplayFeed), DaqError> {
        let recorded = super::open(cfg)?;
        let (tx, rx) = rtrb::RingBuffer::new(FEED_AHEAD);
        let daq = Self {
            feed: rx,
            write_fault: false,
            clocking: recorded.clocking(),
            safe_after: recorded.safe_after_faults(),
            counters: DaqCounters::default(),
        };
        Ok((daq, ReplayFeed(tx)))
    }
}

impl Daq for ReplayDaq {
    fn name(&self) -> &'static str {
        "replay"
    }

    fn clocking(&self) -> Clocking {
        self.clocking
    }

    fn safe_after_faults(&self) -> u32 {
        self.safe_after
    }

    fn start(&mut self) -> Result<(), DaqError> {
        Ok(())
    }

    /// The fed reading; a cycle nobody fed is a disconnect (the recording ended).
    fn read(&mut self) -> Result<f64, DaqFault> {
        let r = self.feed.pop().unwrap_or(Recorded {
            read: Err(DaqFault::Disconnected),
            write_fault: false,
        });
        self.write_fault = r.write_fault;
        if r.read.is_err() {
            self.counters.faults += 1;
        }
        r.read
    }

    fn write(&mut self, _current: f64) -> Result<(), DaqFault> {
        if std::mem::take(&mut self.write_fault) {
            self.counters.faults += 1;
            return Err(DaqFault::Disconnected);
        }
        Ok(())
    }

    fn safe(&mut self) {}

    fn stop(&mut self) {}

    fn counters(&self) -> DaqCounters {
        self.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Backend;

    #[test]
    fn it_takes_the_recorded_backends_fault_rule_and_plays_the_feed_in_order() {
        let mut cfg = Config::default();
        cfg.daq.backend = Backend::Serial;
        cfg.daq.serial.safe_after_timeouts = 7;
        let (mut daq, mut feed) = ReplayDaq::new(&cfg).unwrap();
        assert_eq!(daq.safe_after_faults(), 7);
        assert_eq!(daq.clocking(), Clocking::Device);
        let mock = ReplayDaq::new(&Config::default()).unwrap().0;
        assert_eq!(
            mock.safe_after_faults(),
            crate::daq::mock::MockDaq::new(&Config::default()).safe_after_faults()
        );
        feed.push(Recorded {
            read: Ok(1e-4),
            write_fault: false,
        })
        .unwrap();
        feed.push(Recorded {
            read: Err(DaqFault::FrameLoss),
            write_fault: false,
        })
        .unwrap();
        feed.push(Recorded {
            read: Ok(2e-4),
            write_fault: true,
        })
        .unwrap();
        assert_eq!(daq.read(), Ok(1e-4));
        assert_eq!(daq.write(1.0), Ok(()));
        assert_eq!(daq.read(), Err(DaqFault::FrameLoss));
        assert_eq!(daq.read(), Ok(2e-4));
        assert!(daq.write(1.0).is_err());
        assert_eq!(daq.read(), Err(DaqFault::Disconnected), "nothing fed");
        assert_eq!(daq.counters().faults, 3);
        for _ in 0..FEED_AHEAD {
            feed.push(Recorded {
                read: Ok(0.0),
                write_fault: false,
            })
            .unwrap();
        }
        let e = feed
            .push(Recorded {
                read: Ok(0.0),
                write_fault: false,
            })
            .unwrap_err();
        assert!(e.to_string().contains("4 unread cycles"), "{e}");
    }
}
