//! Built-in sources.

pub mod counter;
pub mod pattern;
pub mod ticker;
