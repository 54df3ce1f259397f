//! Plugins: the C header matches the Rust ABI, example plugins in Rust and C
//! load and run like built-ins, images cross without copies, nothing leaks,
//! and bad libraries are refused with a clear message.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};

use common::{flow, root, stderr, stdout};
use flow_engine::operator::{BuildContext, BuildError, Factory, NodeKind, OperatorDescriptor, PortSpec};
use flow_engine::{GraphSpec, Message, NodeError, NodeImpl, Payload, PortType, RunOptions, Sink, SourceFile, compile};
use flow_plugin_abi as abi;

/// Where cargo puts this profile's artifacts (the test binary's folder's parent).
fn target_dir() -> PathBuf {
    Path::new(env!("CARGO_BIN_EXE_flow")).parent().unwrap().to_owned()
}

/// Builds the Rust example plugin with cargo and returns its library.
fn rust_plugin() -> PathBuf {
    static BUILT: Mutex<bool> = Mutex::new(false);
    let mut built = BUILT.lock().unwrap();
    if !*built {
        let profile = if target_dir().ends_with("release") { vec!["--release"] } else { vec![] };
        let status = Command::new(env!("CARGO"))
            .args(["build", "--quiet", "-p", "flow-plugin-skew-filter"])
            .args(profile)
            .current_dir(root())
            .status()
            .unwrap();
        assert!(status.success(), "building the Rust example plugin failed");
        *built = true;
    }
    target_dir().join("libflow_skew_filter.so")
}

/// Compiles a C file into a shared library (or a program) with the system compiler.
fn compile_c(source: &str, output: &Path, shared: bool) {
    let mut cc = Command::new("cc");
    if shared {
        cc.args(["-shared", "-fPIC"]);
    }
    let status = cc
        .args(["-O2", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root().join("plugins/abi/include"))
        .arg(root().join(source))
        .arg("-o")
        .arg(output)
        .status()
        .expect("a C compiler (cc) is needed for the C plugin tests: apt-get install build-essential");
    assert!(status.success(), "compiling {source} failed");
}

fn c_plugin(dir: &Path, source: &str, name: &str) -> PathBuf {
    let path = dir.join(name);
    compile_c(source, &path, true);
    path
}

macro_rules! layout {
    ($map:ident, $t:ident $(, $f:ident)*) => {
        $map.insert(stringify!($t).to_string(), std::mem::size_of::<abi::$t>());
        $($map.insert(format!("{}.{}", stringify!($t), stringify!($f)), std::mem::offset_of!(abi::$t, $f));)*
    };
}

#[test]
fn the_c_header_matches_the_rust_abi() {
    let dir = tempfile::tempdir().unwrap();
    let probe = dir.path().join("probe");
    compile_c("tests/plugins/layout_probe.c", &probe, false);
    let output = Command::new(&probe).output().unwrap();
    let c: BTreeMap<String, usize> = String::from_utf8(output.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let (name, value) = l.split_once(' ').unwrap();
            (name.to_string(), value.parse().unwrap())
        })
        .collect();
    let mut rust = BTreeMap::new();
    layout!(rust, FlowError);
    layout!(rust, FlowParamValue, integer, number, string);
    layout!(rust, FlowPortDecl, port_type, same_as, doc, type_name);
    layout!(rust, FlowTypeDecl, schema_name, schema, schema_len, message_encoding, topic);
    layout!(rust, FlowParamDecl, default_value, has_minimum, minimum, doc);
    layout!(rust, FlowParam, value);
    layout!(rust, FlowHeader, clock, flags, seq);
    layout!(rust, FlowImage, stride, format, data, len);
    layout!(rust, FlowStereo, right, has_skew, has_geometry, skew_ns, geometry);
    layout!(rust, FlowStereoGeometry, cu, cv, baseline_m);
    layout!(rust, FlowDisparity, density, has_left, left);
    layout!(rust, FlowPose, rotation, frame);
    layout!(rust, FlowOrientation, has_accuracy, accuracy_rad);
    layout!(rust, FlowGps, bearing_deg);
    layout!(rust, FlowPointCloud, colors, count);
    layout!(rust, FlowTyped, type_name, data, len);
    layout!(rust, FlowBytes, data, len);
    layout!(rust, FlowPayload);
    layout!(rust, FlowMessage, payload_type, payload);
    layout!(rust, FlowBuffer, len);
    layout!(rust, FlowEmitter, emit, alloc);
    layout!(
        rust,
        FlowOperatorDecl,
        kind,
        input_count,
        inputs,
        output_count,
        param_count,
        outputs,
        params,
        create,
        process,
        finish,
        destroy
    );
    layout!(rust, FlowPluginDecl, operator_count, type_count, operators, types);
    assert_eq!(c, rust, "include/flow_plugin.h and plugins/abi/src/lib.rs disagree");
}

