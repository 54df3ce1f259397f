//! MCAP recording and replay: files other tools read (checked with the
//! official `mcap` Python packages), lossless round trips, ROS 2 bags,
//! truncated files, and recordings that survive Ctrl-C.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{
    distance, flow_in, path_length, python, python_has, python_mcap, simulate, stderr, stdout, tum_positions,
};

fn write(dir: &Path, name: &str, text: &str) {
    std::fs::write(dir.join(name), text).unwrap();
}

fn run(dir: &Path, graph: &str) {
    let output = flow_in(dir, &["run", "--quiet", graph]);
    assert!(output.status.success(), "{graph}: {}", stderr(&output));
}

fn records(path: &Path) -> Vec<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

const RECORD: &str = r#"
[nodes.cam]
op = "test.pattern"
width = 160
height = 120
frames = 45
max_skew_ms = 20.0
[nodes.rec]
op = "mcap.record"
path = "out.mcap"
images = "IMAGES"
attach = ["calib.yaml"]
rig = { baseline_m = "0.12" }
inputs.stereo = "cam.stereo"
[nodes.log]
op = "debug.json"
path = "direct.json"
inputs.in0 = "cam.stereo"
"#;

const REPLAY: &str = r#"
[nodes.play]
op = "mcap.replay"
path = "out.mcap"
[nodes.log]
op = "debug.json"
path = "replayed.json"
inputs.in0 = "play.stereo"
"#;

fn record(dir: &Path, images: &str) {
    write(dir, "calib.yaml", "%YAML:1.0\nM1: []\n");
    write(dir, "record.toml", &RECORD.replace("IMAGES", images));
    run(dir, "record.toml");
}

#[test]
fn recordings_open_in_the_official_mcap_reader() {
    if !python_mcap() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), "png");
    let summary: serde_json::Value =
        serde_json::from_str(&python("read_mcap.py", &[&dir.path().join("out.mcap")])).unwrap();
    let left = &summary["topics"]["/camera/left/image"];
    assert_eq!(left["schema"], "foxglove.CompressedImage");
    assert_eq!(left["encoding"], "protobuf");
    assert_eq!(left["count"], 45);
    assert_eq!(left["first"]["format"], "png");
    assert_eq!(summary["topics"]["/camera/right/image"]["count"], 45);
    assert_eq!(summary["compression"], serde_json::json!(["zstd"]), "chunks are zstd-compressed");
    assert!(summary["chunks"].as_u64().unwrap() >= 1, "the file is chunked and indexed");
    assert_eq!(summary["metadata"]["flow.rig"]["baseline_m"], "0.12");
    assert_eq!(summary["metadata"]["flow.recording"]["messages"], "90");
    assert_eq!(summary["metadata"]["flow.recording"]["dropped"], "0");
    assert_eq!(summary["attachments"][0]["name"], "calib.yaml");
}

#[test]
fn replay_gives_back_exactly_what_was_recorded() {
    for images in ["png", "raw"] {
        let dir = tempfile::tempdir().unwrap();
        record(dir.path(), images);
        write(dir.path(), "replay.toml", REPLAY);
        run(dir.path(), "replay.toml");
        let (direct, replayed) = (records(&dir.path().join("direct.json")), records(&dir.path().join("replayed.json")));
        assert_eq!(direct.len(), 45);
        assert_eq!(direct, replayed, "{images}: pixels, stamps and skews survive the round trip");
    }
}

