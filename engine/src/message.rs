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
    /// The host's monotonic clock (CLOCK_MONOTONIC), for live capture.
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
