//! Operator declarations: what an operator is called, its ports and
//! parameters, and how to build it. Built-ins and plugins both end up as an
//! [`OperatorDescriptor`] in the [`Registry`].

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use schemars::JsonSchema;
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::diagnostic::nearest;
use crate::live::LiveMetrics;
use crate::node::{NodeImpl, StopToken};
use crate::params::{ParamSpec, from_schema, schema_of};
use crate::payload::PortType;
use crate::ports::PortIndex;
use crate::queue::Policy;
use crate::spec::Step;

/// Which lifecycle a node follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum NodeKind {
    /// No inputs; produces messages. `live` sources (cameras, sockets) cannot
    /// be paused, so their edges default to dropping rather than blocking.
    Source {
        /// Whether the data comes from a device in real time.
        live: bool,
    },
    /// Inputs and outputs.
    Transform,
    /// Inputs only.
    Sink,
}

/// One declared port.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PortSpec {
    /// The name used in `node.port`.
    pub name: Cow<'static, str>,
    /// What it carries.
    #[serde(rename = "type")]
    pub ty: PortType,
    /// For inputs: whether the graph must feed it.
    pub required: bool,
    /// For outputs of type `any`: the input whose type this output takes.
    pub same_as: Option<Cow<'static, str>>,
    /// What it is for.
    pub doc: Cow<'static, str>,
    /// For inputs: delivered as they arrive, not in timestamp order with the
    /// node's other inputs, and never waited for (viewers, monitors).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub unordered: bool,
}

impl PortSpec {
    /// A port of a fixed type (required, if an input).
    pub fn new(name: &'static str, ty: PortType, doc: &'static str) -> Self {
        Self::named(name.into(), ty, doc.into())
    }

    /// [`PortSpec::new`] with a name and doc made at run time.
    pub fn named(name: Cow<'static, str>, ty: PortType, doc: Cow<'static, str>) -> Self {
        Self { name, ty, required: true, same_as: None, doc, unordered: false }
    }

    /// An input the graph may leave unfed.
    pub fn optional(mut self) -> Self {
        self.required = false;
        self
    }

    /// An input taken as it arrives: see [`PortSpec::unordered`].
    pub fn unordered(mut self) -> Self {
        self.unordered = true;
        self
    }

    /// An output that carries whatever type input `input` receives.
    pub fn like_input(name: &'static str, input: &'static str, doc: &'static str) -> Self {
        Self { same_as: Some(input.into()), ..Self::new(name, PortType::Any, doc) }
    }
}

/// Where a node is built: what it may need to resolve paths.
#[derive(Debug, Clone)]
pub struct BuildContext {
    /// The node's name, for messages.
    pub node: String,
    /// The graph file's folder: relative paths resolve from here.
    pub graph_dir: PathBuf,
    /// Whether live data (cameras, sockets) reaches this node: sinks then
    /// prefer dropping to making a device wait.
    pub live: bool,
    /// Each input's edge policy (by port index), `None` where the input has
    /// no edge: operators with optional inputs know what to wait for, and a
    /// node that forwards messages beyond the graph (`zenoh.publish`) knows
    /// whether the graph accepts losing them.
    pub input_policies: Vec<Option<Policy>>,
    /// The run's stop token: sinks ask it at the end whether the run failed.
    pub stop: StopToken,
    /// The run's live counters, for sinks that show them while it runs.
    pub metrics: LiveMetrics,
    /// Threads the node may use for parallel work of its own (the cores per
    /// worker, [`RunOptions::threads_per_node`](crate::RunOptions::threads_per_node)).
    pub threads: usize,
}

impl BuildContext {
    /// A context for building an operator outside a graph (tests, benchmarks): every input wired.
    pub fn standalone(node: &str, graph_dir: &Path) -> Self {
        Self {
            node: node.into(),
            graph_dir: graph_dir.to_owned(),
            live: false,
            input_policies: vec![Some(Policy::Block); 16],
            stop: StopToken::default(),
            metrics: LiveMetrics::default(),
            threads: 1,
        }
    }

    /// Whether input `port` has an edge.
    pub fn is_wired(&self, port: impl PortIndex) -> bool {
        self.policy_of(port).is_some()
    }

    /// The policy of input `port`'s edge, `None` where it has none.
    pub fn policy_of(&self, port: impl PortIndex) -> Option<Policy> {
        self.input_policies.get(port.index()).copied().flatten()
    }

