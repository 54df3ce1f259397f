//! The connection side of a phone server, shared by its transports'
//! threads: the counters, admission limits, and the [`Link`] through which a
//! transport reports one phone's lines to the source ([`super::hub`]).

use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Sender, TrySendError};
use flow_engine::message::engine_now_ns;
use flow_engine::{BuildError, NodeError};

use super::apps::{self, HyperImuColumn};
use super::hub::ServerParams;
use super::messages::PhoneCounts;
use super::protocol::{ParseError, Sample, parse_line};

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
    /// Connections (or, for UDP, senders) turned away by the limits.
    pub refused: AtomicU64,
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

    /// Tells the connection threads to end.
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// Connections admitted and open.
    pub fn connected(&self) -> usize {
        self.connected.load(Ordering::SeqCst)
    }

    /// Counts a sample stamped later than it was taken (see `max_delay_ms`).
    pub fn count_late(&self) {
        self.late.fetch_add(1, Ordering::Relaxed);
    }

    /// The counts so far.
    pub fn counts(&self) -> PhoneCounts {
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

    /// The server's counters, to keep.
    pub fn shared_arc(&self) -> Arc<Shared> {
        self.shared.clone()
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

/// How a transport's lines read.
#[derive(Debug, Clone, Default)]
pub enum LineFormat {
    /// flow's JSON lines, NMEA sentences and HyperIMU's JSON objects, told apart by their first bytes.
    #[default]
    Flow,
    /// HyperIMU's CSV in this column layout (NMEA and JSON lines still read as [`LineFormat::Flow`]).
    HyperImuCsv(Arc<[HyperImuColumn]>),
    /// SensorServer's WebSocket messages, of this sensor type where a message does not name one.
    SensorServer(Option<&'static str>),
}

impl LineFormat {
    /// The format a `hyperimu_columns` parameter names: none, flow's own
    /// lines; else HyperIMU's CSV in that order, which must start with the
    /// timestamp.
    pub fn from_hyperimu_columns(columns: &[String]) -> Result<Self, BuildError> {
        if columns.is_empty() {
            return Ok(LineFormat::Flow);
        }
        let parsed = columns
            .iter()
            .map(|name| {
                HyperImuColumn::named(name).ok_or_else(|| {
                    BuildError::param("hyperimu_columns", format!("`{name}` is not a HyperIMU column")).help(
                        "columns are timestamp, mac, rotation_vector, linear_acceleration, accelerometer, gyroscope, magnetometer, gps and skip (any other sensor), in the order of HyperIMU's sensor list",
                    )
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        if parsed[0] != HyperImuColumn::Timestamp {
            return Err(BuildError::param("hyperimu_columns", "the first column must be `timestamp`")
                .help("turn on Timestamp in HyperIMU's settings: samples are stamped with it"));
        }
        Ok(LineFormat::HyperImuCsv(parsed.into()))
    }

    /// The samples in one line (a line may hold several: a HyperIMU line has one per sensor).
    fn decode(&self, line: &str) -> Result<Vec<Sample>, ParseError> {
        let line = line.trim();
        match self {
            LineFormat::SensorServer(default_type) => apps::sensor_server(line, *default_type).map(|s| vec![s]),
            LineFormat::HyperImuCsv(columns) if !line.starts_with(['{', '$']) => {
                // HyperIMU ends a packet with `\r\n` or, as chosen in the app, `#`.
                let mut samples = Vec::new();
                for packet in line.split('#').filter(|p| !p.trim().is_empty()) {
                    samples.extend(apps::hyperimu_csv(packet, columns)?);
                }
                Ok(samples)
            }
            _ if line.starts_with('{') && line.contains("\"hyperimu\"") => {
                let value: serde_json::Value =
                    serde_json::from_str(line).map_err(|e| ParseError::Malformed(e.to_string()))?;
                if !apps::is_hyperimu_json(&value) {
                    return parse_line(line).map(|s| vec![s]);
                }
                apps::hyperimu_json(&value)
            }
            _ => parse_line(line).map(|s| vec![s]),
        }
    }
}

/// One phone, as its transport reports it to the source.
pub struct Link {
    connection: u64,
    shared: Arc<Shared>,
    events: Sender<Event>,
    /// The admitted connection it came on; none for phones known by address
    /// or name rather than by connection (UDP, HTTP pushes).
    slot: Option<Slot>,
    name: &'static str,
    format: LineFormat,
}

impl Link {
    /// A phone connected through `slot`: counted and reported.
    pub fn open(slot: Slot, peer: SocketAddr, events: Sender<Event>, name: &'static str) -> Link {
        let shared = slot.shared.clone();
        let mut link = Link::detached(shared, peer.to_string(), events, name);
        link.slot = Some(slot);
        link
    }

    /// A phone known by `peer` (an address, a name) rather than by a connection: counted and reported.
    pub fn detached(shared: Arc<Shared>, peer: String, events: Sender<Event>, name: &'static str) -> Link {
        let connection = shared.connections.fetch_add(1, Ordering::Relaxed);
        let _ = events.send_timeout(Event::Connected { connection, peer }, Duration::from_secs(1));
        Link { connection, shared, events, slot: None, name, format: LineFormat::Flow }
    }

    /// Reads this phone's lines as `format`.
    pub fn with_format(mut self, format: LineFormat) -> Link {
        self.format = format;
        self
    }

    /// The server's counters.
    pub fn shared(&self) -> &Shared {
        &self.shared
    }

    /// Decodes one line (a TCP line, a datagram's, a WebSocket message) and
    /// queues its samples; refusals are counted (and the first ten logged).
    pub fn deliver(&self, line: &[u8]) -> Result<(), Gone> {
        if line.iter().all(u8::is_ascii_whitespace) {
            return Ok(());
        }
        self.shared.lines.fetch_add(1, Ordering::Relaxed);
        let decoded = std::str::from_utf8(line)
            .map_err(|_| ParseError::Malformed("not UTF-8 text".into()))
            .and_then(|line| self.format.decode(line));
        match decoded {
            Ok(samples) => samples.into_iter().try_for_each(|sample| self.queue(sample)),
            Err(error) => {
                self.count(&error, line);
                Ok(())
            }
        }
    }

    /// Queues a sample decoded elsewhere (an item of a push), or counts why there is none.
    pub fn deliver_decoded(&self, decoded: Result<Sample, ParseError>, what: &[u8]) -> Result<(), Gone> {
        self.shared.lines.fetch_add(1, Ordering::Relaxed);
        match decoded {
            Ok(sample) => self.queue(sample),
            Err(error) => {
                self.count(&error, what);
                Ok(())
            }
        }
    }

    /// Queues one decoded sample, received now; a full queue drops it (counted).
    pub fn queue(&self, sample: Sample) -> Result<(), Gone> {
        let received_ns = engine_now_ns() as i64;
        match self.events.try_send(Event::Line { connection: self.connection, sample, received_ns }) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                Ok(())
            }
            Err(TrySendError::Disconnected(_)) => Err(Gone),
        }
    }

    /// Counts a line that gave no sample: unsupported (valid, of no use: NMEA
    /// GSV, sensors flow does not read) or refused.
    pub fn count(&self, error: &ParseError, line: &[u8]) {
        match error {
            ParseError::Unsupported(_) => {
                self.shared.unsupported.fetch_add(1, Ordering::Relaxed);
            }
            error => self.refuse(error, line),
        }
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

    /// The phone went away: its slot (if any) is freed, then the source told why.
    pub fn close(mut self, reason: String) {
        drop(self.slot.take());
        // Disconnections must arrive even when samples are being dropped.
        let event = Event::Disconnected { connection: self.connection, reason };
        let _ = self.events.send_timeout(event, Duration::from_secs(1));
    }
}

/// Whether a failed read only timed out (or was interrupted): the
/// transports read with short timeouts, to notice a stop, and read again.
pub fn timed_out(e: &std::io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted)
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
