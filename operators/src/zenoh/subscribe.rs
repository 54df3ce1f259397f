//! `zenoh.subscribe`: the messages a `zenoh.publish` sends, into this graph.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, SendTimeoutError, Sender};
use flow_engine::payload::Image;
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, MessageKind, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Source, SourceStatus, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use super::session::{Side, ZenohParams};
use super::wire::{self, CHANNELS, END_KEY, EndOfStream, Envelope, Half, WIRE_VERSION};

/// Subscribes to what `zenoh.publish` sends under a prefix and sends it on
/// the output of the same name (docs/distributed.md), in the order and with
/// the stamps it was published with, so a graph split across processes
/// computes what it computes in one. Payloads from other Zenoh publishers
/// are read by the schema their encoding names. Gaps in the sequence
/// numbers, unpaired images and samples it had no room for are counted and
/// reported on `status`. The stream ends when the publisher announces its
/// end (`end_with_publisher`).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ZenohSubscribe {
    /// Where and how the session connects.
    #[serde(flatten)]
    pub zenoh: ZenohParams,
    /// Samples held between Zenoh and the graph. When full, samples
    /// published with `block` wait (the publisher slows down); the others
    /// are dropped and counted.
    #[serde(default = "default_queue")]
    #[schemars(range(min = 1, max = 100000))]
    pub queue: usize,
    /// End the stream when every publisher heard from has announced its end
    /// (a split replay ends with its rig side). Off: run until stopped.
    #[serde(default = "yes")]
    pub end_with_publisher: bool,
    /// A publisher that went away without announcing its end (killed, its
    /// machine or link lost: its liveliness token vanished) and stayed
    /// silent this long is taken to be gone: the stream ends without
    /// waiting for it, s.
    #[serde(default = "default_gone_after")]
    #[schemars(range(min = 0.1, max = 86400.0))]
    pub gone_after_s: f64,
}

fn default_gone_after() -> f64 {
    5.0
}

fn default_queue() -> usize {
    64
}

fn yes() -> bool {
    true
}

/// What `zenoh.subscribe` says of the link (its `status` output), each
/// second while samples come and at the end.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LinkStatus {
    /// Messages sent on the outputs.
    pub received: u64,
    /// Bytes received (payloads and envelopes), for the link's bandwidth.
    pub bytes: u64,
    /// Messages the publishers sent that never arrived, whatever the cause
    /// (gaps in their sequence numbers, and what their end says was sent
    /// beyond the last); `dropped` samples are among them.
    pub lost: u64,
    /// Messages sent before this subscriber first heard of their publisher.
    pub before_joining: u64,
    /// Stereo pairs whose left image arrived and right one did not.
    pub incomplete_pairs: u64,
    /// Samples dropped because the queue was full (counted in `lost` or
    /// `incomplete_pairs` too).
    pub dropped: u64,
    /// Messages stamped before one already sent (a second publisher on the
    /// same prefix, or one restarted from an earlier time), not sent.
    pub out_of_order: u64,
    /// Samples that could not be read (unknown key, schema or envelope version).
    pub undecodable: u64,
    /// Publishers heard from (each run of a publisher counts).
    pub publishers: u64,
    /// Publishers that announced their end.
    pub ended: u64,
    /// Messages the ended publishers say they sent: for one publisher,
    /// `received + lost + incomplete_pairs + before_joining` (and what was
    /// stamped out of order) add up to it.
    pub announced: u64,
}

impl MessageKind for LinkStatus {
    const NAME: &'static str = "zenoh.status";
    const SCHEMA: &'static str = "flow.LinkStatus";
    const TOPIC: &'static str = "/zenoh/status";
}

fn outputs() -> Vec<PortSpec> {
    let status = PortSpec::new("status", PortType::of::<LinkStatus>(), "What arrived, what was lost, each second");
    CHANNELS.iter().map(|c| PortSpec::named(c.name.into(), c.ty, c.doc.into())).chain(std::iter::once(status)).collect()
}

