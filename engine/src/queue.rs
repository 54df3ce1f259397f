//! Bounded edge queues and what they do when full.
//!
//! An edge is a mutex-guarded queue between one producer and one consumer.
//! Nothing here grows without bound: `block` makes a source thread wait for
//! room, and a producing task is only run while its `block` edges have room
//! (it may exceed the capacity by what one call emits); the drop policies
//! evict. Every push wakes the consumer; every pop wakes a producer that
//! waits for room.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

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

/// What one edge saw during a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct EdgeCounters {
    /// Messages offered to the queue.
    pub offered: u64,
    /// Messages dropped by the policy.
    pub dropped: u64,
    /// The most messages ever queued at once.
    pub high_water: usize,
    /// Nanoseconds a source thread spent waiting for room (policy `block`).
    pub blocked_ns: u64,
    /// Messages discarded because the drain after a stop ran out of time.
    pub discarded: u64,
}

/// Something to wake when an edge changes: a scheduled task.
pub(crate) trait Wake: Send + Sync {
    /// Makes the waker run (again) soon.
    fn wake(&self);
}

/// What the consumer found.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Taken {
    /// Messages were moved into the consumer's buffer.
    Some,
    /// Nothing yet.
    Empty,
    /// Nothing, and the producer has finished.
    Ended,
}

struct State {
    queue: VecDeque<Message>,
    counters: EdgeCounters,
    /// The producer has finished: once empty, the stream has ended.
    closed: bool,
    /// The consumer failed: pushes are discarded so producers never wait on it.
    consumer_gone: bool,
}

/// One edge.
///
/// The consumer takes messages in batches (the whole queue at once under
/// `block`, one at a time under the drop policies, which must be able to
/// evict) into a buffer of its own; `len` counts both, so the capacity bounds
/// everything between producer and consumer.
pub(crate) struct Edge {
    state: Mutex<State>,
    /// Where a producing source thread waits for room.
    room: Condvar,
    capacity: usize,
    policy: Policy,
    consumer: Arc<dyn Wake>,
    /// The producing task, or `None` for a source thread (which waits on `room`).
    producer: Option<Arc<dyn Wake>>,
    /// Messages queued or in the consumer's buffer.
    len: AtomicUsize,
    /// The producer waits for room and must be woken when `len` drops.
    producer_waiting: AtomicBool,
    /// The consumer's merge waits on this edge's producer watermark.
    pub(crate) wants_watermark: AtomicBool,
    /// The drain after a stop ran out of time: what is queued or offered is
    /// discarded (counted) and the consumer sees the stream end. Set under the lock.
    discarding: AtomicBool,
}

