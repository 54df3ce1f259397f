//! `zenoh.publish`: sends its inputs over Zenoh, one key per port.

use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

use flow_engine::queue::Policy;
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, PortSpec, PortType, Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

use super::session::{Side, ZenohParams};
use super::wire::{self, CHANNELS, END_KEY, EndOfStream, Format, ImageOptions, MESSAGES_KEY, Part};
use crate::view::encode::ImageEncoding;

/// What a publisher does when the link cannot take a message now.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Congestion {
    /// As the input's queue policy says: `block` waits (nothing is lost), the drop policies drop.
    #[default]
    Auto,
    /// Wait for the link (Zenoh closes a link blocked for 5 s, and reconnects).
    Block,
    /// Drop the message; the receiver counts the gap.
    Drop,
}

/// Publishes its inputs over Zenoh for `zenoh.subscribe` in another graph,
/// process or machine (docs/distributed.md): each port on its key
/// `PREFIX/PORT` (a pair's images on `PREFIX/stereo/left` and `/right`,
/// declared types on `PREFIX/messages/TYPE`), in the schemas `mcap.record`
/// writes (Foxglove protobuf, flow's JSON), named in each sample's encoding,
/// with flow's envelope (stamp, sequence, exact values) as its attachment.
/// Messages go out in timestamp order; at the end the publisher announces
/// how many it sent on each port.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ZenohPublish {
    /// Where and how the session connects.
    #[serde(flatten)]
    pub zenoh: ZenohParams,
    /// How images are sent: raw (exact, the default), png (lossless) or jpeg (lossy, about 10x smaller).
    #[serde(default = "raw")]
    pub images: ImageEncoding,
    /// JPEG quality (1-100) with `images = "jpeg"`.
    #[serde(default = "default_jpeg_quality")]
    #[schemars(range(min = 1, max = 100))]
    pub jpeg_quality: u8,
    /// What a congested link does to a message.
    #[serde(default)]
    pub congestion: Congestion,
    /// Wait up to this long for a subscriber before sending the first
    /// message, s (a replay split across processes loses nothing this way;
    /// then it sends anyway). 0: do not wait (live rigs).
    #[serde(default)]
    #[schemars(range(min = 0.0, max = 3600.0))]
    pub wait_for_subscriber_s: f64,
    /// How long a `block` message may wait for a congested link before
    /// Zenoh closes the link (and reconnects; the subscriber counts what
    /// was lost), s: what a stalled subscriber can hold this graph up.
    #[serde(default = "default_block_timeout")]
    #[schemars(range(min = 0.1, max = 3600.0))]
    pub block_timeout_s: f64,
}

fn default_block_timeout() -> f64 {
    30.0
}

fn raw() -> ImageEncoding {
    ImageEncoding::Raw
}

fn default_jpeg_quality() -> u8 {
    90
}

impl BuiltinOperator for ZenohPublish {
    const NAME: &'static str = "zenoh.publish";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        let declared = PortSpec::new(
            "messages",
            PortType::Any,
            "Messages of declared types (statuses, gyroscope, plugins' types), on PREFIX/messages/TYPE",
        );
        CHANNELS
            .iter()
            .map(|c| PortSpec::named(c.name.into(), c.ty, c.doc.into()))
            .chain(std::iter::once(declared))
            .map(PortSpec::optional)
            .collect()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        self.zenoh.check(ctx)
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let mut config = self.zenoh.config(ctx, Side::Publisher)?;
        let micros = ((self.block_timeout_s * 1e6) as u64).to_string();
        config
            .insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", &micros)
            .map_err(|e| BuildError::param("block_timeout_s", e.to_string()))?;
        let session = self.zenoh.open(config)?;
        let congestion = (0..=CHANNELS.len())
            .map(|port| match (self.congestion, ctx.policy_of(port)) {
                (Congestion::Block, _) | (Congestion::Auto, Some(Policy::Block) | None) => CongestionControl::Block,
                _ => CongestionControl::Drop,
            })
            .collect();
        let keys = CHANNELS
            .iter()
            .map(|c| format!("{}/{}", self.zenoh.prefix, c.name))
            .chain(std::iter::once(format!("{}/{MESSAGES_KEY}", self.zenoh.prefix)))
            .collect();
        let id = publisher_id();
        // Subscribers tell a publisher that went away (killed, its machine
        // lost) from one that is only quiet by this token.
        let token = session
            .liveliness()
            .declare_token(wire::liveliness_key(&self.zenoh.prefix, &id))
            .wait()
            .map_err(|e| BuildError::new(format!("cannot declare the publisher's liveliness token: {e}")))?;
        let (ack_tx, acks) = crossbeam_channel::bounded(16);
        let ack_subscriber = session
            .declare_subscriber(wire::ack_key(&self.zenoh.prefix, &id))
            .callback(move |_| {
                let _ = ack_tx.try_send(());
            })
            .wait()
            .map_err(|e| BuildError::new(format!("cannot subscribe to the end's acknowledgements: {e}")))?;
        tracing::info!(node = %ctx.node, publisher = %id, prefix = %self.zenoh.prefix, "publishing over Zenoh");
        Ok(NodeImpl::Sink(Box::new(Publishing {
            node: ctx.node.clone(),
            session,
            token: Some(token),
            acks: (ack_subscriber, acks),
            publishers: HashMap::new(),
            keys,
            prefix: self.zenoh.prefix.clone(),
            congestion,
            id,
            images: ImageOptions { encoding: self.images, jpeg_quality: self.jpeg_quality },
            wait_for_subscriber: Some(Duration::from_secs_f64(self.wait_for_subscriber_s)),
            sent: BTreeMap::new(),
        })))
    }
}