impl BuiltinOperator for ZenohSubscribe {
    const NAME: &'static str = "zenoh.subscribe";
    // Not live: edges downstream block by default, so a slow graph slows the
    // publisher (or, where it publishes with drops, drops there), as a replay does.
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        outputs()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        self.zenoh.check(ctx)
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let config = self.zenoh.config(ctx, Side::Subscriber)?;
        let endpoints = config.get_json("connect/endpoints").unwrap_or_default();
        let session = self.zenoh.open(config)?;
        let (tx, samples) = crossbeam_channel::bounded(self.queue);
        let open = Arc::new(AtomicBool::new(true));
        let dropped = Arc::new(AtomicU64::new(0));
        let prefix = format!("{}/", self.zenoh.prefix);
        let callback = Forward { tx, open: open.clone(), dropped: dropped.clone(), prefix: prefix.clone() };
        let subscriber = session
            .declare_subscriber(format!("{prefix}**"))
            .callback(move |sample| callback.forward(sample))
            .wait()
            .map_err(|e| BuildError::new(format!("cannot subscribe to {prefix}**: {e}")))?;
        // Tokens come and go with publishers' runs: a few, read every call.
        let (alive_tx, liveliness) = crossbeam_channel::bounded(256);
        let tokens = session
            .liveliness()
            .declare_subscriber(wire::liveliness_key(&self.zenoh.prefix, "*"))
            .history(true)
            .callback(move |token| {
                let id = token.key_expr().as_str().rsplit('/').next().unwrap_or_default().to_owned();
                let _ = alive_tx.try_send((id, token.kind() == zenoh::sample::SampleKind::Put));
            })
            .wait()
            .map_err(|e| BuildError::new(format!("cannot follow the publishers' liveliness: {e}")))?;
        tracing::info!(node = %ctx.node, prefix = %self.zenoh.prefix, "subscribed over Zenoh");
        Ok(NodeImpl::Source(Box::new(Subscribing {
            node: ctx.node.clone(),
            prefix: self.zenoh.prefix.clone(),
            session: Some((session, subscriber, tokens)),
            samples,
            liveliness,
            alive: HashSet::new(),
            open,
            dropped,
            end_with_publisher: self.end_with_publisher,
            gone_after: Duration::from_secs_f64(self.gone_after_s),
            publishers: HashMap::new(),
            pending_left: None,
            last_stamp: None,
            waiting: Waiting { since: Instant::now(), endpoints, warned: false },
            status: LinkStatus::default(),
            reported: None,
        })))
    }
}

/// A sample as the callback hands it over.
struct Received {
    /// The key below the prefix.
    key: String,
    payload: Vec<u8>,
    schema: Option<String>,
    attachment: Option<Vec<u8>>,
}

/// The subscriber's callback, on Zenoh's threads: hands samples to the source.
struct Forward {
    tx: Sender<Received>,
    open: Arc<AtomicBool>,
    dropped: Arc<AtomicU64>,
    prefix: String,
}

