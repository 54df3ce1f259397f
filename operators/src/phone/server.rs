//! `phone.tcp`: a TCP server phones stream their sensors to (docs/phone.md).
//!
//! One thread accepts connections, one thread per connection reads lines;
//! parsed samples reach the source through a bounded queue, so a flood costs
//! dropped samples (counted), never memory. Bad lines are counted and logged
//! and never end a connection.

use std::collections::HashMap;
use std::io::{ErrorKind, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use flow_engine::message::engine_now_ns;
use flow_engine::payload::{Acceleration, GpsFix, Orientation};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Clock, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Ports, Source, SourceStatus, StopToken, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::messages::{Gyroscope, MagneticField, PhoneCounts, PhoneStatus};
use super::protocol::{ParseError, Sample, SensorKind, parse_line};

/// A TCP server for phone sensors: JSON lines (rotation vector, linear
/// acceleration, accelerometer, gyroscope, magnetometer, GPS) or NMEA 0183
/// GGA/RMC sentences, from one or more phones (over `adb reverse` or
/// Wi-Fi). Each phone's clock offset to the host is estimated (the minimum of
/// receive time minus device time) and samples are stamped on the host
/// clock. Binds 127.0.0.1 unless `bind` says otherwise (IPv4 or IPv6).
/// A connection silent for `idle_timeout_s` is closed, so idle or half-open
/// connections cannot hold every slot.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct PhoneTcp {
    /// Address to listen on: `127.0.0.1` or `::1` (this machine), `0.0.0.0` or `::` (phones on the network, explicitly).
    pub bind: String,
    /// TCP port.
    pub port: u16,
    /// Longer lines are discarded (counted), bytes.
    #[schemars(range(min = 64, max = 1048576))]
    pub max_line_bytes: usize,
    /// Phones connected at once; more are refused.
    #[schemars(range(min = 1, max = 256))]
    pub max_connections: usize,
    /// Connections from one address at once; more are refused (phones over
    /// `adb reverse` all come from 127.0.0.1).
    #[schemars(range(min = 1, max = 256))]
    pub max_per_address: usize,
    /// A connection that sends no complete line for this long is closed, s
    /// (the first line included); 0: never.
    #[schemars(range(min = 0.0, max = 86400.0))]
    pub idle_timeout_s: f64,
    /// Samples waiting for the graph; beyond, new ones are dropped (counted).
    #[schemars(range(min = 16, max = 1000000))]
    pub queue: usize,
    /// End the stream once no phone has been connected for this long, s; 0: run until stopped.
    #[schemars(range(min = 0.0))]
    pub idle_exit_s: f64,
    /// How long after it was taken a sample may arrive and keep its stamp, ms.
    /// The graph is told that nothing older will come, so merges downstream
    /// (fusion, recorders) wait at most this long for the phone, not for its
    /// next sample (GPS: a second). A later sample is counted (`late`) and
    /// stamped at that promise.
    #[schemars(range(min = 0.0, max = 10000.0))]
    pub max_delay_ms: f64,
}

impl Default for PhoneTcp {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1".into(),
            port: 5555,
            max_line_bytes: 4096,
            max_connections: 8,
            max_per_address: 8,
            idle_timeout_s: 10.0,
            queue: 4096,
            idle_exit_s: 0.0,
            max_delay_ms: 50.0,
        }
    }
}

flow_engine::ports! {
    /// What `phone.tcp` sends.
    enum Out {
        Orientation => PortSpec::new("orientation", PortType::Orientation, "Rotation vector (device to ENU, magnetic north)"),
        Acceleration => PortSpec::new("acceleration", PortType::Acceleration, "Linear acceleration (gravity removed), device axes"),
        Accelerometer => PortSpec::new("accelerometer", PortType::Acceleration, "Raw accelerometer, device axes"),
        Gps => PortSpec::new("gps", PortType::Gps, "Fixes (JSON or NMEA)"),
        Status => PortSpec::new("status", PortType::of::<PhoneStatus>(), "Connections, clock offsets, counts"),
        Gyroscope => PortSpec::new("gyroscope", PortType::of::<Gyroscope>(), "Angular velocity, device axes, rad/s"),
        MagneticField => PortSpec::new("magnetic_field", PortType::of::<MagneticField>(), "Magnetic field, device axes, µT"),
    }
}

