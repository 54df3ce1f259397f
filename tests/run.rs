//! `flow run`: deterministic output, clean stops on Ctrl-C, failures that
//! name the node, and metrics.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{flow_in, graph_copy, root, stderr};

fn records(path: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(path).expect("output written");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{} is not valid JSON ({e}):\n{text}", path.display()))
}

#[test]
fn merged_output_is_bit_identical_over_20_runs() {
    let (dir, graph) = graph_copy("merge.toml");
    let mut first: Option<Vec<u8>> = None;
    for _ in 0..20 {
        let output = flow_in(dir.path(), &["run", "--quiet", graph.to_str().unwrap()]);
        assert!(output.status.success(), "{}", stderr(&output));
        let bytes = std::fs::read(dir.path().join("out.json")).unwrap();
        match &first {
            None => first = Some(bytes),
            Some(expected) => assert!(expected == &bytes, "a run's output differs from the first run's"),
        }
    }
    let records = records(&dir.path().join("out.json"));
    assert_eq!(records.len(), 1300);
    let stamps: Vec<i64> = records.iter().map(|r| r["stamp_ns"].as_i64().unwrap()).collect();
    assert!(stamps.windows(2).all(|w| w[0] <= w[1]), "the log is in timestamp order");
}

#[test]
fn merged_output_matches_the_golden_file() {
    // Regenerate with FLOW_BLESS=1 when a change to the output is intended.
    let (dir, graph) = graph_copy("merge.toml");
    let output = flow_in(dir.path(), &["run", "--quiet", graph.to_str().unwrap()]);
    assert!(output.status.success(), "{}", stderr(&output));
    let actual = std::fs::read_to_string(dir.path().join("out.json")).unwrap();
    let golden = root().join("tests/graphs/good/merge.expected.json");
    if std::env::var_os("FLOW_BLESS").is_some() {
        std::fs::write(&golden, &actual).unwrap();
    }
    let expected = std::fs::read_to_string(&golden).expect("golden file (run with FLOW_BLESS=1 to create it)");
    assert!(actual == expected, "output differs from {}; rerun with FLOW_BLESS=1 if intended", golden.display());
}

#[test]
fn ctrl_c_drains_and_leaves_sinks_closed_and_valid() {
    let (dir, graph) = graph_copy("endless.toml");
    let metrics = dir.path().join("metrics.json");
    let mut child = Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "--metrics", metrics.to_str().unwrap(), graph.to_str().unwrap()])
        .current_dir(dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = dir.path().join("out.json");
    let started = Instant::now();
    // Wait until records are being written (the sink buffers, so a few KiB).
    while std::fs::metadata(&out).map_or(0, |m| m.len()) < 1 && started.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    let status = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let deadline = Instant::now() + Duration::from_secs(20);
    let exit = loop {
        if let Some(exit) = child.try_wait().unwrap() {
            break exit;
        }
        assert!(Instant::now() < deadline, "flow did not stop after Ctrl-C");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(exit.code(), Some(130), "an interrupted run exits 130");
    let records = records(&out);
    assert!(records.len() > 10, "only {} records", records.len());
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&metrics).unwrap()).unwrap();
    assert_eq!(report["stopped_early"], true);
    let ticker_sent = report["nodes"][0]["messages_out"].as_u64().unwrap();
    let dropped = report["edges"][0]["dropped"].as_u64().unwrap();
    assert_eq!(records.len() as u64 + dropped, ticker_sent, "every tick is in the file or counted as dropped");
}

#[test]
fn a_source_that_sends_nothing_fails_the_run_unless_the_graph_allows_it() {
    let dir = tempfile::tempdir().unwrap();
    let graph = |allow: &str| {
        format!(
            "[nodes.none]\nop = \"test.counter\"\ncount = 0\n{allow}\n\
             [nodes.some]\nop = \"test.counter\"\ncount = 3\n\
             [nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"none.out\"\ninputs.in1 = \"some.out\"\n"
        )
    };
    std::fs::write(dir.path().join("empty.toml"), graph("")).unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "empty.toml"]);
    assert_eq!(output.status.code(), Some(1), "an empty source is a failed run");
    let text = stderr(&output);
    assert!(text.contains("source `none` (test.counter) sent nothing"), "{text}");
    assert!(!text.contains("`some`"), "only the empty one is named: {text}");
    assert!(text.contains("allow_empty = true"), "says how to allow it: {text}");
    assert_eq!(records(&dir.path().join("out.json")).len(), 3, "the results are still written");
    std::fs::write(dir.path().join("allowed.toml"), graph("allow_empty = true")).unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "allowed.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    std::fs::write(dir.path().join("typo.toml"), graph("allow_empty = \"yes\"")).unwrap();
    let output = flow_in(dir.path(), &["check", "typo.toml"]);
    assert!(stderr(&output).contains("expected true or false"), "{}", stderr(&output));
}