/// A random id for this run of the publisher.
fn publisher_id() -> String {
    format!("{:016x}", rand::random::<u64>())
}

struct Publishing {
    node: String,
    session: zenoh::Session,
    /// Held while publishing; dropped (undeclared) at the end.
    token: Option<zenoh::liveliness::LivelinessToken>,
    /// Subscribers' acknowledgements of the end.
    acks: (zenoh::pubsub::Subscriber<()>, crossbeam_channel::Receiver<()>),
    /// Declared once per key (a pair's halves and declared types have their own).
    publishers: HashMap<String, zenoh::pubsub::Publisher<'static>>,
    prefix: String,
    /// Each input's key.
    keys: Vec<String>,
    /// Each input's congestion control.
    congestion: Vec<CongestionControl>,
    id: String,
    images: ImageOptions,
    /// Until the first message: how long to wait for a subscriber.
    wait_for_subscriber: Option<Duration>,
    /// Messages sent per channel.
    sent: BTreeMap<String, u64>,
}

impl Publishing {
    fn publisher(
        &mut self,
        key: &str,
        congestion: CongestionControl,
    ) -> Result<&zenoh::pubsub::Publisher<'static>, NodeError> {
        if !self.publishers.contains_key(key) {
            let publisher = self.session.declare_publisher(key.to_owned()).congestion_control(congestion).wait()?;
            self.publishers.insert(key.to_owned(), publisher);
        }
        Ok(&self.publishers[key])
    }

    /// Waits (once) until some subscriber matches the first key, or the time is up.
    fn await_subscriber(&mut self, key: &str, congestion: CongestionControl) -> Result<(), NodeError> {
        let Some(limit) = self.wait_for_subscriber.take().filter(|d| !d.is_zero()) else { return Ok(()) };
        let publisher = self.publisher(key, congestion)?;
        let start = Instant::now();
        while !publisher.matching_status().wait()?.matching() {
            if start.elapsed() > limit {
                tracing::warn!(key, "no subscriber after {:.0} s; publishing anyway", limit.as_secs_f64());
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        tracing::info!(key, "a subscriber is listening after {:.2} s", start.elapsed().as_secs_f64());
        Ok(())
    }

    fn put(&mut self, part: Part, congestion: CongestionControl) -> Result<(), NodeError> {
        let encoding = match part.format {
            Format::Protobuf => Encoding::APPLICATION_PROTOBUF,
            Format::Json => Encoding::APPLICATION_JSON,
        }
        .with_schema(part.schema);
        let attachment = serde_json::to_vec(&part.envelope)?;
        self.publisher(&part.key, congestion)?.put(part.payload).encoding(encoding).attachment(attachment).wait()?;
        Ok(())
    }
}

impl Sink for Publishing {
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError> {
        let (Some(key), Some(&congestion)) = (self.keys.get(input).cloned(), self.congestion.get(input)) else {
            return Err(format!("a message on input {input}, which zenoh.publish lacks").into());
        };
        let parts = wire::encode(&key, msg, &self.id, self.images)?;
        if let Some(first) = parts.first() {
            self.await_subscriber(&first.key.clone(), congestion)?;
        }
        for part in parts {
            self.put(part, congestion)?;
        }
        let channel = CHANNELS.get(input).map_or(MESSAGES_KEY, |c| c.name);
        *self.sent.entry(channel.into()).or_default() += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        let end = EndOfStream { publisher: self.id.clone(), sent: std::mem::take(&mut self.sent) };
        let key = format!("{}/{END_KEY}", self.prefix);
        let data = serde_json::to_vec(&end)?;
        // Closing at once could discard what is still queued for the link:
        // announce the end until a subscriber acknowledges it (everything
        // before it has arrived then) or none is left, within END_TIMEOUT.
        let started = Instant::now();
        let acknowledged = loop {
            self.session
                .put(&key, data.clone())
                .encoding(Encoding::APPLICATION_JSON.with_schema("flow.EndOfStream"))
                .congestion_control(CongestionControl::Block)
                .wait()?;
            if self.acks.1.recv_timeout(Duration::from_millis(250)).is_ok() {
                break true;
            }
            let listened = self.publishers.values().next().map(|p| p.matching_status().wait().map(|m| m.matching()));
            if listened.is_some_and(|m| !m.unwrap_or(false)) || started.elapsed() > END_TIMEOUT {
                break false;
            }
        };
        if acknowledged {
            tracing::info!(node = %self.node, sent = ?end.sent, "zenoh.publish finished: a subscriber has everything");
        } else {
            tracing::warn!(node = %self.node, sent = ?end.sent, "zenoh.publish finished without a subscriber acknowledging the end");
        }
        self.publishers.clear();
        self.token.take();
        self.session.close().wait()?;
        Ok(())
    }
}

/// How long a finishing publisher announces its end waiting for an acknowledgement.
const END_TIMEOUT: Duration = Duration::from_secs(10);
