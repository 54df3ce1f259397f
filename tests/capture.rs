//! Live stereo capture, tested without cameras: `test.cameras` feeds the
//! same capture threads, decoding and pairing as `v4l2.stereo` with
//! simulated cameras that jitter, lag, drop frames and get unplugged. The
//! shipped recording and live graphs run with them in place of the V4L2
//! source. One test needs a real rig and is ignored (see its doc).

mod common;

use std::io::Write;
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::{connect, flow_in, root, stderr, stdout, test_port};
use serde_json::Value;

fn run(dir: &Path, graph: &str, args: &[&str]) -> Output {
    std::fs::write(dir.join("graph.toml"), graph).unwrap();
    let mut all = vec!["run", "--quiet"];
    all.extend_from_slice(args);
    all.push("graph.toml");
    flow_in(dir, &all)
}

/// The records debug.json wrote for one input.
fn records(dir: &Path, file: &str, input: &str) -> Vec<Value> {
    let all: Vec<Value> = serde_json::from_str(&std::fs::read_to_string(dir.join(file)).unwrap()).unwrap();
    all.into_iter().filter(|r| r["input"] == input).map(|r| r["value"].clone()).collect()
}

/// The last flow.CameraStatus among `records`.
fn last_status(records: &[Value]) -> Value {
    records.last().expect("a status message")["json"].clone()
}

fn skews_ms(pairs: &[Value]) -> Vec<f64> {
    pairs.iter().map(|p| p["skew_ns"].as_f64().unwrap() / 1e6).collect()
}

/// The official Python reader's summary of an MCAP file, where it is installed.
fn python_summary(path: &Path) -> Option<Value> {
    let output = Command::new("python3").arg(root().join("tests/mcap/read_mcap.py")).arg(path).output().ok()?;
    if !output.status.success() {
        let why = String::from_utf8_lossy(&output.stderr);
        assert!(why.contains("ModuleNotFoundError"), "the Python reader refused {}: {why}", path.display());
        eprintln!("skipped the Python check: pip install mcap mcap-protobuf-support");
        return None;
    }
    Some(serde_json::from_slice(&output.stdout).unwrap())
}

#[test]
fn pairs_are_made_by_capture_time_despite_jitter_latency_and_drops() {
    let dir = tempfile::tempdir().unwrap();
    // Frames reach the host up to 15 ms late at random: pairing by arrival
    // would scatter the skew by that much; by capture time it stays 6 ± 2 ms.
    let graph = r#"
[nodes.cams]
op = "test.cameras"
duration_s = 4.0
offset_ms = 6.0
jitter_ms = 1.0
latency_ms = 15.0
left_drop_every = 25
right_drop_every = 17
on_skew = "flag"
[nodes.rec]
op = "mcap.record"
path = "rec.mcap"
images = "raw"
inputs.stereo = "cams.stereo"
[nodes.log]
op = "debug.json"
path = "log.json"
inputs.in0 = { from = "cams.stereo", capacity = 64 }
inputs.in1 = { from = "cams.status", capacity = 64 }
"#;
    let output = run(dir.path(), graph, &[]);
    assert!(output.status.success(), "{}", stderr(&output));
    let pairs = records(dir.path(), "log.json", "in0");
    let skews = skews_ms(&pairs);
    assert!(skews.iter().all(|s| (s - 6.0).abs() <= 2.5), "skews {skews:?}");
    let status = last_status(&records(dir.path(), "log.json", "in1"));
    let (left, right) = (&status["left"], &status["right"]);
    // 4 s at 30 fps: 120 frames each, less the drivers' losses, which show as sequence gaps.
    let frames = |c: &Value| c["frames"].as_u64().unwrap();
    assert!((115..=122).contains(&(frames(left) + left["driver_dropped"].as_u64().unwrap())), "{status}");
    assert!(left["driver_dropped"].as_u64().unwrap() >= 4, "{status}");
    assert!(right["driver_dropped"].as_u64().unwrap() >= 6, "{status}");
    // Each lost frame leaves the other camera's frame unpaired; all others pair.
    let paired = status["pairs"].as_u64().unwrap();
    assert_eq!(paired, pairs.len() as u64);
    assert!(paired + left["unpaired"].as_u64().unwrap() + 1 >= frames(left), "{status}");
    assert!(right["unpaired"].as_u64().unwrap() >= 3, "{status}");
    assert_eq!(left["capture_dropped"], 0, "nothing waits on this graph: {status}");
    // The recording holds every pair, and the official reader opens it.
    if let Some(summary) = python_summary(&dir.path().join("rec.mcap")) {
        for topic in ["/camera/left/image", "/camera/right/image"] {
            assert_eq!(summary["topics"][topic]["count"].as_u64(), Some(paired), "{topic}: {summary}");
        }
        assert_eq!(summary["topics"]["/camera/left/image"]["first"]["width"], 320);
    }
}

