//! The tracking error against the true position, estimated from the noisy sensor
//! (docs/control.md §9, "Gains from the rig").
//!
//! A closed loop measures y = x + n, and the error it can log is e_y = x* − y =
//! e − n, with e = x* − x the error that matters. For white sensor noise n and a loop
//! that cannot react to a reading within the cycle it is taken (the plant delays the
//! command by at least one period), e at cycle k depends on n only up to cycle k − 1,
//! so E[e_y²] = E[e²] + σ², and E[e²] = E[e_y²] − σ². Taken over the whole band this is
//! hopeless in a few seconds of data: the fluctuation of the noise's own mean square,
//! σ²·√(2/N), is as large as the error sought (8 µm of noise is 64 µm², a 1 µm error
//! 1 µm²). Nearly all of e lies below a band B — the loop's bandwidth and the
//! reference's first harmonics — and there the relation holds as well, because the
//! loop's complementary sensitivity T, through which n enters x, vanishes above B
//! (∫ Re T = 0 over the whole band, T's value at zero lag). So:
//!
//! ```text
//! ê² = mean((h ∗ e_y)²) − σ̂² Σ h_k²,    σ̂² = mean((Δe_y)²) / 2
//! ```
//!
//! with h a linear-phase low-pass FIR of band B (Blackman-windowed sinc, unit DC gain)
//! and σ̂² the noise variance from the first differences (the error itself moves by
//! far less than the noise from one sample to the next). The variance of ê² is then
//! that of the noise inside B only, σ²·Σh²/√(B·duration), a fraction of the raw one.
//! Checked against the mock rig's true position in `tests/commission.rs`.

/// The half-length M of the FIR of band `band_hz` at `rate_hz` (2M + 1 taps): five
/// samples per period of the band's edge, which puts the Blackman window's transition
/// (about 5.5 rate / (2M + 1)) at about half the band.
fn half_length(rate_hz: f64, band_hz: f64) -> usize {
    (5.0 * rate_hz / band_hz).ceil() as usize
}

/// The low-pass FIR of band `band_hz` at `rate_hz`: Blackman-windowed sinc, Σh = 1.
pub fn low_pass_fir(rate_hz: f64, band_hz: f64) -> Vec<f64> {
    let m = half_length(rate_hz, band_hz);
    let fc = band_hz / rate_hz;
    let n = 2 * m + 1;
    let mut h: Vec<f64> = (0..n)
        .map(|k| {
            let x = k as f64 - m as f64;
            let sinc = if x == 0.0 {
                2.0 * fc
            } else {
                (2.0 * std::f64::consts::PI * fc * x).sin() / (std::f64::consts::PI * x)
            };
            let phase = 2.0 * std::f64::consts::PI * k as f64 / (n - 1) as f64;
            sinc * (0.42 - 0.5 * phase.cos() + 0.08 * (2.0 * phase).cos())
        })
        .collect();
    let sum: f64 = h.iter().sum();
    for v in &mut h {
        *v /= sum;
    }
    h
}

/// What [`estimate`] found.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TrueErrorEstimate {
    /// The estimated RMS of x* − x over the scored samples, m (0 when the noise's share
    /// exceeds the measured band power, which then says the error is below what the
    /// data can resolve).
    pub rms_m: f64,
    /// The sensor noise's standard deviation σ̂, m.
    pub noise_m: f64,
    /// The band B, Hz.
    pub band_hz: f64,
}

/// Why there is no estimate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrueErrorError {
    #[error("the band {band_hz} Hz must be above 0 and below half the rate {rate_hz} Hz")]
    Band { band_hz: f64, rate_hz: f64 },
    #[error("{before} samples before the scored ones and {after} after: the band's filter needs {need} on each side")]
    Reach {
        before: usize,
        after: usize,
        need: usize,
    },
    #[error("fewer than two samples scored")]
    TooFew,
    #[error("sample {0} of the measured error is not a finite number")]
    NotFinite(usize),
}

/// Estimate the RMS of the true error over `errors[scored]` from the measured errors
/// `errors` (x* − y, m, at `rate_hz`), in the band `band_hz`. The filter is centred (no
/// delay): it reads [`fir_reach`] samples before and after the scored ones, which
/// `errors` must hold (a run's unscored first period, what follows the scored span).
pub fn estimate(
    errors: &[f64],
    scored: std::ops::Range<usize>,
    rate_hz: f64,
    band_hz: f64,
) -> Result<TrueErrorEstimate, TrueErrorError> {
    if !(band_hz > 0.0 && band_hz < rate_hz / 2.0) {
        return Err(TrueErrorError::Band { band_hz, rate_hz });
    }
    let m = fir_reach(rate_hz, band_hz);
    if scored.start < m || scored.end + m > errors.len() {
        return Err(TrueErrorError::Reach {
            before: scored.start,
            after: errors.len().saturating_sub(scored.end),
            need: m,
        });
    }
    if scored.len() < 2 {
        return Err(TrueErrorError::TooFew);
    }
    let span = &errors[scored.start - m..scored.end + m];
    if let Some(i) = span.iter().position(|e| !e.is_finite()) {
        return Err(TrueErrorError::NotFinite(scored.start - m + i));
    }
    let h = low_pass_fir(rate_hz, band_hz);
    let inside = &errors[scored.clone()];
    let diff: f64 = inside.windows(2).map(|w| (w[1] - w[0]).powi(2)).sum();
    let noise_var = diff / (2.0 * (inside.len() - 1) as f64);
    let band: f64 = span
        .windows(h.len())
        .map(|w| w.iter().zip(&h).map(|(e, h)| e * h).sum::<f64>().powi(2))
        .sum::<f64>()
        / inside.len() as f64;
    let h2: f64 = h.iter().map(|v| v * v).sum();
    Ok(TrueErrorEstimate {
        rms_m: (band - noise_var * h2).max(0.0).sqrt(),
        noise_m: noise_var.sqrt(),
        band_hz,
    })
}