#[test]
fn a_truncated_recording_replays_up_to_its_last_intact_chunk() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), "raw");
    let data = std::fs::read(dir.path().join("out.mcap")).unwrap();
    std::fs::write(dir.path().join("cut.mcap"), &data[..data.len() * 6 / 10]).unwrap();
    write(dir.path(), "replay.toml", &REPLAY.replace("out.mcap", "cut.mcap"));
    let output = flow_in(dir.path(), &["run", "--quiet", "replay.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    assert!(stderr(&output).contains("replay ended with losses"), "{}", stderr(&output));
    assert!(stderr(&output).contains("(truncated)"), "{}", stderr(&output));
    let replayed = records(&dir.path().join("replayed.json"));
    let direct = records(&dir.path().join("direct.json"));
    assert!(!replayed.is_empty() && replayed.len() < 45, "{} pairs", replayed.len());
    assert_eq!(replayed[..], direct[..replayed.len()], "what is replayed is intact");

    let info = flow_in(dir.path(), &["mcap-info", "cut.mcap"]);
    assert!(info.status.success());
    assert!(stdout(&info).contains("warning: the file does not end with its footer"), "{}", stdout(&info));
    assert!(stdout(&info).contains("log times"), "the lost chunk's times are named: {}", stdout(&info));
}

#[test]
fn mcap_info_summarises_topics() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), "png");
    let output = flow_in(dir.path(), &["mcap-info", "out.mcap"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stdout(&output);
    assert!(
        text.contains("/camera/left/image") && text.contains("foxglove.CompressedImage") && text.contains("45"),
        "{text}"
    );
    assert!(text.contains("30.0"), "the rate is shown: {text}");
    assert!(!text.contains("truncated"));

    write(dir.path(), "not.mcap", "hello");
    let output = flow_in(dir.path(), &["mcap-info", "not.mcap"]);
    assert_eq!(output.status.code(), Some(1));
    assert!(stderr(&output).contains("is not an MCAP file"), "{}", stderr(&output));
}

#[test]
fn ros2_bags_replay_with_a_topic_mapping() {
    if !python_mcap() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    python("make_ros2_bag.py", &[&dir.path().join("bag.mcap")]);
    write(
        dir.path(),
        "ros.toml",
        r#"
        [nodes.play]
        op = "mcap.replay"
        path = "bag.mcap"
        left = "/left/image_raw"
        right = "/right/image_raw"
        image = "/camera/compressed"
        imu = "/imu"
        gps = "/gps/fix"
        left_info = "/left/camera_info"
        right_info = "/right/camera_info"
        [nodes.log]
        op = "debug.json"
        path = "ros.json"
        inputs.in0 = "play.stereo"
        inputs.in1 = "play.image"
        inputs.in2 = "play.acceleration"
        inputs.in3 = "play.gps"
        "#,
    );
    let output = flow_in(dir.path(), &["run", "--quiet", "ros.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let records = records(&dir.path().join("ros.json"));
    let count = |input: &str| records.iter().filter(|r| r["input"] == input).count();
    assert_eq!(
        (count("in0"), count("in1"), count("in2"), count("in3")),
        (10, 10, 50, 3),
        "no-orientation, no-fix unused"
    );
    let log = stderr(&output);
    assert!(log.contains("1 IMU samples had no orientation"), "counted: {log}");
    assert!(log.contains("1 NavSatFix messages had no fix"), "counted: {log}");
    let acceleration = &records.iter().find(|r| r["input"] == "in2").unwrap()["value"];
    assert!(acceleration.to_string().contains("0.0033"), "gravity (9.80665 m/s²) taken out of 9.81: {acceleration}");
    let stereo = records.iter().find(|r| r["input"] == "in0").unwrap();
    assert_eq!(stereo["value"]["skew_ns"], 3_000_000, "skew from the two header stamps");
    assert_eq!(stereo["value"]["left"]["width"], 16);
    let geometry = &stereo["value"]["geometry"];
    assert_eq!((geometry["focal_px"].as_f64(), geometry["cu"].as_f64()), (Some(400.0), Some(8.0)), "{geometry}");
    assert!((geometry["baseline_m"].as_f64().unwrap() - 0.1).abs() < 1e-12, "from the projections: {geometry}");
    let image = records.iter().find(|r| r["input"] == "in1").unwrap();
    assert_eq!(image["value"]["digest"], stereo["value"]["left"]["digest"], "the PNG decodes to the same pixels");
    let stamps: Vec<i64> = records.iter().map(|r| r["stamp_ns"].as_i64().unwrap()).collect();
    assert!(stamps.windows(2).all(|w| w[0] <= w[1]), "messages come out in time order");
}

/// The simulated walk in `dir` as a ROS 2 bag directory (rosbags' writer)
/// of `encoding` images, `dir/bag-ENCODING`; its odometry (see [`odometry`]).
fn odometry_of_bag(dir: &Path, encoding: &str) -> String {
    let bag = dir.join(format!("bag-{encoding}"));
    python("make_colour_bag.py", &[&dir.join("walk.mcap"), &bag, Path::new(encoding)]);
    odometry(dir, &bag, encoding)
}

/// The ROS 2 bag `bag` through rectify → StereoBM → VO (and a point cloud,
/// `NAME.ply`); the TUM trajectory.
fn odometry(dir: &Path, bag: &Path, name: &str) -> String {
    let graph = format!(
        "[nodes.play]\nop = \"mcap.replay\"\npath = \"{}\"\nleft = \"/left/image_raw\"\nright = \"/right/image_raw\"\n\
         [nodes.rectify]\nop = \"rectify\"\ncalibration = \"rig.yaml\"\ninputs.stereo = \"play.stereo\"\n\
         [nodes.bm]\nop = \"stereo.bm\"\ninputs.stereo = \"rectify.stereo\"\n\
         [nodes.vo]\nop = \"vo.stereo\"\ninputs.stereo = \"rectify.stereo\"\n\
         [nodes.trajectory]\nop = \"trajectory.write\"\npath = \"{name}.tum\"\ninputs.pose = \"vo.pose\"\n\
         [nodes.cloud]\nop = \"pointcloud\"\ncalibration = \"rig.yaml\"\ninputs.disparity = \"bm.disparity\"\n\
         [nodes.ply]\nop = \"ply.write\"\npath = \"{name}.ply\"\ninputs.cloud = \"cloud.cloud\"\n",
        bag.display()
    );
    write(dir, &format!("{name}.toml"), &graph);
    run(dir, &format!("{name}.toml"));
    std::fs::read_to_string(dir.join(format!("{name}.tum"))).unwrap()
}

#[test]
fn colour_yuv_bayer_jpeg_and_split_lz4_bags_go_through_rectify_matching_and_odometry() {
    if !python_mcap() || !python_has("rosbags, cv2", "rosbags opencv-python-headless") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), "parking-loop", "3", (640, 360), &["--images", "raw", "--sync", "hardware"]);
    let gray = odometry_of_bag(dir.path(), "mono8");
    let gray_poses = tum_positions(&gray);
    let (gray_end, length) = (*gray_poses.last().unwrap(), path_length(&gray_poses));
    assert!(length > 1.0, "the walk moved: {length} m");
    // Gray in these encodings converts back to exactly the gray pixels.
    for encoding in ["bgr8", "rgb8", "bgra8"] {
        assert_eq!(odometry_of_bag(dir.path(), encoding), gray, "{encoding} gives the gray bag's odometry");
    }
    // Demosaicing, YUV's studio range (rectify makes BGR of both) and JPEG change
    // pixels a little; the odometry stays close.
    for encoding in ["yuv422_yuy2", "yuv422", "bayer_rggb8", "bayer_gbrg8", "jpeg"] {
        let tum = odometry_of_bag(dir.path(), encoding);
        assert_eq!(tum.lines().count(), gray.lines().count(), "{encoding}: a pose per pair");
        let apart = distance(tum_positions(&tum).last().unwrap(), &gray_end);
        assert!(apart < 0.05 * length, "{encoding} ends {apart:.3} m from the gray bag's odometry over {length:.1} m");
    }
    // The same bag split into three LZ4-chunked files (the official mcap writer), as a bag directory.
    let split = dir.path().join("split");
    python("split_bag.py", &[&dir.path().join("bag-mono8"), &split, Path::new("3")]);
    assert_eq!(odometry(dir.path(), &split, "split"), gray, "a split LZ4 bag replays as one stream");
    let info = flow_in(dir.path(), &["mcap-info", "--check", "split"]);
    assert!(info.status.success(), "{}", stderr(&info));
    let text = stdout(&info);
    assert_eq!(text.matches("chunks: lz4\n").count(), 3, "each split, with its chunks' compression: {text}");
    // Colour survives rectification into the point cloud: each point has its pixel's colour
    // (R = G = B for a gray world), not the colourless default.
    let ply = std::fs::read(dir.path().join("bgr8.ply")).unwrap();
    let body = ply.split_at(ply.windows(11).position(|w| w == b"end_header\n").unwrap() + 11).1;
    let colours: Vec<&[u8]> = body.chunks_exact(15).map(|point| &point[12..]).collect();
    assert!(colours.len() > 100, "{} points", colours.len());
    assert!(colours.iter().all(|c| c[0] == c[1] && c[1] == c[2]), "gray pixels give gray points");
    let distinct: std::collections::BTreeSet<u8> = colours.iter().map(|c| c[0]).collect();
    assert!(distinct.len() > 20, "points take their pixels' colours: {distinct:?}");
}

#[test]
fn ctrl_c_during_a_recording_leaves_a_valid_file() {
    let dir = tempfile::tempdir().unwrap();
    write(
        dir.path(),
        "long.toml",
        r#"
        [nodes.cam]
        op = "test.pattern"
        width = 64
        height = 48
        frames = 100000000
        [nodes.rec]
        op = "mcap.record"
        path = "long.mcap"
        inputs.stereo = "cam.stereo"
        "#,
    );
    let mut child = Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "long.toml"])
        .current_dir(dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let file = dir.path().join("long.mcap");
    let started = Instant::now();
    while std::fs::metadata(&file).map_or(0, |m| m.len()) < 300_000 && started.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap().success());
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "flow did not stop after Ctrl-C");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(130));
    let info = flow_in(dir.path(), &["mcap-info", "long.mcap"]);
    let text = stdout(&info);
    assert!(!text.contains("truncated"), "the file was finished properly:\n{text}");
    if python_mcap() {
        let summary: serde_json::Value = serde_json::from_str(&python("read_mcap.py", &[&file])).unwrap();
        let left = summary["topics"]["/camera/left/image"]["count"].as_u64().unwrap();
        assert!(left > 0);
        assert_eq!(summary["metadata"]["flow.recording"]["messages"], (2 * left).to_string());
    }
}

