//! Phone sensors: the line protocol ([`protocol`]) and the servers that
//! take it: `phone.tcp` (lines over TCP) and `phone.web` (a page any phone's
//! browser opens, over a WebSocket), both on one [`hub`].

pub mod hub;
pub mod messages;
mod nmea_clock;
pub mod protocol;
pub mod send;
pub mod tcp;
mod tls;
pub mod web;
