//! Delivers a node's inputs in timestamp order.
//!
//! A node with several inputs sees their messages sorted by capture stamp,
//! ties going to the lower input index, whatever the thread timing: the
//! message with the smallest stamp is delivered only once every other input
//! either has a later head, has ended, or provably cannot send anything older
//! (its producer's watermark has passed). Offline runs are therefore
//! deterministic. Live inputs may set a lateness bound: after waiting that
//! long for a silent input, the merge moves on and counts it.

use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant};

use crate::message::Message;
use std::collections::VecDeque;

use crate::queue::{Edge, Taken};

/// One input of a node.
pub(crate) struct MergeInput {
    /// The input port it feeds, reported with each message and used to break ties.
    port: usize,
    edge: Arc<Edge>,
    /// The producing node's largest sent stamp.
    watermark: Arc<AtomicI64>,
    lateness: Option<Duration>,
    /// Delivered as it arrives, outside the timestamp order (see `PortSpec::unordered`).
    unordered: bool,
    /// Messages taken from the edge in one go, not yet looked at.
    buffer: VecDeque<Message>,
    head: Option<Message>,
    done: bool,
}

impl MergeInput {
    pub(crate) fn new(port: usize, edge: Arc<Edge>, watermark: Arc<AtomicI64>, lateness: Option<Duration>) -> Self {
        Self { port, edge, watermark, lateness, unordered: false, buffer: VecDeque::new(), head: None, done: false }
    }

    /// An input delivered as it arrives, never waited for.
    pub(crate) fn unordered(mut self) -> Self {
        self.unordered = true;
        self
    }

    fn refill(&mut self) {
        if !self.done && self.edge.is_discarding() {
            // A stop ran out of time: what this input holds is dropped, counted on its edge.
            let buffered = self.buffer.len();
            self.edge.discarded_taken(buffered + usize::from(self.head.is_some()), buffered);
            self.buffer.clear();
            self.head = None;
            self.done = true;
        }
        if self.head.is_some() || self.done {
            return;
        }
        if self.buffer.is_empty() && self.edge.take(&mut self.buffer) == Taken::Ended {
            self.done = true;
        }
        if let Some(msg) = self.buffer.pop_front() {
            self.edge.consumed();
            self.head = Some(msg);
        }
    }

    /// Whether this input could still send something that sorts before the
    /// candidate (`stamp`, on port `index`); it may take a head meanwhile.
    fn may_precede(&mut self, stamp: i64, index: usize) -> bool {
        let my_index = self.port;
        if self.head.is_some() || self.done || self.unordered {
            return false;
        }
        let watermark = self.watch();
        match &self.head {
            Some(head) => (head.header.stamp.nanos, my_index) < (stamp, index),
            None => !self.done && (watermark < stamp || (watermark == stamp && my_index < index)),
        }
    }

    /// The smallest stamp this input may still deliver (`None`: it has
    /// ended), and whether it took a head to know.
    fn settled(&mut self) -> (Option<i64>, bool) {
        if self.done {
            return (None, false);
        }
        if let Some(head) = &self.head {
            return (Some(head.header.stamp.nanos), false);
        }
        let watermark = self.watch();
        match &self.head {
            Some(head) => (Some(head.header.stamp.nanos), true),
            None if self.done => (None, false),
            None => (Some(watermark), false),
        }
    }

    /// For an input without a head: the producer's watermark, after asking to
    /// be woken by its next one, then a look at the queue (which may take a
    /// head). The producer raises its watermark before queueing and checks the
    /// request after, so nothing slips between.
    fn watch(&mut self) -> i64 {
        self.edge.wants_watermark.store(true, Ordering::SeqCst);
        let watermark = self.watermark.load(Ordering::SeqCst);
        self.refill();
        watermark
    }
}

/// What a merge did besides delivering.
#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct MergeCounters {
    /// Times the merge moved on without a silent input.
    pub lateness_skips: u64,
    /// Messages that arrived older than one already delivered.
    pub late: u64,
}