#[test]
fn plugin_operators_are_listed_inspected_and_checked_like_built_ins() {
    let dir = tempfile::tempdir().unwrap();
    let rust = rust_plugin();
    let c = c_plugin(dir.path(), "plugins/examples/c-invert/invert.c", "libinvert.so");
    let output = flow(&["--plugin", rust.to_str().unwrap(), "--plugin", c.to_str().unwrap(), "list"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let list = stdout(&output);
    for op in ["skew.filter", "example.forward", "c.invert", "passthrough"] {
        assert!(list.contains(&format!("{op} (")), "`flow list` lacks {op}:\n{list}");
    }
    let inspect = stdout(&flow(&["--plugin", rust.to_str().unwrap(), "inspect", "skew.filter"]));
    assert!(inspect.contains("max_skew_ms    number = 11.1"), "{inspect}");

    // A typo in a plugin operator's parameter is caught like a built-in's.
    let graph = dir.path().join("g.toml");
    let text = format!(
        "[plugins]\npaths = [{rust:?}]\n[nodes.cam]\nop = \"test.pattern\"\n[nodes.f]\nop = \"skew.filter\"\nmax_skew = 3.0\ninputs.stereo = \"cam.stereo\"\n"
    );
    std::fs::write(&graph, text).unwrap();
    let output = flow(&["check", graph.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    assert!(stderr(&output).contains("did you mean `max_skew_ms`?"), "{}", stderr(&output));
}

#[test]
fn a_graph_with_rust_and_c_plugins_runs_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let rust = rust_plugin();
    let c = c_plugin(dir.path(), "plugins/examples/c-invert/invert.c", "libinvert.so");
    let graph = dir.path().join("g.toml");
    let text = format!(
        r#"[plugins]
paths = [{rust:?}, "libinvert.so"]
[nodes.cam]
op = "test.pattern"
width = 64
height = 48
frames = 90
max_skew_ms = 33.3
[nodes.synced]
op = "skew.filter"
inputs.stereo = "cam.stereo"
[nodes.inverted]
op = "c.invert"
inputs.stereo = "synced.stereo"
[nodes.log]
op = "debug.json"
path = "out.json"
inputs.in0 = "inverted.stereo"
"#
    );
    std::fs::write(&graph, text).unwrap();
    assert!(c.exists());
    let output = common::flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    assert!(!records.is_empty() && records.len() < 90, "{} of 90 pairs kept", records.len());
    assert!(records.iter().all(|r| r["value"]["skew_ns"].as_i64().unwrap() <= 11_100_000));
}

/// Records every message it receives, for looking at pixels and pointers.
struct Recorder(Arc<Mutex<Vec<Message>>>);

impl Factory for Recorder {
    fn check(&self, _: &toml::Table, _: &BuildContext) -> Result<(), BuildError> {
        Ok(())
    }
    fn build(&self, _: &toml::Table, _: &BuildContext) -> Result<NodeImpl, BuildError> {
        struct Record(Arc<Mutex<Vec<Message>>>);
        impl Sink for Record {
            fn consume(&mut self, _: usize, msg: &Message) -> Result<(), NodeError> {
                self.0.lock().unwrap().push(msg.clone());
                Ok(())
            }
        }
        Ok(NodeImpl::Sink(Box::new(Record(self.0.clone()))))
    }
}

fn recorder(name: &str, seen: &Arc<Mutex<Vec<Message>>>) -> OperatorDescriptor {
    OperatorDescriptor {
        name: name.into(),
        doc: String::new(),
        kind: NodeKind::Sink,
        inputs: vec![PortSpec::new("in", PortType::Any, "")],
        outputs: vec![],
        params: vec![],
        origin: "test".into(),
        factory: Arc::new(Recorder(seen.clone())),
    }
}

/// What two recording sinks of a run saw.
type Seen = Arc<Mutex<Vec<Message>>>;

/// Runs `graph` in `dir` with both example plugins loaded and two recording
/// sinks, `record.<first>` and `record.<second>`; returns what each saw.
fn run_with_plugins(dir: &Path, graph: &str, [first, second]: [&str; 2]) -> (Seen, Seen) {
    let c = c_plugin(dir, "plugins/examples/c-invert/invert.c", "libinvert.so");
    let mut registry = flow_operators::builtin_registry();
    flow_engine::plugin::load_into(&mut registry, &rust_plugin()).unwrap();
    flow_engine::plugin::load_into(&mut registry, &c).unwrap();
    let seen: (Seen, Seen) = (Arc::default(), Arc::default());
    registry.add(recorder(&format!("record.{first}"), &seen.0)).unwrap();
    registry.add(recorder(&format!("record.{second}"), &seen.1)).unwrap();
    let spec = GraphSpec::parse(SourceFile { path: dir.join("g.toml"), text: graph.into() }).unwrap();
    let plan = compile(spec, &registry).unwrap_or_else(|e| panic!("{e}"));
    let report = flow_engine::run(&plan, &RunOptions::default()).unwrap();
    assert!(report.failures.is_empty(), "{:?}", report.failures);
    seen
}

#[test]
fn images_cross_without_copies_and_nothing_leaks() {
    let dir = tempfile::tempdir().unwrap();
    let graph = r#"
        [nodes.cam]
        op = "test.pattern"
        width = 64
        height = 48
        frames = 30
        [nodes.forward]
        op = "example.forward"
        inputs.in = "cam.stereo"
        [nodes.synced]
        op = "skew.filter"
        inputs.stereo = "forward.out"
        [nodes.before]
        op = "record.before"
        inputs.in = "cam.stereo"
        [nodes.inverted_by_c]
        op = "c.invert"
        inputs.stereo = "synced.stereo"
        [nodes.after]
        op = "record.inverted"
        inputs.in = "inverted_by_c.stereo"
        [nodes.forwarded]
        op = "record.before"
        inputs.in = "synced.stereo"
    "#;
    let (seen_before, seen_inverted) = run_with_plugins(dir.path(), graph, ["before", "inverted"]);

    let pairs = |seen: &Seen| -> Vec<(i64, Arc<flow_engine::payload::StereoPair>)> {
        seen.lock()
            .unwrap()
            .iter()
            .map(|m| match &m.payload {
                Payload::Stereo(p) => (m.header.stamp.nanos, p.clone()),
                other => panic!("unexpected {other:?}"),
            })
            .collect()
    };
    let before = pairs(&seen_before);
    let inverted = pairs(&seen_inverted);
    assert_eq!(before.len(), 60, "the source's pairs and the forwarded ones");
    assert_eq!(inverted.len(), 30);
    for (stamp, pair) in &inverted {
        let originals: Vec<_> = before.iter().filter(|(s, _)| s == stamp).map(|(_, p)| p).collect();
        assert_eq!(originals.len(), 2);
        // Through two Rust plugin nodes, the pixels are the source's own.
        assert_eq!(originals[0].left.data().as_ptr(), originals[1].left.data().as_ptr(), "forwarded without a copy");
        // The C plugin wrote new pixels into a buffer lent by flow: inverted, and not a copy of ours.
        assert_ne!(pair.left.data().as_ptr(), originals[0].left.data().as_ptr());
        for y in 0..pair.left.height() {
            let expected: Vec<u8> = originals[0].left.row(y).iter().map(|v| 255 - v).collect();
            assert_eq!(pair.left.row(y), expected.as_slice());
        }
        assert_eq!(pair.skew_ns, originals[0].skew_ns, "other fields pass through");
    }
    drop((before, inverted, seen_before, seen_inverted));
    assert_eq!(flow_engine::plugin::live_counts(), (0, 0), "plugin states and lent buffers are all released");
}

#[test]
fn a_plugin_between_kitti_and_vo_changes_no_bit_of_the_poses() {
    let kitti = root().join("../shared/data/kitti06_0-50");
    if !kitti.is_dir() {
        eprintln!("skipped: {} not found (see ../shared/data/README.md)", kitti.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let rust = rust_plugin();
    // The same graph twice: pairs straight from the replay, and through a
    // plugin that forwards them (and VO's typed status through another).
    let graph = |through_plugin: bool| {
        let (stereo, status) =
            if through_plugin { ("fwd.out", "fwd_status.out") } else { ("kitti.stereo", "vo.status") };
        format!(
            r#"[plugins]
paths = [{rust:?}]
[nodes.kitti]
op = "kitti.replay"
path = {kitti:?}
[nodes.fwd]
op = "example.forward"
inputs.in = "kitti.stereo"
[nodes.vo]
op = "vo.stereo"
inputs.stereo = "{stereo}"
[nodes.fwd_status]
op = "example.forward"
inputs.in = "vo.status"
[nodes.log]
op = "debug.json"
path = "out.json"
inputs.in0 = "vo.pose"
inputs.in1 = "vo.motion"
inputs.in2 = "{status}"
"#
        )
    };
    let run = |name: &str, through_plugin: bool| {
        std::fs::write(dir.path().join(format!("{name}.toml")), graph(through_plugin)).unwrap();
        let output = common::flow_in(dir.path(), &["run", "--quiet", &format!("{name}.toml")]);
        assert!(output.status.success(), "{name}: {}", stderr(&output));
        std::fs::rename(dir.path().join("out.json"), dir.path().join(format!("{name}.json"))).unwrap();
        std::fs::read_to_string(dir.path().join(format!("{name}.json"))).unwrap()
    };
    let direct = run("direct", false);
    let forwarded = run("forwarded", true);
    let records: Vec<serde_json::Value> = serde_json::from_str(&forwarded).unwrap();
    assert_eq!(records.iter().filter(|r| r["input"] == "in0").count(), 51, "a pose per frame");
    let status = records.iter().find(|r| r["input"] == "in2").unwrap();
    assert_eq!(status["type"], "vo.status");
    assert_eq!(status["value"]["schema"], "flow.VoStatus");
    // Geometry crosses ABI v2 (v1 dropped it and VO failed); every pose bit is the same.
    assert!(direct == forwarded, "the poses differ with the plugin in between");
}

#[test]
fn a_c_and_a_rust_plugin_exchange_a_type_they_declare() {
    let dir = tempfile::tempdir().unwrap();
    let graph = r#"
        [nodes.cam]
        op = "test.pattern"
        width = 64
        height = 48
        frames = 20
        [nodes.measure]
        op = "c.brightness"
        inputs.stereo = "cam.stereo"
        [nodes.read]
        op = "brightness.scalar"
        inputs.brightness = "measure.brightness"
        [nodes.pairs]
        op = "record.pairs"
        inputs.in = "cam.stereo"
        [nodes.means]
        op = "record.means"
        inputs.in = "read.mean"
        [nodes.rec]
        op = "mcap.record"
        path = "typed.mcap"
        inputs.messages = "measure.brightness"
    "#;
    let (seen_pairs, seen_means) = run_with_plugins(dir.path(), graph, ["pairs", "means"]);
    let pairs = seen_pairs.lock().unwrap();
    let means = seen_means.lock().unwrap();
    assert_eq!((pairs.len(), means.len()), (20, 20));
    for (pair, mean) in pairs.iter().zip(means.iter()) {
        let Payload::Stereo(pair) = &pair.payload else { panic!("a pair") };
        let sum: u64 = (0..pair.left.height()).flat_map(|y| pair.left.row(y)).map(|&v| u64::from(v)).sum();
        let expected = sum as f64 / f64::from(pair.left.width() * pair.left.height());
        assert_eq!(mean.payload, Payload::Scalar(expected), "C's mean, through JSON, read in Rust, exactly");
    }
    // The type a plugin declared is recorded with its schema, on its topic.
    if common::python_mcap() {
        let summary = common::python("read_mcap.py", &[&dir.path().join("typed.mcap")]);
        let summary: serde_json::Value = serde_json::from_str(&summary).unwrap();
        let topic = &summary["topics"]["/example/brightness"];
        assert_eq!(topic["schema"], "example.Brightness");
        assert_eq!(topic["encoding"], "json");
        assert_eq!(topic["count"], 20);
        assert_eq!(topic["first"]["frame"], 0);
    }
}

#[test]
fn a_plugin_type_that_contradicts_another_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let source = std::fs::read_to_string(root().join("plugins/examples/c-invert/invert.c")).unwrap();
    let altered =
        source.replace("\\\"mean\\\":{\\\"type\\\":\\\"number\\\"}", "\\\"mean\\\":{\\\"type\\\":\\\"string\\\"}");
    assert_ne!(altered, source, "the schema text was found");
    let path = dir.path().join("altered.c");
    std::fs::write(&path, altered).unwrap();
    let lib = c_plugin(dir.path(), path.to_str().unwrap(), "libaltered.so");
    let output = flow(&["--plugin", rust_plugin().to_str().unwrap(), "--plugin", lib.to_str().unwrap(), "list"]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(text.contains("message type `example.brightness`") && text.contains("one name is one type"), "{text}");
}

#[test]
fn misbehaving_plugins_fail_their_node_with_the_plugins_message() {
    let dir = tempfile::tempdir().unwrap();
    let lib = c_plugin(dir.path(), "tests/plugins/misbehave.c", "libmisbehave.so");
    let run = |op: &str, extra: &str| {
        let graph = dir.path().join(format!("{}.toml", op.replace('.', "_")));
        let text = format!(
            "[plugins]\npaths = [\"libmisbehave.so\"]\n[nodes.src]\nop = \"test.counter\"\n[nodes.bad]\nop = \"{op}\"\n{extra}\ninputs.in = \"src.out\"\n[nodes.sink]\nop = \"null\"\ninputs.in = \"bad.out\"\n"
        );
        std::fs::write(&graph, text).unwrap();
        common::flow_in(dir.path(), &["run", "--quiet", graph.to_str().unwrap()])
    };
    assert!(lib.exists());
    let refused = run("test.refuse", "refuse = true");
    assert_eq!(refused.status.code(), Some(1));
    assert!(
        stderr(&refused).contains("plugin operator `test.refuse` could not start: refusing to start, as asked"),
        "{}",
        stderr(&refused)
    );

    let third = run("test.third", "");
    assert_eq!(third.status.code(), Some(1));
    assert!(
        stderr(&third).contains("node `bad` (test.third) failed: plugin operator `test.third`: bad frame 3"),
        "{}",
        stderr(&third)
    );

    let skipped = run("test.third", "on_error = \"skip\"");
    assert!(skipped.status.success(), "{}", stderr(&skipped));
    assert!(stdout(&skipped).is_empty(), "quiet");

    let bad_emit = run("test.bad_emit", "");
    assert_eq!(bad_emit.status.code(), Some(1));
    assert!(stderr(&bad_emit).contains("image needs 10000 bytes, got 10"), "{}", stderr(&bad_emit));
}

#[test]
fn hostile_declarations_are_refused_and_a_huge_alloc_fails_only_its_node() {
    let dir = tempfile::tempdir().unwrap();
    let lib = c_plugin(dir.path(), "tests/plugins/hostile.c", "libhostile.so");
    let list = |which: &str| {
        let output = Command::new(env!("CARGO_BIN_EXE_flow"))
            .args(["--plugin", lib.to_str().unwrap(), "list"])
            .env("FLOW_HOSTILE", which)
            .output()
            .unwrap();
        (output.status.code(), stderr(&output))
    };
    for (which, expected) in [
        ("null_create", "operator `hostile.op` has no `create` function"),
        ("null_process", "operator `hostile.op` has no `process` function"),
        ("null_destroy", "operator `hostile.op` has no `destroy` function"),
        ("huge_count", "it declares 1000000000 inputs, more than the 64 allowed"),
        ("huge_operator_count", "it declares 2000000000 operators, more than the 4096 allowed"),
        ("empty_name", "an operator name `` is empty"),
        ("twins", "two operators are called `hostile.op`"),
        ("same_ports", "two inputs of `hostile.op` are called `in`"),
    ] {
        let (code, text) = list(which);
        assert_eq!(code, Some(1), "{which}: refused, not crashed: {text}");
        assert!(text.contains("declares something invalid") && text.contains(expected), "{which}: {text}");
    }
    let graph = dir.path().join("g.toml");
    std::fs::write(
        &graph,
        "[plugins]\npaths = [\"libhostile.so\"]\n[nodes.src]\nop = \"test.counter\"\ncount = 3\n[nodes.bad]\nop = \"hostile.greedy\"\ninputs.in = \"src.out\"\n[nodes.sink]\nop = \"null\"\ninputs.in = \"bad.out\"\n",
    )
    .unwrap();
    let output = common::flow_in(dir.path(), &["run", "--quiet", graph.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1), "{}", stderr(&output));
    assert!(stderr(&output).contains("alloc of 2^62 bytes returned NULL"), "{}", stderr(&output));
}

#[test]
fn libraries_that_are_not_plugins_for_this_abi_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let wrong = c_plugin(dir.path(), "tests/plugins/wrong_version.c", "libwrong.so");
    let output = flow(&["--plugin", wrong.to_str().unwrap(), "list"]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(
        text.contains("speaks flow plugin ABI version 999, this flow speaks version 2: rebuild the plugin"),
        "{text}"
    );

    let stranger = c_plugin(dir.path(), "tests/plugins/not_a_plugin.c", "libstranger.so");
    let text = stderr(&flow(&["--plugin", stranger.to_str().unwrap(), "list"]));
    assert!(text.contains("is not a flow plugin: it does not export `flow_plugin_abi_version`"), "{text}");

    let text = stderr(&flow(&["--plugin", "no/such/libplugin.so", "list"]));
    assert!(text.contains("cannot load plugin `no/such/libplugin.so`: no such file"), "{text}");

    // In a graph, the error points at the path.
    let graph = dir.path().join("g.toml");
    std::fs::write(&graph, "[plugins]\npaths = [\"libwrong.so\"]\n[nodes.a]\nop = \"test.counter\"\n").unwrap();
    let text = stderr(&flow(&["check", graph.to_str().unwrap()]));
    assert!(text.contains("g.toml:2:10") && text.contains("ABI version 999"), "{text}");
}

#[test]
fn valgrind_finds_no_leak_across_the_boundary() {
    if Command::new("valgrind").arg("--version").output().is_err() {
        eprintln!("skipped: valgrind is not installed (apt-get install valgrind)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let rust = rust_plugin();
    c_plugin(dir.path(), "plugins/examples/c-invert/invert.c", "libinvert.so");
    let text = format!(
        "[plugins]\npaths = [{rust:?}, \"libinvert.so\"]\n[nodes.cam]\nop = \"test.pattern\"\nwidth = 32\nheight = 24\nframes = 20\nmax_skew_ms = 33.3\n[nodes.synced]\nop = \"skew.filter\"\ninputs.stereo = \"cam.stereo\"\n[nodes.inverted]\nop = \"c.invert\"\ninputs.stereo = \"synced.stereo\"\n[nodes.sink]\nop = \"null\"\ninputs.in = \"inverted.stereo\"\n"
    );
    std::fs::write(dir.path().join("g.toml"), text).unwrap();
    let output = Command::new("valgrind")
        .args(["--leak-check=full", "--errors-for-leak-kinds=definite", "--error-exitcode=9"])
        .arg(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "g.toml"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    let report = stderr(&output);
    assert_eq!(output.status.code(), Some(0), "valgrind reports leaks or errors:\n{report}");
    assert!(report.contains("definitely lost: 0 bytes") || report.contains("no leaks are possible"), "{report}");
}

#[test]
fn the_shipped_plugin_graph_checks() {
    let text = std::fs::read_to_string(root().join("graphs/plugin-demo.toml")).unwrap();
    let released = "../target/release/libflow_skew_filter.so";
    assert!(text.contains(released), "graphs/plugin-demo.toml names the release build");
    let dir = tempfile::tempdir().unwrap();
    let graph = dir.path().join("plugin-demo.toml");
    std::fs::write(&graph, text.replace(released, rust_plugin().to_str().unwrap())).unwrap();
    let output = flow(&["check", graph.to_str().unwrap()]);
    assert!(output.status.success(), "{}", stderr(&output));
}