#[test]
fn replay_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "replay.toml", REPLAY);
    let output = flow_in(dir.path(), &["check", "replay.toml"]);
    assert_eq!(output.status.code(), Some(1));
    assert!(stderr(&output).contains("no recording at") && stderr(&output).contains("out.mcap"), "{}", stderr(&output));
    write(dir.path(), "out.mcap", "not an mcap file");
    let output = flow_in(dir.path(), &["check", "replay.toml"]);
    assert!(stderr(&output).contains("is not an MCAP file"), "{}", stderr(&output));
}

#[test]
fn a_mistyped_topic_is_an_error_that_lists_the_recordings_topics() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), "raw");
    write(
        dir.path(),
        "typo.toml",
        &REPLAY.replace("path = \"out.mcap\"", "path = \"out.mcap\"\nleft = \"/camera/lfet/image\""),
    );
    let output = flow_in(dir.path(), &["check", "typo.toml"]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(text.contains("the recording has no topic `/camera/lfet/image`"), "{text}");
    assert!(text.contains("did you mean `/camera/left/image`?"), "{text}");
    assert!(
        text.contains("/camera/right/image (foxglove.RawImage)"),
        "the topics are listed with their schemas: {text}"
    );
    assert!(text.contains("typo.toml:5:"), "at the key: {text}");
}

