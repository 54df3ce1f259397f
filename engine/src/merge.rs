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

use crossbeam_channel::{Receiver, Select, TryRecvError};

use crate::message::Message;

/// How often a blocked merge re-reads its producers' watermarks. A producer
/// stuck on a full queue of ours sends nothing, but its watermark tells us
/// nothing older can come from it.
const WATERMARK_POLL: Duration = Duration::from_millis(1);

/// One input of a merging node.
pub(crate) struct MergeInput {
    rx: Receiver<Message>,
    /// The producing node's largest sent stamp.
    watermark: Arc<AtomicI64>,
    lateness: Option<Duration>,
    head: Option<Message>,
    done: bool,
}

impl MergeInput {
    pub(crate) fn new(rx: Receiver<Message>, watermark: Arc<AtomicI64>, lateness: Option<Duration>) -> Self {
        Self { rx, watermark, lateness, head: None, done: false }
    }

    fn refill(&mut self) {
        if self.head.is_none() && !self.done {
            match self.rx.try_recv() {
                Ok(msg) => self.head = Some(msg),
                Err(TryRecvError::Disconnected) => self.done = true,
                Err(TryRecvError::Empty) => {}
            }
        }
    }

    /// Whether this input could still send something that sorts before the
    /// candidate (`stamp`, from input `index`); it may take a head meanwhile.
    fn may_precede(&mut self, my_index: usize, stamp: i64, index: usize) -> bool {
        if self.head.is_some() || self.done {
            return false;
        }
        // Read the watermark before looking at the queue again: the producer
        // raises it before queueing, so a message sent before the value we
        // read is already visible here.
        let watermark = self.watermark.load(Ordering::Acquire);
        self.refill();
        match &self.head {
            Some(head) => (head.header.stamp.nanos, my_index) < (stamp, index),
            None => !self.done && (watermark < stamp || (watermark == stamp && my_index < index)),
        }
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

    /// The next message in timestamp order and the input it came from;
    /// `None` once every input has ended.
    pub(crate) fn next(&mut self) -> Option<(usize, Message)> {
        if let [only] = self.inputs.as_slice() {
            return only.rx.recv().ok().map(|msg| (0, msg));
        }
        loop {
            self.inputs.iter_mut().for_each(MergeInput::refill);
            let candidate = self
                .inputs
                .iter()
                .enumerate()
                .filter_map(|(i, input)| input.head.as_ref().map(|m| (m.header.stamp.nanos, i)))
                .min();
            let Some((stamp, index)) = candidate else {
                if self.inputs.iter().all(|i| i.done) {
                    return None;
                }
                self.wait(&self.open_inputs(), None);
                continue;
            };
            let blockers: Vec<usize> =
                (0..self.inputs.len()).filter(|&j| self.inputs[j].may_precede(j, stamp, index)).collect();
            // A blocker that took a head meanwhile sorts first: pick again.
            if blockers.iter().any(|&j| self.inputs[j].head.is_some()) {
                continue;
            }
            if blockers.is_empty() || self.lateness_expired(&blockers) {
                return Some(self.deliver(index));
            }
            self.wait(&blockers, Some(WATERMARK_POLL));
        }
    }

    fn deliver(&mut self, index: usize) -> (usize, Message) {
        let msg = self.inputs[index].head.take().expect("candidate has a head");
        if msg.header.stamp.nanos < self.last_stamp {
            self.counters.late += 1;
        }
        self.last_stamp = self.last_stamp.max(msg.header.stamp.nanos);
        self.waiting_since = None;
        (index, msg)
    }

    /// Whether every blocker has a lateness bound and it has passed; counts the skip.
    fn lateness_expired(&mut self, blockers: &[usize]) -> bool {
        let bounds: Option<Vec<Duration>> = blockers.iter().map(|&j| self.inputs[j].lateness).collect();
        let Some(bound) = bounds.and_then(|b| b.into_iter().max()) else { return false };
        let since = *self.waiting_since.get_or_insert_with(Instant::now);
        let expired = since.elapsed() >= bound;
        if expired {
            self.counters.lateness_skips += blockers.len() as u64;
        }
        expired
    }

    fn open_inputs(&self) -> Vec<usize> {
        (0..self.inputs.len()).filter(|&i| !self.inputs[i].done).collect()
    }

    /// Waits until one of `which` has a message or has ended, or `timeout` passes.
    fn wait(&self, which: &[usize], timeout: Option<Duration>) {
        let mut select = Select::new();
        for &i in which {
            select.recv(&self.inputs[i].rx);
        }
        match timeout {
            Some(t) => {
                let _ = select.ready_timeout(t);
            }
            None => {
                select.ready();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::{Header, Timestamp};
    use crate::payload::Payload;

    fn msg(stamp: i64) -> Message {
        Message { header: Header { stamp: Timestamp::dataset(stamp), seq: 0, origin_ns: 0 }, payload: Payload::Scalar(stamp as f64) }
    }

    #[test]
    fn delivers_in_stamp_order_with_ties_to_the_lower_input() {
        let (tx_a, rx_a) = crossbeam_channel::bounded(8);
        let (tx_b, rx_b) = crossbeam_channel::bounded(8);
        for s in [1, 3, 5] {
            tx_a.send(msg(s)).unwrap();
        }
        for s in [2, 3, 4] {
            tx_b.send(msg(s)).unwrap();
        }
        drop((tx_a, tx_b));
        let mut merge = Merge::new(vec![
            MergeInput::new(rx_a, Arc::default(), None),
            MergeInput::new(rx_b, Arc::default(), None),
        ]);
        let order: Vec<(usize, i64)> = std::iter::from_fn(|| merge.next()).map(|(i, m)| (i, m.header.stamp.nanos)).collect();
        assert_eq!(order, [(0, 1), (1, 2), (0, 3), (1, 3), (1, 4), (0, 5)]);
    }

    #[test]
    fn a_passed_watermark_releases_the_merge_without_a_message() {
        let (tx_a, rx_a) = crossbeam_channel::bounded(8);
        let (_tx_b, rx_b) = crossbeam_channel::bounded::<Message>(8);
        tx_a.send(msg(10)).unwrap();
        let watermark_b = Arc::new(AtomicI64::new(11));
        let mut merge = Merge::new(vec![
            MergeInput::new(rx_a, Arc::default(), None),
            MergeInput::new(rx_b, watermark_b, None),
        ]);
        assert_eq!(merge.next().map(|(i, m)| (i, m.header.stamp.nanos)), Some((0, 10)));
    }

    #[test]
    fn lateness_bound_moves_on_from_a_silent_input_and_counts_it() {
        let (tx_a, rx_a) = crossbeam_channel::bounded(8);
        let (tx_b, rx_b) = crossbeam_channel::bounded::<Message>(8);
        tx_a.send(msg(10)).unwrap();
        let mut merge = Merge::new(vec![
            MergeInput::new(rx_a, Arc::default(), None),
            MergeInput::new(rx_b, Arc::new(AtomicI64::new(i64::MIN)), Some(Duration::from_millis(5))),
        ]);
        assert_eq!(merge.next().map(|(i, _)| i), Some(0));
        assert_eq!(merge.counters.lateness_skips, 1);
        tx_b.send(msg(5)).unwrap();
        drop((tx_a, tx_b));
        assert_eq!(merge.next().map(|(i, _)| i), Some(1));
        assert_eq!(merge.counters.late, 1);
        assert!(merge.next().is_none());
    }
}
