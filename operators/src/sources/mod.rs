//! Built-in sources.

pub mod counter;
mod dataset;
pub mod euroc;
pub mod images;
pub mod kitti;
pub mod pattern;
pub mod ticker;
#[cfg(feature = "opencv")]
pub mod video;
