//! Edges across processes and machines over Zenoh (docs/distributed.md):
//! `zenoh.publish` sends a graph's messages, `zenoh.subscribe` brings them
//! into another graph with their stamps and order. [`wire`] is what crosses
//! a link (no Zenoh types), [`session`] the settings both sides take.

pub mod publish;
pub mod session;
pub mod subscribe;
pub mod wire;
