//! The message envelope: capture timestamp, sequence number and payload.

use std::sync::OnceLock;

use quanta::Instant;

use serde::{Deserialize, Serialize};

use crate::payload::Payload;

/// Which clock a timestamp was read from. Stamps on different clocks are
/// ordered as plain numbers; sources document which clock they use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// The engine's monotonic clock ([`engine_now_ns`]), for live capture;
    /// recordings store it as Unix time ([`Timestamp::recorded_ns`]).
    Host,
    /// Unix time (CLOCK_REALTIME).
    Unix,
    /// A recording's own time base (replay, simulation).
    Dataset,
    /// A remote device's clock (e.g. a phone), by device index.
    Device(u16),
}

/// A capture timestamp: nanoseconds on a named clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Timestamp {
    /// Nanoseconds since the clock's epoch.
    pub nanos: i64,
    /// The clock the value was read from.
    pub clock: Clock,
}

impl Timestamp {
    /// A timestamp on the dataset clock.
    pub fn dataset(nanos: i64) -> Self {
        Self { nanos, clock: Clock::Dataset }
    }
}

/// The envelope around every payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// When the data was captured.
    pub stamp: Timestamp,
    /// Per-stream (per output port) sequence number, from 0.
    pub seq: u64,
    /// When the source emitted the data this message derives from, on the
    /// engine's monotonic clock ([`engine_now_ns`]); used for end-to-end latency.
    pub origin_ns: u64,
}

/// A message on an edge. Cloning shares the payload.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// Timestamp, sequence, origin.
    pub header: Header,
    /// The data.
    pub payload: Payload,
}

/// Nanoseconds since the engine's first use of its clock: the time base of
/// [`Header::origin_ns`] and of latency measurements. Read from the CPU's
/// time-stamp counter where it is reliable (`quanta`): it is read several
/// times per message, and the OS clock costs several times more.
pub fn engine_now_ns() -> u64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    EPOCH.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// Unix time (CLOCK_REALTIME), ns, of an engine-clock reading: the wall
/// clock read once, at the first call, plus the engine clock since. So a
/// run's stamps keep their spacing even if the wall clock is stepped, and
/// recordings made on one machine line up.
pub fn engine_to_unix_ns(engine_ns: i64) -> i64 {
    engine_ns + unix_offset_ns()
}

/// The engine-clock reading of a Unix time (the inverse of
/// [`engine_to_unix_ns`]): how a stamp another process or machine sent as
/// Unix time lands on this one's host clock.
pub fn unix_to_engine_ns(unix_ns: i64) -> i64 {
    unix_ns - unix_offset_ns()
}

/// Unix time minus engine time, read once.
fn unix_offset_ns() -> i64 {
    static OFFSET: OnceLock<i64> = OnceLock::new();
    *OFFSET.get_or_init(|| {
        let engine = engine_now_ns() as i64;
        let unix =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64);
        unix - engine
    })
}

impl Timestamp {
    /// The stamp as recordings and viewers show it: host-clock stamps as
    /// Unix time ([`engine_to_unix_ns`]), others (datasets, replays,
    /// devices) as they are.
    pub fn recorded_ns(&self) -> i64 {
        match self.clock {
            Clock::Host => engine_to_unix_ns(self.nanos),
            _ => self.nanos,
        }
    }
}
