//! Built-in sinks.

pub mod json;
pub mod null;
pub mod slow;
