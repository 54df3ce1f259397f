//! The source half every phone server shares, whatever carries the samples:
//! a bounded queue of samples from the transport's threads, stamped on the
//! host clock, sent on the same ports with the same statuses and counts; and
//! the parameters all servers take.
//!
//! A transport (`phone.tcp`'s lines, `phone.web`'s WebSocket, ...) only turns
//! bytes into protocol lines and hands them to its [`Link`](super::link::Link).

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, bounded};
use flow_engine::message::engine_now_ns;
use flow_engine::payload::{Acceleration, GpsFix, Orientation};
use flow_engine::{
    BuildError, Clock, NodeError, Outputs, Payload, PortSpec, PortType, Source, SourceStatus, StopToken, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::link::{Event, LineFormat, Shared};
use super::messages::{Gyroscope, MagneticField, PhoneStatus};
use super::nmea_clock::NmeaClock;
use super::protocol::{Sample, SensorKind};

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

/// The parameters of the servers that read lines (`phone.tcp`, `phone.udp`).
#[derive(Debug, Clone, Default, Deserialize, Serialize, JsonSchema)]
#[serde(default)]
pub struct LineParams {
    /// HyperIMU's CSV columns in the order of the app's sensor list (e.g.
    /// `["timestamp", "rotation_vector", "linear_acceleration", "gps"]`);
    /// empty: flow's JSON lines and NMEA (HyperIMU's JSON is read either way).
    pub hyperimu_columns: Vec<String>,
    #[serde(flatten)]
    #[allow(missing_docs)]
    pub server: ServerParams,
}

impl LineParams {
    /// Checks the parameters: the address to listen on at `port`, and the line format.
    pub fn check(&self, port: u16) -> Result<(SocketAddr, LineFormat), BuildError> {
        Ok((self.server.address(port)?, LineFormat::from_hyperimu_columns(&self.hyperimu_columns)?))
    }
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
    /// Whether an offset is worth a status: the first, and the first
    /// measured one; then changes above 1 ms or an uncertainty halved, at
    /// most once a second.
    fn report_due(&self, offset: i64, uncertainty: Option<i64>) -> bool {
        let Some((reported, reported_uncertainty, at)) = self.reported else { return true };
        match (reported_uncertainty, uncertainty) {
            (None, Some(_)) => true,
            (old, new) => {
                let sharper = matches!((old, new), (Some(old), Some(new)) if new < old / 2);
                ((reported - offset).abs() > 1_000_000 || sharper) && at.elapsed().as_secs() >= 1
            }
        }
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
                if self.shared.connected() == 0 {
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
            self.shared.count_late();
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
                let idle = self.shared.connected() == 0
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
        self.shared.stop();
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
        let counts = self.shared.counts();
        tracing::info!(?counts, "{}: stopped", self.name);
        Ok(())
    }
}
