//! `phone.tcp`: a TCP server phones stream their sensors to (docs/phone.md).
//!
//! One thread accepts connections, one thread per connection reads lines;
//! parsed samples reach the source through a bounded queue, so a flood costs
//! dropped samples (counted), never memory. Bad lines are counted and logged
//! and never end a connection.

use std::collections::HashMap;
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::Bytes;
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use flow_engine::message::engine_now_ns;
use flow_engine::payload::{Acceleration, Blob, GpsFix, Orientation};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Clock, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Source, SourceStatus, StopToken, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::protocol::{Sample, SensorKind, parse_line};

/// A TCP server for phone sensors: JSON lines (rotation vector, linear
/// acceleration, accelerometer, gyroscope, magnetometer, GPS) or NMEA 0183
/// GGA/RMC sentences, from one or more phones (over `adb reverse` or
/// Wi-Fi). Each phone's clock offset to the host is estimated (the minimum of
/// receive time minus device time) and samples are stamped on the host
/// clock. Binds 127.0.0.1 unless `bind` says otherwise.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct PhoneTcp {
    /// Address to listen on; `0.0.0.0` accepts phones on the network (explicitly).
    pub bind: String,
    /// TCP port.
    pub port: u16,
    /// Longer lines are discarded (counted), bytes.
    #[schemars(range(min = 64, max = 1048576))]
    pub max_line_bytes: usize,
    /// Phones connected at once; more are refused.
    #[schemars(range(min = 1, max = 256))]
    pub max_connections: usize,
    /// Samples waiting for the graph; beyond, new ones are dropped (counted).
    #[schemars(range(min = 16, max = 1000000))]
    pub queue: usize,
    /// End the stream once no phone has been connected for this long, s; 0: run until stopped.
    #[schemars(range(min = 0.0))]
    pub idle_exit_s: f64,
}

impl Default for PhoneTcp {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1".into(),
            port: 5555,
            max_line_bytes: 4096,
            max_connections: 8,
            queue: 4096,
            idle_exit_s: 0.0,
        }
    }
}

const ORIENTATION: usize = 0;
const ACCELERATION: usize = 1;
const ACCELEROMETER: usize = 2;
const GPS: usize = 3;
const STATUS: usize = 4;

/// Schema of the status messages.
pub const STATUS_SCHEMA: &str = "flow.PhoneStatus";

impl BuiltinOperator for PhoneTcp {
    const NAME: &'static str = "phone.tcp";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        vec![
            PortSpec::new("orientation", PortType::Orientation, "Rotation vector (device to ENU, magnetic north)"),
            PortSpec::new("acceleration", PortType::Acceleration, "Linear acceleration (gravity removed), device axes"),
            PortSpec::new("accelerometer", PortType::Acceleration, "Raw accelerometer, device axes"),
            PortSpec::new("gps", PortType::Gps, "Fixes (JSON or NMEA)"),
            PortSpec::new("status", PortType::Bytes, "flow.PhoneStatus JSON: connections, clock offsets, counts"),
        ]
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        format!("{}:{}", self.bind, self.port)
            .parse::<std::net::SocketAddr>()
            .map(|_| ())
            .map_err(|e| BuildError::param("bind", format!("`{}:{}` is not an address: {e}", self.bind, self.port)))
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        self.check(ctx)?;
        let (sender, receiver) = bounded(self.queue);
        Ok(NodeImpl::Source(Box::new(PhoneServer {
            config: self,
            sender: Some(sender),
            receiver,
            shared: Arc::default(),
            threads: Vec::new(),
            devices: HashMap::new(),
            last_stamp: i64::MIN,
            idle_since: Instant::now(),
        })))
    }
}

/// Counters the connection threads update.
#[derive(Default)]
struct Shared {
    stop: AtomicBool,
    connected: AtomicUsize,
    connections: AtomicU64,
    lines: AtomicU64,
    malformed: AtomicU64,
    oversize: AtomicU64,
    dropped: AtomicU64,
    refused: AtomicU64,
}

/// What a connection thread reports.
enum Event {
    Connected { connection: u64, peer: String },
    Line { connection: u64, sample: Sample, received_ns: i64 },
    Disconnected { connection: u64, reason: String },
}

/// A phone as the source knows it.
struct Device {
    name: String,
    /// Host minus device clock, ns: the smallest seen (the least delayed sample).
    offset_ns: Option<i64>,
    /// The offset last reported, and when.
    reported: Option<(i64, Instant)>,
}

struct PhoneServer {
    config: PhoneTcp,
    sender: Option<Sender<Event>>,
    receiver: Receiver<Event>,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    devices: HashMap<u64, Device>,
    last_stamp: i64,
    idle_since: Instant,
}

