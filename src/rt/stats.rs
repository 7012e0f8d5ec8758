//! Timing statistics kept by the control thread without allocation or locks: a
//! log-linear histogram of atomic buckets (≤ 1.6 % relative resolution), written by
//! one thread, read by any.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

const SUB_BITS: u32 = 6;
const SUB: u64 = 1 << SUB_BITS;
/// Covers 0 ns .. 2^40 ns (18 minutes).
const BUCKETS: usize = (SUB as usize) * (40 - SUB_BITS as usize + 1);

pub struct Histogram {
    counts: Box<[AtomicU64]>,
    total: AtomicU64,
    max: AtomicU64,
}

/// Percentiles in microseconds, as `status` reports them.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

fn bucket_of(ns: u64) -> usize {
    if ns < SUB {
        return ns as usize;
    }
    let e = 63 - ns.leading_zeros();
    let shift = e - SUB_BITS;
    let sub = (ns >> shift) & (SUB - 1);
    let idx = (SUB + (shift as u64) * SUB + sub) as usize;
    idx.min(BUCKETS - 1)
}

/// The middle of a bucket, ns.
fn value_of(bucket: usize) -> f64 {
    let b = bucket as u64;
    if b < SUB {
        return b as f64;
    }
    let shift = (b - SUB) / SUB;
    let sub = (b - SUB) % SUB;
    let lo = (SUB + sub) << shift;
    lo as f64 + ((1u64 << shift) as f64 - 1.0) / 2.0
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl Histogram {
    pub fn new() -> Self {
        Self {
            counts: (0..BUCKETS).map(|_| AtomicU64::new(0)).collect(),
            total: AtomicU64::new(0),
            max: AtomicU64::new(0),
        }
    }

    /// Record one value, ns. Wait-free.
    #[inline]
    pub fn record(&self, ns: u64) {
        self.counts[bucket_of(ns)].fetch_add(1, Relaxed);
        self.total.fetch_add(1, Relaxed);
        if ns > self.max.load(Relaxed) {
            self.max.store(ns, Relaxed);
        }
    }

    pub fn count(&self) -> u64 {
        self.total.load(Relaxed)
    }

    pub fn max_ns(&self) -> u64 {
        self.max.load(Relaxed)
    }

    /// The value below which a fraction `q` of the records lie, ns.
    pub fn quantile_ns(&self, q: f64) -> f64 {
        let total = self.count();
        if total == 0 {
            return 0.0;
        }
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c.load(Relaxed);
            if seen >= rank {
                return value_of(i).min(self.max_ns() as f64);
            }
        }
        self.max_ns() as f64
    }

    pub fn percentiles_us(&self) -> Percentiles {
        Percentiles {
            p50: self.quantile_ns(0.5) / 1e3,
            p99: self.quantile_ns(0.99) / 1e3,
            p999: self.quantile_ns(0.999) / 1e3,
            max: self.max_ns() as f64 / 1e3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_within_the_bucket_resolution() {
        let h = Histogram::new();
        for v in 1..=100_000u64 {
            h.record(v * 10);
        }
        for (q, expect) in [(0.5, 500_000.0), (0.99, 990_000.0), (0.999, 999_000.0)] {
            let got = h.quantile_ns(q);
            assert!((got - expect).abs() / expect < 0.016, "q={q}: {got}");
        }
        assert_eq!(h.max_ns(), 1_000_000);
        for ns in [0u64, 1, 63, 64, 65, 1000, 123_456_789] {
            let v = value_of(bucket_of(ns));
            assert!(
                (v - ns as f64).abs() <= ns as f64 / 64.0 + 0.5,
                "{ns} → {v}"
            );
        }
    }
}
