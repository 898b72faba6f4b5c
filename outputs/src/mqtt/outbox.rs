//! The outbox: messages waiting for the broker, bounded. When the broker is away longer than the outbox holds,
//! the oldest go first — the newest verdicts are what a plant acts on — and each drop is counted.

use super::messages::Message;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

#[derive(Debug)]
pub struct Outbox {
    queue: Mutex<VecDeque<Message>>,
    capacity: usize,
    dropped: AtomicU64,
}

impl Outbox {
    pub fn new(capacity: usize) -> Self {
        Self {
            queue: Mutex::new(VecDeque::with_capacity(capacity.min(4096))),
            capacity: capacity.max(1),
            dropped: AtomicU64::new(0),
        }
    }

    /// Queues `m`; when full, the oldest message makes room (counted).
    pub fn push(&self, m: Message) {
        let Ok(mut q) = self.queue.lock() else { return };
        while q.len() >= self.capacity {
            q.pop_front();
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
        q.push_back(m);
    }

    pub fn pop(&self) -> Option<Message> {
        self.queue.lock().ok()?.pop_front()
    }

    pub fn len(&self) -> usize {
        self.queue.lock().map(|q| q.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Messages dropped because the outbox was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oldest_go_first_when_full_and_are_counted() {
        let outbox = Outbox::new(3);
        for i in 0..5u8 {
            outbox.push(Message { topic: format!("t{i}"), payload: vec![i], retain: false });
        }
        assert_eq!((outbox.len(), outbox.dropped()), (3, 2));
        let left: Vec<String> = std::iter::from_fn(|| outbox.pop()).map(|m| m.topic).collect();
        assert_eq!(left, ["t2", "t3", "t4"]);
    }
}
