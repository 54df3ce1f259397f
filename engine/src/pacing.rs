//! Replay pacing: `--realtime` and `--speed X` release messages at their
//! timestamps' pace instead of as fast as possible.

use std::time::{Duration, Instant};

/// Holds a source back until each stamp is due.
#[derive(Debug, Clone)]
pub struct Pacer {
    speed: f64,
    /// The first stamp seen and the wall time it was released.
    start: Option<(i64, Instant)>,
}

impl Pacer {
    /// Paces at `speed` times real time (1.0 = real time).
    pub fn new(speed: f64) -> Self {
        Self { speed, start: None }
    }

    /// Sleeps until the message stamped `nanos` is due.
    pub fn wait_until_due(&mut self, nanos: i64) {
        let (first, wall) = *self.start.get_or_insert((nanos, Instant::now()));
        let offset = (nanos - first).max(0) as f64 / self.speed;
        let due = wall + Duration::from_nanos(offset as u64);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn releases_at_the_stamps_pace() {
        let mut pacer = Pacer::new(2.0);
        let started = Instant::now();
        pacer.wait_until_due(1_000_000_000);
        pacer.wait_until_due(1_040_000_000); // 40 ms of stamps at 2x: 20 ms of wall time
        assert!(started.elapsed() >= Duration::from_millis(20));
    }
}
