//! `phone.web`: phone sensors with nothing to install. flow serves one page
//! (embedded in the binary) that reads the browser's sensors and position
//! and sends them back over a WebSocket on the same port, one protocol line
//! per message (docs/phone.md).
//!
//! Each connection is HTTP or HTTPS, as its first byte tells (a TLS
//! handshake starts with 0x16); browsers give sensors only to secure
//! contexts: `http://localhost` (USB, `adb reverse`) or HTTPS with flow's
//! self-signed certificate ([`super::tls`]). The phone's clock is measured by
//! ping/pong round trips over the socket; the least delayed bounds the error.

use std::collections::{HashMap, VecDeque};
use std::io::{ErrorKind, Read, Write};
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flow_engine::message::engine_now_ns;
use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec, Ports};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use tungstenite::protocol::{Role, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use super::apps::SensorLoggerPush;
use super::hub::{Out, PhoneHub, ServerParams, StartTransport};
use super::link::{Admission, Event, Link, Shared, Slot, spawn_acceptor, timed_out};
use super::tls;

/// A web page for phone sensors: open the URL flow prints (or scan its QR
/// code) in the phone's browser, allow the sensors and location, and the
/// page streams the absolute orientation, linear acceleration, gyroscope
/// and position over a WebSocket on the same port. The same outputs and
/// statuses as `phone.tcp`; several phones at once. Serves HTTP (secure on
/// localhost: USB with `adb reverse`) and HTTPS with a self-signed
/// certificate flow makes once and keeps (phones on the Wi-Fi accept it
/// once). The phone's clock is measured by WebSocket round trips. Also
/// takes Sensor Logger's HTTP pushes (`POST /sensorlogger`). Binds
/// 127.0.0.1 unless `bind` says otherwise.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default)]
pub struct PhoneWeb {
    /// TCP port, for the page and its WebSocket, HTTP and HTTPS alike.
    pub port: u16,
    /// Longer WebSocket messages close the connection (counted as oversize), bytes.
    #[schemars(range(min = 256, max = 1048576))]
    pub max_message_bytes: usize,
    /// Longer Sensor Logger pushes are refused (413), bytes.
    #[schemars(range(min = 1024, max = 67108864))]
    pub max_push_bytes: usize,
    /// Serve HTTPS as well as HTTP (with a self-signed certificate made on first use).
    pub https: bool,
    /// Where the certificate is kept (relative to the graph file); empty: `$XDG_DATA_HOME/flow/phone.web` (else `~/.local/share/flow/phone.web`).
    pub certificate_dir: String,
    /// How often the page's clock is measured, s (after a quick first few).
    #[schemars(range(min = 0.1, max = 60.0))]
    pub ping_interval_s: f64,
    #[serde(flatten)]
    #[allow(missing_docs)]
    pub server: ServerParams,
}

impl Default for PhoneWeb {
    fn default() -> Self {
        Self {
            port: 8443,
            max_message_bytes: 4096,
            max_push_bytes: 4 << 20,
            https: true,
            certificate_dir: String::new(),
            ping_interval_s: 1.0,
            server: ServerParams::default(),
        }
    }
}

impl BuiltinOperator for PhoneWeb {
    const NAME: &'static str = "phone.web";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        self.server.address(self.port).map(|_| ())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        self.check(ctx)?;
        let address = self.server.address(self.port)?;
        let certificate_dir = if self.certificate_dir.is_empty() {
            tls::default_dir()
        } else {
            ctx.resolve(&PathBuf::from(&self.certificate_dir))
        };
        let session = Session {
            max_message: self.max_message_bytes,
            max_push: self.max_push_bytes,
            max_pushers: self.server.max_connections,
            idle_timeout: self.server.idle_timeout(),
            ping_interval: Duration::from_secs_f64(self.ping_interval_s),
        };
        let (admission, https) = (Admission::from(&self.server), self.https);
        let transport: StartTransport = Box::new(move |shared, events| {
            // The certificate first: once the port is open, a client may already ask for it.
            let tls = https.then(|| secure(&certificate_dir, address)).flatten();
            let listener = TcpListener::bind(address)
                .map_err(|e| format!("phone.web cannot listen on {address}: {e} (is another server on that port?)"))?;
            announce(address, tls.is_some());
            let pushers = Pushers::default();
            let serve = move |stream: TcpStream, peer: SocketAddr, slot: Slot| {
                let connection = Connection { slot, pushers: pushers.clone(), peer, events: events.clone(), session };
                connection.serve(stream, tls.clone());
            };
            spawn_acceptor(PhoneWeb::NAME, listener, shared, admission, refuse, serve)
        });
        Ok(NodeImpl::Source(Box::new(PhoneHub::new(PhoneWeb::NAME, self.server, transport))))
    }
}