impl Edge {
    pub(crate) fn new(
        capacity: usize,
        policy: Policy,
        consumer: Arc<dyn Wake>,
        producer: Option<Arc<dyn Wake>>,
    ) -> Self {
        let state =
            State { queue: VecDeque::new(), counters: EdgeCounters::default(), closed: false, consumer_gone: false };
        Self {
            state: Mutex::new(state),
            room: Condvar::new(),
            capacity: capacity.max(1),
            policy,
            consumer,
            producer,
            len: AtomicUsize::new(0),
            producer_waiting: AtomicBool::new(false),
            wants_watermark: AtomicBool::new(false),
            discarding: AtomicBool::new(false),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // Every update under this lock is a single push, pop or swap, so a
        // lock poisoned by a panic elsewhere still guards a consistent queue.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn full(&self) -> bool {
        self.len.load(Ordering::SeqCst) >= self.capacity
    }

    /// Offers a message under the edge's policy. A source thread waits here
    /// for room under `block`; a task never does (it checked
    /// [`Edge::has_room`] before its call). Returns the nanoseconds waited.
    pub(crate) fn push(&self, msg: Message) -> u64 {
        let mut state = self.lock();
        if state.consumer_gone {
            return 0;
        }
        let mut waited_ns = 0;
        state.counters.offered += 1;
        if self.discarding.load(Ordering::SeqCst) {
            state.counters.discarded += 1;
            return 0;
        }
        match self.policy {
            Policy::Block if self.producer.is_none() && self.full() => {
                let waited = Instant::now();
                while !state.consumer_gone && !self.discarding.load(Ordering::SeqCst) {
                    // Announce the wait, then look again: a consumer that
                    // made room before seeing the flag is seen here.
                    self.producer_waiting.store(true, Ordering::SeqCst);
                    if !self.full() {
                        break;
                    }
                    state = self.room.wait(state).unwrap_or_else(|poisoned| poisoned.into_inner());
                }
                waited_ns = waited.elapsed().as_nanos() as u64;
                state.counters.blocked_ns += waited_ns;
                if self.discarding.load(Ordering::SeqCst) {
                    state.counters.discarded += 1;
                }
                if state.consumer_gone || self.discarding.load(Ordering::SeqCst) {
                    return waited_ns;
                }
            }
            Policy::Block => {}
            Policy::DropOldest => {
                if self.full()
                    && let Some(oldest) = state.queue.pop_front()
                {
                    self.len.fetch_sub(1, Ordering::SeqCst);
                    state.counters.dropped += 1;
                    trace_dropped(&oldest);
                }
            }
            Policy::DropNewest => {
                if self.full() {
                    state.counters.dropped += 1;
                    trace_dropped(&msg);
                    return 0;
                }
            }
            Policy::Latest => {
                let cleared = state.queue.len();
                state.queue.drain(..).for_each(|old| trace_dropped(&old));
                self.len.fetch_sub(cleared, Ordering::SeqCst);
                state.counters.dropped += cleared as u64;
            }
        }
        state.queue.push_back(msg);
        let len = self.len.fetch_add(1, Ordering::SeqCst) + 1;
        state.counters.high_water = state.counters.high_water.max(len);
        drop(state);
        self.consumer.wake();
        waited_ns
    }

    /// For a producing task: whether a `block` edge has room for one more
    /// message. If not, the consumer wakes the producer when it makes room.
    pub(crate) fn has_room(&self) -> bool {
        if self.policy != Policy::Block || !self.full() {
            return true;
        }
        self.producer_waiting.store(true, Ordering::SeqCst);
        !self.full() || { self.lock().consumer_gone || self.discarding.load(Ordering::SeqCst) }
    }

    /// Moves what is queued into the consumer's `buffer`.
    pub(crate) fn take(&self, buffer: &mut VecDeque<Message>) -> Taken {
        let mut state = self.lock();
        if self.discarding.load(Ordering::SeqCst) {
            return Taken::Ended;
        }
        if state.queue.is_empty() {
            return if state.closed { Taken::Ended } else { Taken::Empty };
        }
        match self.policy {
            Policy::Block if buffer.is_empty() => std::mem::swap(&mut state.queue, buffer),
            Policy::Block => buffer.append(&mut state.queue),
            _ => buffer.extend(state.queue.pop_front()),
        }
        Taken::Some
    }

    /// The consumer has taken one message out of its buffer: room for another.
    /// A waiting producer is woken once half the queue is free, not at the
    /// first free slot, so producer and consumer do not wake each other per
    /// message.
    pub(crate) fn consumed(&self) {
        let len = self.len.fetch_sub(1, Ordering::SeqCst) - 1;
        if len <= self.capacity / 2
            && self.producer_waiting.load(Ordering::SeqCst)
            && self.producer_waiting.swap(false, Ordering::SeqCst)
        {
            self.wake_producer();
        }
    }

    fn wake_producer(&self) {
        match &self.producer {
            Some(task) => task.wake(),
            None => {
                // Taking the lock orders this after the producer's wait began.
                drop(self.lock());
                self.room.notify_all();
            }
        }
    }

    /// The producer has finished: the consumer sees the end once the queue is empty.
    pub(crate) fn close(&self) {
        self.lock().closed = true;
        self.consumer.wake();
    }

    /// The consumer has failed: drop what is queued and never make the producer wait again.
    pub(crate) fn abandon(&self) {
        let mut state = self.lock();
        state.consumer_gone = true;
        let dropped = state.queue.len();
        state.queue.clear();
        self.len.fetch_sub(dropped, Ordering::SeqCst);
        drop(state);
        self.wake_producer();
    }

    /// Wakes the consumer if its merge waits on this edge's watermark.
    /// Ends the stream for the consumer now: what is queued, and whatever is
    /// offered from here on, is discarded and counted. For a stop whose drain
    /// ran out of time.
    pub(crate) fn discard(&self) {
        let mut state = self.lock();
        self.discarding.store(true, Ordering::SeqCst);
        let queued = state.queue.len();
        state.queue.clear();
        state.counters.discarded += queued as u64;
        self.len.fetch_sub(queued, Ordering::SeqCst);
        drop(state);
        self.wake_producer();
        self.consumer.wake();
    }

    /// Whether [`Edge::discard`] was called.
    pub(crate) fn is_discarding(&self) -> bool {
        self.discarding.load(Ordering::Relaxed)
    }

    /// Counts messages the consumer had taken but drops unread after
    /// [`Edge::discard`]; `buffered` of them were not yet [`Edge::consumed`].
    pub(crate) fn discarded_taken(&self, count: usize, buffered: usize) {
        self.lock().counters.discarded += count as u64;
        self.len.fetch_sub(buffered, Ordering::SeqCst);
    }

    pub(crate) fn watermark_raised(&self) {
        if self.wants_watermark.load(Ordering::SeqCst) && self.wants_watermark.swap(false, Ordering::SeqCst) {
            self.consumer.wake();
        }
    }

    /// Whether the queue is at its capacity.
    pub(crate) fn is_full(&self) -> bool {
        self.full()
    }

    /// Whether the consumer's merge waits for this edge's producer watermark.
    pub(crate) fn waits_for_watermark(&self) -> bool {
        self.wants_watermark.load(Ordering::SeqCst)
    }

    /// Messages queued or in the consumer's buffer now.
    pub(crate) fn queued(&self) -> usize {
        self.len.load(Ordering::Relaxed)
    }

    /// What the edge has seen so far.
    pub(crate) fn counters(&self) -> EdgeCounters {
        self.lock().counters
    }
}

/// Which message a policy dropped, for finding when drops happen (`FLOW_LOG=flow_engine::queue=debug`).
fn trace_dropped(msg: &Message) {
    tracing::debug!(stamp_ns = msg.header.stamp.nanos, seq = msg.header.seq, "a queue policy dropped a message");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::{Header, Timestamp};
    use crate::payload::Payload;
    use std::sync::atomic::AtomicUsize;

    #[derive(Default)]
    struct CountWakes(AtomicUsize);

    impl Wake for CountWakes {
        fn wake(&self) {
            self.0.fetch_add(1, Ordering::SeqCst);
        }
    }

    fn msg(seq: u64) -> Message {
        Message {
            header: Header { stamp: Timestamp::dataset(seq as i64), seq, origin_ns: 0 },
            payload: Payload::Scalar(seq as f64),
        }
    }

    fn drain(edge: &Edge) -> Vec<u64> {
        let mut buffer = VecDeque::new();
        while edge.take(&mut buffer) == Taken::Some {}
        buffer.iter().map(|m| m.header.seq).collect()
    }

    fn fill(policy: Policy, n: u64) -> (EdgeCounters, Vec<u64>) {
        let edge = Edge::new(3, policy, Arc::new(CountWakes::default()), Some(Arc::new(CountWakes::default())));
        for i in 0..n {
            edge.push(msg(i));
        }
        (edge.counters(), drain(&edge))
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
    fn a_source_thread_waits_for_room_and_loses_nothing() {
        let edge = Arc::new(Edge::new(2, Policy::Block, Arc::new(CountWakes::default()), None));
        let producer = {
            let edge = edge.clone();
            std::thread::spawn(move || {
                for i in 0..1000 {
                    edge.push(msg(i));
                }
                edge.close();
            })
        };
        let mut received = Vec::new();
        let mut buffer = VecDeque::new();
        loop {
            match edge.take(&mut buffer) {
                Taken::Some => {
                    for m in buffer.drain(..) {
                        received.push(m.header.seq);
                        edge.consumed();
                    }
                }
                Taken::Empty => std::thread::yield_now(),
                Taken::Ended => break,
            }
        }
        producer.join().unwrap();
        assert_eq!(received, (0..1000).collect::<Vec<_>>());
        let counters = edge.counters();
        assert_eq!(counters.dropped, 0);
        assert!(counters.high_water <= 2);
    }

    #[test]
    fn a_waiting_task_is_woken_by_the_next_pop() {
        let producer = Arc::new(CountWakes::default());
        let edge = Edge::new(1, Policy::Block, Arc::new(CountWakes::default()), Some(producer.clone()));
        assert!(edge.has_room());
        edge.push(msg(0));
        assert!(!edge.has_room());
        let mut buffer = VecDeque::new();
        assert_eq!(edge.take(&mut buffer), Taken::Some);
        assert!(!edge.has_room(), "a message in the consumer's buffer still counts");
        buffer.pop_front();
        edge.consumed();
        assert_eq!(producer.0.load(Ordering::SeqCst), 1);
        assert!(edge.has_room());
    }

    #[test]
    fn an_abandoned_edge_never_makes_the_producer_wait() {
        let edge = Edge::new(1, Policy::Block, Arc::new(CountWakes::default()), None);
        edge.push(msg(0));
        edge.abandon();
        edge.push(msg(1)); // would wait for ever if the consumer's exit were not seen
        edge.push(msg(2));
        assert_eq!(edge.take(&mut VecDeque::new()), Taken::Empty);
    }

    #[test]
    fn policy_names_round_trip() {
        for name in Policy::NAMES {
            assert_eq!(Policy::from_name(name).unwrap().name(), name);
        }
    }
}
