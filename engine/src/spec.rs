//! The graph file: a TOML table of named nodes, parsed with every key's position.
//!
//! ```toml
//! [graph]
//! capacity = 16            # queue capacity of edges that set none
//!
//! [nodes.bm]
//! op = "stereo.bm"
//! num_disparities = 64     # any other key is a parameter of the operator
//! inputs.stereo = { from = "rect.stereo", capacity = 4, policy = "block" }
//! ```
//!
//! This module checks only the file's own structure; [`crate::plan`] checks it
//! against the operators.

use std::ops::Range;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::diagnostic::{Diagnostic, Diagnostics, SourceFile, nearest, suggestion};
use crate::queue::Policy;

/// What a node does when its operator returns an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OnError {
    /// Stop the whole graph and report the error (the default).
    #[default]
    Stop,
    /// Count the error, drop the message and go on.
    Skip,
}

/// Settings from the optional `[graph]` table.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphSettings {
    /// A display name; defaults to the file's stem.
    pub name: String,
    /// Queue capacity of edges that do not set one; `None`: by type
    /// ([`crate::PortType::default_capacity`]).
    pub capacity: Option<usize>,
    /// How long a merging node waits for a silent input before moving on,
    /// for edges that do not set one. `None`: wait for ever (deterministic).
    pub lateness: Option<Duration>,
}

/// `node.port`: where an input comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PortRef {
    /// The producing node's name.
    pub node: String,
    /// The producing node's output port.
    pub port: String,
}

/// One `inputs.PORT = ...` entry.
#[derive(Debug, Clone)]
pub struct InputSpec {
    /// The input port of this node.
    pub port: Spanned<String>,
    /// The output feeding it.
    pub from: Spanned<PortRef>,
    /// Queue capacity, if set on the edge.
    pub capacity: Option<Spanned<usize>>,
    /// Queue policy, if set on the edge.
    pub policy: Option<Spanned<Policy>>,
    /// Merge lateness bound, if set on the edge.
    pub lateness: Option<Duration>,
}

/// One step into a parameter's value: an array element or a table key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Step {
    /// The element at this index.
    Index(usize),
    /// The value under this key.
    Key(String),
}

/// One `[nodes.NAME]` table.
#[derive(Debug, Clone)]
pub struct NodeSpec {
    /// The node's name (span: the key in the table header).
    pub name: Spanned<String>,
    /// The operator's name.
    pub op: Spanned<String>,
    /// What to do on operator errors.
    pub on_error: OnError,
    /// Whether a source may end having sent nothing (`allow_empty = true`);
    /// otherwise `flow run` says so and fails.
    pub allow_empty: bool,
    /// Every other key: the operator's parameters, with their positions.
    pub params: Vec<(Spanned<String>, Spanned<toml::Value>)>,
    /// The node's inputs.
    pub inputs: Vec<InputSpec>,
    /// Every key under `inputs`, also those whose edge could not be read.
    pub declared_inputs: Vec<String>,
}

impl NodeSpec {
    /// The parameters as a plain TOML table, for an operator's config.
    pub fn params_table(&self) -> toml::Table {
        self.params.iter().map(|(key, value)| (key.get_ref().clone(), value.get_ref().clone())).collect()
    }

    /// The span of parameter `name`'s value, if given.
    pub fn param_span(&self, name: &str) -> Option<Range<usize>> {
        self.params.iter().find(|(k, _)| k.get_ref() == name).map(|(_, v)| v.span())
    }

    /// The span of the element `within` parameter `name`'s value (in the
    /// graph `text`), or of the deepest part of it that exists.
    pub fn element_span(&self, text: &str, name: &str, within: &[Step]) -> Option<Range<usize>> {
        let span = self.param_span(name)?;
        // Spans of nested values are not kept: read the value's text again, alone.
        let prefix = "v = ";
        let source = format!("{prefix}{}", text.get(span.clone())?);
        let Ok(root) = DeTable::parse(&source) else { return Some(span) };
        let mut value = root.get_ref().get("v")?;
        for step in within {
            let next = match (step, value.get_ref()) {
                (Step::Index(i), DeValue::Array(items)) => items.get(*i),
                (Step::Key(key), DeValue::Table(table)) => table.get(key.as_str()),
                _ => None,
            };
            match next {
                Some(next) => value = next,
                None => break,
            }
        }
        let inner = value.span();
        Some(span.start + inner.start - prefix.len()..span.start + inner.end - prefix.len())
    }
}

