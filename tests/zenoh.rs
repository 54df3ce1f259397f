//! Graphs across processes over Zenoh: two `flow run`s on loopback
//! (explicit endpoints, scouting off), compared with one; Zenoh's own
//! Python client reading what flow publishes; and the faults a link meets
//! (either side first, a publisher killed and restarted, a stalled process),
//! each bounded in time and checked by counts.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{flow_in, python_has, root, stderr, test_port};
use serde_json::Value;

/// `flow run GRAPH` in `dir`, in the background.
fn spawn(dir: &Path, graph: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", graph])
        .current_dir(dir)
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run flow")
}

/// Waits for `child` to exit, killing it after `limit`; its exit code and standard error.
fn finish(mut child: Child, limit: Duration) -> (Option<i32>, String) {
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            child.kill().unwrap();
            let output = child.wait_with_output().unwrap();
            panic!("flow did not finish within {limit:?}:\n{}", stderr(&output));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let output = child.wait_with_output().unwrap();
    (output.status.code(), stderr(&output))
}

/// Sends `signal` to a child.
fn signal(child: &Child, signal: i32) {
    // SAFETY: kill(2) with a pid this test spawned and a valid signal number.
    unsafe { libc::kill(child.id() as i32, signal) };
}

/// The graph files of the split offline pipeline, in `dir/graphs/split`, on
/// loopback port `port` (so tests running at once do not meet).
fn split_graphs(dir: &Path, port: u16) {
    std::fs::create_dir_all(dir.join("graphs/split")).unwrap();
    std::fs::copy(root().join("graphs/offline.toml"), dir.join("graphs/offline.toml")).unwrap();
    let endpoint = format!("[\"tcp/127.0.0.1:{port}\"]");
    for (name, op, key) in [("offline-rig", "zenoh.publish", "listen"), ("offline-base", "zenoh.subscribe", "connect")]
    {
        let text = std::fs::read_to_string(root().join(format!("graphs/split/{name}.toml"))).unwrap();
        let from = format!("op = \"{op}\"\n");
        assert!(text.contains(&from), "{name}.toml has a {op} node");
        let text = text.replace(&from, &format!("{from}{key} = {endpoint}\n"));
        std::fs::write(dir.join(format!("graphs/split/{name}.toml")), text).unwrap();
    }
}

const OUTPUTS: [&str; 9] = [
    "truth.tum",
    "vo.tum",
    "vo_filtered.tum",
    "vo_rotation.tum",
    "vo_sensors.tum",
    "weighted.tum",
    "gps.tum",
    "verdicts.csv",
    "map.ply",
];

#[test]
fn the_offline_pipeline_split_at_rectify_gives_byte_identical_outputs_in_either_start_order() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let sim = flow_in(
        dir,
        &["sim", "parking-loop", "--seconds", "4", "--width", "640", "--height", "360"]
            .into_iter()
            .chain(["--calibration", "data/sample-rig.yaml", "-o", "data/sample.mcap", "-q"])
            .collect::<Vec<_>>(),
    );
    assert!(sim.status.success(), "{}", stderr(&sim));
    split_graphs(dir, test_port(1));
    let whole = flow_in(dir, &["run", "--quiet", "graphs/offline.toml"]);
    assert!(whole.status.success(), "{}", stderr(&whole));

    // The subscriber first, then the publisher first (it waits for a subscriber).
    for base_first in [true, false] {
        let _ = std::fs::remove_dir_all(dir.join("out/split"));
        let (first, second) =
            if base_first { ("offline-base", "offline-rig") } else { ("offline-rig", "offline-base") };
        let first = spawn(dir, &format!("graphs/split/{first}.toml"));
        std::thread::sleep(Duration::from_millis(1500));
        let second = spawn(dir, &format!("graphs/split/{second}.toml"));
        let mut logs = String::new();
        for (child, side) in [(first, "first"), (second, "second")] {
            let (code, log) = finish(child, Duration::from_secs(240));
            assert_eq!(code, Some(0), "the {side} process (base first: {base_first}):\n{log}");
            logs += &log;
        }
        for name in OUTPUTS {
            let one = std::fs::read(dir.join("out/offline").join(name)).unwrap();
            let split = std::fs::read(dir.join("out/split").join(name)).unwrap();
            let lines = |b: &[u8]| b.iter().filter(|&&c| c == b'\n').count();
            assert!(
                !one.is_empty() && one == split,
                "{name} differs between one process ({} lines) and two ({} lines; base first: {base_first}):\n{logs}",
                lines(&one),
                lines(&split)
            );
        }
    }
}

