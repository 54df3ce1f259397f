//! What every phone server shares, whatever carries the samples: the source
//! half (a bounded queue of samples, stamped on the host clock, sent on the
//! same ports with the same statuses and counts) and the connection
//! bookkeeping its transports' threads use (admission limits, one [`Link`]
//! per phone).
//!
//! A transport (`phone.tcp`'s lines, `phone.web`'s WebSocket) only turns
//! bytes into protocol lines and hands them to its [`Link`].

use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use flow_engine::message::engine_now_ns;
use flow_engine::payload::{Acceleration, GpsFix, Orientation};
use flow_engine::{
    BuildError, Clock, NodeError, Outputs, Payload, PortSpec, PortType, Source, SourceStatus, StopToken, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::messages::{Gyroscope, MagneticField, PhoneCounts, PhoneStatus};
use super::nmea_clock::NmeaClock;
use super::protocol::{ParseError, Sample, SensorKind, parse_line};

/// The parameters every phone server takes (flattened into each operator's own).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default)]
pub struct ServerParams {
    /// Address to listen on: `127.0.0.1` or `::1` (this machine), `0.0.0.0` or `::` (phones on the network, explicitly).
    pub bind: String,
    /// Connections open at once (phones, and for `phone.web` page loads); more are refused.
    #[schemars(range(min = 1, max = 256))]
    pub max_connections: usize,
    /// Connections from one address at once; more are refused (phones over
    /// `adb reverse` all come from 127.0.0.1).
    #[schemars(range(min = 1, max = 256))]
    pub max_per_address: usize,
    /// A connection that sends nothing complete for this long is closed, s
    /// (the first message included); 0: never.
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

impl Default for ServerParams {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1".into(),
            max_connections: 8,
            max_per_address: 8,
            idle_timeout_s: 10.0,
            queue: 4096,
            idle_exit_s: 0.0,
            max_delay_ms: 50.0,
        }
    }
}

impl ServerParams {
    /// The address to listen on, IPv4 or IPv6.
    pub fn address(&self, port: u16) -> Result<SocketAddr, BuildError> {
        let ip: IpAddr = self.bind.parse().map_err(|e| {
            BuildError::param("bind", format!("`{}` is not an IP address: {e}", self.bind))
                .help("e.g. 127.0.0.1 or ::1 (this machine only), 0.0.0.0 or :: (the network)")
        })?;
        Ok(SocketAddr::new(ip, port))
    }

    /// How long a connection may stay silent.
    pub fn idle_timeout(&self) -> Option<Duration> {
        (self.idle_timeout_s > 0.0).then(|| Duration::from_secs_f64(self.idle_timeout_s))
    }
}

flow_engine::ports! {
    /// What a phone server sends.
    pub(crate) enum Out {
        Orientation => PortSpec::new("orientation", PortType::Orientation, "Rotation vector (device to ENU, magnetic north)"),
        Acceleration => PortSpec::new("acceleration", PortType::Acceleration, "Linear acceleration (gravity removed), device axes"),
        Accelerometer => PortSpec::new("accelerometer", PortType::Acceleration, "Raw accelerometer, device axes"),
        Gps => PortSpec::new("gps", PortType::Gps, "Fixes (JSON or NMEA)"),
        Status => PortSpec::new("status", PortType::of::<PhoneStatus>(), "Connections, clock offsets, counts"),
        Gyroscope => PortSpec::new("gyroscope", PortType::of::<Gyroscope>(), "Angular velocity, device axes, rad/s"),
        MagneticField => PortSpec::new("magnetic_field", PortType::of::<MagneticField>(), "Magnetic field, device axes, µT"),
    }
}

/// Counters the connection threads update.
#[derive(Default)]
pub struct Shared {
    stop: AtomicBool,
    connected: AtomicUsize,
    connections: AtomicU64,
    lines: AtomicU64,
    malformed: AtomicU64,
    unsupported: AtomicU64,
    /// Messages longer than the transport's limit.
    pub oversize: AtomicU64,
    dropped: AtomicU64,
    refused: AtomicU64,
    /// Connections closed for silence.
    pub timed_out: AtomicU64,
    late: AtomicU64,
    /// Requests for something the server does not serve.
    pub bad_requests: AtomicU64,
    /// Connections open per peer address.
    per_address: Mutex<HashMap<IpAddr, usize>>,
}

