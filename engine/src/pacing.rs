//! Replay pacing: `--realtime` and `--speed X` release messages at their
//! timestamps' pace instead of as fast as possible.

use std::time::{Duration, Instant};

use crate::node::StopToken;

/// The longest a pacer sleeps before it looks at the stop token again.
const STOP_CHECK: Duration = Duration::from_millis(20);

/// Holds a source back until each stamp is due.
#[derive(Debug, Clone)]
pub struct Pacer {
    speed: f64,
    /// The first stamp seen and the wall time it was released.
    start: Option<(i64, Instant)>,
    /// A stop ends the wait: a gap in a recording must not hold a Ctrl-C.
    stop: StopToken,
}

impl Pacer {
    /// Paces at `speed` times real time (1.0 = real time) until `stop`.
    pub fn new(speed: f64, stop: StopToken) -> Self {
        Self { speed, start: None, stop }
    }

    /// Sleeps until the message stamped `nanos` is due: `true`, or `false`
    /// if the run stopped first (the message is not due yet: not to be sent).
    pub fn wait_until_due(&mut self, nanos: i64) -> bool {
        let (first, wall) = *self.start.get_or_insert((nanos, Instant::now()));
        let offset = (nanos - first).max(0) as f64 / self.speed;
        let due = wall + Duration::from_nanos(offset as u64);
        loop {
            let now = Instant::now();
            if due <= now {
                return true;
            }
            if self.stop.is_stopped() {
                return false;
            }
            std::thread::sleep((due - now).min(STOP_CHECK));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn releases_at_the_stamps_pace() {
        let mut pacer = Pacer::new(2.0, StopToken::default());
        let started = Instant::now();
        assert!(pacer.wait_until_due(1_000_000_000));
        assert!(pacer.wait_until_due(1_040_000_000)); // 40 ms of stamps at 2x: 20 ms of wall time
        assert!(started.elapsed() >= Duration::from_millis(20));
    }

    #[test]
    fn a_stop_ends_the_wait() {
        let stop = StopToken::default();
        let mut pacer = Pacer::new(1.0, stop.clone());
        assert!(pacer.wait_until_due(0));
        stop.stop();
        // An hour of stamps: returns at once, not due.
        assert!(!pacer.wait_until_due(3_600_000_000_000));
    }
}
