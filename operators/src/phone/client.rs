//! `phone.client`: flow connects out to a phone that is the server, as
//! SensorServer (WebSocket) and GPS2IP (TCP, NMEA) are, and connects again
//! with backoff whenever the phone goes away.

use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::Sender;
use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, PortSpec, Ports};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use tungstenite::{Message, WebSocket};

use super::apps::SENSOR_SERVER_TYPES;
use super::hub::{Out, PhoneHub, ServerParams, StartTransport};
use super::link::{Event, LineFormat, Link, Shared, timed_out};
use super::tcp::{Limits, serve};

/// Connects to a phone app that is a server: SensorServer's WebSocket
/// (`url = "ws://<phone>:8080"`: its sensors and `/gps`) or a TCP server
/// that streams lines (`url = "tcp://<phone>:11123"`: GPS2IP's NMEA, or
/// flow's JSON lines). Connects again with backoff (up to `max_backoff_s`)
/// whenever the phone goes away or falls silent. The same outputs and
/// statuses as `phone.tcp`.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct PhoneClient {
    /// The phone's server: `ws://host:port` (SensorServer) or `tcp://host:port` (lines: NMEA, JSON).
    pub url: String,
    /// SensorServer's sensor types to ask for (Android's names); the phone must have each.
    pub sensors: Vec<String>,
    /// How long to wait for the phone to answer a connection, s.
    #[schemars(range(min = 0.1, max = 60.0))]
    pub connect_timeout_s: f64,
    /// The longest wait between attempts, s (it doubles from 0.5 s).
    #[schemars(range(min = 0.5, max = 600.0))]
    pub max_backoff_s: f64,
    /// A connection that brings nothing for this long is closed and tried again, s.
    #[schemars(range(min = 0.5, max = 86400.0))]
    pub idle_timeout_s: f64,
    /// Longer lines are discarded (counted), bytes.
    #[schemars(range(min = 64, max = 1048576))]
    pub max_line_bytes: usize,
    /// Samples waiting for the graph; beyond, new ones are dropped (counted).
    #[schemars(range(min = 16, max = 1000000))]
    pub queue: usize,
    /// How long after it was taken a sample may arrive and keep its stamp, ms (see `phone.tcp`).
    #[schemars(range(min = 0.0, max = 10000.0))]
    pub max_delay_ms: f64,
}

impl Default for PhoneClient {
    fn default() -> Self {
        Self {
            url: String::new(),
            sensors: SENSOR_SERVER_TYPES.iter().map(|s| s.to_string()).collect(),
            connect_timeout_s: 5.0,
            max_backoff_s: 10.0,
            idle_timeout_s: 10.0,
            max_line_bytes: 4096,
            queue: 4096,
            max_delay_ms: 50.0,
        }
    }
}

/// What the URL names.
#[derive(Debug, Clone)]
enum Target {
    /// SensorServer at `ws://authority`.
    SensorServer { authority: String },
    /// A TCP server of lines.
    Lines { authority: String },
}

impl PhoneClient {
    fn target(&self) -> Result<Target, BuildError> {
        let bad = |why: &str| {
            BuildError::param("url", format!("`{}` {why}", self.url))
                .help("e.g. ws://192.168.1.20:8080 (SensorServer) or tcp://192.168.1.20:11123 (GPS2IP)")
        };
        let (scheme, rest) = self.url.split_once("://").ok_or_else(|| bad("has no scheme"))?;
        let authority = rest.trim_end_matches('/').to_string();
        if authority.is_empty() || authority.contains('/') || !authority.contains(':') {
            return Err(bad("must be scheme://host:port"));
        }
        match scheme {
            "ws" => Ok(Target::SensorServer { authority }),
            "tcp" => Ok(Target::Lines { authority }),
            _ => Err(bad("is neither ws:// nor tcp://")),
        }
    }
}

