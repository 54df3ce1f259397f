//! MCAP recording and replay: flow's topics and schemas, shared by
//! `mcap.record`, `mcap.replay` and `flow mcap-info`.
//!
//! Images, GPS fixes, poses and transforms use Foxglove's well-known
//! protobuf schemas, so Foxglove, the `mcap` CLI and any MCAP reader open
//! the files; phone samples use small JSON schemas named `flow.*`.
//! [`topics`] is the table of them; docs/recording.md lists them. [`bag`]
//! finds the files of a rosbag2 directory.

pub mod bag;
pub mod info;
pub mod read;
mod read_ahead;
pub mod record;
pub mod replay;
mod ros2;
pub mod topics;

use std::time::Duration;

use foxglove::messages::Timestamp as FoxgloveTime;

/// A stamp in ns as a Foxglove timestamp (stamps before the epoch clamp to 0).
pub(crate) fn foxglove_time(nanos: i64) -> FoxgloveTime {
    let d = Duration::from_nanos(nanos.max(0) as u64);
    FoxgloveTime::new(d.as_secs().min(u32::MAX as u64) as u32, d.subsec_nanos())
}

/// A Foxglove timestamp in ns.
fn nanos(time: &FoxgloveTime) -> i64 {
    time.sec() as i64 * 1_000_000_000 + time.nsec() as i64
}
