//! Link quality of the serial backend: how many of the last [`WINDOW`] frames of the
//! exchange were lost or damaged. The basis of the `daq.serial.max_frame_loss` safe
//! state, which catches a link that still delivers most samples but is unfit to
//! close a loop over (EMI, a loose connector), where the consecutive-timeout rule
//! would only trip by chance.

/// Frames remembered.
pub const WINDOW: u32 = 64;

/// The last [`WINDOW`] frames, one bit each, newest in bit 0 (1 = lost or damaged).
/// Fixed size, no allocation: updated on the control thread every cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkQuality {
    history: u64,
}

impl LinkQuality {
    /// A SAMPLE arrived intact after `lost` missing ones (its seq gap).
    pub fn received(&mut self, lost: u32) {
        self.push_bad(lost);
        self.history <<= 1;
    }

    /// One frame lost in the other direction (the device flagged a damaged COMMAND).
    pub fn damaged(&mut self) {
        self.push_bad(1);
    }

    /// Lost or damaged frames among the last [`WINDOW`].
    pub fn lost(&self) -> u32 {
        self.history.count_ones()
    }

    /// Forget the history (a new connection).
    pub fn reset(&mut self) {
        self.history = 0;
    }

    fn push_bad(&mut self, n: u32) {
        self.history = if n >= WINDOW {
            u64::MAX
        } else if n == 0 {
            self.history
        } else {
            (self.history << n) | ((1u64 << n) - 1)
        };
    }
}

/// Lost frames of the last [`WINDOW`] at which the loop goes to its safe state for
/// `max_frame_loss` (a fraction, 0 < f ≤ 1): `ceil(f · WINDOW)`, at least 1.
pub fn loss_limit(max_frame_loss: f64) -> u32 {
    ((max_frame_loss * WINDOW as f64).ceil() as u32).clamp(1, WINDOW)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_gaps_and_damage_and_forgets_after_the_window() {
        let mut q = LinkQuality::default();
        q.received(0);
        assert_eq!(q.lost(), 0);
        q.received(3);
        q.damaged();
        assert_eq!(q.lost(), 4);
        for _ in 0..WINDOW - 5 {
            q.received(0);
        }
        assert_eq!(q.lost(), 4, "still inside the window");
        q.received(0);
        assert_eq!(q.lost(), 3, "the oldest bad frame left the window");
        q.received(1000);
        assert_eq!(q.lost(), WINDOW - 1, "a long gap fills the window");
        q.reset();
        assert_eq!(q.lost(), 0);
    }

    #[test]
    fn the_limit_rounds_up_and_stays_in_the_window() {
        assert_eq!(loss_limit(0.25), 16);
        assert_eq!(loss_limit(0.2), 13);
        assert_eq!(loss_limit(1e-9), 1);
        assert_eq!(loss_limit(1.0), WINDOW);
    }
}
