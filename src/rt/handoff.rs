//! Handing a heap object (a trajectory table, a hysteresis model) to the control thread
//! and getting the one it replaces back, without the control thread ever allocating,
//! freeing, locking or waiting. `T` may be unsized: a `Box<[f64]>` of weights is sent as
//! `handoff::<[f64]>`.
//!
//! The sending side builds the new object (allocating as it likes) and pushes its `Box`
//! into a wait-free ring. The control thread, between two cycles, takes it and pushes
//! the object it replaces into a second ring, from which the sending side drops it. The
//! control thread only takes a new object when the return ring has room for the old
//! one, so it never has to free one itself: a full return ring defers the swap by a
//! cycle (the sender empties it on every send and [`HandoffSender::reclaim`]).

use rtrb::{Consumer, Producer, RingBuffer};

/// The non-real-time end: sends new objects, drops the retired ones.
pub struct HandoffSender<T: ?Sized> {
    to_loop: Producer<Box<T>>,
    retired: Consumer<Box<T>>,
}

/// The control thread's end: takes a new object, hands back the one it replaced.
pub struct HandoffReceiver<T: ?Sized> {
    from_sender: Consumer<Box<T>>,
    to_retire: Producer<Box<T>>,
}

/// A sender and a receiver with room for `capacity` objects in flight each way.
pub fn handoff<T: ?Sized>(capacity: usize) -> (HandoffSender<T>, HandoffReceiver<T>) {
    let capacity = capacity.max(1);
    let (to_loop, from_sender) = RingBuffer::new(capacity);
    let (to_retire, retired) = RingBuffer::new(capacity);
    (
        HandoffSender { to_loop, retired },
        HandoffReceiver {
            from_sender,
            to_retire,
        },
    )
}

/// The ring to the control thread is full: the object comes back unsent.
#[derive(Debug)]
pub struct HandoffFull<T: ?Sized>(pub Box<T>);

impl<T: ?Sized> HandoffSender<T> {
    /// Queue `object` for the control thread (it takes effect at the next cycle boundary
    /// at which the loop calls [`HandoffReceiver::take`]). Drops the retired objects first.
    pub fn send(&mut self, object: Box<T>) -> Result<(), HandoffFull<T>> {
        self.reclaim();
        self.to_loop.push(object).map_err(|e| match e {
            rtrb::PushError::Full(b) => HandoffFull(b),
        })
    }

    /// Drop the objects the control thread has replaced; returns how many.
    pub fn reclaim(&mut self) -> usize {
        let mut n = 0;
        while self.retired.pop().is_ok() {
            n += 1;
        }
        n
    }

    /// Objects sent and not yet taken by the control thread.
    pub fn pending(&self) -> usize {
        self.to_loop.buffer().capacity() - self.to_loop.slots()
    }
}

impl<T: ?Sized> HandoffReceiver<T> {
    /// Swap `current` for the newest object sent, if any (older ones in the ring are
    /// retired unseen: the newest wins). Wait-free; never allocates or frees. Returns
    /// whether `current` changed. A full return ring defers the swap (it stays queued).
    pub fn take(&mut self, current: &mut Box<T>) -> bool {
        let mut changed = false;
        while self.to_retire.slots() > 0 {
            let Ok(mut next) = self.from_sender.pop() else {
                break;
            };
            std::mem::swap(current, &mut next);
            // Room was checked above and only this thread pushes: this cannot fail.
            if let Err(rtrb::PushError::Full(lost)) = self.to_retire.push(next) {
                std::mem::forget(lost);
            }
            changed = true;
        }
        changed
    }

    /// Whether an object is waiting.
    pub fn has_pending(&self) -> bool {
        self.from_sender.slots() > 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_object_wins_and_the_old_ones_come_back() {
        let (mut tx, mut rx) = handoff::<u32>(4);
        let mut current = Box::new(0);
        assert!(!rx.take(&mut current));
        tx.send(Box::new(1)).unwrap();
        tx.send(Box::new(2)).unwrap();
        assert_eq!(tx.pending(), 2);
        assert!(rx.take(&mut current));
        assert_eq!(*current, 2);
        assert_eq!(tx.reclaim(), 2, "the initial object and the skipped one");
        assert_eq!(tx.pending(), 0);
    }

    #[test]
    fn a_full_return_ring_defers_the_swap_instead_of_freeing_on_the_loop() {
        let (mut tx, mut rx) = handoff::<u32>(1);
        let mut current = Box::new(0);
        tx.send(Box::new(1)).unwrap();
        assert!(rx.take(&mut current));
        // The retired 0 is still in the return ring: push 2 without reclaiming.
        tx.to_loop.push(Box::new(2)).unwrap();
        assert!(!rx.take(&mut current), "no room to hand 1 back: wait");
        assert_eq!(*current, 1);
        assert!(rx.has_pending());
        assert_eq!(tx.reclaim(), 1);
        assert!(rx.take(&mut current));
        assert_eq!(*current, 2);
    }

    #[test]
    fn a_full_ring_gives_the_object_back() {
        let (mut tx, _rx) = handoff::<u32>(1);
        tx.send(Box::new(1)).unwrap();
        let HandoffFull(back) = tx.send(Box::new(2)).unwrap_err();
        assert_eq!(*back, 2);
    }
}
