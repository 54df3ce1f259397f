//! How flow's data looks in a viewer: Foxglove's schemas and conventions,
//! shared by `mcap.record` (files) and `foxglove.live` (the live view).
//! [`frames`] is the transform tree and the poses' axes, [`calibration`]
//! the cameras' models, [`encode`] each payload as a Foxglove message; `stall`
//! tells the live view when no viewer is reading.

pub mod calibration;
pub mod encode;
pub mod frames;
pub mod live;
mod stall;