impl BuiltinOperator for PhoneTcp {
    const NAME: &'static str = "phone.tcp";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        self.address().map(|_| ())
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

impl PhoneTcp {
    /// The address to listen on, IPv4 or IPv6.
    fn address(&self) -> Result<SocketAddr, BuildError> {
        let ip: IpAddr = self.bind.parse().map_err(|e| {
            BuildError::param("bind", format!("`{}` is not an IP address: {e}", self.bind))
                .help("e.g. 127.0.0.1 or ::1 (this machine only), 0.0.0.0 or :: (the network)")
        })?;
        Ok(SocketAddr::new(ip, self.port))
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
    unsupported: AtomicU64,
    oversize: AtomicU64,
    dropped: AtomicU64,
    refused: AtomicU64,
    timed_out: AtomicU64,
    late: AtomicU64,
    /// Connections open per peer address.
    per_address: Mutex<HashMap<IpAddr, usize>>,
}

/// What a connection may do.
#[derive(Clone, Copy)]
struct Limits {
    max_line: usize,
    idle_timeout: Option<Duration>,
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
    /// The latest stamp sent or promised: no sample is stamped before it.
    last_stamp: i64,
    idle_since: Instant,
}

/// Reads lines from one phone until it disconnects, falls silent for too
/// long, or the server stops.
fn serve(mut stream: TcpStream, connection: u64, limits: Limits, shared: Arc<Shared>, events: Sender<Event>) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let mut lines = LineReader { connection, line: Vec::with_capacity(256), discarding: false, limits };
    let mut buffer = [0u8; 8192];
    let mut last_line = Instant::now();
    let reason = loop {
        if shared.stop.load(Ordering::Relaxed) {
            break "server stopped".to_string();
        }
        if limits.idle_timeout.is_some_and(|limit| last_line.elapsed() > limit) {
            shared.timed_out.fetch_add(1, Ordering::Relaxed);
            break format!("no complete line for {:.0} s (idle_timeout_s)", last_line.elapsed().as_secs_f64());
        }
        let n = match stream.read(&mut buffer) {
            Ok(0) => {
                // A last line without its newline still counts.
                if lines.flush(&shared, &events).is_err() {
                    return;
                }
                break "closed by the phone".into();
            }
            Ok(n) => n,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {
                continue;
            }
            Err(e) => break e.to_string(),
        };
        match lines.feed(&buffer[..n], &shared, &events) {
            Ok(0) => {}
            Ok(_) => last_line = Instant::now(),
            Err(Gone) => return,
        }
    };
    shared.connected.fetch_sub(1, Ordering::SeqCst);
    if let Ok(peer) = stream.peer_addr() {
        release(&shared, peer.ip());
    }
    // Disconnections must arrive even when samples are being dropped.
    let _ = events.send_timeout(Event::Disconnected { connection, reason }, Duration::from_secs(1));
}

/// The source has gone: the connection thread ends.
struct Gone;

/// Splits a connection's bytes into lines, within the length limit.
struct LineReader {
    connection: u64,
    line: Vec<u8>,
    /// Dropping an oversize line up to its newline.
    discarding: bool,
    limits: Limits,
}

impl LineReader {
    /// Handles received bytes; returns how many lines ended in them.
    fn feed(&mut self, bytes: &[u8], shared: &Shared, events: &Sender<Event>) -> Result<usize, Gone> {
        let mut ended = 0;
        for &byte in bytes {
            if byte != b'\n' {
                if !self.discarding {
                    if self.line.len() < self.limits.max_line {
                        self.line.push(byte);
                    } else {
                        // Too long: drop it and what follows up to the next newline.
                        self.discarding = true;
                        self.line.clear();
                        shared.oversize.fetch_add(1, Ordering::Relaxed);
                    }
                }
                continue;
            }
            ended += 1;
            if !std::mem::take(&mut self.discarding) {
                self.flush(shared, events)?;
            }
        }
        Ok(ended)
    }

    /// Parses and hands on the line so far, if any.
    fn flush(&mut self, shared: &Shared, events: &Sender<Event>) -> Result<(), Gone> {
        let line = std::mem::take(&mut self.line);
        if self.discarding || line.iter().all(u8::is_ascii_whitespace) {
            return Ok(());
        }
        let received_ns = engine_now_ns() as i64;
        shared.lines.fetch_add(1, Ordering::Relaxed);
        let parsed =
            std::str::from_utf8(&line).map_err(|_| ParseError::Malformed("not UTF-8 text".into())).and_then(parse_line);
        match parsed {
            Ok(sample) => match events.try_send(Event::Line { connection: self.connection, sample, received_ns }) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) => {
                    shared.dropped.fetch_add(1, Ordering::Relaxed);
                }
                Err(TrySendError::Disconnected(_)) => return Err(Gone),
            },
            Err(ParseError::Unsupported(_)) => {
                // Sentences such as GSV are valid NMEA the protocol does not use.
                shared.unsupported.fetch_add(1, Ordering::Relaxed);
            }
            Err(error) => {
                let count = shared.malformed.fetch_add(1, Ordering::Relaxed);
                if count < 10 {
                    let shown: String = String::from_utf8_lossy(&line).chars().take(80).collect();
                    tracing::warn!(connection = self.connection, %error, line = %shown, "phone.tcp: refused a line");
                }
            }
        }
        Ok(())
    }
}