impl Shared {
    /// Whether the server is stopping: connection threads end.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn counts(&self) -> PhoneCounts {
        PhoneCounts {
            connections: self.connections.load(Ordering::Relaxed),
            lines: self.lines.load(Ordering::Relaxed),
            malformed: self.malformed.load(Ordering::Relaxed),
            unsupported: self.unsupported.load(Ordering::Relaxed),
            oversize: self.oversize.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            refused: self.refused.load(Ordering::Relaxed),
            timed_out: self.timed_out.load(Ordering::Relaxed),
            late: self.late.load(Ordering::Relaxed),
            bad_requests: self.bad_requests.load(Ordering::Relaxed),
        }
    }
}

/// What a connection thread reports, about its connection (numbered from 0).
pub enum Event {
    /// A phone connected from `peer`.
    #[allow(missing_docs)]
    Connected { connection: u64, peer: String },
    /// A sample arrived at `received_ns` on the host clock.
    #[allow(missing_docs)]
    Line { connection: u64, sample: Sample, received_ns: i64 },
    /// The transport measured the phone's clock itself (round trips):
    /// host minus phone, within `uncertainty_ns`.
    #[allow(missing_docs)]
    Clock { connection: u64, offset_ns: i64, uncertainty_ns: i64 },
    /// The phone went away, and why.
    #[allow(missing_docs)]
    Disconnected { connection: u64, reason: String },
}

/// The source has gone: the connection thread ends.
pub struct Gone;

/// An admitted connection: counted against the limits until dropped.
pub struct Slot {
    shared: Arc<Shared>,
    ip: IpAddr,
}

impl Slot {
    /// The server's counters.
    pub fn shared(&self) -> &Shared {
        &self.shared
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.shared.connected.fetch_sub(1, Ordering::SeqCst);
        let mut per_address = self.shared.per_address.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(open) = per_address.get_mut(&self.ip) {
            *open -= 1;
            if *open == 0 {
                per_address.remove(&self.ip);
            }
        }
    }
}

/// How many connections the server takes.
#[derive(Clone, Copy)]
pub struct Admission {
    max_connections: usize,
    max_per_address: usize,
}

impl From<&ServerParams> for Admission {
    fn from(params: &ServerParams) -> Self {
        Self { max_connections: params.max_connections, max_per_address: params.max_per_address }
    }
}

impl Admission {
    /// A slot for a connection from `ip`, or why there is none.
    fn admit(self, shared: &Arc<Shared>, ip: IpAddr) -> Result<Slot, &'static str> {
        if shared.connected.load(Ordering::SeqCst) >= self.max_connections {
            return Err("too many phones connected");
        }
        let mut per_address = shared.per_address.lock().unwrap_or_else(|p| p.into_inner());
        let open = per_address.entry(ip).or_insert(0);
        if *open >= self.max_per_address {
            return Err("too many connections from this address");
        }
        *open += 1;
        shared.connected.fetch_add(1, Ordering::SeqCst);
        Ok(Slot { shared: shared.clone(), ip })
    }
}

/// One phone, as its connection thread reports it to the source.
pub struct Link {
    connection: u64,
    shared: Arc<Shared>,
    events: Sender<Event>,
    slot: Option<Slot>,
    name: &'static str,
}

impl Link {
    /// A phone connected through `slot`: counted and reported.
    pub fn open(slot: Slot, peer: SocketAddr, events: Sender<Event>, name: &'static str) -> Link {
        let shared = slot.shared.clone();
        let connection = shared.connections.fetch_add(1, Ordering::Relaxed);
        let _ = events.send_timeout(Event::Connected { connection, peer: peer.to_string() }, Duration::from_secs(1));
        Link { connection, shared, events, slot: Some(slot), name }
    }

    /// The server's counters.
    pub fn shared(&self) -> &Shared {
        &self.shared
    }