#[test]
fn a_closed_stderr_loses_the_log_not_the_run() {
    // `flow run ... 2>&1 | head`: the reader goes away while the run logs. Every
    // message a `latest` queue drops is logged at debug, so the log never stops.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("g.toml"),
        r#"
[nodes.c]
op = "test.counter"
count = 3000
[nodes.slow]
op = "debug.slow"
delay_ms = 0.2
inputs.in = { from = "c.out", capacity = 1, policy = "latest" }
[nodes.log]
op = "debug.json"
path = "out.json"
inputs.in0 = "c.out"
"#,
    )
    .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "g.toml"])
        .current_dir(dir.path())
        .env("FLOW_LOG", "flow_engine::queue=debug")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stderr.take()); // the reader is gone before the first line
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    assert_eq!(records(&dir.path().join("out.json")).len(), 3000, "the sink wrote everything");
}

#[test]
fn an_operator_error_names_the_node_and_keeps_the_output_valid() {
    let (dir, graph) = graph_copy("failing.toml");
    let output = flow_in(dir.path(), &["run", "--quiet", graph.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(text.contains("node `boom` (test.fail) failed: planned failure at message 10"), "{text}");
    assert_eq!(records(&dir.path().join("out.json")).len(), 9, "what came before the error is kept");
}

#[test]
fn a_failed_run_leaves_earlier_results_untouched() {
    let (dir, _) = graph_copy("failing.toml");
    let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
    let run = |graph: &str| flow_in(dir.path(), &["run", "--quiet", graph]);
    write(
        "good.toml",
        "[nodes.c]\nop = \"test.counter\"\ncount = 5\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"c.out\"\n",
    );
    assert!(run("good.toml").status.success());
    let earlier = std::fs::read(dir.path().join("out.json")).unwrap();

    // A node that cannot start (its recording is missing) after a sink in the file: nothing is opened.
    write(
        "unstartable.toml",
        "[nodes.c]\nop = \"test.counter\"\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"c.out\"\n[nodes.r]\nop = \"mcap.replay\"\npath = \"missing.mcap\"\n[nodes.n]\nop = \"null\"\ninputs.in = \"r.image\"\n",
    );
    assert_eq!(run("unstartable.toml").status.code(), Some(1));
    assert_eq!(std::fs::read(dir.path().join("out.json")).unwrap(), earlier);
    assert!(!dir.path().join("out.json.partial").exists(), "an output of a run that never started is removed");

    // A node that fails mid-run: the earlier result stays, this run's output is kept beside it.
    let failed = run("failing.toml");
    assert_eq!(failed.status.code(), Some(1));
    assert!(stderr(&failed).contains("out.json.partial"), "the log names what was kept: {}", stderr(&failed));
    assert_eq!(std::fs::read(dir.path().join("out.json")).unwrap(), earlier);
    assert_eq!(records(&dir.path().join("out.json.partial")).len(), 9, "what came before the error is kept");

    // A run that succeeds replaces it, and its own `.partial` (written over the stale one) is gone.
    assert!(run("good.toml").status.success());
    assert_eq!(records(&dir.path().join("out.json")).len(), 5);
    assert!(!dir.path().join("out.json.partial").exists());
}

#[test]
fn metrics_cover_every_node_and_edge() {
    let (dir, graph) = graph_copy("merge.toml");
    let metrics = dir.path().join("m.json");
    let output = flow_in(dir.path(), &["run", "--metrics", metrics.to_str().unwrap(), graph.to_str().unwrap()]);
    assert!(output.status.success(), "{}", stderr(&output));
    let table = String::from_utf8_lossy(&output.stdout);
    assert!(table.contains("high water") && table.contains("scaled"), "summary table printed:\n{table}");
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&metrics).unwrap()).unwrap();
    let nodes = report["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 4);
    for node in nodes {
        for key in ["messages_in", "messages_out", "busy_ms", "blocked_ms", "processing"] {
            assert!(!node[key].is_null(), "{} lacks {key}", node["name"]);
        }
    }
    let log = nodes.iter().find(|n| n["name"] == "log").unwrap();
    assert_eq!(log["messages_in"], 1300);
    assert!(log["latency"]["p50_us"].as_f64().unwrap() > 0.0);
    assert_eq!(report["edges"].as_array().unwrap().len(), 3);
}

#[test]
fn realtime_paces_replay_by_timestamps() {
    // 300 video frames span 10 s of stamps; at 50x they take at least 0.2 s.
    let (dir, graph) = graph_copy("merge.toml");
    let started = Instant::now();
    let output = flow_in(dir.path(), &["run", "--quiet", "--speed", "50", graph.to_str().unwrap()]);
    assert!(output.status.success(), "{}", stderr(&output));
    assert!(started.elapsed() >= Duration::from_millis(190));
}

#[test]
fn a_run_in_which_nothing_moves_says_what_it_waits_for() {
    // A sink slower than the stall window behind a one-message queue.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("slow.toml"),
        "[nodes.c]\nop = \"test.counter\"\ncount = 3\n[nodes.slow]\nop = \"debug.slow\"\ndelay_ms = 1500\ninputs.in = { from = \"c.out\", capacity = 1 }\n",
    )
    .unwrap();
    let output = common::flow_in(dir.path(), &["run", "--quiet", "--stall-s", "1", "slow.toml"]);
    assert!(output.status.success(), "a slow graph is warned about, not stopped: {}", common::stderr(&output));
    let stderr = common::stderr(&output);
    assert!(stderr.contains("no message has moved for 1 s"), "{stderr}");
    assert!(stderr.contains("full queues: c.out → slow.in (1 of 1)"), "{stderr}");
}

