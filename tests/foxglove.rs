//! What Foxglove shows: recordings checked against its conventions with
//! the official `mcap` reader (the transform tree, camera calibrations,
//! poses' axes, radians, the clock), and `foxglove.live` checked with
//! Foxglove's own WebSocket client from npm.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use common::{flow_in, python, python_mcap, root, stderr, test_port};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde_json::Value;

/// Simulates a short walk with a calibration into `dir` (walk.mcap, rig.yaml).
fn simulate(dir: &Path, seconds: &str) {
    common::simulate(dir, "parking-loop", seconds, (320, 180), &[]);
}

/// Replay → rectify → VO → fusion, recorded: rectified pairs, VO and fused
/// poses, fixes and truth into `out.mcap`, raw pairs with the calibration
/// file into `raw.mcap`.
const PIPELINE: &str = r#"
[nodes.replay]
op = "mcap.replay"
path = "walk.mcap"
[nodes.rectify]
op = "rectify"
calibration = "rig.yaml"
inputs.stereo = "replay.stereo"
[nodes.vo]
op = "vo.stereo"
inputs.stereo = "rectify.stereo"
[nodes.fusion]
op = "fusion"
mode = "weighted"
phone_clock_offset_ms = 180.0
mount_pitch_deg = 3.0
origin = [-29.7196, -53.7148, 95.0]
start_enu_m = [0.0, 0.0, 1.5]
date = "2026-06-01"
inputs.motion = "vo.motion"
inputs.orientation = "replay.orientation"
inputs.gps = "replay.gps"
# Fusion holds frames back for the phone: the recorder's other inputs wait meanwhile.
[nodes.rec]
op = "mcap.record"
path = "out.mcap"
images = "jpeg"
inputs.stereo = { from = "rectify.stereo", capacity = 64 }
inputs.vo = { from = "vo.pose", capacity = 64 }
inputs.pose = "fusion.pose"
inputs.fused_fix = "fusion.fix"
inputs.gps = { from = "replay.gps", capacity = 64 }
inputs.truth = { from = "replay.truth", capacity = 64 }
[nodes.raw]
op = "mcap.record"
path = "raw.mcap"
calibration = "rig.yaml"
inputs.stereo = "replay.stereo"
[nodes.truth_in]
op = "trajectory.write"
path = "truth_in.tum"
inputs.pose = "replay.truth"
"#;

fn check(file: &Path, calibration: Option<&Path>) -> Value {
    let mut args = vec![file];
    args.extend(calibration);
    serde_json::from_str(&python("check_foxglove.py", &args)).unwrap()
}

fn numbers(value: &Value) -> Vec<f64> {
    value.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()
}

fn assert_close(a: &[f64], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: {a:?} vs {b:?}");
    assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9), "{what}: {a:?} vs {b:?}");
}

