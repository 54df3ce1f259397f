//! `phone.tcp`: a TCP server phones stream their sensors to (docs/phone.md).
//!
//! One thread accepts connections, one thread per connection reads lines;
//! each line goes to the phone's [`Link`], so bad lines are counted and
//! logged and never end a connection.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec, Ports};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::hub::{LineParams, Out, PhoneHub, StartTransport};
use super::link::{Admission, Gone, Link, Slot, spawn_acceptor, timed_out};

/// A TCP server for phone sensors: JSON lines (rotation vector, linear
/// acceleration, accelerometer, gyroscope, magnetometer, GPS) or NMEA 0183
/// sentences (GGA, RMC, GLL, VTG, GSA, ZDA), or HyperIMU's CSV and JSON
/// (its TCP stream), from one or more phones (over
/// `adb reverse` or Wi-Fi). Each phone's clock offset to the host is
/// estimated (the minimum of receive time minus device time) and samples are
/// stamped on the host clock. Binds 127.0.0.1 unless `bind` says otherwise
/// (IPv4 or IPv6). A connection silent for `idle_timeout_s` is closed, so
/// idle or half-open connections cannot hold every slot.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default)]
pub struct PhoneTcp {
    /// TCP port.
    pub port: u16,
    /// Longer lines are discarded (counted), bytes.
    #[schemars(range(min = 64, max = 1048576))]
    pub max_line_bytes: usize,
    #[serde(flatten)]
    #[allow(missing_docs)]
    pub lines: LineParams,
}

impl Default for PhoneTcp {
    fn default() -> Self {
        Self { port: 5555, max_line_bytes: 4096, lines: LineParams::default() }
    }
}

impl BuiltinOperator for PhoneTcp {
    const NAME: &'static str = "phone.tcp";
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
        let limits = Limits { max_line: self.max_line_bytes, idle_timeout: server.idle_timeout() };
        let admission = Admission::from(&server);
        let transport: StartTransport = Box::new(move |shared, events| {
            let listener = TcpListener::bind(address)
                .map_err(|e| format!("phone.tcp cannot listen on {address}: {e} (is another server on that port?)"))?;
            tracing::info!(%address, "phone.tcp: listening");
            let serve = move |stream: TcpStream, peer: SocketAddr, slot: Slot| {
                let link = Link::open(slot, peer, events.clone(), PhoneTcp::NAME).with_format(format.clone());
                serve(stream, link, limits);
            };
            spawn_acceptor(PhoneTcp::NAME, listener, shared, admission, refuse, serve)
        });
        Ok(NodeImpl::Source(Box::new(PhoneHub::new(PhoneTcp::NAME, server, transport))))
    }
}

/// Tells a refused phone why, in a line.
fn refuse(stream: &mut TcpStream, refusal: &str) {
    let _ = stream.write_all(format!("error: {refusal}\n").as_bytes());
}

/// What a connection may do.
#[derive(Clone, Copy)]
pub(super) struct Limits {
    /// Longer lines are dropped.
    pub max_line: usize,
    /// Silent this long, the connection is closed.
    pub idle_timeout: Option<Duration>,
}

/// Reads lines from one phone until it disconnects, falls silent for too
/// long, or the server stops.
pub(super) fn serve(mut stream: TcpStream, link: Link, limits: Limits) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let mut lines = LineReader { line: Vec::with_capacity(256), discarding: false, max_line: limits.max_line };
    let mut buffer = [0u8; 8192];
    let mut last_line = Instant::now();
    let reason = loop {
        if link.shared().stopping() {
            break "server stopped".to_string();
        }
        if limits.idle_timeout.is_some_and(|limit| last_line.elapsed() > limit) {
            link.shared().timed_out.fetch_add(1, Ordering::Relaxed);
            break format!("no complete line for {:.0} s (idle_timeout_s)", last_line.elapsed().as_secs_f64());
        }
        let n = match stream.read(&mut buffer) {
            Ok(0) => {
                // A last line without its newline still counts.
                if lines.flush(&link).is_err() {
                    return;
                }
                break "closed by the phone".into();
            }
            Ok(n) => n,
            Err(e) if timed_out(&e) => {
                continue;
            }
            Err(e) => break e.to_string(),
        };
        match lines.feed(&buffer[..n], &link) {
            Ok(0) => {}
            Ok(_) => last_line = Instant::now(),
            Err(Gone) => return,
        }
    };
    link.close(reason);
}

/// Splits a connection's bytes into lines, within the length limit.
struct LineReader {
    line: Vec<u8>,
    /// Dropping an oversize line up to its newline.
    discarding: bool,
    max_line: usize,
}

impl LineReader {
    /// Handles received bytes; returns how many lines ended in them.
    fn feed(&mut self, bytes: &[u8], link: &Link) -> Result<usize, Gone> {
        let mut ended = 0;
        for &byte in bytes {
            if byte != b'\n' {
                if !self.discarding {
                    if self.line.len() < self.max_line {
                        self.line.push(byte);
                    } else {
                        // Too long: drop it and what follows up to the next newline.
                        self.discarding = true;
                        self.line.clear();
                        link.shared().oversize.fetch_add(1, Ordering::Relaxed);
                    }
                }
                continue;
            }
            ended += 1;
            if !std::mem::take(&mut self.discarding) {
                self.flush(link)?;
            }
        }
        Ok(ended)
    }

    /// Hands on the line so far, if any.
    fn flush(&mut self, link: &Link) -> Result<(), Gone> {
        let line = std::mem::take(&mut self.line);
        if self.discarding {
            return Ok(());
        }
        link.deliver(&line)
    }
}
