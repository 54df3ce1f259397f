//! `phone.udp`: phones that send datagrams rather than connect: NMEA over
//! UDP (GPS forwarders, GPS2IP's UDP push) and HyperIMU's UDP stream. Each
//! sending address is a phone; one that falls silent is let go.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use crossbeam_channel::Sender;
use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec, Ports};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::hub::{LineParams, Out, PhoneHub, StartTransport};
use super::link::{Event, LineFormat, Link, Shared, timed_out};

/// A UDP port for phone sensors: each datagram holds one or more lines of
/// flow's JSON, NMEA 0183 sentences, or HyperIMU's CSV (`hyperimu_columns`)
/// or JSON. Each sending address is a phone (a device with its own clock
/// offset); one silent for `idle_timeout_s` is let go. The same outputs and
/// statuses as `phone.tcp`. Binds 127.0.0.1 unless `bind` says otherwise.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default)]
pub struct PhoneUdp {
    /// UDP port (10110 is NMEA over IP's own).
    pub port: u16,
    /// Longer datagrams are discarded (counted as oversize), bytes.
    #[schemars(range(min = 64, max = 65507))]
    pub max_datagram_bytes: usize,
    #[serde(flatten)]
    #[allow(missing_docs)]
    pub lines: LineParams,
}

impl Default for PhoneUdp {
    fn default() -> Self {
        Self { port: 10110, max_datagram_bytes: 8192, lines: LineParams::default() }
    }
}

impl BuiltinOperator for PhoneUdp {
    const NAME: &'static str = "phone.udp";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        self.lines.check(self.port).map(|_| ())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        self.check(ctx)?;
        let (address, format) = self.lines.check(self.port)?;
        let server = self.lines.server;
        let receiver = Receiver {
            format,
            max_datagram: self.max_datagram_bytes,
            max_phones: server.max_connections,
            max_per_address: server.max_per_address,
            idle_timeout: server.idle_timeout(),
        };
        let transport: StartTransport = Box::new(move |shared, events| {
            let socket = UdpSocket::bind(address)
                .map_err(|e| format!("phone.udp cannot listen on {address}: {e} (is another server on that port?)"))?;
            socket.set_read_timeout(Some(Duration::from_millis(100)))?;
            tracing::info!(%address, "phone.udp: listening");
            std::thread::Builder::new()
                .name("flow:phone.udp".into())
                .spawn(move || receiver.run(&socket, &shared, &events))
                .map_err(|e| format!("phone.udp cannot start its thread: {e}").into())
        });
        Ok(NodeImpl::Source(Box::new(PhoneHub::new(PhoneUdp::NAME, server, transport))))
    }
}

/// The receiving thread's settings.
struct Receiver {
    format: LineFormat,
    max_datagram: usize,
    max_phones: usize,
    max_per_address: usize,
    idle_timeout: Option<Duration>,
}

impl Receiver {
    /// Reads datagrams until the server stops; each sender is a phone.
    fn run(self, socket: &UdpSocket, shared: &Arc<Shared>, events: &Sender<Event>) {
        let mut phones: HashMap<SocketAddr, (Link, Instant)> = HashMap::new();
        // One byte more than allowed tells an oversize datagram from one that fits.
        let mut buffer = vec![0u8; self.max_datagram + 1];
        while !shared.stopping() {
            if let Some(limit) = self.idle_timeout {
                let silent: Vec<SocketAddr> =
                    phones.iter().filter(|(_, (_, last))| last.elapsed() > limit).map(|(peer, _)| *peer).collect();
                for peer in silent {
                    if let Some((link, last)) = phones.remove(&peer) {
                        shared.timed_out.fetch_add(1, Ordering::Relaxed);
                        link.close(format!("no datagram for {:.0} s (idle_timeout_s)", last.elapsed().as_secs_f64()));
                    }
                }
            }
            let (n, peer) = match socket.recv_from(&mut buffer) {
                Ok(received) => received,
                Err(e) if timed_out(&e) => {
                    continue;
                }
                Err(e) => {
                    tracing::warn!(error = %e, "phone.udp: receive failed");
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
            };
            if n > self.max_datagram {
                shared.oversize.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            if !phones.contains_key(&peer) && !self.admit(&phones, peer.ip(), shared) {
                continue;
            }
            let (link, last) = phones.entry(peer).or_insert_with(|| {
                let link = Link::detached(shared.clone(), peer.to_string(), events.clone(), PhoneUdp::NAME);
                (link.with_format(self.format.clone()), Instant::now())
            });
            *last = Instant::now();
            let lines = buffer[..n].split(|b| *b == b'\n');
            if lines.map(|line| link.deliver(line)).any(|delivered| delivered.is_err()) {
                return;
            }
        }
        for (_, (link, _)) in phones {
            link.close("server stopped".into());
        }
    }

    /// Whether a new sender from `ip` may be a phone (counted as refused if not).
    fn admit(&self, phones: &HashMap<SocketAddr, (Link, Instant)>, ip: IpAddr, shared: &Shared) -> bool {
        let from_ip = phones.keys().filter(|peer| peer.ip() == ip).count();
        let admitted = phones.len() < self.max_phones && from_ip < self.max_per_address;
        if !admitted {
            shared.refused.fetch_add(1, Ordering::Relaxed);
        }
        admitted
    }
}