#[test]
fn recordings_follow_foxglove_conventions() {
    if !python_mcap() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), "4");
    std::fs::write(dir.path().join("g.toml"), PIPELINE).unwrap();
    let run = flow_in(dir.path(), &["run", "-q", "g.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let calibration = dir.path().join("rig.yaml");
    let out = check(&dir.path().join("out.mcap"), Some(&calibration));

    // Every frame a message names hangs off `enu`.
    assert_eq!(out["unreachable"], serde_json::json!([]), "frames: {}", out["frames"]);
    for edge in [["enu", "odom"], ["odom", "base"], ["base", "camera_left"], ["base", "camera_right"]] {
        assert!(out["tree"].as_array().unwrap().contains(&serde_json::json!(edge)), "{edge:?} in {}", out["tree"]);
    }
    assert_eq!(out["late_publish"], 0, "publish_time is never after log_time");

    // Rectified pairs: K and P are the rectification's, no distortion, no rotation.
    let opencv = &out["opencv"];
    let left = &out["calibrations"]["/camera/left/camera_info"];
    let right = &out["calibrations"]["/camera/right/camera_info"];
    assert_close(&numbers(&left["P"]), &numbers(&opencv["P1"]), "left P");
    assert_close(&numbers(&right["P"]), &numbers(&opencv["P2"]), "right P");
    let p1 = numbers(&opencv["P1"]);
    assert_close(&numbers(&left["K"]), &[p1[0], p1[1], p1[2], p1[4], p1[5], p1[6], 0.0, 0.0, 1.0], "left K");
    assert_eq!(left["D"], serde_json::json!([]));
    assert_eq!((left["width"].as_u64(), left["frame_id"].as_str()), (Some(320), Some("camera_left")));
    assert_eq!(right["frame_id"], "camera_right");

    // Raw pairs with the calibration file: camera_info as ROS means it.
    let raw = check(&dir.path().join("raw.mcap"), Some(&calibration));
    for (topic, side) in [("/camera/left/camera_info", "1"), ("/camera/right/camera_info", "2")] {
        let info = &raw["calibrations"][topic];
        for (field, key) in [("K", "M"), ("D", "D"), ("R", "R"), ("P", "P")] {
            assert_close(
                &numbers(&info[field]),
                &numbers(&opencv[format!("{key}{side}")]),
                &format!("{topic} {field}"),
            );
        }
    }
    assert_eq!(raw["late_publish"], 0);

    // Poses are the rig's: its +x (the arrow Foxglove draws) points where it goes.
    assert_eq!(out["channels"]["/pose"]["metadata"]["child_frame_id"], "base");
    let truth = out["poses"]["/ground_truth/pose"].as_array().unwrap();
    let mut checked = 0;
    for pair in truth.windows(10).step_by(10) {
        let at = |p: &Value| Vector3::from_vec(numbers(&p["position"]));
        let moved = at(&pair[9]) - at(&pair[0]);
        if moved.norm() < 0.1 {
            continue;
        }
        let q = numbers(&pair[0]["orientation"]);
        let rotation = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
        let forward = rotation * Vector3::x();
        assert!(forward.dot(&moved.normalize()) > 0.9, "arrow {forward:?} while moving {moved:?}");
        checked += 1;
    }
    assert!(checked >= 3, "the walk moved");
    assert!(out["poses"]["/vo/pose"].as_array().unwrap().iter().all(|p| p["frame_id"] == "odom"));
    assert!(out["poses"]["/pose"].as_array().unwrap().iter().all(|p| p["frame_id"] == "enu"));

    // Headings in radians.
    let headings: Vec<f64> =
        out["fixes"]["/phone/gps"].as_array().unwrap().iter().filter_map(|f| f["heading"].as_f64()).collect();
    assert!(!headings.is_empty() && headings.iter().all(|h| (0.0..=std::f64::consts::TAU).contains(h)), "{headings:?}");
    assert!(!out["fixes"]["/fused/fix"].as_array().unwrap().is_empty(), "the fused track is on the map");

    // Replayed, the recorded truth is the truth that went in (the rig's pose turned back to the camera's).
    let replay = "[nodes.play]\nop = \"mcap.replay\"\npath = \"out.mcap\"\n\
                  [nodes.t]\nop = \"trajectory.write\"\npath = \"truth_out.tum\"\ninputs.pose = \"play.truth\"\n";
    std::fs::write(dir.path().join("replay.toml"), replay).unwrap();
    let run = flow_in(dir.path(), &["run", "-q", "replay.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let read = |name: &str| -> Vec<Vec<f64>> {
        std::fs::read_to_string(dir.path().join(name))
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#'))
            .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
            .collect()
    };
    let (before, after) = (read("truth_in.tum"), read("truth_out.tum"));
    assert_eq!(before.len(), after.len());
    for (a, b) in before.iter().zip(&after) {
        // TUM: stamp, position, then x y z w (a quaternion's sign is free).
        let sign = if a[7] * b[7] < 0.0 { -1.0 } else { 1.0 };
        let b: Vec<f64> = b.iter().enumerate().map(|(i, v)| if i >= 4 { v * sign } else { *v }).collect();
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6), "{a:?} vs {b:?}");
    }
}

#[test]
fn live_recordings_are_on_the_unix_clock_with_their_start_in_utc() {
    if !python_mcap() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let graph = "[nodes.cams]\nop = \"test.cameras\"\nwidth = 64\nheight = 48\nduration_s = 1.0\n\
                 [nodes.rec]\nop = \"mcap.record\"\npath = \"live.mcap\"\ninputs.stereo = \"cams.stereo\"\n";
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let unix_ns = || SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64;
    let before = unix_ns();
    let run = flow_in(dir.path(), &["run", "-q", "g.toml"]);
    let after = unix_ns();
    assert!(run.status.success(), "{}", stderr(&run));
    let out = check(&dir.path().join("live.mcap"), None);
    let range: Vec<u64> = out["log_time"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert!(before <= range[0] && range[1] <= after, "log times {range:?} within the run [{before}, {after}]");
    let recording = &out["metadata"]["flow.recording"];
    assert_eq!(recording["time_base"], "unix");
    let start = recording["start_utc"].as_str().unwrap();
    assert!(start.ends_with('Z') && start.len() == 24, "{start}");
    assert_eq!(out["late_publish"], 0);
}

/// The npm packages the live test's client needs, installed by scripts/setup.
fn node_client() -> Option<std::path::PathBuf> {
    let dir = root().join("tests/foxglove");
    let ok = dir.join("node_modules/@foxglove/ws-protocol").is_dir()
        && Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: node or tests/foxglove/node_modules is missing (scripts/setup runs npm ci there)");
    }
    ok.then_some(dir)
}