/// The TLS configuration for `address`, or none (logged) if the certificate cannot be kept.
fn secure(dir: &std::path::Path, address: SocketAddr) -> Option<Arc<rustls::ServerConfig>> {
    let mut names = vec!["localhost".to_string(), "127.0.0.1".to_string(), "::1".to_string()];
    names.extend(reachable_address(address).map(|ip| ip.to_string()).filter(|ip| !names.contains(ip)));
    match tls::load_or_create(dir, &names) {
        Ok(tls) => {
            if tls.created {
                tracing::info!(certificate = %tls.certificate.display(), "phone.web: made a self-signed certificate (a phone accepts it once)");
            }
            Some(tls.config)
        }
        Err(error) => {
            tracing::warn!(%error, "phone.web: serving HTTP only");
            None
        }
    }
}

/// The address a phone on the network reaches the host at: the bound one,
/// or for `0.0.0.0`/`::` the one the host's default route leaves from.
fn reachable_address(address: SocketAddr) -> Option<IpAddr> {
    let ip = address.ip();
    if ip.is_loopback() {
        return None;
    }
    if !ip.is_unspecified() {
        return Some(ip);
    }
    // Connecting a UDP socket sends nothing; it only picks the route (to a documentation address).
    let probe = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0)).ok()?;
    probe.connect((Ipv4Addr::new(192, 0, 2, 1), 9)).ok()?;
    probe.local_addr().ok().map(|local| local.ip()).filter(|ip| !ip.is_unspecified() && !ip.is_loopback())
}

/// Says where to point the phone: the URL on standard error, and as a QR
/// code when that is a terminal.
fn announce(address: SocketAddr, tls: bool) {
    let port = address.port();
    let local = format!("http://localhost:{port}/");
    let url = match reachable_address(address) {
        Some(ip) => {
            let host = if ip.is_ipv6() { format!("[{ip}]") } else { ip.to_string() };
            format!("{}://{host}:{port}/", if tls { "https" } else { "http" })
        }
        None => local.clone(),
    };
    // Printed, not logged: the one thing a user must read to connect a phone.
    let _ = writeln!(
        std::io::stderr(),
        "\nphone.web: open {url} in the phone's browser (over USB: `adb reverse tcp:{port} tcp:{port}`, then {local})"
    );
    use std::io::IsTerminal;
    if std::io::stderr().is_terminal()
        && let Ok(code) = qrcode::QrCode::new(url.as_bytes())
    {
        use qrcode::render::unicode::Dense1x2;
        let picture = code.render::<Dense1x2>().dark_color(Dense1x2::Light).light_color(Dense1x2::Dark).build();
        let _ = writeln!(std::io::stderr(), "{picture}");
    }
    tracing::info!(%address, %url, "phone.web: listening");
}

/// Tells a refused browser why.
fn refuse(stream: &mut TcpStream, refusal: &str) {
    let _ = respond(stream, "503 Service Unavailable", "text/plain; charset=utf-8", refusal.as_bytes());
}

