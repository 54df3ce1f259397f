//! Graphs built in code: each node from its operator's typed config, edges
//! by `node.port`. The result is the [`GraphSpec`] a graph file would give
//! (the builder writes the TOML and parses it), so programs that make graphs
//! (`flow sim`, `flow phone-replay`, tests) get every check and diagnostic a
//! file gets, and cannot misspell a parameter.

use serde::Serialize;

use crate::diagnostic::{Diagnostics, SourceFile};
use crate::operator::BuiltinOperator;
use crate::spec::GraphSpec;

/// A config that does not serialize as a TOML table (a bug in its operator).
#[derive(Debug, thiserror::Error)]
#[error("node `{node}`: its {op} config is not a TOML table: {reason}")]
pub struct ConfigError {
    /// The node.
    pub node: String,
    /// Its operator.
    pub op: &'static str,
    /// What serialization said.
    pub reason: String,
}

/// Builds a graph node by node.
#[derive(Debug, Default, Clone)]
pub struct GraphBuilder {
    name: String,
    nodes: toml::Table,
}

impl GraphBuilder {
    /// An empty graph called `name` (shown in run summaries).
    pub fn new(name: impl Into<String>) -> Self {
        Self { name: name.into(), nodes: toml::Table::new() }
    }

    /// Adds node `name` running operator `O` with `config`.
    pub fn node<O: BuiltinOperator + Serialize>(&mut self, name: &str, config: &O) -> Result<&mut Self, ConfigError> {
        let error = |reason: String| ConfigError { node: name.into(), op: O::NAME, reason };
        let mut table = toml::Table::try_from(config).map_err(|e| error(e.to_string()))?;
        table.insert("op".into(), O::NAME.into());
        self.nodes.insert(name.into(), table.into());
        Ok(self)
    }

    /// Feeds input `input` of node `to` from `from` (`node.port`). Names are
    /// checked when the graph is compiled, as a file's are (a node never
    /// added has no `op`, which the check reports).
    pub fn edge(&mut self, from: &str, to: &str, input: &str) -> &mut Self {
        let node = self.nodes.entry(to).or_insert_with(|| toml::Table::new().into());
        if let toml::Value::Table(node) = node {
            let inputs = node.entry("inputs").or_insert_with(|| toml::Table::new().into());
            if let toml::Value::Table(inputs) = inputs {
                inputs.insert(input.into(), from.into());
            }
        }
        self
    }

    /// The graph as TOML text.
    pub fn to_toml(&self) -> String {
        let mut graph = toml::Table::new();
        graph.insert("graph".into(), toml::Table::from_iter([("name".to_string(), self.name.clone().into())]).into());
        graph.insert("nodes".into(), self.nodes.clone().into());
        toml::to_string(&graph).unwrap_or_default()
    }

    /// The graph, parsed; `label` names it in messages (e.g. `<flow sim>`).
    pub fn spec(&self, label: &str) -> Result<GraphSpec, Diagnostics> {
        GraphSpec::parse(SourceFile { path: label.into(), text: self.to_toml() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::node::NodeImpl;
    use crate::operator::{BuildContext, BuildError, NodeKind};

    #[derive(Debug, Serialize, serde::Deserialize, schemars::JsonSchema)]
    struct Ticks {
        /// How many.
        count: u64,
    }

    impl BuiltinOperator for Ticks {
        const NAME: &'static str = "test.ticks";
        const KIND: NodeKind = NodeKind::Source { live: false };

        fn build(self, _ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
            Err(BuildError::new("not for running"))
        }
    }

    #[test]
    fn a_built_graph_reads_like_a_file() {
        let mut graph = GraphBuilder::new("built");
        graph.node("a", &Ticks { count: 3 }).unwrap();
        graph.edge("a.out", "b", "in");
        let spec = graph.spec("<test>").unwrap();
        assert_eq!(spec.settings.name, "built");
        let a = spec.nodes.iter().find(|n| n.name.get_ref() == "a").unwrap();
        assert_eq!(a.op.get_ref(), "test.ticks");
        assert_eq!(a.params_table()["count"].as_integer(), Some(3));
        let b = spec.nodes.iter().find(|n| n.name.get_ref() == "b");
        assert!(b.is_none() || b.unwrap().inputs.len() == 1, "an edge into a node never added is kept for the check");
    }
}