#[test]
fn a_one_device_stereo_camera_gives_pairs_without_skew() {
    for (layout, format) in [("side-by-side", "MJPG"), ("top-bottom", "YUYV")] {
        let dir = tempfile::tempdir().unwrap();
        let graph = format!(
            "[nodes.cams]\nop = \"test.cameras\"\nlayout = \"{layout}\"\nformat = \"{format}\"\nduration_s = 2.0\n\
             [nodes.log]\nop = \"debug.json\"\npath = \"log.json\"\n\
             inputs.in0 = {{ from = \"cams.stereo\", capacity = 64 }}\ninputs.in1 = {{ from = \"cams.status\", capacity = 64 }}\n"
        );
        let output = run(dir.path(), &graph, &[]);
        assert!(output.status.success(), "{layout}: {}", stderr(&output));
        let pairs = records(dir.path(), "log.json", "in0");
        assert!(pairs.len() >= 50, "{layout}: 2 s at 30 fps gave {} pairs", pairs.len());
        assert!(skews_ms(&pairs).iter().all(|s| *s == 0.0), "{layout}: both views are one exposure");
        let pair = &pairs[10];
        assert_eq!(
            (pair["left"]["width"].as_u64(), pair["left"]["height"].as_u64()),
            (Some(320), Some(240)),
            "{layout}"
        );
        assert_eq!(pair["right"]["width"], 320, "{layout}");
        assert_ne!(pair["left"]["digest"], pair["right"]["digest"], "{layout}: the views differ (disparity)");
        let status = last_status(&records(dir.path(), "log.json", "in1"));
        assert_eq!(status["left"]["frames"], status["right"]["frames"], "{layout}: one device: {status}");
        assert_eq!(status["pairs"].as_u64(), Some(pairs.len() as u64), "{layout}: every frame pairs: {status}");
    }
}

#[test]
fn v4l2_cameras_are_two_devices_or_one_with_a_layout() {
    let dir = tempfile::tempdir().unwrap();
    let graph = "[nodes.both]\nop = \"v4l2.stereo\"\nleft = \"video0\"\nlayout = \"side-by-side\"\n\
                 [nodes.half]\nop = \"v4l2.stereo\"\nleft = \"video0\"\n\
                 [nodes.log]\nop = \"debug.json\"\npath = \"log.json\"\ninputs.in0 = \"both.stereo\"\ninputs.in1 = \"half.stereo\"\n";
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = flow_in(dir.path(), &["check", "g.toml"]);
    assert!(!output.status.success());
    let text = stderr(&output);
    assert!(text.contains("a `layout` needs the one `device`"), "{text}");
    assert!(text.contains("drop `left` and `right`"), "{text}");
    assert!(text.contains("give the right camera"), "{text}");
}

