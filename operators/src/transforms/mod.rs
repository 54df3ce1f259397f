//! Built-in transforms.

pub mod density;
pub mod fail;
pub mod passthrough;
pub mod scale;