/// Reads lines from one phone until it disconnects or the server stops.
fn serve(mut stream: TcpStream, connection: u64, max_line: usize, shared: Arc<Shared>, events: Sender<Event>) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let mut line: Vec<u8> = Vec::with_capacity(256);
    let mut discarding = false;
    let mut buffer = [0u8; 8192];
    let reason = loop {
        if shared.stop.load(Ordering::Relaxed) {
            break "server stopped".to_string();
        }
        let n = match stream.read(&mut buffer) {
            Ok(0) => break "closed by the phone".into(),
            Ok(n) => n,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {
                continue;
            }
            Err(e) => break e.to_string(),
        };
        for &byte in &buffer[..n] {
            if byte != b'\n' {
                if !discarding {
                    if line.len() < max_line {
                        line.push(byte);
                    } else {
                        // Too long: drop it and what follows up to the next newline.
                        discarding = true;
                        line.clear();
                        shared.oversize.fetch_add(1, Ordering::Relaxed);
                    }
                }
                continue;
            }
            if std::mem::take(&mut discarding) {
                continue;
            }
            let received_ns = engine_now_ns() as i64;
            let text = String::from_utf8_lossy(&line);
            if !text.trim().is_empty() {
                shared.lines.fetch_add(1, Ordering::Relaxed);
                match parse_line(&text) {
                    Ok(sample) => match events.try_send(Event::Line { connection, sample, received_ns }) {
                        Ok(()) => {}
                        Err(TrySendError::Full(_)) => {
                            shared.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(TrySendError::Disconnected(_)) => return,
                    },
                    Err(error) => {
                        let count = shared.malformed.fetch_add(1, Ordering::Relaxed);
                        if count < 10 {
                            let shown: String = text.chars().take(80).collect();
                            tracing::warn!(connection, %error, line = %shown, "phone.tcp: refused a line");
                        }
                    }
                }
            }
            line.clear();
        }
    };
    shared.connected.fetch_sub(1, Ordering::SeqCst);
    // Disconnections must arrive even when samples are being dropped.
    let _ = events.send_timeout(Event::Disconnected { connection, reason }, Duration::from_secs(1));
}

impl PhoneServer {
    fn status(&self, out: &mut Outputs, value: serde_json::Value) -> Result<(), NodeError> {
        let blob = Blob { schema: STATUS_SCHEMA.into(), data: Bytes::from(value.to_string()) };
        let stamp = Timestamp { nanos: self.last_stamp.max(engine_now_ns() as i64), clock: Clock::Host };
        Ok(out.send_at(STATUS, stamp, Payload::Bytes(blob))?)
    }

    fn counts(&self) -> serde_json::Value {
        let s = &self.shared;
        json!({
            "connections": s.connections.load(Ordering::Relaxed),
            "lines": s.lines.load(Ordering::Relaxed),
            "malformed": s.malformed.load(Ordering::Relaxed),
            "oversize": s.oversize.load(Ordering::Relaxed),
            "dropped": s.dropped.load(Ordering::Relaxed),
            "refused": s.refused.load(Ordering::Relaxed),
        })
    }

    /// The host-clock stamp of a sample taken at `device_ns` and received at `received_ns`.
    fn host_stamp(&mut self, connection: u64, device_ns: Option<i64>, received_ns: i64) -> (i64, Option<i64>) {
        let Some(device_ns) = device_ns else { return (received_ns, None) };
        let device = self.devices.get_mut(&connection).expect("a connected device");
        let offset = device.offset_ns.map_or(received_ns - device_ns, |o| o.min(received_ns - device_ns));
        device.offset_ns = Some(offset);
        // Report the first estimate, then changes above 1 ms at most once a second.
        let report =
            device.reported.is_none_or(|(r, at)| (r - offset).abs() > 1_000_000 && at.elapsed().as_secs() >= 1);
        (device_ns + offset, report.then_some(offset))
    }

