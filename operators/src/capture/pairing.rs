//! Pairs the frames of two free-running cameras by their capture timestamps.
//!
//! A left and a right frame become a pair when they lie within half a frame
//! period of each other and neither camera has a nearer frame. Two cameras
//! running at the same rate always have such a partner for each frame,
//! whatever their phase; a frame without one (its partner was lost by the
//! driver, or the phase wrapped as the clocks drift) is discarded and
//! counted, never paired with a frame from the wrong moment.

use std::collections::VecDeque;

/// Which camera a frame came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The left camera (the pair's timestamp).
    Left,
    /// The right camera.
    Right,
}

impl Side {
    /// 0 for left, 1 for right.
    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }

    /// `left` or `right`.
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

/// A frame (or anything) with its capture time.
#[derive(Debug, Clone, PartialEq)]
pub struct Stamped<T> {
    /// Capture time, ns.
    pub stamp_ns: i64,
    /// The frame.
    pub item: T,
}

/// A left and a right frame taken close together.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair<T> {
    /// The left frame.
    pub left: Stamped<T>,
    /// The right frame.
    pub right: Stamped<T>,
}

impl<T> Pair<T> {
    /// Right capture time minus left capture time, ns.
    pub fn skew_ns(&self) -> i64 {
        self.right.stamp_ns - self.left.stamp_ns
    }
}

/// Matches frames from two cameras into pairs by nearest capture time.
#[derive(Debug)]
pub struct Pairer<T> {
    waiting: [VecDeque<Stamped<T>>; 2],
    period_ns: i64,
    max_waiting: usize,
    unpaired: [u64; 2],
}

impl<T> Pairer<T> {
    /// A pairer for cameras taking a frame every `period_ns`; at most
    /// `max_waiting` frames of one camera wait for the other (older ones are
    /// discarded: the other camera is late or stopped).
    pub fn new(period_ns: i64, max_waiting: usize) -> Self {
        Self {
            waiting: [VecDeque::new(), VecDeque::new()],
            period_ns,
            max_waiting: max_waiting.max(2),
            unpaired: [0; 2],
        }
    }

    /// Frames of each camera (left, right) discarded without a partner.
    pub fn unpaired(&self) -> [u64; 2] {
        self.unpaired
    }

    /// Adds a frame and returns the pairs it completes, oldest first.
    /// Stamps of one camera must not decrease.
    pub fn push(&mut self, side: Side, frame: Stamped<T>) -> Vec<Pair<T>> {
        let queue = &mut self.waiting[side.index()];
        queue.push_back(frame);
        if queue.len() > self.max_waiting {
            queue.pop_front();
            self.unpaired[side.index()] += 1;
        }
        let mut pairs = Vec::new();
        while let Some(pair) = self.next_pair() {
            pairs.push(pair);
        }
        pairs
    }