/// A parsed graph file.
#[derive(Debug, Clone)]
pub struct GraphSpec {
    /// The file, for error messages and relative paths.
    pub file: Arc<SourceFile>,
    /// The `[graph]` settings.
    pub settings: GraphSettings,
    /// Plugin libraries from `[plugins] paths = [...]`, as written.
    pub plugins: Vec<Spanned<String>>,
    /// The nodes, in file order.
    pub nodes: Vec<NodeSpec>,
    /// Structural problems found while parsing; [`crate::compile`] reports
    /// them together with its own, so a user sees every problem at once.
    pub problems: Vec<Diagnostic>,
}

/// Why a graph file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("cannot read the graph file: {0}\n  help: check the path; the graphs that ship with flow are in graphs/")]
    Read(crate::files::FileError),
    /// The file has problems, each with its position.
    #[error("{0}")]
    Invalid(Diagnostics),
}

impl GraphSpec {
    /// Reads and parses a graph file.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let text = crate::files::read_text(path, crate::files::MAX_GRAPH_BYTES).map_err(LoadError::Read)?;
        Self::parse(SourceFile { path: path.to_owned(), text }).map_err(LoadError::Invalid)
    }

    /// Parses graph text. Fails only on invalid TOML; structural problems
    /// (a node without `op`, a bad edge) are kept in [`GraphSpec::problems`]
    /// and the rest of the file is still read.
    pub fn parse(file: SourceFile) -> Result<Self, Diagnostics> {
        let file = Arc::new(file);
        match DeTable::parse(&file.text) {
            Ok(root) => Ok(parse_root(&file, root.into_inner())),
            Err(err) => Err(Diagnostics { file, items: vec![toml_error(&err)] }),
        }
    }
}

fn toml_error(err: &toml::de::Error) -> Diagnostic {
    let message = err.message().trim().to_string();
    let help = if message.contains("duplicate key") {
        "each key may appear once; an input takes exactly one edge"
    } else {
        "this is not valid TOML; see https://toml.io for the syntax"
    };
    match err.span() {
        Some(span) => Diagnostic::at(span, message).help(help),
        None => Diagnostic::whole_file(message).help(help),
    }
}

fn parse_root(file: &Arc<SourceFile>, root: DeTable<'_>) -> GraphSpec {
    let mut problems = Vec::new();
    let errors = &mut problems;
    let stem = file.path.file_stem().map_or("graph".into(), |s| s.to_string_lossy().into_owned());
    let mut settings = GraphSettings { name: stem, capacity: None, lateness: None };
    let mut plugins = Vec::new();
    let mut nodes = Vec::new();
    let mut saw_nodes = false;
    for (key, value) in root {
        match key.get_ref().as_ref() {
            "graph" => parse_settings(&value, &mut settings, errors),
            "plugins" => plugins = parse_plugins(&value, errors),
            "nodes" => {
                saw_nodes = true;
                match value.get_ref() {
                    DeValue::Table(table) => {
                        for (name, node) in table {
                            nodes.extend(parse_node(name, node, errors));
                        }
                    }
                    _ => errors.push(expected(&value, "a table of nodes: [nodes.NAME]")),
                }
            }
            other => errors.push(
                Diagnostic::at(key.span(), format!("unknown top-level key `{other}`"))
                    .label("not a section of a graph file")
                    .help(suggestion(other, ["graph", "plugins", "nodes"])),
            ),
        }
    }
    if !saw_nodes {
        errors.push(
            Diagnostic::whole_file("the graph has no nodes").help(
                "add at least one `[nodes.NAME]` table with an `op = \"...\"` key; `flow list` shows the operators",
            ),
        );
    }
    GraphSpec { file: file.clone(), settings, plugins, nodes, problems }
}

