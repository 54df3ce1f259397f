//! Generated docs stay in sync with the code, and the crates keep their layers.

mod common;

use std::collections::{BTreeSet, HashMap};

use common::{flow, root, stdout};

#[test]
fn operator_reference_is_up_to_date() {
    let generated = stdout(&flow(&["list", "--markdown"]));
    let path = root().join("docs/operators.md");
    if std::env::var_os("FLOW_BLESS").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "docs/operators.md is stale: run `cargo run -- list --markdown > docs/operators.md`"
    );
}

#[test]
fn every_operator_is_in_the_readme() {
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let list = stdout(&flow(&["list"]));
    for line in list.lines().filter(|l| !l.starts_with(' ') && !l.is_empty()) {
        let name = line.split_whitespace().next().unwrap();
        assert!(readme.contains(&format!("`{name}`")), "README.md does not mention operator `{name}`");
    }
}

/// The layer rule of ARCHITECTURE.md: the engine depends on neither the
/// operators nor OpenCV, not even indirectly; plugins see only the SDK.
#[test]
fn crates_keep_their_layers() {
    // Only the host's dependencies: other platforms' crates need not be fetched.
    let rustc = std::process::Command::new("rustc").arg("-vV").output().unwrap();
    let version = String::from_utf8_lossy(&rustc.stdout).into_owned();
    let host = version.lines().find_map(|l| l.strip_prefix("host: ")).expect("rustc -vV names the host").to_string();
    let output = std::process::Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--filter-platform", &host])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let names: HashMap<&str, &str> = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["name"].as_str().unwrap()))
        .collect();
    let nodes = meta["resolve"]["nodes"].as_array().unwrap();
    let deps: HashMap<&str, Vec<&str>> = nodes
        .iter()
        .map(|n| {
            let normal = n["deps"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["dep_kinds"].as_array().unwrap().iter().any(|k| k["kind"].is_null()));
            (n["id"].as_str().unwrap(), normal.map(|d| d["pkg"].as_str().unwrap()).collect())
        })
        .collect();
    let reachable = |crate_name: &str| {
        let start = names.iter().find(|(_, name)| **name == crate_name).map(|(id, _)| *id).expect("a workspace crate");
        let mut seen = BTreeSet::new();
        let mut stack = vec![start];
        while let Some(id) = stack.pop() {
            if seen.insert(names[id]) {
                stack.extend(&deps[id]);
            }
        }
        seen
    };
    let seen = reachable("flow-engine");
    for forbidden in ["flow-operators", "flow", "opencv", "opencv-sys"] {
        assert!(!seen.contains(forbidden), "flow-engine depends on {forbidden}: {seen:?}");
    }
    // Plugins see only the SDK of flow's crates, and the SDK only the ABI
    // (a plugin may use any other crate: the example parses JSON with serde_json).
    for (crate_name, allowed) in [
        ("flow-plugin-abi", &["flow-plugin-abi"][..]),
        ("flow-plugin-sdk", &["flow-plugin-sdk", "flow-plugin-abi"][..]),
        ("flow-plugin-skew-filter", &["flow-plugin-skew-filter", "flow-plugin-sdk", "flow-plugin-abi"][..]),
    ] {
        let reached = reachable(crate_name);
        let flow_crates: Vec<_> = reached.iter().filter(|c| c.starts_with("flow") || c.starts_with("opencv")).collect();
        assert!(flow_crates.iter().all(|c| allowed.contains(c)), "{crate_name} depends on {flow_crates:?}");
        if crate_name != "flow-plugin-skew-filter" {
            assert!(reached.iter().all(|c| allowed.contains(c)), "{crate_name} depends on {reached:?}");
        }
    }
}

/// Without its `opencv` feature the operators crate, and the CLI built
/// without default features, reach no OpenCV crate (and no v4l, no plotters).
#[test]
fn a_build_without_default_features_has_no_opencv() {
    for package in ["flow-operators", "flow"] {
        let output = std::process::Command::new(env!("CARGO"))
            .args(["tree", "-p", package, "--no-default-features", "-e", "normal", "--prefix", "none", "--offline"])
            .current_dir(root())
            .output()
            .unwrap();
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
        let tree = String::from_utf8(output.stdout).unwrap();
        for forbidden in ["opencv", "v4l", "plotters"] {
            assert!(
                !tree.lines().any(|l| l.starts_with(forbidden)),
                "{package} without default features depends on {forbidden}:\n{tree}"
            );
        }
    }
}

/// docs/foxglove-layout.json: every panel it places is configured, and
/// every topic it names is one docs/recording.md lists (so a renamed topic
/// cannot leave the layout showing nothing).
#[test]
fn the_foxglove_layout_shows_topics_flow_publishes() {
    fn panels(node: &serde_json::Value, out: &mut Vec<String>) {
        match node {
            serde_json::Value::String(id) => out.push(id.clone()),
            serde_json::Value::Object(split) => {
                for side in ["first", "second"] {
                    panels(&split[side], out);
                }
            }
            other => panic!("not a layout node: {other}"),
        }
    }
    fn topics(value: &serde_json::Value, out: &mut Vec<String>) {
        match value {
            serde_json::Value::String(s) if s.starts_with('/') => {
                out.push(s.split(['.', '{']).next().unwrap().to_string());
            }
            serde_json::Value::Array(items) => items.iter().for_each(|v| topics(v, out)),
            serde_json::Value::Object(map) => {
                for (key, v) in map {
                    if key.starts_with('/') {
                        out.push(key.clone());
                    }
                    topics(v, out);
                }
            }
            _ => {}
        }
    }
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join("docs/foxglove-layout.json")).unwrap()).unwrap();
    let mut placed = Vec::new();
    panels(&layout["layout"], &mut placed);
    for id in &placed {
        assert!(layout["configById"][id].is_object(), "panel {id} has no config");
    }
    let recording = std::fs::read_to_string(root().join("docs/recording.md")).unwrap();
    let mut named = Vec::new();
    topics(&layout["configById"], &mut named);
    assert!(named.len() > 10, "{named:?}");
    for topic in named {
        assert!(
            recording.contains(&format!("`{topic}`")),
            "the layout shows `{topic}`, which docs/recording.md does not list"
        );
    }
}