#[test]
fn kitti_trajectories_come_with_their_times_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("g.toml"),
        "[nodes.sim]\nop = \"sim.rig\"\nscenario = \"parking-loop\"\nwidth = 32\nheight = 24\nduration_s = 1.0\n[nodes.out]\nop = \"trajectory.write\"\npath = \"truth.kitti\"\nformat = \"kitti\"\ninputs.pose = \"sim.truth\"\n[nodes.tum]\nop = \"trajectory.write\"\npath = \"truth.tum\"\ninputs.pose = \"sim.truth\"\n",
    )
    .unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let lines = |name: &str| std::fs::read_to_string(dir.path().join(name)).unwrap().lines().count();
    assert!(lines("truth.kitti") > 10);
    assert_eq!(lines("truth.times.txt"), lines("truth.kitti"), "a time for every pose");
    // Stamped by the times file, the KITTI poses match the TUM ones against each other exactly.
    let eval =
        flow_in(dir.path(), &["eval", "--truth", "truth.tum", "--estimate", "kitti=truth.kitti", "-o", "report"]);
    assert!(eval.status.success(), "{}", stderr(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("report/report.json")).unwrap()).unwrap();
    let kitti = &report["trajectories"][1];
    assert_eq!(kitti[0], "kitti");
    assert_eq!(kitti[1]["accuracy"]["poses"], kitti[1]["poses"], "every pose associated by its time: {kitti}");
    assert!(kitti[1]["accuracy"]["ate_m"].as_f64().unwrap() < 1e-6, "{kitti}");
}

#[test]
fn bad_run_options_are_refused_by_name() {
    let (dir, graph) = graph_copy("merge.toml");
    for (args, expected) in [
        (["--drain-s", "nan"], "--drain-s must be a number of seconds between 0 and 3600"),
        (["--drain-s", "1e9"], "--drain-s must be a number of seconds between 0 and 3600"),
        (["--workers", "0"], "--workers must be between 1 and 1024"),
        (["--workers", "100000"], "--workers must be between 1 and 1024"),
        (["--speed", "inf"], "--speed must be a positive number"),
    ] {
        let output = flow_in(dir.path(), &["run", "--quiet", args[0], args[1], graph.to_str().unwrap()]);
        assert_eq!(output.status.code(), Some(1), "{args:?}");
        assert!(stderr(&output).contains(expected), "{args:?}: {}", stderr(&output));
        assert!(!dir.path().join("out.json").exists(), "{args:?}: nothing was written");
    }
}
