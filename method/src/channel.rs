//! Bounded channels that never block the producer: when full, the oldest item is dropped and counted. A stage that
//! falls behind thus works on the newest windows, and memory stays bounded.

use crossbeam_channel::{Receiver, Sender, TrySendError};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Sending half. Holds a receiver clone so it can evict the oldest item itself.
pub struct DropOldestSender<T> {
    tx: Sender<T>,
    evict: Receiver<T>,
    dropped: Arc<AtomicU64>,
}

/// A bounded drop-oldest channel of `capacity` (at least 1) and its drop counter.
pub fn drop_oldest<T>(capacity: usize) -> (DropOldestSender<T>, Receiver<T>, Arc<AtomicU64>) {
    let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
    let dropped = Arc::new(AtomicU64::new(0));
    (DropOldestSender { tx, evict: rx.clone(), dropped: Arc::clone(&dropped) }, rx, dropped)
}

impl<T> DropOldestSender<T> {
    /// Sends `item`, evicting the oldest queued items as needed. Never blocks. (The sender's own evicting receiver
    /// keeps the channel open, so shutdown flows downstream: a stage ends when all its senders are dropped.)
    pub fn send(&self, mut item: T) {
        loop {
            match self.tx.try_send(item) {
                Ok(()) => return,
                Err(TrySendError::Disconnected(_)) => return,
                Err(TrySendError::Full(back)) => {
                    item = back;
                    if self.evict.try_recv().is_ok() {
                        self.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        }
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_newest_and_counts_drops() {
        let (tx, rx, dropped) = drop_oldest(2);
        for i in 0..5 {
            tx.send(i);
        }
        assert_eq!(rx.try_iter().collect::<Vec<_>>(), vec![3, 4]);
        assert_eq!(dropped.load(Ordering::Relaxed), 3);
    }

    #[test]
    fn dropping_the_sender_ends_the_receiver_after_the_queue() {
        let (tx, rx, _) = drop_oldest::<u8>(2);
        tx.send(1);
        drop(tx);
        assert_eq!(rx.iter().collect::<Vec<_>>(), vec![1]);
    }
}