/// Runs `graph` (paced at real time) in `dir` with Foxglove's clients, one
/// per entry of `viewers` (its extra flags, e.g. `--stall`), connecting
/// after `delay` and listening for `listen`; what each decoded (the first
/// also writes the raw images it got into `dir`), and flow's log.
fn watch(
    dir: &Path,
    graph: &str,
    port: u16,
    viewers: &[&str],
    delay: Duration,
    listen: Duration,
) -> (Vec<Value>, String) {
    std::fs::write(dir.join("g.toml"), graph).unwrap();
    let client_dir = root().join("tests/foxglove");
    let mut flow = Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "-q", "--speed", "1", "g.toml"])
        .current_dir(dir)
        .env("FLOW_LOG", "info")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(delay);
    let clients: Vec<_> = viewers
        .iter()
        .enumerate()
        .map(|(i, flags)| {
            let mut client = Command::new("node");
            client.arg(client_dir.join("client.mjs")).arg(format!("ws://127.0.0.1:{port}"));
            client.arg(listen.as_millis().to_string());
            if i == 0 {
                client.arg(dir);
            }
            client.args(flags.split_whitespace());
            client.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
        })
        .collect();
    let seen = clients
        .into_iter()
        .map(|client| {
            let client = client.wait_with_output().unwrap();
            assert!(client.status.success(), "client: {}", String::from_utf8_lossy(&client.stderr));
            serde_json::from_slice(&client.stdout).unwrap()
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(60);
    while flow.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "flow did not end");
        std::thread::sleep(Duration::from_millis(50));
    }
    let flow = flow.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&flow.stderr).into_owned();
    assert!(flow.status.success(), "{log}");
    (seen, log)
}

/// The digest `debug.json` gives bytes.
fn digest(bytes: &[u8]) -> String {
    use std::hash::{DefaultHasher, Hasher};
    let mut hasher = DefaultHasher::new();
    hasher.write(bytes);
    format!("{:016x}", hasher.finish())
}

/// The message `debug.json` logged on `input` at `stamp`.
fn logged<'a>(log: &'a [Value], input: &str, stamp: i64) -> &'a Value {
    log.iter()
        .find(|m| m["input"] == input && m["stamp_ns"].as_i64() == Some(stamp))
        .unwrap_or_else(|| panic!("nothing on {input} at {stamp}"))
}