    /// Parses one protocol line (a TCP line or a WebSocket message) and queues
    /// its sample; refusals are counted (and the first ten logged).
    pub fn deliver(&self, line: &[u8]) -> Result<(), Gone> {
        if line.iter().all(u8::is_ascii_whitespace) {
            return Ok(());
        }
        let received_ns = engine_now_ns() as i64;
        let shared = &self.shared;
        shared.lines.fetch_add(1, Ordering::Relaxed);
        let parsed =
            std::str::from_utf8(line).map_err(|_| ParseError::Malformed("not UTF-8 text".into())).and_then(parse_line);
        match parsed {
            Ok(sample) => {
                match self.events.try_send(Event::Line { connection: self.connection, sample, received_ns }) {
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) => {
                        shared.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(TrySendError::Disconnected(_)) => return Err(Gone),
                }
            }
            Err(ParseError::Unsupported(_)) => {
                // Sentences such as GSV are valid NMEA the protocol does not use.
                shared.unsupported.fetch_add(1, Ordering::Relaxed);
            }
            Err(error) => self.refuse(&error, line),
        }
        Ok(())
    }

    /// Counts a message that is not a sample, and logs the first ten.
    pub fn refuse(&self, error: &dyn std::fmt::Display, message: &[u8]) {
        let count = self.shared.malformed.fetch_add(1, Ordering::Relaxed);
        if count < 10 {
            let shown: String = String::from_utf8_lossy(message).chars().take(80).collect();
            tracing::warn!(connection = self.connection, %error, message = %shown, "{}: refused a message", self.name);
        }
    }

    /// Reports the phone's clock as the transport measured it.
    pub fn clock(&self, offset_ns: i64, uncertainty_ns: i64) -> Result<(), Gone> {
        let event = Event::Clock { connection: self.connection, offset_ns, uncertainty_ns };
        match self.events.try_send(event) {
            Err(TrySendError::Disconnected(_)) => Err(Gone),
            // A full queue loses this estimate; a later one follows.
            _ => Ok(()),
        }
    }

    /// The phone went away: its slot is freed, then the source told why.
    pub fn close(mut self, reason: String) {
        drop(self.slot.take());
        // Disconnections must arrive even when samples are being dropped.
        let event = Event::Disconnected { connection: self.connection, reason };
        let _ = self.events.send_timeout(event, Duration::from_secs(1));
    }
}

