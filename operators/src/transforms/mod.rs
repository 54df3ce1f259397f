//! Built-in transforms.

pub mod fail;
pub mod passthrough;
pub mod scale;