fn respond(stream: &mut impl Write, status: &str, content_type: &str, body: &[u8]) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body)?;
    stream.flush()
}

/// The page: HTML, CSS and script in one file, no CDN.
const PAGE: &str = include_str!("page.html");

/// The longest request head read, bytes.
const MAX_REQUEST: usize = 8192;
/// How long a connection has to send its request (and TLS handshake).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);

/// What a phone's WebSocket or push may do.
#[derive(Clone, Copy)]
struct Session {
    max_message: usize,
    max_push: usize,
    max_pushers: usize,
    idle_timeout: Option<Duration>,
    ping_interval: Duration,
}

/// Phones that push (Sensor Logger), by their `deviceId`.
type Pushers = Arc<Mutex<HashMap<String, Arc<Link>>>>;

/// One accepted connection: a page load, a phone's WebSocket or a push.
struct Connection {
    slot: Slot,
    pushers: Pushers,
    peer: SocketAddr,
    events: crossbeam_channel::Sender<Event>,
    session: Session,
}

/// Why a request is refused: its status line.
struct Refusal(&'static str);

impl Connection {
    /// Serves the connection over TLS if it starts a handshake and HTTPS is on, else as plain HTTP.
    fn serve(self, stream: TcpStream, tls: Option<Arc<rustls::ServerConfig>>) {
        let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
        let _ = stream.set_write_timeout(Some(Duration::from_secs(2)));
        let deadline = Instant::now() + REQUEST_TIMEOUT;
        let mut first = [0u8; 1];
        let starts_tls = loop {
            match stream.peek(&mut first) {
                Ok(0) => return,
                Ok(_) => break first[0] == 0x16,
                Err(e) if timed_out(&e) && Instant::now() < deadline => continue,
                Err(_) => return,
            }
        };
        match tls {
            Some(config) if starts_tls => match rustls::ServerConnection::new(config) {
                Ok(session) => self.http(rustls::StreamOwned::new(session, stream), deadline),
                Err(e) => tracing::warn!(error = %e, "phone.web: cannot start TLS"),
            },
            _ => self.http(stream, deadline),
        }
    }

    /// Answers one request: the page, or the upgrade to the phone's WebSocket.
    fn http<S: Read + Write>(self, mut stream: S, deadline: Instant) {
        let shared = self.slot.shared();
        let refuse = |stream: &mut S, Refusal(status)| {
            shared.bad_requests.fetch_add(1, Ordering::Relaxed);
            let _ = respond(stream, status, "text/plain; charset=utf-8", status.as_bytes());
        };
        let Request { path, key, body, rest } = match read_request(&mut stream, deadline, self.session.max_push) {
            Ok(request) => request,
            Err(None) => return,
            Err(Some(refusal)) => return refuse(&mut stream, refusal),
        };
        if let Some(length) = body {
            let answer = read_body(&mut stream, rest, length, deadline).and_then(|body| self.push(&body));
            match answer {
                Ok(()) => {
                    let _ = respond(&mut stream, "200 OK", "text/plain; charset=utf-8", b"ok");
                }
                Err(Some(refusal)) => refuse(&mut stream, refusal),
                Err(None) => {}
            }
            return;
        }
        let _ = match (path.as_str(), key) {
            ("/ws", Some(key)) => {
                let accept = tungstenite::handshake::derive_accept_key(key.as_bytes());
                let head = format!(
                    "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n\r\n"
                );
                if stream.write_all(head.as_bytes()).and_then(|()| stream.flush()).is_ok() {
                    let config = WebSocketConfig::default()
                        .read_buffer_size(4096)
                        .write_buffer_size(0)
                        .max_write_buffer_size(64 << 10)
                        .max_message_size(Some(self.session.max_message))
                        .max_frame_size(Some(self.session.max_message));
                    let socket = WebSocket::from_partially_read(stream, rest, Role::Server, Some(config));
                    let (session, peer, events) = (self.session, self.peer, self.events);
                    session.run(socket, Link::open(self.slot, peer, events, PhoneWeb::NAME));
                }
                return;
            }
            ("/" | "/index.html", _) => respond(&mut stream, "200 OK", "text/html; charset=utf-8", PAGE.as_bytes()),
            ("/favicon.ico", _) => respond(&mut stream, "204 No Content", "text/plain", b""),
            _ => {
                shared.bad_requests.fetch_add(1, Ordering::Relaxed);
                let served = b"phone.web serves / and /ws (and POST /sensorlogger)";
                respond(&mut stream, "404 Not Found", "text/plain; charset=utf-8", served)
            }
        };
    }

    /// Takes a Sensor Logger push: each item a sample of the phone its
    /// `deviceId` names, a phone of its own from its first push on.
    fn push(&self, body: &[u8]) -> Result<(), Option<Refusal>> {
        let push = SensorLoggerPush::parse(body).map_err(|_| Some(Refusal("400 Bad Request")))?;
        let link = {
            let mut pushers = self.pushers.lock().unwrap_or_else(|p| p.into_inner());
            if !pushers.contains_key(&push.device_id) && pushers.len() >= self.session.max_pushers {
                return Err(Some(Refusal("503 Service Unavailable")));
            }
            let shared = self.slot.shared_arc();
            let peer = format!("Sensor Logger {} at {}", push.device_id, self.peer);
            let make = || Arc::new(Link::detached(shared, peer, self.events.clone(), PhoneWeb::NAME));
            pushers.entry(push.device_id.clone()).or_insert_with(make).clone()
        };
        for decoded in push.samples() {
            // The source has gone: the run is ending, nothing to answer.
            link.deliver_decoded(decoded, b"a Sensor Logger item").map_err(|_| None)?;
        }
        Ok(())
    }
}

/// A request head, as far as `phone.web` needs it.
struct Request {
    path: String,
    /// The WebSocket key of an upgrade.
    key: Option<String>,
    /// A push's body length (POST).
    body: Option<usize>,
    /// Bytes read past the head.
    rest: Vec<u8>,
}

/// Where Sensor Logger pushes (its HTTP Push URL: `http://<host>:<port>/sensorlogger`).
const PUSH_PATH: &str = "/sensorlogger";

/// Reads a request head within the deadline and size limit.
/// `Err(None)`: the client went away or stalled (nothing to answer).
fn read_request(stream: &mut impl Read, deadline: Instant, max_body: usize) -> Result<Request, Option<Refusal>> {
    let mut buffer = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let mut headers = [httparse::EMPTY_HEADER; 32];
        let mut request = httparse::Request::new(&mut headers);
        match request.parse(&buffer) {
            Ok(httparse::Status::Complete(length)) => {
                let path = request.path.unwrap_or("/").split('?').next().unwrap_or("/").to_string();
                let header = |name: &str| {
                    request
                        .headers
                        .iter()
                        .find(|h| h.name.eq_ignore_ascii_case(name))
                        .and_then(|h| std::str::from_utf8(h.value).ok())
                };
                let body = match (request.method, path.as_str()) {
                    (Some("GET"), _) => None,
                    (Some("POST"), PUSH_PATH) => match header("content-length").map(|l| l.trim().parse::<usize>()) {
                        Some(Ok(length)) if length <= max_body => Some(length),
                        Some(Ok(_)) => return Err(Some(Refusal("413 Content Too Large"))),
                        _ => return Err(Some(Refusal("411 Length Required"))),
                    },
                    _ => return Err(Some(Refusal("405 Method Not Allowed"))),
                };
                let upgrade = header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
                let key = header("sec-websocket-key").map(str::to_owned);
                if path == "/ws" && !(upgrade && key.is_some() && header("sec-websocket-version") == Some("13")) {
                    return Err(Some(Refusal("400 Bad Request")));
                }
                return Ok(Request { path, key: key.filter(|_| upgrade), body, rest: buffer[length..].to_vec() });
            }
            Ok(httparse::Status::Partial) if buffer.len() < MAX_REQUEST => {}
            Ok(httparse::Status::Partial) => return Err(Some(Refusal("431 Request Header Fields Too Large"))),
            Err(_) => return Err(Some(Refusal("400 Bad Request"))),
        }
        read_more(stream, &mut buffer, &mut chunk, deadline)?;
    }
}

