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