#[test]
fn a_corrupt_chunk_is_skipped_and_named_and_the_rest_replays() {
    let dir = tempfile::tempdir().unwrap();
    record(dir.path(), "raw");
    let mut data = std::fs::read(dir.path().join("out.mcap")).unwrap();
    // The first chunk's compressed content, well inside it.
    let first_chunk = (8..data.len()).find(|&i| data[i] == 0x06).unwrap();
    data[first_chunk + 200] ^= 0x40;
    std::fs::write(dir.path().join("flipped.mcap"), &data).unwrap();
    write(dir.path(), "replay.toml", &REPLAY.replace("out.mcap", "flipped.mcap"));
    let output = flow_in(dir.path(), &["run", "--quiet", "replay.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let text = stderr(&output);
    assert!(text.contains("the recording is damaged at bytes"), "{text}");
    assert!(text.contains("messages lost:") || text.contains("could not be read"), "{text}");
    let replayed = records(&dir.path().join("replayed.json"));
    assert!(!replayed.is_empty() && replayed.len() < 45, "{} pairs", replayed.len());
    let info = flow_in(dir.path(), &["mcap-info", "--check", "flipped.mcap"]);
    assert_eq!(info.status.code(), Some(1), "--check fails a damaged file");
    let whole = flow_in(dir.path(), &["mcap-info", "--check", "out.mcap"]);
    assert!(whole.status.success(), "{}", stdout(&whole));
}
