//! Graphviz DOT output of a plan, edges labelled by type and queue policy.

use std::fmt::Write;

use crate::plan::Plan;

/// The plan as a DOT digraph.
pub fn to_dot(plan: &Plan) -> String {
    let mut dot = String::new();
    let quote = |s: &str| format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""));
    writeln!(dot, "digraph {} {{", quote(&plan.spec.settings.name)).unwrap();
    writeln!(dot, "  rankdir=LR;\n  node [shape=box, style=rounded, fontname=\"Helvetica\"];\n  edge [fontname=\"Helvetica\", fontsize=10];").unwrap();
    for node in &plan.nodes {
        let label = format!("{}\\n({})", node.name, node.op.name);
        writeln!(dot, "  {} [label=\"{}\"];", quote(&node.name), label.replace('"', "\\\"")).unwrap();
    }
    for e in &plan.edges {
        let (from, to) = (&plan.nodes[e.from.0], &plan.nodes[e.to.0]);
        let label = format!(
            "{} → {}\\n{} · {} · cap {}",
            from.op.outputs[e.from.1].name,
            to.op.inputs[e.to.1].name,
            e.ty,
            e.policy.name(),
            e.capacity
        );
        writeln!(dot, "  {} -> {} [label=\"{label}\"];", quote(&from.name), quote(&to.name)).unwrap();
    }
    dot.push_str("}\n");
    dot
}
