//! An example flow plugin in Rust.
//!
//! - `skew.filter` drops stereo pairs whose left/right capture skew exceeds a
//!   bound: with software-synchronised cameras, a pair taken more than about
//!   a third of a frame apart misleads stereo matching and odometry.
//! - `example.forward` forwards anything unchanged; it measures what crossing
//!   the plugin boundary costs (`cargo bench --bench plugin`).
//! - `brightness.scalar` reads `example.brightness`, a message type declared
//!   by plugins (this one and the C example, which sends it), and sends its
//!   mean as a number.
//!
//! Build with `cargo build --release -p flow-plugin-skew-filter`; the library
//! is `target/release/libflow_skew_filter.so`.

#![warn(missing_docs)]

use flow_plugin_sdk::{Emitter, Error, Message, Operator, Param, Params, Payload, Port, PortType, TypeDecl};

/// Drops stereo pairs taken too far apart.
struct SkewFilter {
    max_skew_ns: i64,
    keep_unknown: bool,
}

impl Operator for SkewFilter {
    const NAME: &'static str = "skew.filter";
    const DOC: &'static str = "Drops stereo pairs whose right image was captured more than `max_skew_ms` before or after the left one (plugin example).";

    fn inputs() -> Vec<Port> {
        vec![Port::new("stereo", PortType::Stereo, "Stereo pairs with their measured skew")]
    }

    fn outputs() -> Vec<Port> {
        vec![Port::new("stereo", PortType::Stereo, "The pairs within the bound, unchanged")]
    }

    fn params() -> Vec<Param> {
        vec![
            Param::number(
                "max_skew_ms",
                11.1,
                "Largest |right - left| capture time kept, ms (a third of a frame at 30 fps)",
            )
            .min(0.0),
            Param::boolean("keep_unknown", true, "Keep pairs whose skew is not known"),
        ]
    }

    fn new(params: &Params) -> Result<Self, Error> {
        Ok(Self {
            max_skew_ns: (params.number("max_skew_ms")? * 1e6) as i64,
            keep_unknown: params.boolean("keep_unknown")?,
        })
    }

    fn process(&mut self, _input: usize, msg: &Message<'_>, out: &mut Emitter<'_>) -> Result<(), Error> {
        let Payload::Stereo { skew_ns, .. } = msg.payload else {
            return Err("skew.filter takes stereo pairs".into());
        };
        let keep = match skew_ns {
            Some(skew) => skew.abs() <= self.max_skew_ns,
            None => self.keep_unknown,
        };
        if keep {
            // The same images go out: flow sees its own buffers and copies nothing.
            out.send(0, &msg.payload)?;
        }
        Ok(())
    }
}

/// Forwards every message unchanged.
struct Forward;

impl Operator for Forward {
    const NAME: &'static str = "example.forward";
    const DOC: &'static str = "Forwards every message unchanged (plugin example; measures the boundary's cost).";

    fn inputs() -> Vec<Port> {
        vec![Port::new("in", PortType::Any, "Messages of any type")]
    }

    fn outputs() -> Vec<Port> {
        vec![Port::like("out", "in", "The same messages")]
    }

    fn new(_params: &Params) -> Result<Self, Error> {
        Ok(Forward)
    }

    fn process(&mut self, _input: usize, msg: &Message<'_>, out: &mut Emitter<'_>) -> Result<(), Error> {
        out.send(0, &msg.payload)
    }
}

/// The name of the plugin-declared type, and its schema: the same bytes as
/// the C example's, since one name is one type.
const BRIGHTNESS: &str = "example.brightness";
const BRIGHTNESS_SCHEMA: &str = r#"{"type":"object","properties":{"frame":{"type":"integer"},"mean":{"type":"number"}},"required":["frame","mean"]}"#;

/// An `example.brightness` message.
#[derive(serde::Deserialize)]
struct Brightness {
    mean: f64,
}

/// Turns `example.brightness` messages into numbers.
struct BrightnessScalar;

impl Operator for BrightnessScalar {
    const NAME: &'static str = "brightness.scalar";
    const DOC: &'static str = "Sends the mean of each example.brightness message as a number (plugin example).";

    fn inputs() -> Vec<Port> {
        vec![Port::new("brightness", PortType::Typed(BRIGHTNESS), "Mean gray levels")]
    }

    fn outputs() -> Vec<Port> {
        vec![Port::new("mean", PortType::Scalar, "The mean")]
    }

    fn new(_params: &Params) -> Result<Self, Error> {
        Ok(BrightnessScalar)
    }

    fn process(&mut self, _input: usize, msg: &Message<'_>, out: &mut Emitter<'_>) -> Result<(), Error> {
        let Payload::Typed { type_name: BRIGHTNESS, data } = msg.payload else {
            return Err("brightness.scalar takes example.brightness messages".into());
        };
        let brightness: Brightness = serde_json::from_slice(data)?;
        out.send(0, &Payload::Scalar(brightness.mean))
    }
}

flow_plugin_sdk::export_plugin!(
    "skew-filter",
    [SkewFilter, Forward, BrightnessScalar],
    types = [TypeDecl::json(BRIGHTNESS, "example.Brightness", BRIGHTNESS_SCHEMA).topic("/example/brightness")]
);