impl Forward {
    fn forward(&self, sample: zenoh::sample::Sample) {
        let received = Received {
            key: sample.key_expr().as_str().strip_prefix(&self.prefix).unwrap_or_default().to_owned(),
            payload: sample.payload().to_bytes().into_owned(),
            schema: schema_of(sample.encoding()),
            attachment: sample.attachment().map(|a| a.to_bytes().into_owned()),
        };
        if sample.congestion_control() == CongestionControl::Drop {
            if self.tx.try_send(received).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
        // Published with `block`: hold Zenoh (and so the publisher) until there is room.
        let mut received = received;
        while self.open.load(Ordering::Relaxed) {
            match self.tx.send_timeout(received, Duration::from_millis(100)) {
                Ok(()) => return,
                Err(SendTimeoutError::Timeout(back)) => received = back,
                Err(SendTimeoutError::Disconnected(_)) => break,
            }
        }
        self.dropped.fetch_add(1, Ordering::Relaxed);
    }
}

/// The schema an encoding names (`application/protobuf;foxglove.RawImage`).
fn schema_of(encoding: &zenoh::bytes::Encoding) -> Option<String> {
    encoding.to_string().split_once(';').map(|(_, schema)| schema.to_owned()).filter(|s| !s.is_empty())
}

/// What the subscriber knows of one run of a publisher.
#[derive(Debug)]
struct Publisher {
    /// The next sequence number expected on each channel.
    next_seq: [Option<u64>; CHANNELS.len()],
    ended: bool,
    last_heard: Instant,
}

impl Default for Publisher {
    fn default() -> Self {
        Self { next_seq: Default::default(), ended: false, last_heard: Instant::now() }
    }
}

impl Publisher {
    /// Whether nothing more is to come from it: it ended, or it went away
    /// (its liveliness token vanished) and stayed silent for `gone_after`.
    fn is_done(&self, alive: bool, gone_after: Duration) -> bool {
        self.ended || (!alive && self.last_heard.elapsed() > gone_after)
    }
}

struct Subscribing {
    node: String,
    prefix: String,
    /// Dropped to unsubscribe and close, at stop.
    session: Option<(zenoh::Session, zenoh::pubsub::Subscriber<()>, zenoh::pubsub::Subscriber<()>)>,
    samples: Receiver<Received>,
    /// Publishers' liveliness tokens appearing (true) and vanishing.
    liveliness: Receiver<(String, bool)>,
    /// The publishers whose token is there.
    alive: HashSet<String>,
    /// Cleared at stop: a callback waiting for room gives up.
    open: Arc<AtomicBool>,
    dropped: Arc<AtomicU64>,
    end_with_publisher: bool,
    gone_after: Duration,
    publishers: HashMap<String, Publisher>,
    /// A pair's left image, waiting for its right one.
    pending_left: Option<(Envelope, Image)>,
    last_stamp: Option<Timestamp>,
    waiting: Waiting,
    status: LinkStatus,
    /// When the status was last sent, and what it said.
    reported: Option<(Instant, LinkStatus)>,
}

/// How long a subscriber waits for its first publisher before saying so.
const WAIT_WARNING: Duration = Duration::from_secs(10);

/// Until the first publisher is heard: since when, and where the session connects.
struct Waiting {
    since: Instant,
    endpoints: String,
    warned: bool,
}

/// The status output's index, after the channels.
const STATUS: usize = CHANNELS.len();

impl Source for Subscribing {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let result = match self.samples.recv_timeout(Duration::from_millis(20)) {
            Ok(sample) => self.handle(sample, out).map(|()| SourceStatus::Continue),
            Err(RecvTimeoutError::Timeout) => Ok(SourceStatus::Idle),
            Err(RecvTimeoutError::Disconnected) => Ok(SourceStatus::End),
        }?;
        for (id, alive) in self.liveliness.try_iter() {
            tracing::debug!(node = %self.node, publisher = %id, alive, "liveliness");
            if alive {
                self.alive.insert(id);
            } else {
                self.alive.remove(&id);
            }
        }
        if self.publishers.is_empty() && !self.waiting.warned && self.waiting.since.elapsed() > WAIT_WARNING {
            self.waiting.warned = true;
            tracing::warn!(node = %self.node, prefix = %self.prefix, "no publisher heard for {} s; connecting to {}",
                WAIT_WARNING.as_secs(), self.waiting.endpoints);
        }
        let ended = self.end_with_publisher
            && !self.publishers.is_empty()
            && self.publishers.iter().all(|(id, p)| p.is_done(self.alive.contains(id), self.gone_after))
            && self.samples.is_empty();
        if ended {
            for (id, _) in self.publishers.iter().filter(|(_, p)| !p.ended) {
                tracing::warn!(node = %self.node, publisher = %id, "a publisher went away without announcing its end");
            }
            if self.pending_left.take().is_some() {
                self.status.incomplete_pairs += 1;
            }
            self.report(out, true)?;
            return Ok(SourceStatus::End);
        }
        self.report(out, false)?;
        Ok(result)
    }