/// A small simulated rig publishing its pairs and true poses, and recording
/// the same into `rig.mcap` (raw images), which the Python reader checks against.
fn python_rig(port: u16) -> String {
    format!(
        "[nodes.sim]\nop = \"sim.rig\"\nscenario = \"parking-loop\"\nwidth = 64\nheight = 48\nduration_s = 0.5\n\
         [nodes.rec]\nop = \"mcap.record\"\npath = \"rig.mcap\"\nimages = \"raw\"\n\
         inputs.stereo = \"sim.stereo\"\ninputs.truth = \"sim.truth\"\n\
         [nodes.link]\nop = \"zenoh.publish\"\nprefix = \"flow/test\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\n\
         wait_for_subscriber_s = 30.0\ninputs.stereo = \"sim.stereo\"\ninputs.truth = \"sim.truth\"\n"
    )
}

#[test]
fn zenohs_python_client_decodes_the_images_and_poses_flow_publishes() {
    if !python_has("zenoh, foxglove_schemas_protobuf, mcap_protobuf", "eclipse-zenoh foxglove-schemas-protobuf") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(2);
    std::fs::write(dir.path().join("rig.toml"), python_rig(port)).unwrap();
    let python = Command::new("python3")
        .arg(root().join("tests/zenoh/subscribe.py"))
        .args([format!("tcp/127.0.0.1:{port}"), "flow/test".into(), "60".into()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rig = flow_in(dir.path(), &["run", "--quiet", "rig.toml"]);
    assert!(rig.status.success(), "{}", stderr(&rig));
    let output = python.wait_with_output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let samples: Vec<Value> =
        String::from_utf8(output.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let on = |key: &str| -> Vec<&Value> { samples.iter().filter(|s| s["key"] == key).collect() };

    // What the official MCAP reader finds in the rig's own recording of the same messages.
    let recorded: Vec<Value> =
        serde_json::from_str(&common::python("dump_mcap.py", &[&dir.path().join("rig.mcap")])).unwrap();
    let topic = |name: &str| -> Vec<&Value> { recorded.iter().filter(|m| m["topic"] == name).collect() };
    let (left, right, poses) = (on("flow/test/stereo/left"), on("flow/test/stereo/right"), on("flow/test/truth"));
    assert_eq!((left.len(), right.len(), poses.len()), (15, 15, 15), "every pair and pose arrived");
    for (i, (sample, image)) in left.iter().zip(topic("/camera/left/image")).enumerate() {
        assert_eq!(sample["encoding"], "application/protobuf;foxglove.RawImage");
        assert_eq!(sample["envelope"]["seq"], i as u64);
        assert_eq!(sample["envelope"]["half"], "left");
        let payload = &sample["payload"];
        assert_eq!((payload["width"].as_u64(), payload["height"].as_u64()), (Some(64), Some(48)));
        assert_eq!(payload["encoding"], image["fields"]["encoding"]);
        assert_eq!(payload["data"], image["fields"]["data"], "pair {i}: the pixels are the recorded ones");
        assert_eq!(payload["stamp_ns"], sample["envelope"]["stamp_ns"]);
    }
    for (i, (sample, right)) in right.iter().zip(topic("/camera/right/image")).enumerate() {
        assert_eq!(sample["payload"]["data"], right["fields"]["data"], "pair {i}'s right image");
        assert_eq!(sample["envelope"]["skew_ns"], left[i]["envelope"]["skew_ns"]);
    }
    for (sample, pose) in poses.iter().zip(topic("/ground_truth/pose")) {
        assert_eq!(sample["encoding"], "application/protobuf;foxglove.PoseInFrame");
        let fields = &pose["fields"]["pose"];
        let position: Vec<f64> =
            ["x", "y", "z"].iter().map(|k| fields["position"][k].as_f64().unwrap_or(0.0)).collect();
        let orientation: Vec<f64> =
            ["x", "y", "z", "w"].iter().map(|k| fields["orientation"][k].as_f64().unwrap_or(0.0)).collect();
        assert_eq!(sample["payload"]["position"], serde_json::json!(position));
        assert_eq!(sample["payload"]["orientation"], serde_json::json!(orientation));
        assert_eq!(sample["payload"]["frame_id"], pose["fields"]["frame_id"]);
        assert_eq!(sample["envelope"]["exact"]["kind"], "pose", "the exact pose rides along for flow");
    }
    // The end is announced until acknowledged: at least once, always the same.
    let end = on("flow/test/end");
    assert!(!end.is_empty() && end.iter().all(|e| e["payload"] == end[0]["payload"]));
    assert_eq!(end[0]["payload"]["sent"], serde_json::json!({"stereo": 15, "truth": 15}));
}

/// A live rig: simulated cameras (host clock) recorded in place and published.
fn live_rig(port: u16, seconds: f64, recording: &str) -> String {
    format!(
        "[nodes.cams]\nop = \"test.cameras\"\nwidth = 160\nheight = 120\nfps = 20.0\nduration_s = {seconds:?}\n\
         [nodes.rec]\nop = \"mcap.record\"\npath = \"{recording}\"\nimages = \"raw\"\nin_place = true\nchunk_kib = 64\n\
         inputs.stereo = \"cams.stereo\"\n\
         [nodes.link]\nop = \"zenoh.publish\"\nprefix = \"flow/live\"\nlisten = [\"tcp/127.0.0.1:{port}\"]\n\
         inputs.stereo = \"cams.stereo\"\n"
    )
}

/// The base of a live rig: every pair and the link's statuses into `base.json`.
fn live_base(port: u16) -> String {
    format!(
        "[nodes.link]\nop = \"zenoh.subscribe\"\nprefix = \"flow/live\"\nconnect = [\"tcp/127.0.0.1:{port}\"]\n\
         gone_after_s = 15.0\n\
         [nodes.log]\nop = \"debug.json\"\npath = \"base.json\"\ninputs.in0 = \"link.stereo\"\ninputs.in1 = \"link.status\"\n"
    )
}

/// A live rig sending for `seconds` (0: until stopped) as `rig.toml` and its base as `base.toml`, on `port`.
fn live_graphs(dir: &Path, port: u16, seconds: f64) {
    std::fs::write(dir.join("base.toml"), live_base(port)).unwrap();
    std::fs::write(dir.join("rig.toml"), live_rig(port, seconds, "rig.mcap")).unwrap();
}

/// The pairs and the last status `base.json` holds.
fn base_log(dir: &Path) -> (usize, Value) {
    let records: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(dir.join("base.json")).unwrap()).unwrap();
    let pairs = records.iter().filter(|r| r["input"] == "in0").count();
    let status = records.iter().rev().find(|r| r["input"] == "in1").expect("a status")["value"]["json"].clone();
    (pairs, status)
}

/// The pairs a recording holds, by `flow mcap-info` (which reads a file cut short up to its last chunk).
fn recorded_pairs(dir: &Path, name: &str) -> u64 {
    let info = flow_in(dir, &["mcap-info", name]);
    assert!(info.status.success(), "{name} does not open: {}", stderr(&info));
    let text = common::stdout(&info);
    let row = text.lines().find(|l| l.contains("/camera/left/image")).unwrap_or_else(|| panic!("no images:\n{text}"));
    let cells: Vec<&str> = row.split_whitespace().collect();
    cells[4].parse().unwrap_or_else(|_| panic!("{row}"))
}

#[test]
fn a_publisher_killed_and_restarted_is_a_new_publisher_and_its_recording_replays() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let port = test_port(3);
    std::fs::write(dir.join("base.toml"), live_base(port)).unwrap();
    std::fs::write(dir.join("rig1.toml"), live_rig(port, 0.0, "rig1.mcap")).unwrap();
    std::fs::write(dir.join("rig2.toml"), live_rig(port, 2.0, "rig2.mcap")).unwrap();
    let base = spawn(dir, "base.toml");
    let rig = spawn(dir, "rig1.toml");
    std::thread::sleep(Duration::from_secs(4));
    signal(&rig, libc::SIGKILL);
    finish(rig, Duration::from_secs(10));
    let rig = spawn(dir, "rig2.toml");
    let (code, log) = finish(rig, Duration::from_secs(60));
    assert_eq!(code, Some(0), "{log}");
    // The base ends once the second publisher announces its end and the first has been gone 15 s.
    let (code, log) = finish(base, Duration::from_secs(60));
    assert_eq!(code, Some(0), "{log}");
    let (pairs, status) = base_log(dir);
    assert_eq!(status["publishers"], 2, "{status}");
    assert_eq!(status["ended"], 1, "{status}");
    assert_eq!(status["received"].as_u64(), Some(pairs as u64), "{status}");
    assert_eq!(status["out_of_order"], 0, "the second run's stamps follow the first's: {status}");
    // The killed rig's recording replays up to its last chunk; the second is complete.
    assert!(recorded_pairs(dir, "rig1.mcap") > 0);
    let second = recorded_pairs(dir, "rig2.mcap");
    assert!((35..=41).contains(&second), "2 s at 20 fps: {second}");
    assert!(pairs as u64 > second, "the base got pairs of both runs: {pairs}");
}

#[test]
fn a_stalled_subscriber_neither_hangs_the_rig_nor_loses_count_of_what_it_missed() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    live_graphs(dir, test_port(4), 6.0);
    let base = spawn(dir, "base.toml");
    std::thread::sleep(Duration::from_millis(1500));
    let rig = spawn(dir, "rig.toml");
    std::thread::sleep(Duration::from_secs(2));
    signal(&base, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(3));
    signal(&base, libc::SIGCONT);
    let (code, log) = finish(rig, Duration::from_secs(60));
    assert_eq!(code, Some(0), "the rig finished on time while its subscriber was stalled:\n{log}");
    let (code, log) = finish(base, Duration::from_secs(60));
    assert_eq!(code, Some(0), "{log}");
    let recorded = recorded_pairs(dir, "rig.mcap");
    assert!((110..=121).contains(&recorded), "the rig recorded every pair (6 s at 20 fps): {recorded}");
    let (pairs, status) = base_log(dir);
    let count = |key: &str| status[key].as_u64().unwrap();
    assert_eq!(count("received"), pairs as u64, "{status}");
    assert_eq!(count("ended"), 1, "{status}");
    // Every pair the rig published is either received or counted as missed.
    let accounted = ["received", "lost", "incomplete_pairs", "before_joining"].iter().map(|k| count(k)).sum::<u64>();
    assert_eq!(accounted, count("announced"), "{status}");
    assert_eq!(count("announced"), recorded, "the rig published what it recorded: {status}");
    assert!(pairs > 0, "{status}");
}