fn parse_settings(value: &Spanned<DeValue<'_>>, settings: &mut GraphSettings, errors: &mut Vec<Diagnostic>) {
    let Some(table) = value.get_ref().as_table() else {
        errors.push(expected(value, "a table: [graph]"));
        return;
    };
    for (key, value) in table {
        match key.get_ref().as_ref() {
            "name" => match value.get_ref().as_str() {
                Some(name) => settings.name = name.to_string(),
                None => errors.push(expected(value, "a string")),
            },
            "capacity" => settings.capacity = capacity(value, errors),
            "lateness_ms" => settings.lateness = positive_integer("lateness_ms", value, errors).map(duration_ms),
            other => errors.push(
                Diagnostic::at(key.span(), format!("unknown graph setting `{other}`"))
                    .help(suggestion(other, ["name", "capacity", "lateness_ms"])),
            ),
        }
    }
}

fn parse_plugins(value: &Spanned<DeValue<'_>>, errors: &mut Vec<Diagnostic>) -> Vec<Spanned<String>> {
    let paths = value.get_ref().as_table().and_then(|t| t.get("paths"));
    let Some(DeValue::Array(items)) = paths.map(|p| p.get_ref()) else {
        errors.push(expected(value, "a table with `paths = [\"path/to/libplugin.so\", ...]`"));
        return Vec::new();
    };
    items
        .iter()
        .filter_map(|item| match item.get_ref().as_str() {
            Some(path) => Some(Spanned::new(item.span(), path.to_string())),
            None => {
                errors.push(expected(item, "a path string"));
                None
            }
        })
        .collect()
}

fn parse_node(
    name: &Spanned<std::borrow::Cow<'_, str>>,
    value: &Spanned<DeValue<'_>>,
    errors: &mut Vec<Diagnostic>,
) -> Option<NodeSpec> {
    let node_name = Spanned::new(name.span(), name.get_ref().to_string());
    let Some(table) = value.get_ref().as_table() else {
        errors.push(expected(value, "a node table with an `op` key"));
        return None;
    };
    if node_name.get_ref().contains('.') || node_name.get_ref().is_empty() {
        errors.push(
            Diagnostic::at(name.span(), format!("invalid node name `{}`", node_name.get_ref()))
                .help("node names are referred to as `node.port`, so they cannot be empty or contain `.`"),
        );
    }
    let mut op = None;
    let mut on_error = OnError::Stop;
    let mut allow_empty = false;
    let mut params = Vec::new();
    let mut inputs = Vec::new();
    let mut declared_inputs = Vec::new();
    for (key, value) in table {
        match key.get_ref().as_ref() {
            "op" => match value.get_ref().as_str() {
                Some(s) => op = Some(Spanned::new(value.span(), s.to_string())),
                None => errors.push(expected(value, "an operator name string, e.g. op = \"stereo.bm\"")),
            },
            "on_error" => match value.get_ref().as_str() {
                Some("stop") => on_error = OnError::Stop,
                Some("skip") => on_error = OnError::Skip,
                _ => errors
                    .push(Diagnostic::at(value.span(), "`on_error` must be \"stop\" or \"skip\"").help(
                        "\"stop\" ends the run on the first error; \"skip\" counts errors and drops the message",
                    )),
            },
            "allow_empty" => match value.get_ref().as_bool() {
                Some(allowed) => allow_empty = allowed,
                None => errors.push(expected(value, "true or false")),
            },
            "inputs" => match value.get_ref().as_table() {
                Some(table) => {
                    declared_inputs = table.keys().map(|k| k.get_ref().to_string()).collect();
                    inputs = table.iter().filter_map(|(port, edge)| parse_input(port, edge, errors)).collect();
                }
                None => errors.push(expected(value, "a table: inputs.PORT = \"node.port\"")),
            },
            other => match to_toml_value(value.get_ref()) {
                Ok(parsed) => {
                    params.push((Spanned::new(key.span(), other.to_string()), Spanned::new(value.span(), parsed)))
                }
                Err(problem) => errors.push(
                    Diagnostic::at(value.span(), format!("`{other}`: {problem}"))
                        .help("give a value within range; `flow inspect OP` shows each parameter's range"),
                ),
            },
        }
    }
    let Some(op) = op else {
        errors.push(
            Diagnostic::at(name.span(), format!("node `{}` has no `op`", node_name.get_ref()))
                .help("add `op = \"OPERATOR\"`; `flow list` shows the operators"),
        );
        return None;
    };
    Some(NodeSpec { name: node_name, op, on_error, allow_empty, params, inputs, declared_inputs })
}

