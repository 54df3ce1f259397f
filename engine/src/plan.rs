//! Checks a parsed graph against the operators and resolves it into a
//! [`Plan`]: nodes with their descriptors, typed edges with their queue
//! settings, and an order to start them in.

use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;
use std::time::Duration;

use petgraph::algo::kosaraju_scc;
use petgraph::graph::DiGraph;

use crate::diagnostic::{Diagnostic, Diagnostics, suggestion};
use crate::live::LiveMetrics;
use crate::node::{NodeImpl, StopToken};
use crate::operator::{BuildContext, BuildError, NodeKind, OperatorDescriptor, Registry};
use crate::params::{check_params, well_typed};
use crate::payload::PortType;
use crate::queue::Policy;
use crate::spec::{GraphSpec, NodeSpec, OnError};

/// How long a merge waits for a silent live input when nothing says otherwise.
pub const DEFAULT_LIVE_LATENESS: Duration = Duration::from_millis(200);

/// A node ready to be built.
#[derive(Debug, Clone)]
pub struct PlannedNode {
    /// The node's name.
    pub name: String,
    /// Its operator.
    pub op: Arc<OperatorDescriptor>,
    /// Its parameters.
    pub params: toml::Table,
    /// What to do on operator errors.
    pub on_error: OnError,
    /// Whether a source may end having sent nothing.
    pub allow_empty: bool,
    /// Whether live data reaches it.
    pub live: bool,
    /// Resolved type of each output port.
    pub output_types: Vec<PortType>,
}

/// An edge with its queue settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedEdge {
    /// Producing node and output port.
    pub from: (usize, usize),
    /// Consuming node and input port.
    pub to: (usize, usize),
    /// What it carries.
    pub ty: PortType,
    /// Queue capacity.
    pub capacity: usize,
    /// What a full queue does.
    pub policy: Policy,
    /// How long the consumer's merge waits for this input before moving on.
    pub lateness: Option<Duration>,
}

/// A checked graph.
#[derive(Debug, Clone)]
pub struct Plan {
    /// What it was made from.
    pub spec: GraphSpec,
    /// Nodes, in file order.
    pub nodes: Vec<PlannedNode>,
    /// Edges.
    pub edges: Vec<PlannedEdge>,
}

struct RawEdge {
    from: (usize, usize),
    to: (usize, usize),
    /// Where the edge's `from` is written.
    span: Range<usize>,
    /// Which of the consumer's `inputs` entries declared it.
    declared: usize,
}

/// Checks `spec` against `registry`, reporting every problem at once.
pub fn compile(spec: GraphSpec, registry: &Registry) -> Result<Plan, Diagnostics> {
    let mut errors = spec.problems.clone();
    let mut params_ok = Vec::new();
    let ops: Vec<Option<Arc<OperatorDescriptor>>> = spec
        .nodes
        .iter()
        .map(|node| {
            let op = resolve_operator(node, registry, &mut errors);
            params_ok.push(op.as_ref().is_some_and(|op| well_typed(&op.params, &node.params)));
            op
        })
        .collect();
    let index: HashMap<&str, usize> =
        spec.nodes.iter().enumerate().map(|(i, n)| (n.name.get_ref().as_str(), i)).collect();
    let edges = resolve_edges(&spec, &ops, &index, &mut errors);
    let incoming = incoming(spec.nodes.len(), &edges);
    check_required_inputs(&spec, &ops, &edges, &incoming, &mut errors);
    let order = topological_order(&spec, &edges, &mut errors);
    let output_types = resolve_types(&spec, &ops, &edges, &incoming, &order, &mut errors);
    if !errors.is_empty() {
        // The graph is wrong already: add what the operators' own checks
        // find in the nodes whose parameters are well-typed, so one run of
        // `flow check` shows every problem.
        for (i, ((node, op), ok)) in spec.nodes.iter().zip(&ops).zip(&params_ok).enumerate() {
            if let (Some(op), true) = (op, ok) {
                let mut ctx = BuildContext::standalone(node.name.get_ref(), spec.file.dir());
                // The graph's own policy where it names one (live defaults are not known yet).
                let policy =
                    |e: &RawEdge| node.inputs[e.declared].policy.as_ref().map_or(Policy::Block, |p| *p.get_ref());
                ctx.input_policies = (0..op.inputs.len())
                    .map(|p| incoming[i].iter().map(|&e| &edges[e]).find(|e| e.to.1 == p).map(policy))
                    .collect();
                // Values may be out of range here; a check that cannot take them adds nothing.
                let checked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    op.factory.check(&node.params_table(), &ctx)
                }));
                if let Ok(Err(err)) = checked {
                    errors.extend(build_diagnostics(node, &spec.file.text, &op.name, err));
                }
            }
        }
        return Err(Diagnostics { file: spec.file.clone(), items: sorted(errors) });
    }
    let ops: Vec<_> = ops.into_iter().flatten().collect();
    let live = liveness(&ops, &edges, &incoming, &order);
    let nodes = spec
        .nodes
        .iter()
        .zip(ops)
        .zip(output_types)
        .enumerate()
        .map(|(i, ((node, op), output_types))| PlannedNode {
            name: node.name.get_ref().clone(),
            op,
            params: node.params_table(),
            on_error: node.on_error,
            allow_empty: node.allow_empty,
            live: live[i],
            output_types,
        })
        .collect::<Vec<_>>();
    let edges = edges
        .iter()
        .map(|e| {
            let input = &spec.nodes[e.to.0].inputs[e.declared];
            let producer_live = nodes[e.from.0].live;
            let ty = nodes[e.from.0].output_types[e.from.1];
            PlannedEdge {
                from: e.from,
                to: e.to,
                ty,
                capacity: input
                    .capacity
                    .as_ref()
                    .map(|c| *c.get_ref())
                    .or(spec.settings.capacity)
                    .unwrap_or(ty.default_capacity()),
                policy: input.policy.as_ref().map(|p| *p.get_ref()).unwrap_or(if producer_live {
                    Policy::DropOldest
                } else {
                    Policy::Block
                }),
                lateness: input.lateness.or(spec.settings.lateness).or(producer_live.then_some(DEFAULT_LIVE_LATENESS)),
            }
        })
        .collect();
    Ok(Plan { spec, nodes, edges })
}

