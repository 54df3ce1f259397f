//! Phone sensors over TCP: the line protocol ([`protocol`]) and the `phone.tcp` server.

pub mod messages;
pub mod protocol;
pub mod send;
pub mod server;
