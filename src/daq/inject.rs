//! Fault injection for the daemon's own tests of its exit paths (docs/service.md,
//! "How msmd ends"): `MSMD_FAULT_INJECT=panic-control:N` wraps the configured
//! backend so that the control thread panics in its N-th read, the way a bug in a
//! backend or in the controller would. Nothing is wrapped unless the variable is set.

use super::{Clocking, Daq, DaqCounters, DaqError, DaqFault, EmergencyZero};

/// The configured backend, panicking in its `reads`-th read.
pub struct PanicOnRead {
    inner: Box<dyn Daq>,
    reads_left: u64,
}

impl PanicOnRead {
    pub fn new(inner: Box<dyn Daq>, reads: u64) -> Self {
        Self {
            inner,
            reads_left: reads.max(1),
        }
    }
}

impl Daq for PanicOnRead {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn clocking(&self) -> Clocking {
        self.inner.clocking()
    }
    fn safe_after_faults(&self) -> u32 {
        self.inner.safe_after_faults()
    }
    fn start(&mut self) -> Result<(), DaqError> {
        self.inner.start()
    }
    fn read(&mut self) -> Result<f64, DaqFault> {
        self.reads_left -= 1;
        if self.reads_left == 0 {
            panic!("injected fault: panic in the control thread (MSMD_FAULT_INJECT)");
        }
        self.inner.read()
    }
    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        self.inner.write(current)
    }
    fn safe(&mut self) {
        self.inner.safe()
    }
    fn stop(&mut self) {
        self.inner.stop()
    }
    fn counters(&self) -> DaqCounters {
        self.inner.counters()
    }
    fn emergency_zero(&self) -> Option<EmergencyZero> {
        self.inner.emergency_zero()
    }
    fn true_position(&self) -> Option<f64> {
        self.inner.true_position()
    }
}

/// Why `MSMD_FAULT_INJECT` was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InjectionError {
    #[error("MSMD_FAULT_INJECT=`{0}`: expected panic-control:N or panic-server:MS")]
    Form(String),
    #[error("MSMD_FAULT_INJECT=`{text}`: `{number}` is not a whole number")]
    Number { text: String, number: String },
    #[error("MSMD_FAULT_INJECT=`{text}`: unknown fault `{kind}` (panic-control, panic-server)")]
    Kind { text: String, kind: String },
}

/// What `MSMD_FAULT_INJECT` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Injection {
    /// Panic in the control thread at its N-th DAQ read.
    PanicControl(u64),
    /// Panic in a task of the socket server's runtime after N ms.
    PanicServer(u64),
}

impl Injection {
    /// Parse `panic-control:N` or `panic-server:MS`.
    pub fn parse(text: &str) -> Result<Self, InjectionError> {
        let (kind, n) = text
            .split_once(':')
            .ok_or_else(|| InjectionError::Form(text.into()))?;
        let n: u64 = n.parse().map_err(|_| InjectionError::Number {
            text: text.into(),
            number: n.into(),
        })?;
        match kind {
            "panic-control" => Ok(Injection::PanicControl(n)),
            "panic-server" => Ok(Injection::PanicServer(n)),
            other => Err(InjectionError::Kind {
                text: text.into(),
                kind: other.into(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn injections_parse_and_bad_ones_say_what_is_wrong() {
        assert_eq!(
            Injection::parse("panic-control:5"),
            Ok(Injection::PanicControl(5))
        );
        assert_eq!(
            Injection::parse("panic-server:200"),
            Ok(Injection::PanicServer(200))
        );
        assert!(matches!(
            Injection::parse("panic-control"),
            Err(InjectionError::Form(_))
        ));
        assert!(matches!(
            Injection::parse("panic-control:soon"),
            Err(InjectionError::Number { .. })
        ));
        let e = Injection::parse("hang:1").unwrap_err();
        assert!(matches!(e, InjectionError::Kind { .. }));
        assert!(e.to_string().contains("unknown fault `hang`"), "{e}");
    }
}