fn sorted(mut errors: Vec<Diagnostic>) -> Vec<Diagnostic> {
    errors.sort_by_key(|d| d.span.as_ref().map_or(0, |s| s.start));
    errors
}

fn resolve_operator(
    node: &NodeSpec,
    registry: &Registry,
    errors: &mut Vec<Diagnostic>,
) -> Option<Arc<OperatorDescriptor>> {
    let name = node.op.get_ref();
    let Some(op) = registry.get(name) else {
        let help = match registry.nearest(name) {
            Some(near) => format!("did you mean `{near}`? `flow list` shows every operator"),
            None => "`flow list` shows every operator; plugin operators need their library in [plugins]".into(),
        };
        errors.push(
            Diagnostic::at(node.op.span(), format!("unknown operator `{name}`"))
                .label("no operator has this name")
                .help(help),
        );
        return None;
    };
    errors.extend(check_params(&op.params, &node.params, name, node.op.span()));
    Some(op.clone())
}

fn port_index(ports: &[crate::operator::PortSpec], name: &str) -> Option<usize> {
    ports.iter().position(|p| p.name == name)
}

fn resolve_edges(
    spec: &GraphSpec,
    ops: &[Option<Arc<OperatorDescriptor>>],
    index: &HashMap<&str, usize>,
    errors: &mut Vec<Diagnostic>,
) -> Vec<RawEdge> {
    let mut edges = Vec::new();
    for (to_node, node) in spec.nodes.iter().enumerate() {
        for (declared, input) in node.inputs.iter().enumerate() {
            let from = input.from.get_ref();
            let to_port = ops[to_node].as_ref().and_then(|op| match port_index(&op.inputs, input.port.get_ref()) {
                Some(port) => Some(port),
                None => {
                    let names: Vec<&str> = op.inputs.iter().map(|p| p.name.as_ref()).collect();
                    let help = if names.is_empty() {
                        format!("`{}` is a source and takes no inputs", op.name)
                    } else {
                        format!(
                            "{} (`flow inspect {}` lists its ports)",
                            suggestion(input.port.get_ref(), names),
                            op.name
                        )
                    };
                    errors.push(
                        Diagnostic::at(
                            input.port.span(),
                            format!("operator `{}` has no input `{}`", op.name, input.port.get_ref()),
                        )
                        .label("unknown input port")
                        .help(help),
                    );
                    None
                }
            });
            let Some(&from_node) = index.get(from.node.as_str()) else {
                errors.push(
                    Diagnostic::at(input.from.span(), format!("no node named `{}`", from.node))
                        .label("unknown node")
                        .help(suggestion(&from.node, index.keys().copied())),
                );
                continue;
            };
            let from_port = ops[from_node].as_ref().and_then(|op| match port_index(&op.outputs, &from.port) {
                Some(port) => Some(port),
                None => {
                    let names: Vec<&str> = op.outputs.iter().map(|p| p.name.as_ref()).collect();
                    errors.push(
                        Diagnostic::at(
                            input.from.span(),
                            format!("node `{}` ({}) has no output `{}`", from.node, op.name, from.port),
                        )
                        .label("unknown output port")
                        .help(if names.is_empty() {
                            format!("`{}` is a sink and has no outputs", op.name)
                        } else {
                            suggestion(&from.port, names)
                        }),
                    );
                    None
                }
            });
            if let (Some(to_port), Some(from_port)) = (to_port, from_port) {
                edges.push(RawEdge {
                    from: (from_node, from_port),
                    to: (to_node, to_port),
                    span: input.from.span(),
                    declared,
                });
            }
        }
    }
    edges
}

