//! Whether every viewer has stopped reading, from the kernel's send queues
//! of the server's connections (Linux's `/proc/net/tcp` and `tcp6`).
//!
//! The WebSocket server drops what a viewer does not take, but only after
//! the view has encoded it: a viewer that hangs would still cost the
//! encoding. A connection whose send queue holds bytes that have not moved
//! between two looks has a shut receive window: its viewer reads nothing.
//! When every connection is like that, the view stops encoding images until
//! one moves again. Where the tables cannot be read, nothing counts as
//! stalled and the view encodes as usual.

use std::collections::HashMap;
use std::time::{Duration, Instant};

/// How often the tables are read (a look costs a few microseconds per connection).
const LOOK_EVERY: Duration = Duration::from_millis(250);

/// TCP's ESTABLISHED state in the tables.
const ESTABLISHED: &str = "01";

/// Watches the connections to one local port.
pub(super) struct StallWatch {
    port: u16,
    /// Each connection's send queue at the last look, by remote address.
    queued: HashMap<String, u64>,
    all_stalled: bool,
    looked: Option<Instant>,
}

impl StallWatch {
    /// Watches the connections a server listening on `port` accepted.
    pub(super) fn new(port: u16) -> Self {
        Self { port, queued: HashMap::new(), all_stalled: false, looked: None }
    }

    /// Whether there are viewers and none of them has read since the last look.
    pub(super) fn all_stalled(&mut self) -> bool {
        if self.looked.is_some_and(|at| at.elapsed() < LOOK_EVERY) {
            return self.all_stalled;
        }
        self.looked = Some(Instant::now());
        let tables = ["/proc/net/tcp", "/proc/net/tcp6"].map(|path| std::fs::read_to_string(path).unwrap_or_default());
        let now = send_queues(self.port, tables.iter().map(String::as_str));
        self.all_stalled = every_one_stalled(&self.queued, &now);
        self.queued = now;
        self.all_stalled
    }
}

/// Whether there are connections `now` and each holds the same unsent
/// bytes as `before` (a new connection has not stalled yet).
fn every_one_stalled(before: &HashMap<String, u64>, now: &HashMap<String, u64>) -> bool {
    !now.is_empty() && now.iter().all(|(remote, queued)| *queued > 0 && before.get(remote) == Some(queued))
}

/// The send queue (bytes) of each established connection whose local port
/// is `port`, by remote address, from tables in `/proc/net/tcp`'s format.
fn send_queues<'a>(port: u16, tables: impl Iterator<Item = &'a str>) -> HashMap<String, u64> {
    let local_port = format!(":{port:04X}");
    tables
        .flat_map(|table| table.lines().skip(1))
        .filter_map(|line| {
            // sl local_address rem_address st tx_queue:rx_queue ...
            let fields: Vec<&str> = line.split_whitespace().take(5).collect();
            let [_, local, remote, state, queues] = fields[..] else { return None };
            if !local.ends_with(&local_port) || state != ESTABLISHED {
                return None;
            }
            let tx = u64::from_str_radix(queues.split(':').next()?, 16).ok()?;
            Some((remote.to_string(), tx))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE: &str = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100007F:223D 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 1 1 0000000000000000 100 0 0 10 0
   1: 0100007F:223D 0100007F:9C40 01 003F0000:00000000 01:00000014 00000000     0        0 2 1 0000000000000000 20 4 30 10 -1
   2: 0100007F:9C40 0100007F:223D 01 00000000:00200000 00:00000000 00000000     0        0 3 1 0000000000000000 20 4 30 10 -1
   3: 0100007F:223D 0100007F:9C41 01 00000000:00000000 00:00000000 00000000     0        0 4 1 0000000000000000 20 4 30 10 -1
";

    #[test]
    fn only_the_servers_established_connections_count() {
        let queues = send_queues(0x223D, [TABLE].into_iter());
        let expected = HashMap::from([("0100007F:9C40".to_string(), 0x3F0000), ("0100007F:9C41".to_string(), 0)]);
        assert_eq!(queues, expected, "the listener and the client's own end are not the server's viewers");
    }

    #[test]
    fn a_queue_that_does_not_move_is_stalled_and_an_empty_one_is_not() {
        let queues = |entries: &[(&str, u64)]| -> HashMap<String, u64> {
            entries.iter().map(|(remote, queued)| (remote.to_string(), *queued)).collect()
        };
        let before = queues(&[("a", 100), ("b", 0), ("c", 50)]);
        assert!(every_one_stalled(&before, &queues(&[("a", 100)])));
        assert!(every_one_stalled(&before, &queues(&[("a", 100), ("c", 50)])));
        assert!(!every_one_stalled(&before, &queues(&[("a", 100), ("c", 40)])), "c is reading");
        assert!(!every_one_stalled(&before, &queues(&[("b", 0)])), "an empty queue is a viewer keeping up");
        assert!(!every_one_stalled(&before, &queues(&[("a", 100), ("d", 100)])), "d just came");
        assert!(!every_one_stalled(&before, &queues(&[])), "no viewers");
        assert!(send_queues(0x223D, [""].into_iter()).is_empty(), "no table to read: nothing is stalled");
    }
}