/// Reads what comes next into `buffer`, within the deadline.
fn read_more(
    stream: &mut impl Read,
    buffer: &mut Vec<u8>,
    chunk: &mut [u8],
    deadline: Instant,
) -> Result<(), Option<Refusal>> {
    loop {
        match stream.read(chunk) {
            Ok(0) => return Err(None),
            Ok(n) => {
                buffer.extend_from_slice(&chunk[..n]);
                return Ok(());
            }
            Err(e) if timed_out(&e) && Instant::now() < deadline => {}
            // Not TLS after all, or a handshake that failed.
            Err(e) if e.kind() == ErrorKind::InvalidData => return Err(Some(Refusal("400 Bad Request"))),
            // A handshake the browser broke off (its certificate not yet accepted) ends here too.
            Err(_) => return Err(None),
        }
    }
}

/// Reads a body of `length` bytes, `rest` of it read already, within the deadline.
fn read_body(
    stream: &mut impl Read,
    mut rest: Vec<u8>,
    length: usize,
    deadline: Instant,
) -> Result<Vec<u8>, Option<Refusal>> {
    let mut chunk = [0u8; 8192];
    while rest.len() < length {
        read_more(stream, &mut rest, &mut chunk, deadline)?;
    }
    rest.truncate(length);
    Ok(rest)
}