impl BuiltinOperator for PhoneClient {
    const NAME: &'static str = "phone.client";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        self.target()?;
        if let Some(unknown) = self.sensors.iter().find(|s| !SENSOR_SERVER_TYPES.contains(&s.as_str())) {
            return Err(BuildError::param("sensors", format!("flow does not read `{unknown}`"))
                .help(format!("it reads {}", SENSOR_SERVER_TYPES.join(", "))));
        }
        Ok(())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        self.check(ctx)?;
        let (target, config) = (self.target()?, Arc::new(self.clone()));
        let transport: StartTransport = Box::new(move |shared, events| {
            let streams: Vec<(String, LineFormat)> = match &target {
                Target::SensorServer { authority } => {
                    let types: Vec<String> = config.sensors.iter().map(|s| format!("%22{s}%22")).collect();
                    let sensors = format!("ws://{authority}/sensors/connect?types=%5B{}%5D", types.join("%2C"));
                    vec![
                        (sensors, LineFormat::SensorServer(None)),
                        (format!("ws://{authority}/gps"), LineFormat::SensorServer(None)),
                    ]
                }
                Target::Lines { authority } => vec![(format!("tcp://{authority}"), LineFormat::Flow)],
            };
            let threads = streams
                .into_iter()
                .map(|(url, format)| {
                    let (config, shared, events) = (config.clone(), shared.clone(), events.clone());
                    std::thread::Builder::new()
                        .name("flow:phone.client".into())
                        .spawn(move || Connector { config, url, format, shared, events }.run())
                        .map_err(|e| NodeError::from(format!("phone.client cannot start its thread: {e}")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            // One handle for the hub: it waits for every connector.
            std::thread::Builder::new()
                .name("flow:phone.client:join".into())
                .spawn(move || threads.into_iter().for_each(|t| drop(t.join())))
                .map_err(|e| format!("phone.client cannot start its thread: {e}").into())
        });
        let params = ServerParams { queue: self.queue, max_delay_ms: self.max_delay_ms, ..ServerParams::default() };
        Ok(NodeImpl::Source(Box::new(PhoneHub::new(PhoneClient::NAME, params, transport))))
    }
}

/// A connected stream from the phone.
enum Stream {
    /// Lines over TCP.
    Lines(TcpStream),
    /// SensorServer's WebSocket, upgraded.
    WebSocket(Box<WebSocket<TcpStream>>),
}

/// Keeps one stream from the phone connected.
struct Connector {
    config: Arc<PhoneClient>,
    url: String,
    format: LineFormat,
    shared: Arc<Shared>,
    events: Sender<Event>,
}

impl Connector {
    /// Connects, reads until the stream ends, and again, until the server stops.
    fn run(self) {
        let mut backoff = Duration::from_millis(500);
        let mut failures = 0u64;
        while !self.shared.stopping() {
            match self.connect() {
                Ok((stream, peer)) => {
                    tracing::info!(url = %self.url, "phone.client: connected");
                    backoff = Duration::from_millis(500);
                    failures = 0;
                    let peer = format!("{} ({peer})", self.url);
                    let link = Link::detached(self.shared.clone(), peer, self.events.clone(), PhoneClient::NAME)
                        .with_format(self.format.clone());
                    let idle_timeout = Some(Duration::from_secs_f64(self.config.idle_timeout_s));
                    match stream {
                        Stream::Lines(stream) => {
                            serve(stream, link, Limits { max_line: self.config.max_line_bytes, idle_timeout })
                        }
                        Stream::WebSocket(socket) => self.websocket(socket, link, idle_timeout),
                    }
                }
                Err(error) => {
                    // The first failure is news; a phone that stays away is not.
                    if failures == 0 {
                        tracing::warn!(url = %self.url, %error, "phone.client: cannot connect; trying again with backoff");
                    }
                    failures += 1;
                    self.pause(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs_f64(self.config.max_backoff_s));
                }
            }
        }
    }

    /// Sleeps, in slices, unless the server stops.
    fn pause(&self, length: Duration) {
        let until = Instant::now() + length;
        while !self.shared.stopping() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(50).min(until - Instant::now()));
        }
    }

    /// The stream from the URL's host, connected (and for a WebSocket,
    /// upgraded) within the connect timeout.
    fn connect(&self) -> Result<(Stream, SocketAddr), String> {
        let authority = self.url.split_once("://").map_or("", |(_, rest)| rest).split('/').next().unwrap_or_default();
        let address = authority
            .to_socket_addrs()
            .map_err(|e| format!("cannot resolve {authority}: {e}"))?
            .next()
            .ok_or_else(|| format!("{authority} has no address"))?;
        let timeout = Duration::from_secs_f64(self.config.connect_timeout_s);
        let stream = TcpStream::connect_timeout(&address, timeout).map_err(|e| e.to_string())?;
        if self.url.starts_with("tcp://") {
            return Ok((Stream::Lines(stream), address));
        }
        let _ = stream.set_read_timeout(Some(timeout));
        let _ = stream.set_write_timeout(Some(Duration::from_secs(2)));
        let limit = Some(self.config.max_line_bytes);
        let config = tungstenite::protocol::WebSocketConfig::default().max_message_size(limit).max_frame_size(limit);
        let (socket, _) = tungstenite::client::client_with_config(self.url.as_str(), stream, Some(config))
            .map_err(|e| format!("the WebSocket handshake failed: {e}"))?;
        let _ = socket.get_ref().set_read_timeout(Some(Duration::from_millis(100)));
        Ok((Stream::WebSocket(Box::new(socket)), address))
    }

    /// Reads SensorServer's messages until the phone goes, falls silent or the server stops.
    fn websocket(&self, mut socket: Box<WebSocket<TcpStream>>, link: Link, idle_timeout: Option<Duration>) {
        let mut last = Instant::now();
        let reason = loop {
            if self.shared.stopping() {
                let _ = socket.close(None);
                break "server stopped".to_string();
            }
            if idle_timeout.is_some_and(|limit| last.elapsed() > limit) {
                break format!("nothing for {:.0} s (idle_timeout_s)", last.elapsed().as_secs_f64());
            }
            match socket.read() {
                Ok(Message::Text(text)) => {
                    last = Instant::now();
                    if link.deliver(text.as_bytes()).is_err() {
                        return;
                    }
                }
                Err(tungstenite::Error::Capacity(e)) => {
                    link.shared().oversize.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    break format!("{e} (max_line_bytes)");
                }
                Ok(Message::Close(frame)) => {
                    break frame.map_or_else(
                        || "closed by the phone".into(),
                        |f| format!("closed by the phone: {}", f.reason),
                    );
                }
                Ok(_) => last = Instant::now(),
                Err(tungstenite::Error::Io(e)) if timed_out(&e) => {}
                Err(e) => break e.to_string(),
            }
        };
        link.close(reason);
    }
}
