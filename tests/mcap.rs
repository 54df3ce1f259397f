//! MCAP recording and replay: files other tools read (checked with the
//! official `mcap` Python packages), lossless round trips, ROS 2 bags,
//! truncated files, and recordings that survive Ctrl-C.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{flow_in, python, python_mcap, stderr, stdout};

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
        [nodes.log]
        op = "debug.json"
        path = "ros.json"
        inputs.in0 = "play.stereo"
        inputs.in1 = "play.image"
        inputs.in2 = "play.acceleration"
        inputs.in3 = "play.gps"
        "#,
    );
    run(dir.path(), "ros.toml");
    let records = records(&dir.path().join("ros.json"));
    let count = |input: &str| records.iter().filter(|r| r["input"] == input).count();
    assert_eq!((count("in0"), count("in1"), count("in2"), count("in3")), (10, 10, 50, 3));
    let stereo = records.iter().find(|r| r["input"] == "in0").unwrap();
    assert_eq!(stereo["value"]["skew_ns"], 3_000_000, "skew from the two header stamps");
    assert_eq!(stereo["value"]["left"]["width"], 16);
    let image = records.iter().find(|r| r["input"] == "in1").unwrap();
    assert_eq!(image["value"]["digest"], stereo["value"]["left"]["digest"], "the PNG decodes to the same pixels");
    let stamps: Vec<i64> = records.iter().map(|r| r["stamp_ns"].as_i64().unwrap()).collect();
    assert!(stamps.windows(2).all(|w| w[0] <= w[1]), "messages come out in time order");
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
