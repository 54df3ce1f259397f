//! What crossing the plugin boundary costs, against the same work built in,
//! measured in the same run.
//!
//! `cargo bench --bench plugin` builds the example Rust plugin (release) and
//! sends messages through 5 × `example.forward` (plugin) and 5 ×
//! `passthrough` (built in): small scalars, and 640x360 stereo frames.

use std::path::PathBuf;
use std::process::Command;

use flow_engine::metrics::RunReport;
use flow_engine::{GraphSpec, Registry, RunOptions, SourceFile, compile};

fn plugin() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let status = Command::new(env!("CARGO"))
        .args(["build", "--release", "--quiet", "-p", "flow-plugin-skew-filter"])
        .current_dir(&root)
        .status()
        .unwrap();
    assert!(status.success());
    root.join("target/release/libflow_skew_filter.so")
}

fn chain(registry: &Registry, source: &str, port: &str, op: &str) -> RunReport {
    let mut graph = format!("[nodes.src]\n{source}\n");
    let mut upstream = format!("src.{port}");
    for i in 0..5 {
        graph += &format!("[nodes.p{i}]\nop = \"{op}\"\ninputs.in = \"{upstream}\"\n");
        upstream = format!("p{i}.out");
    }
    graph += &format!("[nodes.sink]\nop = \"null\"\ninputs.in = \"{upstream}\"\n");
    let spec = GraphSpec::parse(SourceFile { path: "bench.toml".into(), text: graph }).unwrap();
    let plan = compile(spec, registry).unwrap_or_else(|e| panic!("{e}"));
    flow_engine::run(&plan, &RunOptions::default()).unwrap()
}

/// Mean time inside the five stages, per message, ns.
fn per_hop_ns(report: &RunReport) -> f64 {
    let stages: Vec<_> = report.nodes.iter().filter(|n| n.name.starts_with('p')).collect();
    stages.iter().map(|n| n.processing.mean_us * 1e3).sum::<f64>() / stages.len() as f64
}

fn main() {
    let mut registry = flow_operators::builtin_registry();
    flow_engine::plugin::load_into(&mut registry, &plugin()).unwrap();
    println!("flow plugin boundary benchmark: source → 5 stages → null\n");
    println!(
        "{:<22} {:>14} {:>14} {:>12} {:>12} {:>10}",
        "payload", "built-in msg/s", "plugin msg/s", "built-in ns", "plugin ns", "overhead"
    );
    let cases = [
        ("scalars (1 000 000)", "op = \"test.counter\"\ncount = 1000000", "out"),
        ("640x360 stereo (600)", "op = \"test.pattern\"\nframes = 600", "stereo"),
    ];
    for (name, source, port) in cases {
        let built_in = chain(&registry, source, port, "passthrough");
        let plugin = chain(&registry, source, port, "example.forward");
        let count = built_in.node("sink").unwrap().messages_in as f64;
        let (a, b) = (per_hop_ns(&built_in), per_hop_ns(&plugin));
        println!(
            "{name:<22} {:>14.0} {:>14.0} {a:>12.0} {b:>12.0} {:>+9.0}ns",
            count / built_in.wall_s,
            count / plugin.wall_s,
            b - a
        );
    }
    println!("\nns: mean time inside one stage per message (the operator call; queues excluded).");
}
