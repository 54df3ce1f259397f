//! The Zenoh settings both operators take, and the session they open.
//!
//! By default nothing leaves the machine: a peer on loopback with multicast
//! scouting off; `zenoh.publish` listens on `tcp/127.0.0.1:7447` and
//! `zenoh.subscribe` connects to it. A graph names other endpoints, or a
//! Zenoh configuration file, to cross machines.

use std::path::PathBuf;

use flow_engine::{BuildContext, BuildError, Problems};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use zenoh::Wait;

/// The endpoint `zenoh.publish` listens on and `zenoh.subscribe` connects to by default.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// How a Zenoh session takes part in the network.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks to other peers directly.
    #[default]
    Peer,
    /// Goes through a router (`zenohd`) named in `connect`.
    Client,
}

/// Where a Zenoh session connects, as a graph says it (flattened into both operators).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize, JsonSchema)]
pub struct ZenohParams {
    /// Key prefix of every channel: a port `gps` is `PREFIX/gps`. Rigs
    /// sharing a network each take their own (`flow/rig1`).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// Peer or client.
    #[serde(default)]
    pub mode: Mode,
    /// Endpoints to listen on (`tcp/0.0.0.0:7447` to accept other machines).
    /// Default: `zenoh.publish` listens on tcp/127.0.0.1:7447, `zenoh.subscribe` on none.
    #[serde(default)]
    pub listen: Option<Vec<String>>,
    /// Endpoints to connect to, retried until they answer (`tcp/192.168.1.20:7447`).
    /// Default: `zenoh.subscribe` connects to tcp/127.0.0.1:7447, `zenoh.publish` to none.
    #[serde(default)]
    pub connect: Option<Vec<String>>,
    /// Find peers by multicast scouting (off: only the endpoints named are used).
    #[serde(default)]
    pub scouting: bool,
    /// A Zenoh configuration file (JSON5) to start from; the keys above
    /// that the graph sets override it. Relative to the graph file.
    #[serde(default)]
    pub config: Option<PathBuf>,
}

fn default_prefix() -> String {
    "flow".into()
}

/// Which side of a link a session is, for the default endpoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// `zenoh.publish`: listens by default.
    Publisher,
    /// `zenoh.subscribe`: connects by default.
    Subscriber,
}