fn parse_input(
    port: &Spanned<std::borrow::Cow<'_, str>>,
    value: &Spanned<DeValue<'_>>,
    errors: &mut Vec<Diagnostic>,
) -> Option<InputSpec> {
    let port = Spanned::new(port.span(), port.get_ref().to_string());
    let (mut capacity, mut policy, mut lateness) = (None, None, None);
    let from = match value.get_ref() {
        DeValue::String(_) => parse_port_ref(value, errors),
        DeValue::Array(items) => {
            errors.push(
                Diagnostic::at(value.span(), format!("input `{}` is fed {} times", port.get_ref(), items.len()))
                    .label("an input takes exactly one edge")
                    .help("give each producer its own input port, or put a merging node in between"),
            );
            None
        }
        DeValue::Table(table) => {
            if !table.contains_key("from") {
                errors.push(
                    Diagnostic::at(value.span(), format!("input `{}` has no `from`", port.get_ref()))
                        .help("add `from = \"node.port\"`"),
                );
            }
            let mut from = None;
            for (key, value) in table {
                match key.get_ref().as_ref() {
                    "from" => from = parse_port_ref(value, errors),
                    "capacity" => capacity = self::capacity(value, errors).map(|c| Spanned::new(value.span(), c)),
                    "policy" => policy = parse_policy(value, errors),
                    "lateness_ms" => lateness = positive_integer("lateness_ms", value, errors).map(duration_ms),
                    other => errors.push(
                        Diagnostic::at(key.span(), format!("unknown edge setting `{other}`"))
                            .help(suggestion(other, ["from", "capacity", "policy", "lateness_ms"])),
                    ),
                }
            }
            from
        }
        _ => {
            errors.push(expected(value, "\"node.port\" or { from = \"node.port\", capacity = N, policy = \"block\" }"));
            None
        }
    };
    Some(InputSpec { port, from: from?, capacity, policy, lateness })
}

fn parse_port_ref(value: &Spanned<DeValue<'_>>, errors: &mut Vec<Diagnostic>) -> Option<Spanned<PortRef>> {
    let Some(text) = value.get_ref().as_str() else {
        errors.push(expected(value, "a string \"node.port\""));
        return None;
    };
    match text.split_once('.') {
        Some((node, port)) if !node.is_empty() && !port.is_empty() => {
            Some(Spanned::new(value.span(), PortRef { node: node.into(), port: port.into() }))
        }
        _ => {
            errors.push(
                Diagnostic::at(value.span(), format!("`{text}` is not a `node.port` reference"))
                    .help("name the producing node and its output port, e.g. \"rect.stereo\""),
            );
            None
        }
    }
}

fn parse_policy(value: &Spanned<DeValue<'_>>, errors: &mut Vec<Diagnostic>) -> Option<Spanned<Policy>> {
    let text = value.get_ref().as_str().unwrap_or_default();
    match Policy::from_name(text) {
        Some(policy) => Some(Spanned::new(value.span(), policy)),
        None => {
            errors.push(Diagnostic::at(value.span(), format!("unknown queue policy `{text}`")).help(
                match nearest(text, Policy::NAMES) {
                    Some(near) => format!("did you mean `{near}`? Policies: block, drop-oldest, drop-newest, latest"),
                    None => "policies: block, drop-oldest, drop-newest, latest".into(),
                },
            ));
            None
        }
    }
}

/// The deepest queue a graph may ask for: more would only hide a slow stage
/// behind memory (a 1280x720 stereo pair is 1.8 MB).
pub const MAX_CAPACITY: usize = 1 << 20;
/// The longest lateness bound, ms (a day).
const MAX_LATENESS_MS: usize = 86_400_000;

fn capacity(value: &Spanned<DeValue<'_>>, errors: &mut Vec<Diagnostic>) -> Option<usize> {
    let capacity = positive_integer("capacity", value, errors)?;
    if capacity > MAX_CAPACITY {
        errors.push(
            Diagnostic::at(value.span(), format!("`capacity` = {capacity} is more than {MAX_CAPACITY}"))
                .help("a queue that deep hides a slow stage behind memory; give a smaller capacity or another policy"),
        );
        return None;
    }
    Some(capacity)
}