/// Accepts connections on `listener` until the server stops: each admitted
/// one is handed, with its slot, to `serve` on a thread of its own; refused
/// ones are told why by `refuse` and counted.
pub fn spawn_acceptor<S>(
    name: &'static str,
    listener: TcpListener,
    shared: Arc<Shared>,
    admission: Admission,
    refuse: fn(&mut TcpStream, &str),
    serve: S,
) -> Result<JoinHandle<()>, NodeError>
where
    S: Fn(TcpStream, SocketAddr, Slot) + Clone + Send + 'static,
{
    listener.set_nonblocking(true)?;
    let accept = move || {
        let mut workers: Vec<JoinHandle<()>> = Vec::new();
        let mut next = 0u64;
        while !shared.stopping() {
            match listener.accept() {
                Ok((mut stream, peer)) => {
                    let slot = match admission.admit(&shared, peer.ip()) {
                        Ok(slot) => slot,
                        Err(refusal) => {
                            shared.refused.fetch_add(1, Ordering::Relaxed);
                            let _ = stream.set_write_timeout(Some(Duration::from_millis(100)));
                            refuse(&mut stream, refusal);
                            continue;
                        }
                    };
                    let _ = stream.set_nonblocking(false);
                    workers.retain(|w| !w.is_finished());
                    let serve = serve.clone();
                    next += 1;
                    let worker = std::thread::Builder::new()
                        .name(format!("flow:{name}:{next}"))
                        .spawn(move || serve(stream, peer, slot));
                    match worker {
                        Ok(worker) => workers.push(worker),
                        // The system refused a thread: this phone is turned away (its slot freed), the others go on.
                        Err(e) => tracing::warn!(error = %e, %peer, "{name}: cannot serve a connection"),
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(10)),
                Err(e) => {
                    tracing::warn!(error = %e, "{name}: accept failed");
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
        for worker in workers {
            let _ = worker.join();
        }
    };
    std::thread::Builder::new()
        .name(format!("flow:{name}:accept"))
        .spawn(accept)
        .map_err(|e| format!("{name} cannot start its accept thread: {e}").into())
}

/// Starts a transport's threads: given the counters and the event queue, it
/// listens and returns its accept thread.
pub type StartTransport = Box<dyn FnOnce(Arc<Shared>, Sender<Event>) -> Result<JoinHandle<()>, NodeError> + Send>;

/// A phone as the source knows it.
struct Device {
    name: String,
    /// Host minus device clock, ns: the smallest seen (the least delayed sample).
    offset_ns: Option<i64>,
    /// Host minus device clock as the transport measured it, and how closely.
    measured: Option<(i64, i64)>,
    /// The offset last reported, its uncertainty where measured, and when.
    reported: Option<(i64, Option<i64>, Instant)>,
    /// The time of its NMEA fixes, on the satellites' clock.
    nmea: NmeaClock,
}

impl Device {
    /// Whether an offset is worth a status: the first, then changes above
    /// 1 ms or an uncertainty halved, at most once a second.
    fn report_due(&self, offset: i64, uncertainty: Option<i64>) -> bool {
        self.reported.is_none_or(|(r, u, at)| {
            let sharper = matches!((u, uncertainty), (Some(u), Some(new)) if new < u / 2);
            ((r - offset).abs() > 1_000_000 || sharper) && at.elapsed().as_secs() >= 1
        })
    }
}

/// The source half of a phone server: samples from its transport's threads,
/// stamped on the host clock, onto the [`Out`] ports.
pub struct PhoneHub {
    name: &'static str,
    params: ServerParams,
    transport: Option<StartTransport>,
    sender: Option<Sender<Event>>,
    receiver: Receiver<Event>,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    devices: HashMap<u64, Device>,
    /// The latest stamp sent or promised: no sample is stamped before it.
    last_stamp: i64,
    idle_since: Instant,
}

/// How often the graph hears how far the phones' time has got, at the least.
const PROMISE_EVERY: Duration = Duration::from_millis(10);

impl PhoneHub {
    /// A source named `name` whose samples come from `transport`.
    pub fn new(name: &'static str, params: ServerParams, transport: StartTransport) -> Self {
        let (sender, receiver) = bounded(params.queue);
        Self {
            name,
            params,
            transport: Some(transport),
            sender: Some(sender),
            receiver,
            shared: Arc::default(),
            threads: Vec::new(),
            devices: HashMap::new(),
            last_stamp: i64::MIN,
            idle_since: Instant::now(),
        }
    }

    fn status(&self, out: &mut Outputs, status: PhoneStatus) -> Result<(), NodeError> {
        let stamp = Timestamp { nanos: self.last_stamp.max(engine_now_ns() as i64), clock: Clock::Host };
        Ok(out.send_at(Out::Status, stamp, Payload::typed(status))?)
    }

    /// The host-clock stamp of a sample taken at `device_ns` and received at
    /// `received_ns`, and the offset to report if it is news.
    fn host_stamp(&mut self, connection: u64, device_ns: Option<i64>, received_ns: i64) -> (i64, Option<i64>) {
        let Some(device_ns) = device_ns else { return (received_ns, None) };
        let device = self.devices.get_mut(&connection).expect("a connected device");
        let offset = device.offset_ns.map_or(received_ns - device_ns, |o| o.min(received_ns - device_ns));
        device.offset_ns = Some(offset);
        // A measured offset is better: it does not include the link's delay.
        if let Some((measured, _)) = device.measured {
            return (device_ns + measured, None);
        }
        (device_ns + offset, device.report_due(offset, None).then_some(offset))
    }

    fn report_clock(
        &mut self,
        out: &mut Outputs,
        connection: u64,
        offset: i64,
        uncertainty_ns: Option<i64>,
    ) -> Result<(), NodeError> {
        let device = self.devices.get_mut(&connection).expect("a connected device");
        device.reported = Some((offset, uncertainty_ns, Instant::now()));
        let status = PhoneStatus::Clock {
            device: device.name.clone(),
            offset_ms: offset as f64 / 1e6,
            uncertainty_ms: uncertainty_ns.map(|u| u as f64 / 1e6),
        };
        self.status(out, status)
    }

    fn handle(&mut self, event: Event, out: &mut Outputs) -> Result<(), NodeError> {
        let name = self.name;
        match event {
            Event::Connected { connection, peer } => {
                let device = format!("phone{connection}");
                tracing::info!(%peer, %device, "{name}: connected");
                let entry = Device {
                    name: device.clone(),
                    offset_ns: None,
                    measured: None,
                    reported: None,
                    nmea: NmeaClock::default(),
                };
                self.devices.insert(connection, entry);
                self.status(out, PhoneStatus::Connected { device, peer })
            }
            Event::Disconnected { connection, reason } => {
                let device = self.devices.remove(&connection).map_or_else(String::new, |d| d.name);
                tracing::info!(%device, %reason, "{name}: disconnected");
                if self.shared.connected.load(Ordering::SeqCst) == 0 {
                    self.idle_since = Instant::now();
                }
                self.status(out, PhoneStatus::Disconnected { device, reason, counts: self.shared.counts() })
            }
            Event::Clock { connection, offset_ns, uncertainty_ns } => {
                let Some(device) = self.devices.get_mut(&connection) else { return Ok(()) };
                device.measured = Some((offset_ns, uncertainty_ns));
                if device.report_due(offset_ns, Some(uncertainty_ns)) {
                    self.report_clock(out, connection, offset_ns, Some(uncertainty_ns))?;
                }
                Ok(())
            }
            Event::Line { connection, sample, received_ns } => self.sample(connection, sample, received_ns, out),
        }
    }

    fn sample(
        &mut self,
        connection: u64,
        sample: Sample,
        received_ns: i64,
        out: &mut Outputs,
    ) -> Result<(), NodeError> {
        let Some(device) = self.devices.get_mut(&connection) else { return Ok(()) };
        let (sample, device_ns) = match sample {
            Sample::Hello { device: named } => {
                device.name.clone_from(&named);
                return self.status(out, PhoneStatus::Hello { device: named });
            }
            // The pieces of an NMEA epoch: kept for the fixes that follow.
            Sample::Dilution { .. } | Sample::Course { .. } | Sample::Date { .. } => {
                device.nmea.note(&sample);
                return Ok(());
            }
            Sample::Fix { device_ns: None, .. } => {
                let (fix, utc_stamp) = device.nmea.complete(sample, received_ns);
                if let Some(stamp) = utc_stamp {
                    return self.emit(fix, stamp, out);
                }
                (fix, None)
            }
            Sample::Sensor { device_ns, .. } => (sample, Some(device_ns)),
            Sample::Fix { device_ns, .. } => (sample, device_ns),
        };
        let (stamp, new_offset) = self.host_stamp(connection, device_ns, received_ns);
        if let Some(offset) = new_offset {
            self.report_clock(out, connection, offset, None)?;
        }
        self.emit(sample, stamp, out)
    }

    /// Sends a sample at `stamp`, or at the last stamp if that is later.
    fn emit(&mut self, sample: Sample, stamp: i64, out: &mut Outputs) -> Result<(), NodeError> {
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
            Sample::Fix { latitude_deg, longitude_deg, altitude_m, accuracy_m, speed_mps, bearing_deg, .. } => (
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
            // A rotation vector without its quaternion; the rest were handled by `sample`.
            _ => return Ok(()),
        };
        Ok(out.send_at(port, stamp, payload)?)
    }
}

impl Source for PhoneHub {
    fn start(&mut self, _stop: &StopToken) -> Result<(), NodeError> {
        let transport = self.transport.take().expect("started once");
        let events = self.sender.take().expect("started once");
        self.threads.push(transport(self.shared.clone(), events)?);
        self.idle_since = Instant::now();
        Ok(())
    }

    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        // Samples still on their way are at most `max_delay_ms` old.
        let promised = engine_now_ns() as i64 - (self.params.max_delay_ms * 1e6) as i64;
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
                    && self.params.idle_exit_s > 0.0
                    && self.idle_since.elapsed().as_secs_f64() > self.params.idle_exit_s;
                if idle {
                    self.status(out, PhoneStatus::End { counts: self.shared.counts() })?;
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
        let counts = self.shared.counts();
        tracing::info!(?counts, "{}: stopped", self.name);
        Ok(())
    }
}