/// The outcome of [`Merge::poll`].
pub(crate) enum Poll {
    /// The next message in order, and the input port it came to.
    Ready(usize, Message),
    /// Nothing can be delivered yet; a push, a watermark or (if given) this
    /// deadline will change that.
    Pending(Option<Instant>),
    /// Every input has ended.
    Ended,
}

/// All inputs of one node.
pub(crate) struct Merge {
    inputs: Vec<MergeInput>,
    last_stamp: i64,
    waiting_since: Option<Instant>,
    pub(crate) counters: MergeCounters,
}

impl Merge {
    pub(crate) fn new(inputs: Vec<MergeInput>) -> Self {
        Self { inputs, last_stamp: i64::MIN, waiting_since: None, counters: MergeCounters::default() }
    }

    /// The next message in timestamp order, if it can be known now.
    pub(crate) fn poll(&mut self) -> Poll {
        loop {
            self.inputs.iter_mut().for_each(MergeInput::refill);
            if let Some(index) = self.inputs.iter().position(|i| i.unordered && i.head.is_some()) {
                let msg = self.inputs[index].head.take().expect("has a head");
                return Poll::Ready(self.inputs[index].port, msg);
            }
            let candidate = self
                .inputs
                .iter()
                .enumerate()
                .filter_map(|(i, input)| input.head.as_ref().map(|m| (m.header.stamp.nanos, input.port, i)))
                .min();
            let Some((stamp, port, index)) = candidate else {
                return if self.inputs.iter().all(|i| i.done) { Poll::Ended } else { Poll::Pending(None) };
            };
            let blockers: Vec<usize> =
                (0..self.inputs.len()).filter(|&j| self.inputs[j].may_precede(stamp, port)).collect();
            // A blocker that took a head meanwhile sorts first: pick again.
            if blockers.iter().any(|&j| self.inputs[j].head.is_some()) {
                continue;
            }
            if blockers.is_empty() {
                return self.deliver(index);
            }
            let bounds: Option<Vec<Duration>> = blockers.iter().map(|&j| self.inputs[j].lateness).collect();
            let Some(bound) = bounds.and_then(|b| b.into_iter().max()) else { return Poll::Pending(None) };
            let deadline = *self.waiting_since.get_or_insert_with(Instant::now) + bound;
            if Instant::now() < deadline {
                return Poll::Pending(Some(deadline));
            }
            self.counters.lateness_skips += blockers.len() as u64;
            return self.deliver(index);
        }
    }

    fn deliver(&mut self, index: usize) -> Poll {
        let msg = self.inputs[index].head.take().expect("candidate has a head");
        if msg.header.stamp.nanos < self.last_stamp {
            self.counters.late += 1;
        }
        self.last_stamp = self.last_stamp.max(msg.header.stamp.nanos);
        self.waiting_since = None;
        Poll::Ready(self.inputs[index].port, msg)
    }

    /// The smallest stamp any input may still deliver (`None`: all have
    /// ended), and whether a message arrived meanwhile (then poll again). A
    /// node that stamps its outputs with its inputs' sends nothing older.
    pub(crate) fn settled(&mut self) -> (Option<i64>, bool) {
        let mut arrived = false;
        let settled = self
            .inputs
            .iter_mut()
            .filter_map(|input| {
                let (stamp, took) = input.settled();
                arrived |= took;
                stamp
            })
            .min();
        (settled, arrived)
    }