fn positive_integer(key: &str, value: &Spanned<DeValue<'_>>, errors: &mut Vec<Diagnostic>) -> Option<usize> {
    let parsed =
        value.get_ref().as_integer().and_then(|i| i64::from_str_radix(&i.as_str().replace('_', ""), i.radix()).ok());
    match parsed {
        Some(n) if n > 0 && (key != "lateness_ms" || n as usize <= MAX_LATENESS_MS) => Some(n as usize),
        Some(n) => {
            errors.push(Diagnostic::at(value.span(), format!("`{key}` must be a positive integer, got {n}")).help(
                format!("`{key}` counts from 1{}", if key == "lateness_ms" { " to 86400000 (a day)" } else { "" }),
            ));
            None
        }
        None => {
            errors.push(
                Diagnostic::at(value.span(), format!("`{key}` must be a positive integer, found {}", describe(value)))
                    .help(format!("e.g. `{key} = 16`")),
            );
            None
        }
    }
}

/// What a value is, for messages: its type, and the digits of an integer too big to read.
fn describe(value: &Spanned<DeValue<'_>>) -> String {
    match value.get_ref() {
        DeValue::Integer(i) => format!("{}, which does not fit in 64 bits", i.as_str()),
        other => other.type_str().to_string(),
    }
}

fn duration_ms(ms: usize) -> Duration {
    Duration::from_millis(ms as u64)
}

fn expected(value: &Spanned<DeValue<'_>>, what: &str) -> Diagnostic {
    Diagnostic::at(value.span(), format!("expected {what}, found {}", value.get_ref().type_str()))
}

/// Converts a spanned TOML value into a plain one.
pub fn to_toml_value(value: &DeValue<'_>) -> Result<toml::Value, String> {
    Ok(match value {
        DeValue::String(s) => toml::Value::String(s.to_string()),
        DeValue::Integer(i) => {
            let digits = i.as_str().replace('_', "");
            toml::Value::Integer(i64::from_str_radix(&digits, i.radix()).map_err(|_| {
                format!("{} does not fit in a 64-bit integer ({} to {})", i.as_str(), i64::MIN, i64::MAX)
            })?)
        }
        DeValue::Float(f) => toml::Value::Float(
            f.as_str().replace('_', "").parse().map_err(|_| format!("{} is not a number flow can read", f.as_str()))?,
        ),
        DeValue::Boolean(b) => toml::Value::Boolean(*b),
        DeValue::Datetime(d) => toml::Value::Datetime(*d),
        DeValue::Array(items) => {
            toml::Value::Array(items.iter().map(|v| to_toml_value(v.get_ref())).collect::<Result<_, _>>()?)
        }
        DeValue::Table(table) => toml::Value::Table(
            table
                .iter()
                .map(|(k, v)| Ok((k.get_ref().to_string(), to_toml_value(v.get_ref())?)))
                .collect::<Result<_, String>>()?,
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> GraphSpec {
        GraphSpec::parse(SourceFile { path: "test.toml".into(), text: text.into() }).unwrap()
    }

    #[test]
    fn parses_nodes_params_and_edges() {
        let spec = parse(
            r#"
            [graph]
            capacity = 8
            [nodes.a]
            op = "test.counter"
            count = 5
            [nodes.b]
            op = "null"
            inputs.in = { from = "a.out", capacity = 2, policy = "drop-oldest", lateness_ms = 5 }
            "#,
        );
        assert!(spec.problems.is_empty());
        assert_eq!(spec.settings.capacity, Some(8));
        assert_eq!(spec.nodes.len(), 2);
        assert_eq!(spec.nodes[0].params_table()["count"].as_integer(), Some(5));
        let input = &spec.nodes[1].inputs[0];
        assert_eq!(input.from.get_ref(), &PortRef { node: "a".into(), port: "out".into() });
        assert_eq!(*input.capacity.as_ref().unwrap().get_ref(), 2);
        assert_eq!(*input.policy.as_ref().unwrap().get_ref(), Policy::DropOldest);
        assert_eq!(input.lateness, Some(Duration::from_millis(5)));
    }

    #[test]
    fn collects_every_structural_error() {
        let spec = parse(
            r#"
            [nodes.a]
            count = 5
            [nodes.b]
            op = "null"
            inputs.in = { from = "a", policy = "dropoldest" }
            "#,
        );
        let messages: Vec<_> = spec.problems.iter().map(|d| d.message.as_str()).collect();
        assert_eq!(
            messages,
            ["node `a` has no `op`", "`a` is not a `node.port` reference", "unknown queue policy `dropoldest`"]
        );
    }
}