/// Each node's incoming edges, by index into `edges`: every per-node look
/// at the edges goes through this, so checking stays linear in the graph's size.
fn incoming(nodes: usize, edges: &[RawEdge]) -> Vec<Vec<usize>> {
    let mut incoming = vec![Vec::new(); nodes];
    for (i, e) in edges.iter().enumerate() {
        incoming[e.to.0].push(i);
    }
    incoming
}

fn check_required_inputs(
    spec: &GraphSpec,
    ops: &[Option<Arc<OperatorDescriptor>>],
    edges: &[RawEdge],
    incoming: &[Vec<usize>],
    errors: &mut Vec<Diagnostic>,
) {
    for (i, (node, op)) in spec.nodes.iter().zip(ops).enumerate() {
        let Some(op) = op else { continue };
        // An input written under an unknown name is already reported as a
        // likely typo of this one; saying it is unfed as well would be noise.
        let has_unknown_input =
            node.declared_inputs.iter().any(|name| op.inputs.iter().all(|p| p.name != name.as_str()));
        for (port, input) in op.inputs.iter().enumerate() {
            let fed = incoming[i].iter().any(|&e| edges[e].to.1 == port)
                || node.declared_inputs.iter().any(|name| name == input.name.as_ref());
            if input.required && !fed && !has_unknown_input {
                let what = if input.ty == PortType::Any {
                    "any output".to_string()
                } else {
                    format!("an output of type {}", input.ty)
                };
                errors.push(
                    Diagnostic::at(
                        node.name.span(),
                        format!("input `{}` of node `{}` ({}) is not fed", input.name, node.name.get_ref(), op.name),
                    )
                    .label("this node needs it")
                    .help(format!("add `inputs.{} = \"NODE.PORT\"` naming {what}", input.name)),
                );
            }
        }
    }
}

/// Nodes in an order where every producer comes before its consumers; a cycle is an error.
fn topological_order(spec: &GraphSpec, edges: &[RawEdge], errors: &mut Vec<Diagnostic>) -> Vec<usize> {
    let mut graph = DiGraph::<usize, usize>::new();
    let ids: Vec<_> = (0..spec.nodes.len()).map(|i| graph.add_node(i)).collect();
    for (i, e) in edges.iter().enumerate() {
        graph.add_edge(ids[e.from.0], ids[e.to.0], i);
    }
    // SCCs come out in reverse topological order. Kosaraju's, not Tarjan's: petgraph's
    // Kosaraju walks with an explicit stack, so a long chain cannot overflow the thread's.
    let mut order = Vec::new();
    for scc in kosaraju_scc(&graph).into_iter().rev() {
        let is_cycle = scc.len() > 1 || graph.contains_edge(scc[0], scc[0]);
        if is_cycle {
            let mut members: Vec<usize> = scc.iter().map(|n| graph[*n]).collect();
            members.sort();
            let edge = edges
                .iter()
                .find(|e| members.contains(&e.from.0) && members.contains(&e.to.0))
                .expect("a cycle has an edge");
            let mut path: Vec<&str> = members.iter().map(|&m| spec.nodes[m].name.get_ref().as_str()).collect();
            path.push(path[0]);
            errors.push(
                Diagnostic::at(edge.span.clone(), format!("the graph has a cycle: {}", path.join(" → ")))
                    .label("this edge closes the loop")
                    .help("dataflow graphs must be acyclic: remove one of these edges"),
            );
        }
        order.extend(scc.iter().map(|n| graph[*n]));
    }
    order
}