    /// Resolves a path written in the graph file.
    pub fn resolve(&self, path: &Path) -> PathBuf {
        if path.is_absolute() { path.to_owned() } else { self.graph_dir.join(path) }
    }
}

/// Why a node could not be built; points at a parameter where it can.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct BuildError {
    /// What is wrong.
    pub message: String,
    /// The parameter at fault, if one is.
    pub param: Option<String>,
    /// Where inside the parameter's value, if the fault is in an element.
    pub within: Vec<Step>,
    /// What to do.
    pub help: Option<String>,
    /// Further problems of the same node, each reported at its own parameter.
    pub more: Vec<BuildError>,
}

impl BuildError {
    /// An error about the node as a whole.
    pub fn new(message: impl Into<String>) -> Self {
        Self { message: message.into(), param: None, within: Vec::new(), help: None, more: Vec::new() }
    }

    /// An error about one parameter.
    pub fn param(param: &str, message: impl Into<String>) -> Self {
        Self { param: Some(param.into()), ..Self::new(message) }
    }

    /// An error from reading a config, at the key or element serde names.
    fn config(error: serde_path_to_error::Error<toml::de::Error>) -> Self {
        let mut steps = error.path().iter().filter_map(|segment| match segment {
            serde_path_to_error::Segment::Seq { index } => Some(Step::Index(*index)),
            serde_path_to_error::Segment::Map { key } | serde_path_to_error::Segment::Enum { variant: key } => {
                Some(Step::Key(key.clone()))
            }
            serde_path_to_error::Segment::Unknown => None,
        });
        let param = match steps.next() {
            Some(Step::Key(key)) => Some(key),
            _ => None,
        };
        let within: Vec<Step> = steps.collect();
        let message = error.into_inner().message().to_string();
        let message = match (&param, within.is_empty()) {
            (Some(param), true) => format!("`{param}`: {message}"),
            (Some(param), false) => format!("`{param}{}`: {message}", describe_steps(&within)),
            (None, _) => message,
        };
        Self { param, within, ..Self::new(message) }
    }

    /// This problem and the further ones, one by one.
    pub fn into_all(mut self) -> Vec<BuildError> {
        let more = std::mem::take(&mut self.more);
        std::iter::once(self).chain(more.into_iter().flat_map(BuildError::into_all)).collect()
    }

    /// Adds what to do.
    pub fn help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }
}

/// Collects every problem of a node's parameters, so a check reports them
/// all at once rather than the first.
#[derive(Debug, Default)]
pub struct Problems(Vec<BuildError>);

impl Problems {
    /// Adds a problem.
    pub fn push(&mut self, error: BuildError) {
        self.0.push(error);
    }

    /// Adds the problem `error` makes unless `ok`.
    pub fn require(&mut self, ok: bool, error: impl FnOnce() -> BuildError) {
        if !ok {
            self.0.push(error());
        }
    }

    /// Adds the problems of a check that may have failed.
    pub fn merge(&mut self, result: Result<(), BuildError>) {
        if let Err(error) = result {
            self.0.extend(error.into_all());
        }
    }

    /// Every problem as one error (the first, with the rest in `more`), or `Ok`.
    pub fn finish(self) -> Result<(), BuildError> {
        let mut problems = self.0.into_iter();
        match problems.next() {
            None => Ok(()),
            Some(mut first) => {
                first.more.extend(problems);
                Err(first)
            }
        }
    }
}

/// Builds nodes of one operator from their parameters.
pub trait Factory: Send + Sync {
    /// Checks the parameters and what they refer to (files, devices) without
    /// starting anything: the second tier of `flow check`.
    fn check(&self, params: &toml::Table, ctx: &BuildContext) -> Result<(), BuildError>;

    /// Builds a node, ready to run.
    fn build(&self, params: &toml::Table, ctx: &BuildContext) -> Result<NodeImpl, BuildError>;
}

/// Everything the engine knows about an operator.
#[derive(Clone)]
pub struct OperatorDescriptor {
    /// The name graphs use in `op = "..."`.
    pub name: String,
    /// What it does (the config's doc comment for built-ins).
    pub doc: String,
    /// Source, transform or sink.
    pub kind: NodeKind,
    /// Input ports, by index.
    pub inputs: Vec<PortSpec>,
    /// Output ports, by index.
    pub outputs: Vec<PortSpec>,
    /// Parameters.
    pub params: Vec<ParamSpec>,
    /// Where it comes from: `built-in`, or a plugin's path.
    pub origin: String,
    /// Builds nodes.
    pub factory: Arc<dyn Factory>,
}