#[test]
fn pairs_over_the_skew_limit_are_dropped_or_flagged() {
    let dir = tempfile::tempdir().unwrap();
    // The right camera's clock runs 5% fast: the phase sweeps a whole frame every 20 frames.
    let cameras = |policy: &str| {
        format!(
            "op = \"test.cameras\"\nformat = \"YUYV\"\nduration_s = 3.0\ndrift_ppm = 50000.0\nmax_skew_ms = 8.0\non_skew = \"{policy}\"\n"
        )
    };
    let graph = format!(
        "[nodes.dropping]\n{}[nodes.flagging]\n{}[nodes.log]\nop = \"debug.json\"\npath = \"log.json\"\n\
         inputs.in0 = {{ from = \"dropping.stereo\", capacity = 128 }}\ninputs.in1 = {{ from = \"flagging.stereo\", capacity = 128 }}\n\
         inputs.in2 = {{ from = \"dropping.status\", capacity = 64 }}\ninputs.in3 = {{ from = \"flagging.status\", capacity = 64 }}\n",
        cameras("drop"),
        cameras("flag")
    );
    let output = run(dir.path(), &graph, &[]);
    assert!(output.status.success(), "{}", stderr(&output));
    let dropped = skews_ms(&records(dir.path(), "log.json", "in0"));
    let flagged = skews_ms(&records(dir.path(), "log.json", "in1"));
    assert!(dropped.iter().all(|s| s.abs() <= 8.0), "{dropped:?}");
    assert!(flagged.iter().any(|s| s.abs() > 8.0), "{flagged:?}");
    assert!(flagged.iter().all(|s| s.abs() <= 17.5), "always the nearest frame: {flagged:?}");
    let over = |input: &str| last_status(&records(dir.path(), "log.json", input))["over_skew_limit"].as_u64().unwrap();
    assert!(over("in2") > 10, "the sweep crosses the limit often");
    let (kept_and_over, flagged) = (dropped.len() as i64 + over("in2") as i64, flagged.len() as i64);
    assert!((kept_and_over - flagged).abs() <= 3, "same cameras, about the same pairs: {kept_and_over} vs {flagged}");
}

#[test]
fn an_unplugged_camera_ends_the_run_with_an_error_and_the_recording_stays_valid() {
    let dir = tempfile::tempdir().unwrap();
    let graph = r#"
[nodes.cams]
op = "test.cameras"
unplug_after_s = 1.5
[nodes.rec]
op = "mcap.record"
path = "rec.mcap"
inputs.stereo = "cams.stereo"
"#;
    let output = run(dir.path(), graph, &[]);
    assert!(!output.status.success(), "an unplugged camera is an error");
    let message = stderr(&output);
    assert!(message.contains("camera `fake-right` is gone"), "{message}");
    assert!(message.contains("stays valid"), "{message}");
    let pairs: u64 = message.split("; the ").nth(1).and_then(|s| s.split(' ').next()).unwrap().parse().unwrap();
    assert!((35..=47).contains(&pairs), "1.5 s at 30 fps: {pairs} pairs");
    let info = flow_in(dir.path(), &["mcap-info", "rec.mcap"]);
    assert!(info.status.success(), "{}", stderr(&info));
    assert!(!stdout(&info).contains("damage"), "{}", stdout(&info));
    if let Some(summary) = python_summary(&dir.path().join("rec.mcap")) {
        assert_eq!(summary["topics"]["/camera/left/image"]["count"].as_u64(), Some(pairs), "{summary}");
        assert_eq!(summary["topics"]["/camera/left/image"]["first"]["format"], "png");
    }
}

#[test]
fn a_slow_consumer_costs_counted_drops_never_a_stalled_camera() {
    let dir = tempfile::tempdir().unwrap();
    // One rig feeds a consumer that drops what it cannot take; the other one
    // that blocks. Either way each camera delivers all its 90 frames.
    let graph = r#"
[nodes.a]
op = "test.cameras"
duration_s = 3.0
[nodes.b]
op = "test.cameras"
duration_s = 3.0
[nodes.slow_a]
op = "debug.slow"
delay_ms = 150.0
inputs.in = { from = "a.stereo", capacity = 2, policy = "drop-oldest" }
[nodes.slow_b]
op = "debug.slow"
delay_ms = 150.0
inputs.in = { from = "b.stereo", capacity = 2, policy = "block" }
[nodes.log]
op = "debug.json"
path = "log.json"
inputs.in0 = { from = "a.status", capacity = 64 }
inputs.in1 = { from = "b.status", capacity = 64 }
"#;
    let output = run(dir.path(), graph, &["--metrics", "metrics.json", "--workers", "2"]);
    assert!(output.status.success(), "{}", stderr(&output));
    for input in ["in0", "in1"] {
        let status = last_status(&records(dir.path(), "log.json", input));
        for side in ["left", "right"] {
            let frames = status[side]["frames"].as_u64().unwrap();
            assert!(frames >= 85, "{input} {side}: the camera kept its rate: {status}");
        }
        if input == "in1" {
            // Blocked downstream: the frames are dropped at capture, counted.
            assert!(status["left"]["capture_dropped"].as_u64().unwrap() > 30, "{status}");
        }
    }
    let metrics: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap()).unwrap();
    let edge = metrics["edges"].as_array().unwrap().iter().find(|e| e["from"] == "a.stereo").unwrap().clone();
    assert!(edge["dropped"].as_u64().unwrap() > 30, "{edge}");
}

