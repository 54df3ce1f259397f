//! Built-in sinks.

pub mod json;
pub mod null;
pub mod ply;
pub mod slow;
pub mod trajectory;
pub mod verdicts;
