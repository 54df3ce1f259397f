//! `filter.density`: the dissertation's adaptive density filter (eq. 4.1),
//! dropping frames whose cameras were out of sync.

use std::collections::VecDeque;

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, MessageKind, NodeError, NodeImpl, NodeKind, Outputs, Payload,
    PortSpec, PortType, Ports, Transform,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Keeps frame *i* iff `mp_i + mp_i·(vb + (i − k)·vpf) > mp_k`, where *k* is
/// the last kept frame and *mp* the StereoBM density (eq. 4.1): a
/// desynchronised pair matches badly, so its density falls. The first frame
/// is kept and becomes the reference. The allowance grows by `vpf` per frame
/// since the last kept one, so a run of rejections relaxes the test; after
/// `max_rejections` in a row the next frame is kept anyway and becomes the
/// new reference (a scene that really got poorer in texture must not stop
/// odometry for good). Passes kept stereo pairs and their disparity on, and
/// a verdict for every frame.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct DensityFilter {
    /// Base variation allowed (eq. 4.1's vb).
    #[schemars(range(min = 0.0, max = 10.0))]
    pub vb: f64,
    /// Extra variation allowed per frame since the last kept one (vpf).
    #[schemars(range(min = 0.0, max = 10.0))]
    pub vpf: f64,
    /// Rejections in a row after which the next frame is kept and re-anchors the filter; 0: never.
    #[schemars(range(min = 0))]
    pub max_rejections: u64,
}

impl Default for DensityFilter {
    fn default() -> Self {
        Self { vb: 0.07, vpf: 0.015, max_rejections: 30 }
    }
}

/// The filter's decision about one frame (its `verdict` output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FrameVerdict {
    /// Sequence number of the frame judged.
    pub frame_seq: u64,
    /// The frame's disparity density, percent.
    pub density: f32,
    /// Whether the frame was kept.
    pub kept: bool,
    /// The pair's skew (right minus left capture time), ms, where known.
    pub skew_ms: Option<f64>,
}

impl MessageKind for FrameVerdict {
    const NAME: &'static str = "verdict";
    const SCHEMA: &'static str = "flow.FrameVerdict";
    const TOPIC: &'static str = "/filter/verdict";
}

flow_engine::ports! {
    /// What `filter.density` takes.
    enum In {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "The pairs the disparities were computed from"),
        Disparity => PortSpec::new("disparity", PortType::Disparity, "StereoBM disparity maps with their density"),
    }
}

flow_engine::ports! {
    /// What it sends.
    enum Out {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "Kept pairs"),
        Disparity => PortSpec::new("disparity", PortType::Disparity, "Disparities of kept pairs"),
        Verdict => PortSpec::new("verdict", PortType::of::<FrameVerdict>(), "Every frame's density and whether it was kept"),
    }
}

impl BuiltinOperator for DensityFilter {
    const NAME: &'static str = "filter.density";
    const KIND: NodeKind = NodeKind::Transform;

    fn inputs() -> Vec<PortSpec> {
        In::specs()
    }

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Transform(Box::new(Filter { rule: Rule::new(self), pairs: VecDeque::new(), frame: 0 })))
    }
}

/// Eq. 4.1 and its state.
#[derive(Debug, Clone)]
pub struct Rule {
    config: DensityFilter,
    /// Index and density of the last kept frame.
    reference: Option<(u64, f64)>,
    rejections: u64,
}

impl Rule {
    /// A filter that has seen no frame.
    pub fn new(config: DensityFilter) -> Self {
        Self { config, reference: None, rejections: 0 }
    }

    /// Whether frame `i` with density `mp` is kept.
    pub fn keep(&mut self, i: u64, mp: f64) -> bool {
        let keep = match self.reference {
            None => true,
            Some((k, mp_k)) => {
                let passes = mp + mp * (self.config.vb + (i - k) as f64 * self.config.vpf) > mp_k;
                passes || (self.config.max_rejections > 0 && self.rejections >= self.config.max_rejections)
            }
        };
        if keep {
            self.reference = Some((i, mp));
            self.rejections = 0;
        } else {
            self.rejections += 1;
        }
        keep
    }
}

struct Filter {
    rule: Rule,
    /// Pairs waiting for their disparity (same stamp), oldest first.
    pairs: VecDeque<Message>,
    frame: u64,
}

impl Transform for Filter {
    fn process(&mut self, input: usize, msg: &Message, out: &mut Outputs) -> Result<(), NodeError> {
        if In::of(input)? == In::Stereo {
            self.pairs.push_back(msg.clone());
            // A pair whose disparity never comes (the matcher skipped it) is not kept for ever.
            while self.pairs.len() > 64 {
                self.pairs.pop_front();
            }
            return Ok(());
        }
        let Payload::Disparity(disparity) = &msg.payload else { return Err("filter.density takes disparities".into()) };
        let stamp = msg.header.stamp;
        while self.pairs.front().is_some_and(|p| p.header.stamp.nanos < stamp.nanos) {
            self.pairs.pop_front();
        }
        let pair = self.pairs.front().filter(|p| p.header.stamp == stamp).cloned();
        let i = self.frame;
        self.frame += 1;
        let kept = self.rule.keep(i, disparity.density as f64);
        let skew_ns = match pair.as_ref().map(|p| &p.payload) {
            Some(Payload::Stereo(stereo)) => stereo.skew_ns,
            _ => None,
        };
        if kept {
            if let Some(pair) = pair {
                self.pairs.pop_front();
                out.send(Out::Stereo, pair.payload)?;
            }
            out.send(Out::Disparity, msg.payload.clone())?;
        }
        let skew_ms = skew_ns.map(|s| s as f64 / 1e6);
        let verdict = FrameVerdict { frame_seq: msg.header.seq, density: disparity.density, kept, skew_ms };
        out.send(Out::Verdict, Payload::typed(verdict))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq_4_1_with_the_dissertations_constants() {
        let mut rule = Rule::new(DensityFilter::default());
        assert!(rule.keep(0, 60.0), "the first frame is kept");
        // 60·(1 + 0.07 + 0.015) = 65.1 > 60: a frame as good as the reference passes.
        assert!(rule.keep(1, 60.0));
        // A desynchronised pair: 15·(1.085) = 16.3 < 60.
        assert!(!rule.keep(2, 15.0));
        // One frame later the allowance is 0.07 + 2·0.015 = 0.1: 54.6·1.1 = 60.06 > 60.
        assert!(rule.keep(3, 54.6));
        // Frame 4 against frame 3 (54.6): 50·1.085 = 54.25 < 54.6.
        assert!(!rule.keep(4, 50.0));
    }

    #[test]
    fn a_long_run_of_rejections_re_anchors() {
        let mut rule = Rule::new(DensityFilter { max_rejections: 3, ..DensityFilter::default() });
        assert!(rule.keep(0, 80.0));
        let verdicts: Vec<bool> = (1..=5).map(|i| rule.keep(i, 20.0)).collect();
        assert_eq!(verdicts, [false, false, false, true, true], "kept after 3 rejections, then 20 is the reference");
    }

    #[test]
    fn zero_density_never_passes_on_its_own() {
        let mut rule = Rule::new(DensityFilter { max_rejections: 0, ..DensityFilter::default() });
        rule.keep(0, 10.0);
        assert!((1..1000).all(|i| !rule.keep(i, 0.0)));
    }
}