/// The page's answer to a ping: its clock when it got it.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Pong {
    #[serde(rename = "type")]
    _type: String,
    id: u64,
    t: i64,
}

/// The phone's clock, from ping/pong round trips: the offset of the least
/// delayed of the recent ones, within half its round trip.
#[derive(Default)]
struct RoundTrips {
    /// Pings sent and not yet answered: id, host time sent.
    pending: VecDeque<(u64, i64)>,
    /// Recent answers: round trip, offset.
    recent: VecDeque<(i64, i64)>,
    next_id: u64,
    best: Option<(i64, i64)>,
}

/// Answers kept: the best is chosen among these (a minute at 1 Hz).
const ROUND_TRIPS_KEPT: usize = 64;
/// Pings sent quickly at first, so samples are soon stamped by a measured clock.
const QUICK_PINGS: u64 = 8;

impl RoundTrips {
    /// A new ping's id, sent at `host_ns`.
    fn ping(&mut self, host_ns: i64) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        if self.pending.len() >= 8 {
            self.pending.pop_front();
        }
        self.pending.push_back((id, host_ns));
        id
    }

    /// An answer: the new best (offset, uncertainty) if it changed.
    fn pong(&mut self, pong: &Pong, host_ns: i64) -> Option<(i64, i64)> {
        // A clock before the page's origin is no answer (and would overflow below).
        if pong.t < 0 {
            return None;
        }
        let at = self.pending.iter().position(|(id, _)| *id == pong.id)?;
        let (_, sent) = self.pending.remove(at)?;
        let round_trip = host_ns - sent;
        // The page read its clock between sending and receiving: halfway, within half the trip.
        let offset = sent + round_trip / 2 - pong.t;
        if self.recent.len() == ROUND_TRIPS_KEPT {
            self.recent.pop_front();
        }
        self.recent.push_back((round_trip, offset));
        let best = self.recent.iter().min_by_key(|(trip, _)| *trip).map(|(trip, offset)| (*offset, trip / 2 + 1));
        if best == self.best {
            return None;
        }
        self.best = best;
        best
    }

    /// When the next ping is due.
    fn next_ping(&self, interval: Duration) -> Duration {
        if self.next_id < QUICK_PINGS { Duration::from_millis(100) } else { interval }
    }
}