#[test]
fn a_stalled_publisher_does_not_hold_its_subscriber_past_a_stop() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    live_graphs(dir, test_port(5), 0.0);
    let rig = spawn(dir, "rig.toml");
    let base = spawn(dir, "base.toml");
    std::thread::sleep(Duration::from_secs(3));
    signal(&rig, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(1));
    // Ctrl-C on the base while its publisher is frozen: it stops in order, its file complete.
    signal(&base, libc::SIGINT);
    let (code, log) = finish(base, Duration::from_secs(20));
    assert_eq!(code, Some(130), "{log}");
    let (pairs, status) = base_log(dir);
    assert!(pairs > 0, "{status}");
    signal(&rig, libc::SIGCONT);
    signal(&rig, libc::SIGINT);
    let (code, log) = finish(rig, Duration::from_secs(20));
    assert_eq!(code, Some(130), "{log}");
    assert!(recorded_pairs(dir, "rig.mcap") > 0);
}

#[test]
fn bad_zenoh_settings_are_explained_before_anything_opens() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("g.toml"),
        "[nodes.link]\nop = \"zenoh.subscribe\"\nprefix = \"flow/*\"\nconnect = [\"localhost:7447\"]\n\
         [nodes.log]\nop = \"debug.json\"\npath = \"o.json\"\ninputs.in0 = \"link.gps\"\n",
    )
    .unwrap();
    let output = flow_in(dir.path(), &["check", "g.toml"]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(text.contains("`flow/*` is not a key prefix"), "{text}");
    assert!(text.contains("`localhost:7447` is not a Zenoh endpoint"), "{text}");
}

#[test]
fn the_shipped_split_graphs_check() {
    // Beside the data scripts/demo makes (a fresh checkout has none): a second of it will do.
    let dir = tempfile::tempdir().unwrap();
    let sim = ["sim", "parking-loop", "--seconds", "1", "--width", "64", "--height", "48", "-q"];
    let output =
        flow_in(dir.path(), &[&sim[..], &["--calibration", "data/sample-rig.yaml", "-o", "data/sample.mcap"]].concat());
    assert!(output.status.success(), "{}", stderr(&output));
    std::fs::create_dir_all(dir.path().join("graphs/split")).unwrap();
    for graph in ["offline-rig", "offline-base", "base"] {
        let path = format!("graphs/split/{graph}.toml");
        std::fs::copy(root().join(&path), dir.path().join(&path)).unwrap();
        let output = flow_in(dir.path(), &["check", &path]);
        assert!(output.status.success(), "{graph}: {}", stderr(&output));
    }
}