/// A phone that streams a still orientation at 50 Hz and a fix a second for `seconds`.
fn phone(port: u16, seconds: f64) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let mut stream = connect(port);
        phone_samples(seconds, |line| writeln!(stream, "{line}").is_ok());
    })
}

/// A phone as `phone.web`'s page is one: the same lines, one per WebSocket message.
fn web_phone(port: u16, seconds: f64) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let stream = connect(port);
        let (mut socket, _) = tungstenite::client(format!("ws://127.0.0.1:{port}/ws"), stream).expect("the upgrade");
        phone_samples(seconds, |line| socket.send(tungstenite::Message::text(line)).is_ok());
    })
}

/// A rotation vector every 20 ms and a fix every second, for `seconds`, each line to `send`.
fn phone_samples(seconds: f64, mut send: impl FnMut(String) -> bool) {
    let t0 = Instant::now();
    let mut i = 0u64;
    while t0.elapsed().as_secs_f64() < seconds {
        let t = t0.elapsed().as_nanos();
        let _ = send(format!(r#"{{"type":"rotation_vector","t":{t},"values":[0.5,-0.5,0.5,0.5],"accuracy":0.05}}"#));
        if i % 50 == 0 {
            let _ = send(format!(r#"{{"type":"gps","t":{t},"lat":-29.72,"lon":-53.71,"alt":95.0,"accuracy":4.0}}"#));
        }
        i += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A shipped graph with test.cameras in place of its V4L2 cameras and the phone on `port`, ending on its own.
fn with_fake_rig(graph: &str, port: u16, seconds: f64) -> String {
    let text = std::fs::read_to_string(root().join("graphs").join(graph)).unwrap();
    let start = text.find("[nodes.cams]").expect("a cams node");
    let end = start + 1 + text[start + 1..].find("\n[").expect("a node after cams");
    let cams = &text[start..end];
    assert!(cams.contains("op = \"v4l2.stereo\""), "{graph}: {cams}");
    let fake = format!("[nodes.cams]\nop = \"test.cameras\"\nduration_s = {seconds}\n");
    // The live view on any free port, so parallel tests do not collide on 8765.
    text.replace(cams, &fake)
        .replace("port = 5555", &format!("port = {port}\nidle_exit_s = 1.0"))
        // phone.web on this machine only, its certificate kept with the test.
        .replace("port = 8443", &format!("port = {port}\nidle_exit_s = 1.0\ncertificate_dir = \"cert\""))
        .replace("bind = \"0.0.0.0\"", "bind = \"127.0.0.1\"")
        .replace("op = \"foxglove.live\"", "op = \"foxglove.live\"\nport = 0")
}

#[test]
fn the_recording_graph_records_cameras_and_phone() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("graphs")).unwrap();
    let port = test_port(2);
    std::fs::write(dir.path().join("graphs/record.toml"), with_fake_rig("record.toml", port, 3.0)).unwrap();
    let sender = phone(port, 3.0);
    let output = flow_in(dir.path(), &["run", "--quiet", "graphs/record.toml"]);
    sender.join().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let recording = dir.path().join("recordings/run.mcap");
    let info = stdout(&flow_in(dir.path(), &["mcap-info", recording.to_str().unwrap()]));
    for topic in ["/camera/left/image", "/camera/right/image", "/phone/rotation_vector", "/phone/gps"] {
        assert!(info.contains(topic), "{topic} recorded: {info}");
    }
    let status: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("recordings/run-status.json")).unwrap()).unwrap();
    assert!(status.iter().any(|r| r["value"]["json"]["event"] == "clock"), "the phone's clock offset is logged");
    if let Some(summary) = python_summary(&recording) {
        let pairs = summary["topics"]["/camera/left/image"]["count"].as_u64().unwrap();
        assert!(pairs >= 80, "3 s at 30 fps, every pair kept: {pairs}");
    }
}

#[test]
fn the_live_graph_runs_the_pipeline_and_reports_latency() {
    let dir = tempfile::tempdir().unwrap();
    for folder in ["graphs", "data"] {
        std::fs::create_dir_all(dir.path().join(folder)).unwrap();
    }
    // A calibration for 320x240 cameras (the simulator's rig, scaled to the fake cameras' size).
    let sim = flow_in(
        dir.path(),
        &[
            "sim",
            "parking-loop",
            "--seconds",
            "0.2",
            "--width",
            "320",
            "--height",
            "240",
            "--calibration",
            "data/rig.yaml",
            "-o",
            "sim.mcap",
            "-q",
        ],
    );
    assert!(sim.status.success(), "{}", stderr(&sim));
    let port = test_port(3);
    std::fs::write(dir.path().join("graphs/live.toml"), with_fake_rig("live.toml", port, 4.0)).unwrap();
    let sender = web_phone(port, 4.0);
    let output = flow_in(dir.path(), &["run", "--quiet", "--metrics", "metrics.json", "graphs/live.toml"]);
    sender.join().unwrap();
    assert!(output.status.success(), "{}", stderr(&output));
    let poses = std::fs::read_to_string(dir.path().join("out/live/vo.tum")).unwrap();
    assert!(poses.lines().filter(|l| !l.starts_with('#')).count() > 10, "VO ran live: {poses}");
    let metrics: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap()).unwrap();
    let node = |name: &str| metrics["nodes"].as_array().unwrap().iter().find(|n| n["name"] == name).unwrap().clone();
    let latency = node("vo_trajectory")["latency"]["p50_us"].as_f64().unwrap();
    assert!(latency > 0.0, "capture-to-sink latency is measured");
    assert!(node("rec")["messages_in"].as_u64().unwrap() >= 100, "the recording gets every pair and sample");
}

/// Needs two V4L2 cameras: `FLOW_LEFT=/dev/v4l/by-id/... FLOW_RIGHT=... cargo test --test capture -- --ignored`
/// (defaults /dev/video0 and /dev/video2, 640x480 MJPG at 30 fps).
#[test]
#[ignore = "needs two USB cameras"]
fn a_real_stereo_rig_captures_synchronised_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let left = std::env::var("FLOW_LEFT").unwrap_or_else(|_| "/dev/video0".into());
    let right = std::env::var("FLOW_RIGHT").unwrap_or_else(|_| "/dev/video2".into());
    let graph = format!(
        "[nodes.cams]\nop = \"v4l2.stereo\"\nleft = {left:?}\nright = {right:?}\nwidth = 640\nheight = 480\non_skew = \"flag\"\n\
         [nodes.log]\nop = \"debug.json\"\npath = \"log.json\"\ninputs.in0 = {{ from = \"cams.stereo\", capacity = 256 }}\n\
         inputs.in1 = {{ from = \"cams.status\", capacity = 64 }}\n"
    );
    std::fs::write(dir.path().join("graph.toml"), graph).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "graph.toml"])
        .current_dir(dir.path())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(5));
    // Ctrl-C, as a user ends a capture.
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    assert_eq!(child.wait().unwrap().code(), Some(130));
    let pairs = records(dir.path(), "log.json", "in0");
    assert!(pairs.len() >= 60, "{} pairs in 5 s", pairs.len());
    assert!(skews_ms(&pairs).iter().all(|s| s.abs() <= 17.0), "nearest frames are under half a period apart");
    assert_eq!(pairs[0]["left"]["width"], 640);
}

#[test]
fn flow_devices_lists_cameras_or_says_how_to_get_them_listed() {
    let output = flow_in(&root(), &["devices"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stdout(&output);
    let any =
        std::fs::read_dir("/dev").unwrap().flatten().any(|e| e.file_name().to_string_lossy().starts_with("video"));
    if any {
        assert!(text.contains("/dev/video"), "{text}");
    } else {
        assert!(text.contains("No V4L2 devices") && text.contains("video` group"), "{text}");
    }
}
