//! What a running node is: the lifecycle traits operators implement, and the
//! [`Outputs`] handle they send through.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU8, Ordering};

use crate::message::{Header, Message, Timestamp, engine_now_ns};
use crate::pacing::Pacer;
use crate::payload::{Payload, PortType};
use crate::ports::PortIndex;
use crate::queue::Edge;

/// An operator's error while running; the engine names the node it came from.
pub type NodeError = Box<dyn std::error::Error + Send + Sync>;

/// What a source's [`Source::produce`] call achieved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceStatus {
    /// It may have sent something; call again.
    Continue,
    /// Nothing is ready right now (a live device); the engine waits briefly and calls again.
    Idle,
    /// The stream has ended.
    End,
}

/// The run's state as its nodes see it: long-running calls notice that the
/// run is stopping (Ctrl-C, or another node failed), and sinks learn at the
/// end whether the run failed or never started.
#[derive(Debug, Clone, Default)]
pub struct StopToken {
    /// RUNNING, STOPPED or FAILED.
    state: Arc<AtomicU8>,
    /// Every node was built and the run began.
    started: Arc<AtomicBool>,
}

/// [`StopToken`] states; a failure outranks a plain stop.
const RUNNING: u8 = 0;
const STOPPED: u8 = 1;
const FAILED: u8 = 2;

impl StopToken {
    /// Asks every source to stop.
    pub fn stop(&self) {
        self.state.fetch_max(STOPPED, Ordering::SeqCst);
    }

