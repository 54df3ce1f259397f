//! `phone.send`: plays phone samples into a `phone.tcp` server, as a phone would.

use std::io::{BufWriter, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, Message, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType,
    Sink,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

/// Connects to a `phone.tcp` server (or anything speaking docs/phone.md) and
/// sends every orientation, linear acceleration and GPS fix it receives as a
/// JSON line, `t` being the message's stamp: `flow phone-replay` uses it to
/// play a recording's phone into a live graph, for tests and demos.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PhoneSend {
    /// The server, `HOST:PORT`.
    pub to: String,
    /// How long to keep trying to connect, s.
    #[serde(default = "default_connect")]
    #[schemars(range(min = 0.0, max = 3600.0))]
    pub connect_timeout_s: f64,
    /// The `hello` name to send.
    #[serde(default = "default_device")]
    pub device: String,
}

fn default_connect() -> f64 {
    10.0
}
fn default_device() -> String {
    "flow-phone-replay".into()
}

impl BuiltinOperator for PhoneSend {
    const NAME: &'static str = "phone.send";
    const KIND: NodeKind = NodeKind::Sink;

    fn inputs() -> Vec<PortSpec> {
        vec![
            PortSpec::new("orientation", PortType::Orientation, "Rotation vectors").optional(),
            PortSpec::new("acceleration", PortType::Acceleration, "Linear accelerations").optional(),
            PortSpec::new("gps", PortType::Gps, "Fixes").optional(),
        ]
    }

    fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        Ok(NodeImpl::Sink(Box::new(Sender { config: self, out: None })))
    }
}

struct Sender {
    config: PhoneSend,
    out: Option<BufWriter<TcpStream>>,
}

impl Sender {
    /// The connection, made on the first sample (the server may start after us).
    fn connection(&mut self) -> Result<&mut BufWriter<TcpStream>, NodeError> {
        if self.out.is_none() {
            let deadline = Instant::now() + Duration::from_secs_f64(self.config.connect_timeout_s);
            let stream = loop {
                match TcpStream::connect(&self.config.to) {
                    Ok(stream) => break stream,
                    Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(100)),
                    Err(e) => return Err(format!("cannot connect to {}: {e}", self.config.to).into()),
                }
            };
            let mut out = BufWriter::new(stream);
            writeln!(out, "{}", json!({ "type": "hello", "device": self.config.device }))?;
            self.out = Some(out);
        }
        Ok(self.out.as_mut().expect("connected"))
    }
}

impl Sink for Sender {
    fn consume(&mut self, _input: usize, msg: &Message) -> Result<(), NodeError> {
        let t = msg.header.stamp.nanos;
        let line = match &msg.payload {
            Payload::Orientation(o) => {
                let q = o.rotation;
                json!({ "type": "rotation_vector", "t": t, "values": [q.i, q.j, q.k, q.w], "accuracy": o.accuracy_rad })
            }
            Payload::Acceleration(a) => {
                json!({ "type": "linear_acceleration", "t": t, "values": [a.linear.x, a.linear.y, a.linear.z] })
            }
            Payload::Gps(f) => json!({
                "type": "gps", "t": t, "lat": f.latitude_deg, "lon": f.longitude_deg, "alt": f.altitude_m,
                "accuracy": f.accuracy_m, "speed": f.speed_mps, "bearing": f.bearing_deg,
            }),
            other => return Err(format!("phone.send cannot send a {} message", other.port_type()).into()),
        };
        let to = self.config.to.clone();
        let out = self.connection()?;
        writeln!(out, "{line}").and_then(|()| out.flush()).map_err(|e| format!("the server at {to} went away: {e}"))?;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), NodeError> {
        if let Some(out) = &mut self.out {
            out.flush()?;
        }
        Ok(())
    }
}