/// Counts a connection from `ip`, unless it already has `max` of them.
fn admit(shared: &Shared, ip: IpAddr, max: usize) -> bool {
    let mut per_address = shared.per_address.lock().unwrap_or_else(|p| p.into_inner());
    let open = per_address.entry(ip).or_insert(0);
    if *open >= max {
        return false;
    }
    *open += 1;
    true
}

/// Forgets one connection from `ip`.
fn release(shared: &Shared, ip: IpAddr) {
    let mut per_address = shared.per_address.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(open) = per_address.get_mut(&ip) {
        *open -= 1;
        if *open == 0 {
            per_address.remove(&ip);
        }
    }
}

impl PhoneServer {
    fn status(&self, out: &mut Outputs, status: PhoneStatus) -> Result<(), NodeError> {
        let stamp = Timestamp { nanos: self.last_stamp.max(engine_now_ns() as i64), clock: Clock::Host };
        Ok(out.send_at(Out::Status, stamp, Payload::typed(status))?)
    }

    fn counts(&self) -> PhoneCounts {
        let s = &self.shared;
        PhoneCounts {
            connections: s.connections.load(Ordering::Relaxed),
            lines: s.lines.load(Ordering::Relaxed),
            malformed: s.malformed.load(Ordering::Relaxed),
            unsupported: s.unsupported.load(Ordering::Relaxed),
            oversize: s.oversize.load(Ordering::Relaxed),
            dropped: s.dropped.load(Ordering::Relaxed),
            refused: s.refused.load(Ordering::Relaxed),
            timed_out: s.timed_out.load(Ordering::Relaxed),
            late: s.late.load(Ordering::Relaxed),
        }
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
                self.status(out, PhoneStatus::Connected { device: name, peer })
            }
            Event::Disconnected { connection, reason } => {
                let name = self.devices.get(&connection).map_or_else(String::new, |d| d.name.clone());
                tracing::info!(device = %name, %reason, "phone.tcp: disconnected");
                if self.shared.connected.load(Ordering::SeqCst) == 0 {
                    self.idle_since = Instant::now();
                }
                self.status(out, PhoneStatus::Disconnected { device: name, reason, counts: self.counts() })
            }
            Event::Line { connection, sample, received_ns } => {
                let device_ns = match &sample {
                    Sample::Hello { device } => {
                        if let Some(d) = self.devices.get_mut(&connection) {
                            d.name.clone_from(device);
                        }
                        return self.status(out, PhoneStatus::Hello { device: device.clone() });
                    }
                    Sample::Sensor { device_ns, .. } => Some(*device_ns),
                    Sample::Fix { device_ns, .. } => *device_ns,
                };
                let (stamp, new_offset) = self.host_stamp(connection, device_ns, received_ns);
                if let Some(offset) = new_offset {
                    let device = self.devices.get_mut(&connection).expect("a connected device");
                    device.reported = Some((offset, Instant::now()));
                    let name = device.name.clone();
                    self.status(out, PhoneStatus::Clock { device: name, offset_ms: offset as f64 / 1e6 })?;
                }
                // Stamps must not go back: a late sample, a late-estimated
                // offset or another phone's clock could.
                if stamp < self.last_stamp {
                    self.shared.late.fetch_add(1, Ordering::Relaxed);
                }
                let stamp = Timestamp { nanos: stamp.max(self.last_stamp), clock: Clock::Host };
                self.last_stamp = stamp.nanos;
                let (port, payload) = match sample {
                    Sample::Sensor { kind: SensorKind::RotationVector, rotation: Some(rotation), accuracy, .. } => {
                        (Out::Orientation, Payload::Orientation(Orientation { rotation, accuracy_rad: accuracy }))
                    }
                    Sample::Sensor { kind: SensorKind::LinearAcceleration, values, .. } => {
                        (Out::Acceleration, Payload::Acceleration(Acceleration { linear: values }))
                    }
                    Sample::Sensor { kind: SensorKind::Accelerometer, values, .. } => {
                        (Out::Accelerometer, Payload::Acceleration(Acceleration { linear: values }))
                    }
                    Sample::Sensor { kind: SensorKind::Gyroscope, values, .. } => {
                        (Out::Gyroscope, Payload::typed(Gyroscope { x: values.x, y: values.y, z: values.z }))
                    }
                    Sample::Sensor { kind: SensorKind::Magnetometer, values, .. } => {
                        (Out::MagneticField, Payload::typed(MagneticField { x: values.x, y: values.y, z: values.z }))
                    }
                    // A rotation vector without its quaternion; hellos were handled above.
                    Sample::Sensor { .. } | Sample::Hello { .. } => return Ok(()),
                    Sample::Fix {
                        latitude_deg, longitude_deg, altitude_m, accuracy_m, speed_mps, bearing_deg, ..
                    } => (
                        Out::Gps,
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

/// How often the graph hears how far the phones' time has got, at the least.
const PROMISE_EVERY: Duration = Duration::from_millis(10);

impl Source for PhoneServer {
    fn start(&mut self, _stop: &StopToken) -> Result<(), NodeError> {
        let address = self.config.address()?;
        let listener = TcpListener::bind(address)
            .map_err(|e| format!("phone.tcp cannot listen on {address}: {e} (is another server on that port?)"))?;
        listener.set_nonblocking(true)?;
        tracing::info!(%address, "phone.tcp: listening");
        let (shared, events) = (self.shared.clone(), self.sender.take().expect("started once"));
        let config = &self.config;
        let limits = Limits {
            max_line: config.max_line_bytes,
            idle_timeout: (config.idle_timeout_s > 0.0).then(|| Duration::from_secs_f64(config.idle_timeout_s)),
        };
        let (max_connections, max_per_address) = (config.max_connections, config.max_per_address);
        let accept = move || {
            let mut workers: Vec<JoinHandle<()>> = Vec::new();
            while !shared.stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((mut stream, peer)) => {
                        let refusal = if shared.connected.load(Ordering::SeqCst) >= max_connections {
                            Some("too many phones connected")
                        } else if !admit(&shared, peer.ip(), max_per_address) {
                            Some("too many connections from this address")
                        } else {
                            None
                        };
                        if let Some(refusal) = refusal {
                            shared.refused.fetch_add(1, Ordering::Relaxed);
                            let _ = stream.set_write_timeout(Some(Duration::from_millis(100)));
                            let _ = stream.write_all(format!("error: {refusal}\n").as_bytes());
                            continue;
                        }
                        let _ = stream.set_nonblocking(false);
                        shared.connected.fetch_add(1, Ordering::SeqCst);
                        let connection = shared.connections.fetch_add(1, Ordering::Relaxed);
                        let _ = events.send_timeout(
                            Event::Connected { connection, peer: peer.to_string() },
                            Duration::from_secs(1),
                        );
                        let (reader_shared, reader_events) = (shared.clone(), events.clone());
                        workers.retain(|w| !w.is_finished());
                        let reader = std::thread::Builder::new()
                            .name(format!("flow:phone.tcp:{connection}"))
                            .spawn(move || serve(stream, connection, limits, reader_shared, reader_events));
                        match reader {
                            Ok(reader) => workers.push(reader),
                            Err(e) => {
                                // The system refused a thread: this phone is turned away, the others go on.
                                tracing::warn!(error = %e, "phone.tcp: cannot serve connection {connection}");
                                shared.connected.fetch_sub(1, Ordering::SeqCst);
                                release(&shared, peer.ip());
                                let reason = format!("cannot start its reader thread: {e}");
                                let _ = events
                                    .send_timeout(Event::Disconnected { connection, reason }, Duration::from_secs(1));
                            }
                        }
                    }
                    Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(10)),
                    Err(e) => {
                        tracing::warn!(error = %e, "phone.tcp: accept failed");
                        std::thread::sleep(Duration::from_millis(10));
                    }
                }
            }
            for worker in workers {
                let _ = worker.join();
            }
        };
        self.threads.push(
            std::thread::Builder::new()
                .name("flow:phone.tcp:accept".into())
                .spawn(accept)
                .map_err(|e| format!("phone.tcp cannot start its accept thread: {e}"))?,
        );
        self.idle_since = Instant::now();
        Ok(())
    }

    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        // Samples still on their way are at most `max_delay_ms` old.
        let promised = engine_now_ns() as i64 - (self.config.max_delay_ms * 1e6) as i64;
        if promised > self.last_stamp {
            self.last_stamp = promised;
            out.advance(promised);
        }
        match self.receiver.recv_timeout(PROMISE_EVERY) {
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
                    self.status(out, PhoneStatus::End { counts: self.counts() })?;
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
        tracing::info!(?counts, "phone.tcp: stopped");
        Ok(())
    }
}