#[test]
fn the_live_view_serves_foxglove_clients() {
    if node_client().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), "3");
    let port = test_port(1);
    let graph = PIPELINE.split("# Fusion holds").next().unwrap().to_string()
        + &format!(
            "[nodes.view]\nop = \"foxglove.live\"\nport = {port}\nimages = \"raw\"\n\
             inputs.stereo = \"rectify.stereo\"\ninputs.vo = \"vo.pose\"\ninputs.fused = \"fusion.pose\"\n\
             inputs.gps = \"replay.gps\"\ninputs.fused_fix = \"fusion.fix\"\ninputs.vo_status = \"vo.status\"\n\
             [nodes.log]\nop = \"debug.json\"\npath = \"sent.json\"\n\
             inputs.in0 = {{ from = \"rectify.stereo\", capacity = 64 }}\ninputs.in1 = \"fusion.pose\"\n"
        );
    // Two viewers at once, each listening until the run ends: both get every
    // channel. How many images a viewer keeps up with depends on the
    // machine's speed, so the second is held to the first.
    let until_end = "--until-close";
    let (viewers, _) =
        watch(dir.path(), &graph, port, &[until_end, until_end], Duration::ZERO, Duration::from_secs(30));
    let images = |viewer: &Value| viewer["topics"]["/camera/left/image"]["count"].as_u64().unwrap_or(0);
    let (first, other) = (images(&viewers[0]), images(&viewers[1]));
    assert!(other > 0 && other * 2 >= first, "the second viewer got {other} images, the first {first}");
    let seen = &viewers[0];
    let log: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("sent.json")).unwrap()).unwrap();
    let topics = &seen["topics"];
    for topic in [
        "/camera/left/image",
        "/camera/right/image",
        "/camera/left/camera_info",
        "/vo/pose",
        "/pose",
        "/fused/fix",
        "/tf",
        "/phone/gps",
        "/vo/status",
        "/flow/metrics",
    ] {
        assert!(topics[topic]["count"].as_u64().unwrap_or(0) > 0, "{topic} in {}", seen["advertised"]);
    }
    assert_eq!(topics["/camera/left/image"]["schema"], "foxglove.RawImage");

    // The last image's pixels are those of the pair flow sent at its stamp.
    let image = &topics["/camera/left/image"]["last"];
    let pixels = std::fs::read(dir.path().join("_camera_left_image.raw")).unwrap();
    let pair = &logged(&log, "in0", image["stamp"].as_i64().unwrap())["value"];
    assert_eq!(image["width"], pair["left"]["width"]);
    assert_eq!(digest(&pixels), pair["left"]["digest"], "the image's pixels");

    // The fused pose is flow's: the rig's, in enu, at the left camera.
    let pose = &topics["/pose"]["last"];
    assert_eq!(pose["frame_id"], "enu");
    let flow_pose = &logged(&log, "in1", pose["stamp"].as_i64().unwrap())["value"];
    assert_close(&numbers(&pose["position"]), &numbers(&flow_pose["translation"]), "position");
    let q = numbers(&flow_pose["rotation_wxyz"]);
    let camera = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    let o = numbers(&pose["orientation"]);
    let rig = UnitQuaternion::from_quaternion(Quaternion::new(o[3], o[0], o[1], o[2]));
    assert!((rig * Vector3::x() - camera * Vector3::z()).norm() < 1e-9, "the rig's x is the camera's optical axis");

    // The tree, with the cameras a baseline apart.
    let tree = &seen["tree"];
    for edge in ["enu>odom", "odom>base", "base>camera_left", "base>camera_right"] {
        assert!(tree[edge].is_object(), "{edge} in {tree}");
    }
    let baseline = Vector3::from_vec(numbers(&tree["base>camera_right"]["translation"])).norm();
    let p = numbers(&topics["/camera/right/camera_info"]["last"]["P"]);
    assert!((baseline - -p[3] / p[0]).abs() < 1e-9, "baseline {baseline} against P {p:?}");

    // Headings in radians; every node's rates.
    let heading = topics["/phone/gps"]["max_heading"].as_f64().unwrap();
    assert!(heading > 0.0 && heading <= std::f64::consts::TAU, "{heading}");
    let metrics = &topics["/flow/metrics"];
    assert!(metrics["last"]["nodes"].as_array().unwrap().iter().any(|n| n["name"] == "vo"), "{metrics}");
    assert!(metrics["max_in_hz"]["vo"].as_f64().unwrap_or(0.0) > 0.0, "{metrics}");
}

#[test]
fn a_viewer_that_connects_late_gets_the_newest_of_each_channel() {
    if node_client().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(2);
    // A pair every 2 s (paced): the viewer connects between the first and the second.
    let graph = format!(
        "[nodes.cam]\nop = \"test.pattern\"\nwidth = 64\nheight = 48\nframes = 2\nfps = 0.5\n\
         [nodes.view]\nop = \"foxglove.live\"\nport = {port}\nimages = \"png\"\ninputs.stereo = \"cam.stereo\"\n"
    );
    let (seen, _) = watch(dir.path(), &graph, port, &[""], Duration::from_millis(400), Duration::from_millis(1000));
    let seen = &seen[0];
    let left = &seen["topics"]["/camera/left/image"];
    assert_eq!(left["count"], 1, "the newest pair, once: {seen}");
    assert_eq!(left["last"]["format"], "png");
    assert_eq!(left["last"]["stamp"], 0, "the first pair, sent before the viewer came");
}

#[test]
fn a_port_in_use_is_a_clear_error_at_the_port() {
    let dir = tempfile::tempdir().unwrap();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let graph = format!(
        "[nodes.cam]\nop = \"test.pattern\"\nframes = 3\n\
         [nodes.view]\nop = \"foxglove.live\"\nport = {port}\ninputs.stereo = \"cam.stereo\"\n"
    );
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let run = flow_in(dir.path(), &["run", "-q", "g.toml"]);
    assert!(!run.status.success());
    let text = stderr(&run);
    assert!(
        text.contains(&format!("cannot listen on 127.0.0.1:{port}")) && text.contains("pick another port"),
        "{text}"
    );
    assert!(text.contains(&format!("port = {port}")), "points at the parameter: {text}");
}