    fn stop(&mut self) -> Result<(), NodeError> {
        self.open.store(false, Ordering::Relaxed);
        self.status.dropped = self.dropped.load(Ordering::Relaxed);
        let s = &self.status;
        if s.lost + s.incomplete_pairs + s.dropped + s.out_of_order + s.undecodable > 0 {
            tracing::warn!(node = %self.node, status = ?s, "zenoh.subscribe: not everything published arrived");
        } else {
            tracing::info!(node = %self.node, status = ?s, "zenoh.subscribe finished");
        }
        if let Some((session, subscriber, tokens)) = self.session.take() {
            drop((subscriber, tokens));
            session.close().wait()?;
        }
        Ok(())
    }
}

impl Subscribing {
    fn handle(&mut self, sample: Received, out: &mut Outputs) -> Result<(), NodeError> {
        self.status.bytes += (sample.payload.len() + sample.attachment.as_ref().map_or(0, Vec::len)) as u64;
        let envelope = match sample.attachment.as_deref().map(serde_json::from_slice::<Envelope>) {
            Some(Ok(envelope)) if envelope.flow == WIRE_VERSION => Some(envelope),
            Some(_) => return self.undecodable(&sample.key, "its attachment is not flow's envelope (version 1)"),
            None => None,
        };
        if sample.key == END_KEY {
            return self.end(&sample.payload);
        }
        if sample.key.starts_with("ack/") {
            // This or another subscriber acknowledging an end.
            return Ok(());
        }
        if let Some(half) = sample.key.strip_prefix("stereo/") {
            return self.half(half, &sample, envelope, out);
        }
        let Some(port) = CHANNELS.iter().position(|c| c.name == sample.key) else {
            // Declared types (`messages/...`) are for other clients; anything else is not flow's.
            if !sample.key.starts_with(wire::MESSAGES_KEY) {
                self.undecodable(&sample.key, "no output reads this key")?;
            }
            return Ok(());
        };
        let ty = CHANNELS[port].ty;
        let schema = sample.schema.as_deref().unwrap_or(wire::default_schema(ty));
        let (payload, capture) = match wire::decode(ty, schema, &sample.payload, envelope.as_ref()) {
            Ok(decoded) => decoded,
            Err(e) => return self.undecodable(&sample.key, &e.to_string()),
        };
        if let Some(envelope) = &envelope {
            self.count_seq(port, envelope);
        }
        let stamp = match &envelope {
            Some(envelope) => wire::stamp_of(envelope),
            None => Timestamp { nanos: capture.unwrap_or_default(), clock: flow_engine::Clock::Unix },
        };
        self.send(out, port, stamp, envelope.as_ref().map(wire::origin_of), payload)
    }

    /// One image of a pair: a left one waits for its right one.
    fn half(
        &mut self,
        half: &str,
        sample: &Received,
        envelope: Option<Envelope>,
        out: &mut Outputs,
    ) -> Result<(), NodeError> {
        let Some(envelope) = envelope.filter(|e| e.half.is_some_and(|h| h.key() == half)) else {
            return self.undecodable(&sample.key, "a pair's image without flow's envelope for it");
        };
        let schema = sample.schema.as_deref().unwrap_or("foxglove.RawImage");
        let image = match wire::decode(PortType::Image, schema, &sample.payload, None) {
            Ok((Payload::Image(image), _)) => image,
            Ok(_) => unreachable!("images decode to images"),
            Err(e) => return self.undecodable(&sample.key, &e.to_string()),
        };
        match envelope.half {
            Some(Half::Left) => {
                self.count_seq(0, &envelope);
                if self.pending_left.replace((envelope, image)).is_some() {
                    self.status.incomplete_pairs += 1;
                }
                Ok(())
            }
            _ => {
                // A right image whose left one is not here: that pair is counted
                // already, as lost (a gap in the left images' numbers).
                let Some((left_envelope, left)) = self.pending_left.take() else { return Ok(()) };
                if (&left_envelope.publisher, left_envelope.seq) != (&envelope.publisher, envelope.seq) {
                    self.status.incomplete_pairs += 1;
                    return Ok(());
                }
                let pair = wire::pair(left, image, &left_envelope);
                let (stamp, origin) = (wire::stamp_of(&left_envelope), wire::origin_of(&left_envelope));
                self.send(out, 0, stamp, Some(origin), Payload::Stereo(Arc::new(pair)))
            }
        }
    }

