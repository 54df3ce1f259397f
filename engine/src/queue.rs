//! Bounded edge queues and what they do when full.
//!
//! Every edge is a bounded crossbeam channel; nothing here is unbounded, so
//! memory stays within the capacities the graph declares.

use std::time::Instant;

use crossbeam_channel::{Receiver, Sender, TrySendError};
use serde::Serialize;

use crate::message::Message;

/// What a full queue does with a new message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// The producer waits: true backpressure, nothing is lost.
    Block,
    /// The oldest queued message is dropped to make room.
    DropOldest,
    /// The new message is dropped.
    DropNewest,
    /// Everything queued is dropped; the consumer only ever sees the newest.
    Latest,
}

impl Policy {
    /// The names used in graph files.
    pub const NAMES: [&'static str; 4] = ["block", "drop-oldest", "drop-newest", "latest"];

    /// Parses a graph file's policy name.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "block" => Some(Policy::Block),
            "drop-oldest" => Some(Policy::DropOldest),
            "drop-newest" => Some(Policy::DropNewest),
            "latest" => Some(Policy::Latest),
            _ => None,
        }
    }

    /// The graph file's name for this policy.
    pub fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }
}

/// What one edge saw during a run. Kept by the producing thread (no atomics
/// on the hot path) and handed back when the producer ends.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct EdgeCounters {
    /// Messages offered to the queue.
    pub offered: u64,
    /// Messages dropped by the policy.
    pub dropped: u64,
    /// The most messages ever queued at once.
    pub high_water: usize,
    /// Nanoseconds the producer spent waiting for room (policy `block`).
    pub blocked_ns: u64,
}

/// The producing end of an edge.
#[derive(Debug)]
pub struct EdgeSender {
    tx: Sender<Message>,
    /// The same queue's receiving end, used to evict under `drop-oldest` and
    /// `latest`. Held only for those: a held receiver hides a consumer's exit,
    /// which `block` must see so it never waits on a queue nobody drains.
    evict: Option<Receiver<Message>>,
    policy: Policy,
    counters: EdgeCounters,
    connected: bool,
}

/// Makes one edge: its producer end and its consumer end.
pub fn edge(capacity: usize, policy: Policy) -> (EdgeSender, Receiver<Message>) {
    let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
    let evict = matches!(policy, Policy::DropOldest | Policy::Latest).then(|| rx.clone());
    let sender = EdgeSender { tx, evict, policy, counters: EdgeCounters::default(), connected: true };
    (sender, rx)
}

impl EdgeSender {
    /// Offers a message under the edge's policy. A consumer that has gone
    /// (it failed or finished early) silently discards it.
    pub fn push(&mut self, msg: Message) {
        if !self.connected {
            return;
        }
        self.counters.offered += 1;
        let result = match self.policy {
            Policy::Block => self.push_blocking(msg),
            Policy::DropNewest => match self.tx.try_send(msg) {
                Err(TrySendError::Full(_)) => {
                    self.counters.dropped += 1;
                    Ok(())
                }
                other => other.map_err(|_| ()),
            },
            Policy::DropOldest => self.push_evicting(msg),
            Policy::Latest => {
                self.counters.dropped += self.evict.iter().flat_map(|rx| rx.try_iter()).count() as u64;
                self.push_evicting(msg)
            }
        };
        if result.is_err() {
            self.connected = false;
        }
        self.counters.high_water = self.counters.high_water.max(self.tx.len());
    }

    fn push_blocking(&mut self, msg: Message) -> Result<(), ()> {
        match self.tx.try_send(msg) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(msg)) => {
                let waited = Instant::now();
                let sent = self.tx.send(msg).map_err(|_| ());
                self.counters.blocked_ns += waited.elapsed().as_nanos() as u64;
                sent
            }
            Err(TrySendError::Disconnected(_)) => Err(()),
        }
    }

    fn push_evicting(&mut self, mut msg: Message) -> Result<(), ()> {
        loop {
            match self.tx.try_send(msg) {
                Ok(()) => return Ok(()),
                Err(TrySendError::Full(back)) => {
                    if self.evict.as_ref().is_some_and(|rx| rx.try_recv().is_ok()) {
                        self.counters.dropped += 1;
                    }
                    msg = back;
                }
                Err(TrySendError::Disconnected(_)) => return Err(()),
            }
        }
    }

    /// What the edge has seen so far.
    pub fn counters(&self) -> EdgeCounters {
        self.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::{Header, Timestamp};
    use crate::payload::Payload;

    fn msg(seq: u64) -> Message {
        Message { header: Header { stamp: Timestamp::dataset(seq as i64), seq, origin_ns: 0 }, payload: Payload::Scalar(seq as f64) }
    }

    fn fill(policy: Policy, n: u64) -> (EdgeCounters, Vec<u64>) {
        let (mut tx, rx) = edge(3, policy);
        for i in 0..n {
            tx.push(msg(i));
        }
        (tx.counters(), rx.try_iter().map(|m| m.header.seq).collect())
    }

    #[test]
    fn drop_oldest_keeps_the_newest_capacity() {
        let (counters, kept) = fill(Policy::DropOldest, 10);
        assert_eq!(kept, [7, 8, 9]);
        assert_eq!((counters.offered, counters.dropped, counters.high_water), (10, 7, 3));
    }

    #[test]
    fn drop_newest_keeps_the_first_capacity() {
        let (counters, kept) = fill(Policy::DropNewest, 10);
        assert_eq!(kept, [0, 1, 2]);
        assert_eq!(counters.dropped, 7);
    }

    #[test]
    fn latest_keeps_only_the_last() {
        let (counters, kept) = fill(Policy::Latest, 10);
        assert_eq!(kept, [9]);
        assert_eq!(counters.dropped, 9);
    }

    #[test]
    fn block_waits_for_room_and_loses_nothing() {
        let (mut tx, rx) = edge(2, Policy::Block);
        let consumer = std::thread::spawn(move || rx.iter().map(|m| m.header.seq).collect::<Vec<_>>());
        for i in 0..1000 {
            tx.push(msg(i));
        }
        let counters = tx.counters();
        drop(tx);
        assert_eq!(consumer.join().unwrap(), (0..1000).collect::<Vec<_>>());
        assert_eq!(counters.dropped, 0);
        assert!(counters.high_water <= 2);
    }

    #[test]
    fn a_gone_consumer_is_not_an_error() {
        let (mut tx, rx) = edge(1, Policy::Block);
        drop(rx);
        tx.push(msg(0));
        tx.push(msg(1));
        assert_eq!(tx.counters().dropped, 0);
    }

    #[test]
    fn policy_names_round_trip() {
        for name in Policy::NAMES {
            assert_eq!(Policy::from_name(name).unwrap().name(), name);
        }
    }
}