/// Samples the estimate's filter reads on each side of a scored one.
pub fn fir_reach(rate_hz: f64, band_hz: f64) -> usize {
    half_length(rate_hz, band_hz)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn the_filter_passes_its_band_and_stops_above_it() {
        let h = low_pass_fir(2000.0, 50.0);
        let gain = |f: f64| {
            let (mut re, mut im) = (0.0, 0.0);
            for (k, v) in h.iter().enumerate() {
                let w = 2.0 * std::f64::consts::PI * f / 2000.0 * k as f64;
                re += v * w.cos();
                im -= v * w.sin();
            }
            re.hypot(im)
        };
        assert!((gain(0.0) - 1.0).abs() < 1e-12);
        for f in [1.0, 5.0, 10.0, 25.0] {
            assert!((gain(f) - 1.0).abs() < 2e-3, "{f} Hz: {}", gain(f));
        }
        for f in [80.0, 150.0, 500.0, 999.0] {
            assert!(gain(f) < 2e-3, "{f} Hz: {}", gain(f));
        }
    }

    /// A known error (a few harmonics of 1 Hz) under white noise 8 µm, 8 to 16 times its
    /// size: the estimate finds its mean square within four standard deviations of the
    /// noise inside the band, σ²·Σh²/√(B·duration); the raw mean square is all noise.
    #[test]
    fn finds_a_small_error_under_white_noise() {
        let (rate, band, sigma) = (2000.0, 50.0, 8e-6);
        let h2: f64 = low_pass_fir(rate, band).iter().map(|v| v * v).sum();
        for (amp, seed) in [(1e-6, 1u64), (0.5e-6, 2), (2e-6, 3)] {
            let mut rng = Rng::new(seed);
            let (n, from) = (42_000, 2000);
            let (mut errors, mut truth) = (Vec::new(), Vec::new());
            for k in 0..n {
                let w = 2.0 * std::f64::consts::PI * k as f64 / rate;
                let e = amp * (w.sin() + 0.5 * (3.0 * w).cos() + 0.3 * (7.0 * w + 1.0).sin());
                truth.push(e);
                errors.push(e - sigma * rng.gaussian());
            }
            let est = estimate(&errors, from..n - from, rate, band).unwrap();
            let ms = |v: &[f64]| v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64;
            let true_ms = ms(&truth[from..n - from]);
            let duration = (n - 2 * from) as f64 / rate;
            let sd = sigma * sigma * h2 / (band * duration).sqrt();
            assert!(
                (est.rms_m.powi(2) - true_ms).abs() < 4.0 * sd,
                "amplitude {amp}: estimate {} against {} (sd of the mean square {sd})",
                est.rms_m,
                true_ms.sqrt()
            );
            assert!(
                (est.noise_m - sigma).abs() < 0.02 * sigma,
                "{}",
                est.noise_m
            );
            assert!(ms(&errors[from..n - from]) > 10.0 * true_ms);
        }
    }

    #[test]
    fn bad_input_is_refused_by_name() {
        let e = vec![0.0; 3000];
        assert_eq!(fir_reach(2000.0, 50.0), 200);
        assert_eq!(
            estimate(&e, 100..2000, 2000.0, 50.0),
            Err(TrueErrorError::Reach {
                before: 100,
                after: 1000,
                need: 200
            })
        );
        assert!(matches!(
            estimate(&e, 300..2900, 2000.0, 50.0),
            Err(TrueErrorError::Reach { after: 100, .. })
        ));
        assert!(matches!(
            estimate(&e, 500..2000, 2000.0, 1000.0),
            Err(TrueErrorError::Band { .. })
        ));
        let mut bad = e.clone();
        bad[2100] = f64::NAN;
        assert_eq!(
            estimate(&bad, 500..2000, 2000.0, 50.0),
            Err(TrueErrorError::NotFinite(2100))
        );
        assert_eq!(
            estimate(&e, 500..501, 2000.0, 50.0),
            Err(TrueErrorError::TooFew)
        );
        assert_eq!(estimate(&e, 500..2000, 2000.0, 50.0).unwrap().rms_m, 0.0);
    }
}