impl std::fmt::Debug for OperatorDescriptor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OperatorDescriptor").field("name", &self.name).field("kind", &self.kind).finish_non_exhaustive()
    }
}

/// A built-in operator, declared by its config struct: the struct's doc
/// comment and fields become the operator's doc and parameters.
pub trait BuiltinOperator: DeserializeOwned + JsonSchema + Send + Sync + 'static {
    /// The name graphs use.
    const NAME: &'static str;
    /// Source, transform or sink.
    const KIND: NodeKind;

    /// Input ports, by index.
    fn inputs() -> Vec<PortSpec> {
        Vec::new()
    }

    /// Output ports, by index.
    fn outputs() -> Vec<PortSpec> {
        Vec::new()
    }

    /// Context checks beyond the parameters' types (files exist, ...).
    fn check(&self, _ctx: &BuildContext) -> Result<(), BuildError> {
        Ok(())
    }

    /// Builds the running node.
    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError>;
}

/// `[1]`, `.key`, as a person writes the path into a value.
fn describe_steps(steps: &[Step]) -> String {
    steps
        .iter()
        .map(|step| match step {
            Step::Index(i) => format!("[{i}]"),
            Step::Key(key) => format!(".{key}"),
        })
        .collect()
}

/// Reads operator `O`'s config from a node's parameters, defaults filled in
/// as a graph file's are (so code that builds a graph names only what it sets).
pub fn config_of<O: BuiltinOperator>(params: &toml::Table) -> Result<O, BuildError> {
    serde_path_to_error::deserialize(toml::Value::Table(params.clone())).map_err(BuildError::config)
}

struct BuiltinFactory<O>(PhantomData<fn() -> O>);

impl<O: BuiltinOperator> Factory for BuiltinFactory<O> {
    fn check(&self, params: &toml::Table, ctx: &BuildContext) -> Result<(), BuildError> {
        config_of::<O>(params)?.check(ctx)
    }

    fn build(&self, params: &toml::Table, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let config = config_of::<O>(params)?;
        config.check(ctx)?;
        config.build(ctx)
    }
}

/// Describes a built-in operator from its config type.
pub fn describe<O: BuiltinOperator>() -> OperatorDescriptor {
    let (doc, params) = from_schema(schema_of::<O>().as_value());
    OperatorDescriptor {
        name: O::NAME.to_string(),
        doc,
        kind: O::KIND,
        inputs: O::inputs(),
        outputs: O::outputs(),
        params,
        origin: "built-in".into(),
        factory: Arc::new(BuiltinFactory::<O>(PhantomData)),
    }
}

/// Two operators claimed the same name.
#[derive(Debug, thiserror::Error)]
#[error("operator `{name}` from {new} is already registered (from {existing})")]
pub struct DuplicateOperator {
    /// The name.
    pub name: String,
    /// Where the first came from.
    pub existing: String,
    /// Where the second came from.
    pub new: String,
}

/// Every operator a graph may use, by name.
#[derive(Debug, Default, Clone)]
pub struct Registry {
    operators: BTreeMap<String, Arc<OperatorDescriptor>>,
}

impl Registry {
    /// Adds an operator; names are unique.
    pub fn add(&mut self, op: OperatorDescriptor) -> Result<(), DuplicateOperator> {
        if let Some(existing) = self.operators.get(&op.name) {
            return Err(DuplicateOperator { name: op.name, existing: existing.origin.clone(), new: op.origin });
        }
        self.operators.insert(op.name.clone(), Arc::new(op));
        Ok(())
    }

    /// Adds a built-in operator.
    ///
    /// # Panics
    /// If the name is taken: built-in names are fixed at compile time, so that
    /// is a bug in the list of built-ins.
    pub fn register<O: BuiltinOperator>(&mut self) {
        if let Err(err) = self.add(describe::<O>()) {
            panic!("{err}");
        }
    }

    /// The operator called `name`.
    pub fn get(&self, name: &str) -> Option<&Arc<OperatorDescriptor>> {
        self.operators.get(name)
    }

    /// Every operator, by name.
    pub fn iter(&self) -> impl Iterator<Item = &Arc<OperatorDescriptor>> {
        self.operators.values()
    }

    /// The registered name closest to `name`.
    pub fn nearest(&self, name: &str) -> Option<&str> {
        nearest(name, self.operators.keys().map(String::as_str))
    }
}
