//! Phone sensors (docs/phone.md): flow's line protocol ([`protocol`]) and
//! the apps' formats ([`apps`]), and the sources that take them, all one
//! [`hub`] behind different transports: `phone.web` (a page any phone's
//! browser opens, over a WebSocket; Sensor Logger's pushes), `phone.tcp`
//! (lines over TCP), `phone.udp` (datagrams) and `phone.client` (flow
//! connects to the phone: SensorServer, GPS2IP).

pub mod apps;
pub mod client;
pub mod hub;
pub mod link;
pub mod messages;
mod nmea_clock;
pub mod protocol;
pub mod send;
pub mod tcp;
mod tls;
pub mod udp;
pub mod web;