impl ZenohParams {
    /// Checks what can be checked before opening: the prefix, the endpoints, the file.
    pub fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        problems.merge(check_prefix(&self.prefix));
        for (param, endpoints) in [("listen", &self.listen), ("connect", &self.connect)] {
            for endpoint in endpoints.iter().flatten() {
                if let Err(e) = endpoint.parse::<zenoh::config::EndPoint>() {
                    let help = "an endpoint is PROTOCOL/ADDRESS:PORT, e.g. tcp/192.168.1.20:7447";
                    problems.push(
                        BuildError::param(param, format!("`{endpoint}` is not a Zenoh endpoint: {e}")).help(help),
                    );
                }
            }
        }
        if let Some(file) = &self.config {
            problems.merge(self.base_config(ctx, file).map(|_| ()));
        }
        problems.finish()
    }

    fn base_config(&self, ctx: &BuildContext, file: &std::path::Path) -> Result<zenoh::Config, BuildError> {
        let path = ctx.resolve(file);
        let text = flow_engine::files::read_limited(&path, 1 << 20)
            .map_err(|e| BuildError::param("config", format!("cannot read the Zenoh configuration {e}")))?;
        let text = String::from_utf8(text)
            .map_err(|_| BuildError::param("config", format!("{} is not UTF-8 text", path.display())))?;
        zenoh::Config::from_json5(&text)
            .map_err(|e| BuildError::param("config", format!("{} is not a Zenoh configuration: {e}", path.display())))
    }

    /// The session's configuration for `side`.
    pub fn config(&self, ctx: &BuildContext, side: Side) -> Result<zenoh::Config, BuildError> {
        let from_file = self.config.is_some();
        let mut config = match &self.config {
            Some(file) => self.base_config(ctx, file)?,
            None => zenoh::Config::default(),
        };
        let defaults = |mine: bool| if mine && !from_file { vec![DEFAULT_ENDPOINT.to_string()] } else { Vec::new() };
        let listen = self.listen.clone().unwrap_or_else(|| defaults(side == Side::Publisher));
        let connect = self.connect.clone().unwrap_or_else(|| defaults(side == Side::Subscriber));
        let mut set = |key: &str, value: serde_json::Value| {
            config
                .insert_json5(key, &value.to_string())
                .map_err(|e| BuildError::new(format!("cannot set the Zenoh setting `{key}` to {value}: {e}")))
        };
        let mode = match self.mode {
            Mode::Peer => "peer",
            Mode::Client => "client",
        };
        if !from_file || self.mode != Mode::Peer {
            set("mode", mode.into())?;
        }
        if !from_file || self.listen.is_some() {
            set("listen/endpoints", listen.into())?;
        }
        if !from_file || self.connect.is_some() {
            set("connect/endpoints", connect.into())?;
            // Keep retrying, every second at most: a subscriber may start
            // first, and a publisher may restart.
            set("connect/timeout_ms", (-1).into())?;
            set("connect/exit_on_failure", false.into())?;
            let retry = serde_json::json!({"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2});
            set("connect/retry", retry)?;
        }
        if !from_file || self.scouting {
            set("scouting/multicast/enabled", self.scouting.into())?;
            set("scouting/gossip/enabled", self.scouting.into())?;
        }
        Ok(config)
    }

    /// Opens a session with `config` (from [`ZenohParams::config`]).
    pub fn open(&self, config: zenoh::Config) -> Result<zenoh::Session, BuildError> {
        zenoh::open(config).wait().map_err(|e| {
            let endpoints = self.listen.clone().unwrap_or_else(|| vec![DEFAULT_ENDPOINT.into()]).join(", ");
            BuildError::new(format!("cannot open a Zenoh session: {e}")).help(format!(
                "another program may be listening on {endpoints} already (a second publisher on this machine \
                 needs its own `listen` endpoint)"
            ))
        })
    }
}

/// A key prefix is one or more non-empty chunks without wildcards.
fn check_prefix(prefix: &str) -> Result<(), BuildError> {
    let valid =
        !prefix.is_empty() && prefix.split('/').all(|chunk| !chunk.is_empty() && !chunk.contains(['*', '$', '?', '#']));
    if valid {
        return Ok(());
    }
    Err(BuildError::param("prefix", format!("`{prefix}` is not a key prefix"))
        .help("write chunks separated by `/`, without wildcards or empty chunks, e.g. `flow/rig1`"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn params(toml: &str) -> ZenohParams {
        toml::from_str(toml).unwrap()
    }

    #[test]
    fn defaults_keep_everything_on_loopback() {
        let ctx = BuildContext::standalone("z", Path::new("."));
        let config = params("").config(&ctx, Side::Subscriber).unwrap();
        let json = |key: &str| config.get_json(key).unwrap();
        assert_eq!(json("connect/endpoints"), r#"["tcp/127.0.0.1:7447"]"#);
        assert_eq!(json("listen/endpoints"), "[]");
        assert_eq!(json("scouting/multicast/enabled"), "false");
        let config = params("").config(&ctx, Side::Publisher).unwrap();
        assert_eq!(config.get_json("listen/endpoints").unwrap(), r#"["tcp/127.0.0.1:7447"]"#);
    }

    #[test]
    fn bad_prefixes_and_endpoints_name_their_parameter() {
        let ctx = BuildContext::standalone("z", Path::new("."));
        let err = params(r#"prefix = "flow/*""#).check(&ctx).unwrap_err();
        assert_eq!(err.param.as_deref(), Some("prefix"));
        let err = params(r#"connect = ["127.0.0.1:7447"]"#).check(&ctx).unwrap_err();
        assert_eq!(err.param.as_deref(), Some("connect"));
        assert!(err.message.contains("`127.0.0.1:7447` is not a Zenoh endpoint"), "{}", err.message);
        let err = params(r#"config = "missing.json5""#).check(&ctx).unwrap_err();
        assert_eq!(err.param.as_deref(), Some("config"));
        assert!(params(r#"prefix = "flow/rig1""#).check(&ctx).is_ok());
    }
}