    /// Tells every producer that nothing more will be read.
    pub(crate) fn abandon(&self) {
        for input in &self.inputs {
            input.edge.abandon();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::{Header, Timestamp};
    use crate::payload::Payload;
    use crate::queue::{Policy, Wake};

    struct NoWake;
    impl Wake for NoWake {
        fn wake(&self) {}
    }

    fn msg(stamp: i64) -> Message {
        Message {
            header: Header { stamp: Timestamp::dataset(stamp), seq: 0, origin_ns: 0 },
            payload: Payload::Scalar(stamp as f64),
        }
    }

    fn edge() -> Arc<Edge> {
        Arc::new(Edge::new(8, Policy::Block, Arc::new(NoWake), Some(Arc::new(NoWake))))
    }

    fn watermark(value: i64) -> Arc<AtomicI64> {
        Arc::new(AtomicI64::new(value))
    }

    #[test]
    fn delivers_in_stamp_order_with_ties_to_the_lower_input() {
        let (a, b) = (edge(), edge());
        for s in [1, 3, 5] {
            a.push(msg(s));
        }
        for s in [2, 3, 4] {
            b.push(msg(s));
        }
        a.close();
        b.close();
        let mut merge = Merge::new(vec![
            MergeInput::new(0, a, watermark(i64::MIN), None),
            MergeInput::new(1, b, watermark(i64::MIN), None),
        ]);
        let order: Vec<(usize, i64)> = std::iter::from_fn(|| match merge.poll() {
            Poll::Ready(i, m) => Some((i, m.header.stamp.nanos)),
            _ => None,
        })
        .collect();
        assert_eq!(order, [(0, 1), (1, 2), (0, 3), (1, 3), (1, 4), (0, 5)]);
        assert!(matches!(merge.poll(), Poll::Ended));
    }

    #[test]
    fn unordered_inputs_are_delivered_as_they_come_and_never_waited_for() {
        let (a, b) = (edge(), edge());
        a.push(msg(10));
        b.push(msg(20));
        let mut merge = Merge::new(vec![
            MergeInput::new(0, a, watermark(i64::MIN), None).unordered(),
            MergeInput::new(1, b.clone(), watermark(i64::MIN), None).unordered(),
        ]);
        assert!(matches!(merge.poll(), Poll::Ready(0, m) if m.header.stamp.nanos == 10));
        assert!(matches!(merge.poll(), Poll::Ready(1, m) if m.header.stamp.nanos == 20));
        b.push(msg(5));
        assert!(matches!(merge.poll(), Poll::Ready(1, m) if m.header.stamp.nanos == 5), "older, still delivered");
        assert!(matches!(merge.poll(), Poll::Pending(None)));
    }

    #[test]
    fn waits_for_a_silent_input_until_its_watermark_passes() {
        let (a, b) = (edge(), edge());
        a.push(msg(10));
        let b_watermark = watermark(9);
        let mut merge = Merge::new(vec![
            MergeInput::new(0, a, watermark(i64::MIN), None),
            MergeInput::new(1, b, b_watermark.clone(), None),
        ]);
        assert!(matches!(merge.poll(), Poll::Pending(None)), "b may still send something older");
        b_watermark.store(11, Ordering::SeqCst);
        assert!(matches!(merge.poll(), Poll::Ready(0, _)));
    }

    #[test]
    fn lateness_bound_moves_on_from_a_silent_input_and_counts_it() {
        let (a, b) = (edge(), edge());
        a.push(msg(10));
        let mut merge = Merge::new(vec![
            MergeInput::new(0, a.clone(), watermark(i64::MIN), None),
            MergeInput::new(1, b.clone(), watermark(i64::MIN), Some(Duration::from_millis(5))),
        ]);
        let Poll::Pending(Some(deadline)) = merge.poll() else { panic!("must wait with a deadline") };
        std::thread::sleep(deadline.saturating_duration_since(Instant::now()));
        assert!(matches!(merge.poll(), Poll::Ready(0, _)));
        assert_eq!(merge.counters.lateness_skips, 1);
        b.push(msg(5));
        a.close();
        b.close();
        assert!(matches!(merge.poll(), Poll::Ready(1, _)));
        assert_eq!(merge.counters.late, 1);
        assert!(matches!(merge.poll(), Poll::Ended));
    }
}