    fn handle(&mut self, event: Event, out: &mut Outputs) -> Result<(), NodeError> {
        match event {
            Event::Connected { connection, peer } => {
                let name = format!("phone{connection}");
                tracing::info!(%peer, device = %name, "phone.tcp: connected");
                self.devices.insert(connection, Device { name: name.clone(), offset_ns: None, reported: None });
                self.status(out, json!({ "event": "connected", "device": name, "peer": peer }))
            }
            Event::Disconnected { connection, reason } => {
                let name = self.devices.get(&connection).map_or_else(String::new, |d| d.name.clone());
                tracing::info!(device = %name, %reason, "phone.tcp: disconnected");
                if self.shared.connected.load(Ordering::SeqCst) == 0 {
                    self.idle_since = Instant::now();
                }
                self.status(
                    out,
                    json!({ "event": "disconnected", "device": name, "reason": reason, "counts": self.counts() }),
                )
            }
            Event::Line { connection, sample, received_ns } => {
                let device_ns = match &sample {
                    Sample::Hello { device } => {
                        if let Some(d) = self.devices.get_mut(&connection) {
                            d.name.clone_from(device);
                        }
                        return self.status(out, json!({ "event": "hello", "device": device }));
                    }
                    Sample::Sensor { device_ns, .. } => Some(*device_ns),
                    Sample::Fix { device_ns, .. } => *device_ns,
                };
                let (stamp, new_offset) = self.host_stamp(connection, device_ns, received_ns);
                if let Some(offset) = new_offset {
                    let device = self.devices.get_mut(&connection).expect("a connected device");
                    device.reported = Some((offset, Instant::now()));
                    let name = device.name.clone();
                    self.status(out, json!({ "event": "clock", "device": name, "offset_ms": offset as f64 / 1e6 }))?;
                }
                // Stamps must not go back: a late-estimated offset or another phone's clock could.
                let stamp = Timestamp { nanos: stamp.max(self.last_stamp), clock: Clock::Host };
                self.last_stamp = stamp.nanos;
                let (port, payload) = match sample {
                    Sample::Sensor { kind: SensorKind::RotationVector, rotation: Some(rotation), accuracy, .. } => {
                        (ORIENTATION, Payload::Orientation(Orientation { rotation, accuracy_rad: accuracy }))
                    }
                    Sample::Sensor { kind: SensorKind::LinearAcceleration, values, .. } => {
                        (ACCELERATION, Payload::Acceleration(Acceleration { linear: values }))
                    }
                    Sample::Sensor { kind: SensorKind::Accelerometer, values, .. } => {
                        (ACCELEROMETER, Payload::Acceleration(Acceleration { linear: values }))
                    }
                    // Gyroscope and magnetometer samples are parsed and counted; no graph uses them yet.
                    Sample::Sensor { .. } | Sample::Hello { .. } => return Ok(()),
                    Sample::Fix {
                        latitude_deg, longitude_deg, altitude_m, accuracy_m, speed_mps, bearing_deg, ..
                    } => (
                        GPS,
                        Payload::Gps(Arc::new(GpsFix {
                            latitude_deg,
                            longitude_deg,
                            altitude_m,
                            accuracy_m,
                            speed_mps,
                            bearing_deg,
                        })),
                    ),
                };
                Ok(out.send_at(port, stamp, payload)?)
            }
        }
    }
}

impl Source for PhoneServer {
    fn start(&mut self, _stop: &StopToken) -> Result<(), NodeError> {
        let address = format!("{}:{}", self.config.bind, self.config.port);
        let listener = TcpListener::bind(&address)
            .map_err(|e| format!("phone.tcp cannot listen on {address}: {e} (is another server on that port?)"))?;
        listener.set_nonblocking(true)?;
        tracing::info!(%address, "phone.tcp: listening");
        let (shared, events) = (self.shared.clone(), self.sender.take().expect("started once"));
        let (max_line, max_connections) = (self.config.max_line_bytes, self.config.max_connections);
        self.threads.push(std::thread::spawn(move || {
            let mut workers = Vec::new();
            while !shared.stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((mut stream, peer)) => {
                        if shared.connected.load(Ordering::SeqCst) >= max_connections {
                            shared.refused.fetch_add(1, Ordering::Relaxed);
                            let _ = stream.write_all(b"error: too many phones connected\n");
                            continue;
                        }
                        let _ = stream.set_nonblocking(false);
                        shared.connected.fetch_add(1, Ordering::SeqCst);
                        let connection = shared.connections.fetch_add(1, Ordering::Relaxed);
                        let _ = events.send_timeout(
                            Event::Connected { connection, peer: peer.to_string() },
                            Duration::from_secs(1),
                        );
                        let (shared, events) = (shared.clone(), events.clone());
                        workers.push(std::thread::spawn(move || serve(stream, connection, max_line, shared, events)));
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(10)),
                    Err(e) => tracing::warn!(error = %e, "phone.tcp: accept failed"),
                }
            }
            for worker in workers {
                let _ = worker.join();
            }
        }));
        self.idle_since = Instant::now();
        Ok(())
    }

    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        match self.receiver.recv_timeout(Duration::from_millis(50)) {
            Ok(event) => {
                self.handle(event, out)?;
                Ok(SourceStatus::Continue)
            }
            Err(_) => {
                let idle = self.shared.connected.load(Ordering::SeqCst) == 0
                    && self.receiver.is_empty()
                    && self.config.idle_exit_s > 0.0
                    && self.idle_since.elapsed().as_secs_f64() > self.config.idle_exit_s;
                if idle {
                    self.status(out, json!({ "event": "end", "counts": self.counts() }))?;
                    return Ok(SourceStatus::End);
                }
                Ok(SourceStatus::Continue)
            }
        }
    }

    fn stop(&mut self) -> Result<(), NodeError> {
        self.shared.stop.store(true, Ordering::Relaxed);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
        let counts = self.counts();
        tracing::info!(%counts, "phone.tcp: stopped");
        Ok(())
    }
}