    fn next_pair(&mut self) -> Option<Pair<T>> {
        loop {
            let left = self.waiting[0].front()?.stamp_ns;
            let right = self.waiting[1].front()?.stamp_ns;
            // The earlier of the two fronts, and the other camera's front (its
            // nearest candidate: older frames of that camera are gone already).
            let (early, late_stamp) = if left <= right { (0, right) } else { (1, left) };
            let gap = late_stamp - self.waiting[early][0].stamp_ns;
            // The later frame's camera has nothing earlier left: a frame more
            // than half a period before it has no partner, nor has one whose
            // camera's next frame is nearer to it.
            let nearer_next = self.waiting[early].get(1).is_some_and(|next| (next.stamp_ns - late_stamp).abs() < gap);
            if 2 * gap <= self.period_ns && !nearer_next {
                break;
            }
            self.waiting[early].pop_front();
            self.unpaired[early] += 1;
        }
        let left = self.waiting[0].pop_front()?;
        let right = self.waiting[1].pop_front()?;
        Some(Pair { left, right })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: i64 = 33_333_333;

    fn frame(stamp_ns: i64) -> Stamped<i64> {
        Stamped { stamp_ns, item: stamp_ns }
    }

    /// Feeds two streams interleaved in arrival order and collects the pairs.
    fn pair_all(left: &[i64], right: &[i64]) -> (Vec<Pair<i64>>, [u64; 2]) {
        let mut pairer = Pairer::new(PERIOD, 8);
        let mut events: Vec<(i64, Side)> =
            left.iter().map(|&t| (t, Side::Left)).chain(right.iter().map(|&t| (t, Side::Right))).collect();
        events.sort_by_key(|e| e.0);
        let mut pairs = Vec::new();
        for (t, side) in events {
            pairs.extend(pairer.push(side, frame(t)));
        }
        (pairs, pairer.unpaired())
    }

    #[test]
    fn frames_a_few_ms_apart_pair_one_to_one() {
        let left: Vec<i64> = (0..30).map(|i| i * PERIOD).collect();
        let right: Vec<i64> = (0..30).map(|i| i * PERIOD + 7_000_000).collect();
        let (pairs, unpaired) = pair_all(&left, &right);
        assert_eq!(pairs.len(), 30);
        assert_eq!(unpaired, [0, 0]);
        assert!(pairs.iter().all(|p| p.skew_ns() == 7_000_000));
    }

    #[test]
    fn a_dropped_frame_leaves_its_partner_unpaired_and_the_rest_paired() {
        let left: Vec<i64> = (0..30).filter(|i| i % 10 != 5).map(|i| i * PERIOD).collect();
        let right: Vec<i64> = (0..30).map(|i| i * PERIOD - 12_000_000).collect();
        let (pairs, unpaired) = pair_all(&left, &right);
        assert_eq!(pairs.len(), 27);
        assert_eq!(unpaired, [0, 3]);
        assert!(pairs.iter().all(|p| p.skew_ns() == -12_000_000), "never paired across the gap");
    }

    #[test]
    fn half_a_period_out_of_phase_still_pairs_each_frame_with_its_nearest() {
        // Right lags by 16 ms, almost half a period.
        let left: Vec<i64> = (0..20).map(|i| i * PERIOD).collect();
        let right: Vec<i64> = (0..20).map(|i| i * PERIOD + 16_000_000).collect();
        let (pairs, _) = pair_all(&left, &right);
        assert!(pairs.len() >= 19, "{}", pairs.len());
        assert!(pairs.iter().all(|p| p.skew_ns() == 16_000_000));
    }

    #[test]
    fn frames_lost_on_both_sides_never_pair_across_the_gap() {
        // Left loses frame 10, right frame 11: left 11 and right 10 are 27 ms
        // apart, each other's nearest, and still not a pair.
        let left: Vec<i64> = (0..20).filter(|&i| i != 10).map(|i| i * PERIOD).collect();
        let right: Vec<i64> = (0..20).filter(|&i| i != 11).map(|i| i * PERIOD + 6_000_000).collect();
        let (pairs, unpaired) = pair_all(&left, &right);
        assert!(
            pairs.iter().all(|p| p.skew_ns() == 6_000_000),
            "{:?}",
            pairs.iter().map(Pair::skew_ns).collect::<Vec<_>>()
        );
        assert_eq!(pairs.len(), 18);
        assert_eq!(unpaired, [1, 1]);
    }

    #[test]
    fn drifting_clocks_skip_a_frame_when_the_phase_wraps() {
        // The right camera runs 1% fast: every ~100 frames it gains a whole frame.
        let left: Vec<i64> = (0..300).map(|i| i * PERIOD).collect();
        let right: Vec<i64> = (0..303).map(|i| i * PERIOD * 99 / 100).collect();
        let (pairs, unpaired) = pair_all(&left, &right);
        assert!(pairs.iter().all(|p| 2 * p.skew_ns().abs() <= PERIOD), "always the nearest frame");
        assert_eq!(pairs.len() as u64 + unpaired[0], 300);
        assert!(unpaired[1] >= 2, "{unpaired:?}");
    }

    #[test]
    fn a_stopped_camera_bounds_what_waits() {
        let mut pairer = Pairer::new(PERIOD, 4);
        for i in 0..100 {
            assert!(pairer.push(Side::Left, frame(i * PERIOD)).is_empty());
        }
        assert_eq!(pairer.unpaired(), [96, 0]);
        // The right camera comes back: it pairs with the newest left frames.
        let pairs = pairer.push(Side::Right, frame(99 * PERIOD + 1_000_000));
        assert_eq!(pairs.len(), 1);
        assert_eq!(pairs[0].left.stamp_ns, 99 * PERIOD);
        assert_eq!(pairer.unpaired(), [99, 0], "the older left frames had no partner");
    }
}