    fn send(
        &mut self,
        out: &mut Outputs,
        port: usize,
        stamp: Timestamp,
        origin: Option<u64>,
        payload: Payload,
    ) -> Result<(), NodeError> {
        if self.last_stamp.is_some_and(|last| stamp.nanos < last.nanos) {
            self.status.out_of_order += 1;
            if self.status.out_of_order == 1 {
                tracing::warn!(node = %self.node, "a message stamped before one already sent was not sent \
                    (two publishers on one prefix, or a publisher restarted from an earlier time?)");
            }
            return Ok(());
        }
        self.last_stamp = Some(stamp);
        self.status.received += 1;
        let header = flow_engine::Header {
            stamp,
            seq: 0,
            origin_ns: origin.unwrap_or_else(flow_engine::message::engine_now_ns),
        };
        out.send_as(port, &header, payload)?;
        Ok(())
    }

    /// Counts what a message's sequence number says was missed.
    fn count_seq(&mut self, port: usize, envelope: &Envelope) {
        if !self.publishers.contains_key(&envelope.publisher) {
            self.status.publishers += 1;
            tracing::info!(node = %self.node, publisher = %envelope.publisher, "a publisher is sending");
        }
        let publisher = self.publishers.entry(envelope.publisher.clone()).or_default();
        publisher.last_heard = Instant::now();
        match publisher.next_seq[port] {
            None => self.status.before_joining += envelope.seq,
            Some(next) => self.status.lost += envelope.seq.saturating_sub(next),
        }
        publisher.next_seq[port] = Some(envelope.seq + 1);
    }

    fn end(&mut self, payload: &[u8]) -> Result<(), NodeError> {
        let Ok(end) = serde_json::from_slice::<EndOfStream>(payload) else {
            return self.undecodable(END_KEY, "not a flow.EndOfStream");
        };
        // Everything the publisher sent before its end has been handled: say so (again, if it repeats).
        if let Some((session, ..)) = &self.session {
            session.put(wire::ack_key(&self.prefix, &end.publisher), Vec::<u8>::new()).wait()?;
        }
        let publisher = self.publishers.entry(end.publisher.clone()).or_default();
        if publisher.ended {
            return Ok(());
        }
        publisher.ended = true;
        for (port, channel) in CHANNELS.iter().enumerate() {
            let sent = end.sent.get(channel.name).copied().unwrap_or(0);
            self.status.announced += sent;
            self.status.lost += sent.saturating_sub(publisher.next_seq[port].unwrap_or(0));
        }
        self.status.ended += 1;
        tracing::info!(node = %self.node, publisher = %end.publisher, "a publisher ended");
        Ok(())
    }

    fn undecodable(&mut self, key: &str, why: &str) -> Result<(), NodeError> {
        self.status.undecodable += 1;
        if self.status.undecodable <= 5 {
            tracing::warn!(node = %self.node, key, "a sample could not be read: {why}");
        }
        Ok(())
    }

    /// Sends the status once a second while it changes, and at the end.
    fn report(&mut self, out: &mut Outputs, last: bool) -> Result<(), NodeError> {
        self.status.dropped = self.dropped.load(Ordering::Relaxed);
        let due = match &self.reported {
            Some((at, said)) => *said != self.status && (last || at.elapsed() >= Duration::from_secs(1)),
            None => self.status != LinkStatus::default() || last,
        };
        if !due {
            return Ok(());
        }
        self.reported = Some((Instant::now(), self.status.clone()));
        let stamp = self.last_stamp.unwrap_or(Timestamp::dataset(0));
        let header = flow_engine::Header { stamp, seq: 0, origin_ns: flow_engine::message::engine_now_ns() };
        out.send_as(STATUS, &header, Payload::typed(self.status.clone()))?;
        Ok(())
    }
}