impl Session {
    /// Reads a phone's messages until it goes, falls silent or the server stops.
    fn run<S: Read + Write>(self, mut socket: WebSocket<S>, link: Link) {
        let mut clock = RoundTrips::default();
        let mut last_message = Instant::now();
        let mut last_ping: Option<Instant> = None;
        let reason = loop {
            let shared: &Shared = link.shared();
            if shared.stopping() {
                let _ = socket.close(None);
                let _ = socket.flush();
                break "server stopped".to_string();
            }
            if self.idle_timeout.is_some_and(|limit| last_message.elapsed() > limit) {
                shared.timed_out.fetch_add(1, Ordering::Relaxed);
                break format!("no message for {:.0} s (idle_timeout_s)", last_message.elapsed().as_secs_f64());
            }
            if last_ping.is_none_or(|at| at.elapsed() >= clock.next_ping(self.ping_interval)) {
                let id = clock.ping(engine_now_ns() as i64);
                last_ping = Some(Instant::now());
                if let Err(reason) = send(&mut socket, format!(r#"{{"type":"ping","id":{id}}}"#)) {
                    break reason;
                }
            }
            let text = match socket.read() {
                Ok(Message::Text(text)) => text,
                Ok(Message::Binary(bytes)) => {
                    last_message = Instant::now();
                    link.refuse(&"a binary message (the page sends text)", &bytes);
                    continue;
                }
                Ok(Message::Close(_))
                | Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                    break "closed by the phone".into();
                }
                Ok(_) => continue,
                Err(tungstenite::Error::Io(e)) if timed_out(&e) => continue,
                Err(tungstenite::Error::Capacity(e)) => {
                    shared.oversize.fetch_add(1, Ordering::Relaxed);
                    break format!("{e} (max_message_bytes)");
                }
                Err(e) => break e.to_string(),
            };
            last_message = Instant::now();
            let received_ns = engine_now_ns() as i64;
            let pong = text.starts_with(r#"{"type":"pong""#).then(|| serde_json::from_str::<Pong>(&text));
            let delivered = match pong {
                Some(Ok(pong)) => match clock.pong(&pong, received_ns) {
                    Some((offset, uncertainty)) => {
                        let news = format!(
                            r#"{{"type":"clock","offset_ms":{},"uncertainty_ms":{}}}"#,
                            offset as f64 / 1e6,
                            uncertainty as f64 / 1e6
                        );
                        if let Err(reason) = send(&mut socket, news) {
                            break reason;
                        }
                        link.clock(offset, uncertainty)
                    }
                    None => Ok(()),
                },
                Some(Err(error)) => {
                    link.refuse(&error, text.as_bytes());
                    Ok(())
                }
                None => link.deliver(text.as_bytes()),
            };
            if delivered.is_err() {
                return;
            }
        };
        link.close(reason);
    }
}

/// Sends a text message; a page that stopped reading fills the bounded
/// write buffer and is let go.
fn send<S: Read + Write>(socket: &mut WebSocket<S>, text: String) -> Result<(), String> {
    match socket.send(Message::text(text)) {
        Ok(()) => Ok(()),
        Err(tungstenite::Error::Io(e)) if timed_out(&e) => Ok(()),
        Err(e) => Err(format!("cannot write to the page: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_least_delayed_round_trip_sets_the_clock() {
        let mut clock = RoundTrips::default();
        // The page's clock is 1 s behind the host's; trips of 40, 10 and 30 ms.
        let mut best = None;
        for (sent, trip) in [(2_000_000_000, 40_000_000), (2_100_000_000, 10_000_000), (2_200_000_000, 30_000_000)] {
            let id = clock.ping(sent);
            // The page answers at its own clock, a third of the way through the trip.
            let pong = Pong { _type: "pong".into(), id, t: sent + trip / 3 - 1_000_000_000 };
            best = clock.pong(&pong, sent + trip).or(best);
        }
        let (offset, uncertainty) = best.unwrap();
        assert!((offset - 1_000_000_000).abs() <= uncertainty, "{offset} ± {uncertainty}");
        assert_eq!(uncertainty, 5_000_001);
        // An answer to no ping, or to one answered already, changes nothing.
        assert_eq!(clock.pong(&Pong { _type: "pong".into(), id: 1, t: 0 }, 0), None);
        assert_eq!(clock.pong(&Pong { _type: "pong".into(), id: 99, t: 0 }, 0), None);
        // A clock before the page's origin is no answer.
        let id = clock.ping(3_000_000_000);
        assert_eq!(clock.pong(&Pong { _type: "pong".into(), id, t: i64::MIN }, 3_000_000_001), None);
    }

    #[test]
    fn a_page_open_for_hours_keeps_its_clock_in_bounded_memory() {
        let mut clock = RoundTrips::default();
        // Ten hours of pings at 1 Hz, a tenth never answered.
        for second in 0..36_000i64 {
            let sent = 1_000_000_000 * (second + 1);
            let id = clock.ping(sent);
            if second % 10 != 0 {
                let pong = Pong { _type: "pong".into(), id, t: sent + 5_000_000 - 1_000_000 };
                clock.pong(&pong, sent + 10_000_000 + second % 7 * 1_000_000);
            }
            assert!(clock.pending.len() <= 8 && clock.recent.len() <= ROUND_TRIPS_KEPT);
        }
        let (offset, uncertainty) = clock.best.unwrap();
        assert_eq!((offset, uncertainty), (1_000_000, 5_000_001));
    }

    #[test]
    fn requests_are_read_within_their_limits() {
        let ok = b"GET /ws?x=1 HTTP/1.1\r\nHost: a\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\nrest";
        let Request { path, key, rest, body } = read_request(&mut &ok[..], Instant::now(), 1024).ok().unwrap();
        assert_eq!(
            (path.as_str(), key.as_deref(), rest.as_slice(), body),
            ("/ws", Some("dGhlIHNhbXBsZSBub25jZQ=="), &b"rest"[..], None)
        );
        let push = b"POST /sensorlogger HTTP/1.1\r\nContent-Length: 12\r\n\r\n{\"payload\"";
        let request = read_request(&mut &push[..], Instant::now(), 1024).ok().unwrap();
        assert_eq!((request.body, request.rest.len()), (Some(12), 10));
        let refused = |request: &[u8]| match read_request(&mut &request[..], Instant::now(), 1024) {
            Err(Some(Refusal(status))) => status,
            _ => "accepted",
        };
        assert_eq!(refused(b"POST / HTTP/1.1\r\n\r\n"), "405 Method Not Allowed");
        assert_eq!(refused(b"POST /sensorlogger HTTP/1.1\r\n\r\n"), "411 Length Required");
        assert_eq!(refused(b"POST /sensorlogger HTTP/1.1\r\nContent-Length: 5000\r\n\r\n"), "413 Content Too Large");
        assert_eq!(refused(b"GET /ws HTTP/1.1\r\nHost: a\r\n\r\n"), "400 Bad Request");
        assert_eq!(refused(b"\x00\x01garbage\r\n\r\n"), "400 Bad Request");
        let long = [b"GET / HTTP/1.1\r\nX: ".as_slice(), &[b'a'; 9000]].concat();
        assert_eq!(refused(&long), "431 Request Header Fields Too Large");
        // A client that stops half-way is let go, not answered.
        assert!(matches!(read_request(&mut &b"GET / HT"[..], Instant::now(), 1024), Err(None)));
    }
}
