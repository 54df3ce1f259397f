//! `flow check`: every kind of bad graph gets a clear error that points at
//! the line and says what to do. The messages are snapshots in
//! tests/snapshots/ (review changes with `cargo insta review`).

mod common;

use common::{flow, stderr, stdout};

fn check_fails(name: &str) -> String {
    let path = format!("tests/graphs/bad/{name}.toml");
    let output = flow(&["check", &path]);
    assert_eq!(output.status.code(), Some(1), "{name} must fail: {}", stdout(&output));
    stderr(&output)
}

macro_rules! bad_graph {
    ($($name:ident),* $(,)?) => {$(
        #[test]
        fn $name() {
            insta::assert_snapshot!(stringify!($name), check_fails(stringify!($name)));
        }
    )*};
}

bad_graph!(
    unknown_operator,
    unknown_parameter,
    missing_parameter,
    wrong_type,
    out_of_range,
    unknown_port,
    type_mismatch,
    fed_twice,
    unfed_input,
    cycle,
    unknown_policy,
    not_toml,
    output_is_folder,
    many_problems,
);

#[test]
fn many_problems_are_reported_at_once() {
    let text = check_fails("many_problems");
    assert!(text.contains("5 problems in"), "{text}");
}

#[test]
fn missing_graph_file_names_the_path() {
    let output = flow(&["check", "graphs/no-such-graph.toml"]);
    assert_eq!(output.status.code(), Some(1));
    insta::assert_snapshot!("missing_file", stderr(&output));
}

#[test]
fn good_graphs_pass() {
    for graph in ["tests/graphs/good/merge.toml", "tests/graphs/good/endless.toml"] {
        let output = flow(&["check", graph]);
        assert!(output.status.success(), "{graph}: {}", stderr(&output));
        assert!(stdout(&output).contains(": ok ("), "{}", stdout(&output));
    }
}

#[test]
fn graph_prints_dot_with_types_and_policies() {
    let output = flow(&["graph", "tests/graphs/good/merge.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    insta::assert_snapshot!("merge_dot", stdout(&output));
}

#[test]
fn every_problem_of_one_node_is_reported_at_its_key() {
    let dir = tempfile::tempdir().unwrap();
    let graph = dir.path().join("bm.toml");
    std::fs::write(
        &graph,
        "[nodes.cam]\nop = \"test.pattern\"\n[nodes.bm]\nop = \"stereo.bm\"\nnum_disparities = 50\nblock_size = 14\npre_filter_cap = 100\npre_filter_size = 8\ninputs.stereo = \"cam.stereo\"\n",
    )
    .unwrap();
    let output = flow(&["check", graph.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    for (line, what) in [
        (5, "multiple of 16"),
        (6, "`block_size` must be odd"),
        (7, "out of range"),
        (8, "`pre_filter_size` must be odd"),
    ] {
        assert!(text.contains(&format!("bm.toml:{line}:")) && text.contains(what), "{what} at line {line}:\n{text}");
    }
    assert!(text.contains("4 problems in"), "{text}");
}

#[test]
fn checking_a_long_chain_needs_no_deep_stack() {
    // 20,000 nodes in a chain, checked on a thread with a 512 KiB stack: any
    // recursion along the chain would overflow it.
    let mut text = String::from("[nodes.n0]\nop = \"test.counter\"\n");
    for i in 1..20_000 {
        text += &format!("[nodes.n{i}]\nop = \"passthrough\"\ninputs.in = \"n{}.out\"\n", i - 1);
    }
    let checked = std::thread::Builder::new()
        .stack_size(512 * 1024)
        .spawn(move || {
            let spec =
                flow_engine::GraphSpec::parse(flow_engine::SourceFile { path: "chain.toml".into(), text }).unwrap();
            flow_engine::compile(spec, &flow_operators::builtin_registry()).map(|plan| plan.nodes.len())
        })
        .unwrap()
        .join()
        .expect("no stack overflow");
    assert_eq!(checked.unwrap(), 20_000);
}

#[test]
fn an_error_inside_a_parameter_points_at_the_element() {
    let dir = tempfile::tempdir().unwrap();
    let graph = "[nodes.cam]\nop = \"test.pattern\"\n[nodes.fuse]\nop = \"fusion\"\nmode = \"vo\"\norigin = [1.0, \"north\", 3.0]\ninputs.motion = \"vo.motion\"\n[nodes.vo]\nop = \"vo.stereo\"\ncalibration = \"none.yaml\"\ninputs.stereo = \"cam.stereo\"\n";
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = common::flow_in(dir.path(), &["check", "g.toml"]);
    assert_eq!(output.status.code(), Some(1));
    let text = common::stderr(&output);
    assert!(text.contains("`origin[1]`: invalid type: string \"north\", expected f64"), "{text}");
    assert!(text.contains("g.toml:6:16"), "the element, not the `op` line:\n{text}");
}
