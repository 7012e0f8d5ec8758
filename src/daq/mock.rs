//! The mock backend: the mock rig of docs/control.md §5, host-clocked, in real time.

use super::{Clocking, Daq, DaqCounters, DaqError, DaqFault};
use crate::config::Config;
use crate::model::MockRig;

pub struct MockDaq {
    rig: MockRig,
    counters: DaqCounters,
}

impl MockDaq {
    pub fn new(cfg: &Config) -> Self {
        Self {
            rig: MockRig::new(&cfg.model, &cfg.daq.mock, cfg.loop_.rate_hz),
            counters: DaqCounters::default(),
        }
    }
}

impl Daq for MockDaq {
    fn name(&self) -> &'static str {
        "mock"
    }

    fn clocking(&self) -> Clocking {
        Clocking::Host
    }

    fn safe_after_faults(&self) -> u32 {
        // 10 ms at the default rate.
        20
    }

    fn start(&mut self) -> Result<(), DaqError> {
        Ok(())
    }

    fn read(&mut self) -> Result<f64, DaqFault> {
        self.rig.read().map_err(|_| {
            self.counters.faults += 1;
            DaqFault::Dropout
        })
    }

    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        self.rig.apply(current);
        Ok(())
    }

    fn safe(&mut self) {}

    fn stop(&mut self) {}

    fn counters(&self) -> DaqCounters {
        self.counters
    }

    fn true_position(&self) -> Option<f64> {
        Some(self.rig.true_position())
    }
}