#[test]
fn garbage_silent_and_stalled_peers_leave_the_view_and_the_run_alone() {
    if node_client().is_none() {
        return;
    }
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(3);
    let graph = format!(
        "[nodes.cam]\nop = \"test.pattern\"\nwidth = 320\nheight = 240\nframes = 30\nfps = 10.0\n\
         [nodes.view]\nop = \"foxglove.live\"\nport = {port}\ninputs.stereo = \"cam.stereo\"\n\
         [nodes.log]\nop = \"debug.json\"\npath = \"sent.json\"\ninputs.in0 = \"cam.stereo\"\n"
    );
    // Peers that are not viewers: bytes that are no HTTP, a request for a wrong path,
    // and one that connects and never says anything.
    let peers = std::thread::spawn(move || {
        let connect = || {
            let deadline = Instant::now() + Duration::from_secs(10);
            loop {
                match std::net::TcpStream::connect(("127.0.0.1", port)) {
                    Ok(stream) => return stream,
                    Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                    Err(e) => panic!("the view never listened: {e}"),
                }
            }
        };
        let mut garbage = connect();
        let _ = garbage.write_all(&vec![0xAB; 1 << 20]);
        let mut wrong = connect();
        let _ = wrong.write_all(b"GET /nope HTTP/1.1\r\nHost: x\r\n\r\n");
        let silent = connect();
        std::thread::sleep(Duration::from_secs(2));
        drop((garbage, wrong, silent));
    });
    let (seen, _) =
        watch(dir.path(), &graph, port, &["", "--stall"], Duration::from_millis(200), Duration::from_millis(2500));
    peers.join().unwrap();
    let images = seen[0]["topics"]["/camera/left/image"]["count"].as_u64().unwrap_or(0);
    // 25 pairs went by while it listened; under a loaded machine the view yields to the graph.
    assert!(images >= 5, "the reading viewer kept getting pairs beside the others: {}", seen[0]);
    let log: Vec<Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("sent.json")).unwrap()).unwrap();
    assert_eq!(log.len(), 30, "the run got every pair through");
}

#[test]
fn a_viewer_that_stops_reading_is_not_encoded_for() {
    if node_client().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let port = test_port(4);
    // Raw VGA pairs fill the socket's buffers within a second of the viewer stopping.
    let graph = format!(
        "[nodes.cam]\nop = \"test.pattern\"\nwidth = 640\nheight = 480\nframes = 60\nfps = 15.0\n\
         [nodes.view]\nop = \"foxglove.live\"\nport = {port}\nimages = \"raw\"\ninputs.stereo = \"cam.stereo\"\n"
    );
    let (_, log) =
        watch(dir.path(), &graph, port, &["--stall"], Duration::from_millis(200), Duration::from_millis(3500));
    let unread: u64 = log
        .split(" images not encoded while no viewer was reading")
        .next()
        .and_then(|before| before.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0);
    assert!(unread > 0, "the view stopped encoding once its only viewer stopped reading: {log}");
    assert!(!log.contains("ERROR"), "a viewer going away is no error: {log}");
}

#[test]
fn bad_view_and_recorder_parameters_are_errors_at_their_lines() {
    let dir = tempfile::tempdir().unwrap();
    let graph = "[nodes.cam]\nop = \"test.pattern\"\n\
                 [nodes.rec]\nop = \"mcap.record\"\npath = \"out.mcap\"\ncalibration = \"missing.yaml\"\ninputs.stereo = \"cam.stereo\"\n\
                 [nodes.view]\nop = \"foxglove.live\"\ncalibration = \"missing.yaml\"\nmax_image_hz = nan\njpeg_quality = 0\n\
                 inputs.stereo = \"cam.stereo\"\n";
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let check = flow_in(dir.path(), &["check", "g.toml"]);
    assert!(!check.status.success());
    let text = stderr(&check);
    assert!(text.contains("g.toml:6:"), "the recorder's calibration, at its line: {text}");
    for (line, what) in [(10, "calibration"), (11, "max_image_hz"), (12, "jpeg_quality")] {
        assert!(text.contains(&format!("g.toml:{line}:")), "{what} at line {line}: {text}");
    }
    assert!(!dir.path().join("out.mcap").exists());
}
