//! `test.ticker`: a live source that ticks on the host clock.

use std::time::{Duration, Instant};

use flow_engine::message::engine_now_ns;
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Clock, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec,
    PortType, Source, SourceStatus, Timestamp,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Emits scalars at `rate_hz` in real time, stamped on the host clock, like a
/// device would: a live source for testing drop policies and lateness.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Ticker {
    /// Ticks per second.
    #[schemars(range(min = 0.001, max = 1000000.0))]
    pub rate_hz: f64,
    /// How many ticks before the stream ends; 0 ticks until the run is stopped.
    pub count: u64,
}

impl Default for Ticker {
    fn default() -> Self {
        Self { rate_hz: 100.0, count: 0 }
    }
}

impl BuiltinOperator for Ticker {
    const NAME: &'static str = "test.ticker";
    const KIND: NodeKind = NodeKind::Source { live: true };

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("out", PortType::Scalar, "The tick number")]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let period = Duration::from_secs_f64(1.0 / self.rate_hz);
        Ok(NodeImpl::Source(Box::new(TickerSource { count: self.count, period, next: 0, started: Instant::now() })))
    }
}

struct TickerSource {
    count: u64,
    period: Duration,
    next: u64,
    started: Instant,
}

impl Source for TickerSource {
    fn start(&mut self, _stop: &flow_engine::StopToken) -> Result<(), NodeError> {
        self.started = Instant::now();
        Ok(())
    }

    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        if self.count > 0 && self.next >= self.count {
            return Ok(SourceStatus::End);
        }
        let due = self.started + self.period * self.next as u32;
        let now = Instant::now();
        if due > now {
            // Sleep in short steps so a stop request is seen promptly.
            std::thread::sleep((due - now).min(Duration::from_millis(20)));
            return Ok(SourceStatus::Continue);
        }
        let stamp = Timestamp { nanos: engine_now_ns() as i64, clock: Clock::Host };
        out.send_at(0, stamp, Payload::Scalar(self.next as f64))?;
        self.next += 1;
        Ok(SourceStatus::Continue)
    }

    fn expected_messages(&self) -> Option<u64> {
        (self.count > 0).then_some(self.count)
    }
}