    /// Stops the run because a node failed: sinks then keep what they wrote
    /// beside their targets instead of replacing earlier results.
    pub fn fail(&self) {
        self.state.store(FAILED, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn is_stopped(&self) -> bool {
        self.state.load(Ordering::Relaxed) != RUNNING
    }

    /// Whether the run stopped because a node failed.
    pub fn has_failed(&self) -> bool {
        self.state.load(Ordering::SeqCst) == FAILED
    }

    /// Marks that every node was built and the run began.
    pub fn mark_started(&self) {
        self.started.store(true, Ordering::SeqCst);
    }

    /// Whether the run began; a node dropped before that was never run
    /// (another node could not be built).
    pub fn has_started(&self) -> bool {
        self.started.load(Ordering::SeqCst)
    }
}

/// Produces messages: a device, a file replay, a simulator.
pub trait Source: Send {
    /// Called once before the first [`Source::produce`].
    fn start(&mut self, _stop: &StopToken) -> Result<(), NodeError> {
        Ok(())
    }

    /// Sends zero or more messages with [`Outputs::send_at`]. Stamps must not
    /// decrease across calls: downstream merges rely on it.
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError>;

    /// Called once after the last call, also when the run is stopped early.
    fn stop(&mut self) -> Result<(), NodeError> {
        Ok(())
    }

    /// How many messages the source will send in all, where it knows (for progress and ETA).
    fn expected_messages(&self) -> Option<u64> {
        None
    }
}

/// Turns input messages into output messages.
pub trait Transform: Send {
    /// Handles one message that arrived on input port `input`, in timestamp order
    /// across inputs.
    fn process(&mut self, input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError>;

    /// Called once when every input has ended; may send what it still holds.
    fn finish(&mut self, _out: &mut Outputs) -> Result<(), NodeError> {
        Ok(())
    }

    /// Whether everything this transform sends carries the stamp of the
    /// message it is processing ([`Outputs::send`]). The engine then moves the
    /// node's watermark along with its inputs' while it waits, so a merge
    /// downstream learns that nothing older will come without waiting for the
    /// node's next output. A transform that holds messages and sends them later
    /// with older stamps ([`Outputs::send_at`]), or sends from
    /// [`Transform::finish`], must return `false`.
    fn sends_input_stamps(&self) -> bool {
        true
    }
}

/// Consumes messages: files, reports, displays.
pub trait Sink: Send {
    /// Handles one message that arrived on input port `input`, in timestamp order.
    fn consume(&mut self, input: usize, msg: &Message) -> Result<(), NodeError>;

    /// Called once when every input has ended, or the run stopped: close files here.
    fn finish(&mut self) -> Result<(), NodeError> {
        Ok(())
    }
}

/// A built node, ready to run.
pub enum NodeImpl {
    /// See [`Source`].
    Source(Box<dyn Source>),
    /// See [`Transform`].
    Transform(Box<dyn Transform>),
    /// See [`Sink`].
    Sink(Box<dyn Sink>),
}

/// An operator sent a payload that does not match its port.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// The port index does not exist.
    #[error("sent on output port {port}, but the operator has only {count} outputs")]
    NoSuchPort {
        /// The index used.
        port: usize,
        /// How many outputs there are.
        count: usize,
    },
    /// The payload's type differs from the port's.
    #[error("sent a {sent} payload on output `{port}`, which carries {declared}")]
    WrongType {
        /// The port's name.
        port: String,
        /// What was sent.
        sent: PortType,
        /// What the port declares.
        declared: PortType,
    },
}

/// One output port: its type, its edges and its sequence counter.
pub(crate) struct OutputPort {
    pub(crate) name: String,
    pub(crate) ty: PortType,
    /// The port's edges, with their index in the plan.
    pub(crate) edges: Vec<(usize, Arc<Edge>)>,
    pub(crate) next_seq: u64,
}

/// The handle an operator sends messages through.
pub struct Outputs {
    ports: Vec<OutputPort>,
    /// Stamp and origin of the message being processed, inherited by [`Outputs::send`].
    current: Option<(Timestamp, u64)>,
    /// The largest stamp this node has sent; merging consumers read it to know
    /// that nothing older can still come from this node.
    watermark: Arc<AtomicI64>,
    pacer: Option<Pacer>,
    /// What was sent, for [`Outputs::detached`] handles in operator tests.
    captured: Option<Vec<(usize, Message)>>,
    pub(crate) sent: u64,
    pub(crate) out_of_order: u64,
    /// Time a source thread waited for room on `block` edges, ns.
    pub(crate) blocked_ns: u64,
}

impl Outputs {
    pub(crate) fn new(ports: Vec<OutputPort>, watermark: Arc<AtomicI64>, pacer: Option<Pacer>) -> Self {
        Self { ports, current: None, watermark, pacer, captured: None, sent: 0, out_of_order: 0, blocked_ns: 0 }
    }

    /// A handle with no edges, for testing operators on their own: what is
    /// sent is checked against `types` and kept for [`Outputs::captured`].
    pub fn detached(types: &[PortType]) -> Self {
        let ports = types
            .iter()
            .enumerate()
            .map(|(i, ty)| OutputPort { name: format!("#{i}"), ty: *ty, edges: Vec::new(), next_seq: 0 })
            .collect();
        Self { captured: Some(Vec::new()), ..Self::new(ports, Arc::default(), None) }
    }

    /// What a [`Outputs::detached`] handle was sent: (port, message).
    pub fn captured(&self) -> &[(usize, Message)] {
        self.captured.as_deref().unwrap_or_default()
    }

    /// Takes what a [`Outputs::detached`] handle was sent so far, so a long
    /// test or benchmark does not hold every output.
    pub fn take_captured(&mut self) -> Vec<(usize, Message)> {
        self.captured.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// Makes `header` the message being processed, whose stamp and origin
    /// [`Outputs::send`] inherits. The engine calls it before each
    /// [`Transform::process`]; operator tests call it themselves.
    pub fn set_current(&mut self, header: &Header) {
        self.current = Some((header.stamp, header.origin_ns));
    }

    /// Sends `payload` on output `port`, stamped like the message being processed.
    pub fn send(&mut self, port: impl PortIndex, payload: Payload) -> Result<(), SendError> {
        let (stamp, origin) = self.current.unwrap_or_else(|| (Timestamp::dataset(0), engine_now_ns()));
        self.emit(port.index(), stamp, origin, payload)
    }

    /// Sends `payload` on output `port` with capture time `stamp` (for sources,
    /// and for operators that make new timestamps). A paced source waits here
    /// until the stamp is due; if the run stops first, nothing is sent.
    pub fn send_at(&mut self, port: impl PortIndex, stamp: Timestamp, payload: Payload) -> Result<(), SendError> {
        if self.pacer.is_some() {
            // A paced source knows its next stamp before it is due: saying so
            // lets merges downstream deliver what sorts before it meanwhile.
            self.advance(stamp.nanos);
        }
        if let Some(pacer) = &mut self.pacer
            && !pacer.wait_until_due(stamp.nanos)
        {
            // The run stopped before the message was due: a replay stops where it was.
            return Ok(());
        }
        let origin = self.current.map_or_else(engine_now_ns, |(_, origin)| origin);
        self.emit(port.index(), stamp, origin, payload)
    }

    /// Promises that nothing this node sends from now on is stamped before
    /// `nanos`, without sending anything: merges downstream stop waiting on
    /// this node for older messages. For sources whose outputs are quieter
    /// than their knowledge, e.g. a live source between samples (its clock
    /// minus the longest delay it accepts). Stamps sent later must keep the
    /// promise, as they must stay in order.
    pub fn advance(&mut self, nanos: i64) {
        if self.watermark.fetch_max(nanos, Ordering::AcqRel) < nanos {
            self.watermark_raised();
        }
    }

    /// Sends `payload` on output `port` stamped like the earlier message
    /// `of`, its capture time and origin both (for operators that hold
    /// messages and send them later: latencies still count from the capture).
    pub fn send_as(&mut self, port: impl PortIndex, of: &Header, payload: Payload) -> Result<(), SendError> {
        self.emit(port.index(), of.stamp, of.origin_ns, payload)
    }

    fn emit(&mut self, port: usize, stamp: Timestamp, origin_ns: u64, payload: Payload) -> Result<(), SendError> {
        let count = self.ports.len();
        let out = self.ports.get_mut(port).ok_or(SendError::NoSuchPort { port, count })?;
        if payload.port_type() != out.ty && out.ty != PortType::Any {
            return Err(SendError::WrongType { port: out.name.clone(), sent: payload.port_type(), declared: out.ty });
        }
        // Raise the watermark before queueing: a consumer that sees it and
        // then finds this edge empty knows the message is still on its way.
        if self.watermark.fetch_max(stamp.nanos, Ordering::AcqRel) > stamp.nanos {
            self.out_of_order += 1;
        }
        let header = Header { stamp, seq: out.next_seq, origin_ns };
        out.next_seq += 1;
        self.sent += 1;
        if let Some(captured) = &mut self.captured {
            captured.push((port, Message { header, payload: payload.clone() }));
        }
        if let Some(((_, last), rest)) = out.edges.split_last() {
            let mut waited = 0;
            for (_, edge) in rest {
                waited += edge.push(Message { header, payload: payload.clone() });
            }
            waited += last.push(Message { header, payload });
            self.blocked_ns += waited;
        }
        // Consumers of this node's other ports may be waiting on the watermark.
        self.watermark_raised();
        Ok(())
    }

    fn watermark_raised(&self) {
        for (_, edge) in self.ports.iter().flat_map(|p| &p.edges) {
            edge.watermark_raised();
        }
    }

    /// For a task: whether every `block` edge has room for one more message.
    pub(crate) fn has_room(&self) -> bool {
        self.ports.iter().flat_map(|p| &p.edges).all(|(_, edge)| edge.has_room())
    }

    /// Ends every stream downstream.
    pub(crate) fn close(&mut self) {
        for (_, edge) in self.ports.iter_mut().flat_map(|p| p.edges.drain(..)) {
            edge.close();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrong_payload_type_is_an_error_not_a_panic() {
        let mut out = Outputs::detached(&[PortType::Image]);
        out.send(
            0,
            Payload::Image(crate::payload::Image::packed(1, 1, crate::payload::PixelFormat::Gray8, vec![7]).unwrap()),
        )
        .unwrap();
        assert_eq!(out.captured().len(), 1);
        let err = out.send(0, Payload::Scalar(1.0)).unwrap_err();
        assert_eq!(err.to_string(), "sent a scalar payload on output `#0`, which carries image");
        assert!(matches!(out.send(3, Payload::Scalar(1.0)), Err(SendError::NoSuchPort { port: 3, count: 1 })));
    }
}