/// Each node's output types, following `same_as` outputs through the graph;
/// reports edges whose types do not fit. Nodes with unknown operators are skipped.
fn resolve_types(
    spec: &GraphSpec,
    ops: &[Option<Arc<OperatorDescriptor>>],
    edges: &[RawEdge],
    incoming: &[Vec<usize>],
    order: &[usize],
    errors: &mut Vec<Diagnostic>,
) -> Vec<Vec<PortType>> {
    let mut types: Vec<Vec<PortType>> =
        ops.iter().map(|op| op.iter().flat_map(|op| op.outputs.iter().map(|p| p.ty)).collect()).collect();
    for &node in order {
        let Some(op) = &ops[node] else { continue };
        let mut input_types = vec![PortType::Any; op.inputs.len()];
        for e in incoming[node].iter().map(|&e| &edges[e]) {
            let carried = types[e.from.0][e.from.1];
            let wanted = op.inputs[e.to.1].ty;
            input_types[e.to.1] = carried;
            if !carried.feeds(wanted) {
                let producer = &spec.nodes[e.from.0];
                errors.push(
                    Diagnostic::at(
                        e.span.clone(),
                        format!(
                            "type mismatch: `{}.{}` carries {carried}, but input `{}` of `{}` ({}) takes {wanted}",
                            producer.name.get_ref(),
                            producer_port(ops, e),
                            op.inputs[e.to.1].name,
                            spec.nodes[node].name.get_ref(),
                            op.name
                        ),
                    )
                    .label(format!("this is {carried}"))
                    .help(format!("connect an output that carries {wanted}, or put a converting operator in between")),
                );
            }
        }
        for (port, spec) in op.outputs.iter().enumerate() {
            if let Some(input) = &spec.same_as {
                let index = op.inputs.iter().position(|p| &p.name == input).expect("same_as names an input");
                types[node][port] = input_types[index];
            }
        }
    }
    types
}

fn producer_port<'a>(ops: &'a [Option<Arc<OperatorDescriptor>>], e: &RawEdge) -> &'a str {
    ops[e.from.0].as_ref().map_or("?", |op| op.outputs[e.from.1].name.as_ref())
}

fn liveness(ops: &[Arc<OperatorDescriptor>], edges: &[RawEdge], incoming: &[Vec<usize>], order: &[usize]) -> Vec<bool> {
    let mut live: Vec<bool> = ops.iter().map(|op| matches!(op.kind, NodeKind::Source { live: true })).collect();
    for &node in order {
        if incoming[node].iter().any(|&e| live[edges[e].from.0]) {
            live[node] = true;
        }
    }
    live
}

impl Plan {
    /// The context tier of `flow check`: every node's operator checks what
    /// its parameters refer to (files, devices), without starting anything.
    pub fn check_context(&self) -> Result<(), Diagnostics> {
        self.each_node(&StopToken::default(), &LiveMetrics::default(), 1, |node, ctx| {
            node.op.factory.check(&node.params, ctx)
        })
        .map(|_| ())
    }

    /// Builds every node, after checking them all: no node opens an output
    /// while another's parameters are still wrong. `stop` is the run's token;
    /// `threads` what each node may use of its own ([`BuildContext::threads`]).
    pub fn build_nodes(
        &self,
        stop: &StopToken,
        metrics: &LiveMetrics,
        threads: usize,
    ) -> Result<Vec<NodeImpl>, Diagnostics> {
        self.check_context()?;
        self.each_node(stop, metrics, threads, |node, ctx| node.op.factory.build(&node.params, ctx))
    }

    fn each_node<T>(
        &self,
        stop: &StopToken,
        metrics: &LiveMetrics,
        threads: usize,
        mut f: impl FnMut(&PlannedNode, &BuildContext) -> Result<T, BuildError>,
    ) -> Result<Vec<T>, Diagnostics> {
        let mut policies: Vec<Vec<Option<Policy>>> = self.nodes.iter().map(|n| vec![None; n.op.inputs.len()]).collect();
        for e in &self.edges {
            policies[e.to.0][e.to.1] = Some(e.policy);
        }
        let mut errors = Vec::new();
        let mut built = Vec::new();
        for ((node, spec), input_policies) in self.nodes.iter().zip(&self.spec.nodes).zip(policies) {
            let ctx = BuildContext {
                node: node.name.clone(),
                graph_dir: self.spec.file.dir().to_owned(),
                live: node.live,
                input_policies,
                stop: stop.clone(),
                metrics: metrics.clone(),
                threads,
            };
            match f(node, &ctx) {
                Ok(value) => built.push(value),
                Err(err) => errors.extend(build_diagnostics(spec, &self.spec.file.text, &node.op.name, err)),
            }
        }
        if errors.is_empty() { Ok(built) } else { Err(Diagnostics { file: self.spec.file.clone(), items: errors }) }
    }
}

/// One diagnostic per problem of a node, each at its parameter.
fn build_diagnostics(spec: &NodeSpec, text: &str, op: &str, err: BuildError) -> Vec<Diagnostic> {
    err.into_all()
        .into_iter()
        .map(|err| {
            let span = err
                .param
                .as_deref()
                .and_then(|p| spec.element_span(text, p, &err.within))
                .unwrap_or_else(|| spec.op.span());
            let diagnostic = Diagnostic::at(span, format!("node `{}` ({op}): {}", spec.name.get_ref(), err.message));
            match err.help {
                Some(help) => diagnostic.help(help),
                None => diagnostic,
            }
        })
        .collect()
}
