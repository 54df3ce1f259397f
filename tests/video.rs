//! `video.replay`: stereo videos as people record them (two files, or one
//! side-by-side file, written by OpenCV's VideoWriter), through the offline
//! chain; and the errors a wrong video gives.

mod common;

use std::path::Path;

use common::{distance, flow_in, path_length, python, python_has, python_mcap, simulate, stderr, tum_positions};

/// `source` (a node's TOML body) through rectify → VO into `NAME.tum`; the trajectory.
fn odometry(dir: &Path, name: &str, source: &str) -> String {
    let graph = format!(
        "[nodes.play]\n{source}\n\
         [nodes.rectify]\nop = \"rectify\"\ncalibration = \"rig.yaml\"\ninputs.stereo = \"play.stereo\"\n\
         [nodes.vo]\nop = \"vo.stereo\"\ninputs.stereo = \"rectify.stereo\"\n\
         [nodes.trajectory]\nop = \"trajectory.write\"\npath = \"{name}.tum\"\ninputs.pose = \"vo.pose\"\n"
    );
    std::fs::write(dir.join(format!("{name}.toml")), graph).unwrap();
    let output = flow_in(dir, &["run", "--quiet", &format!("{name}.toml")]);
    assert!(output.status.success(), "{name}: {}", stderr(&output));
    std::fs::read_to_string(dir.join(format!("{name}.tum"))).unwrap()
}

#[test]
fn a_video_pair_and_a_side_by_side_video_go_through_the_offline_chain() {
    if !python_mcap() || !python_has("cv2", "opencv-python-headless") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), "parking-loop", "3", (640, 360), &["--images", "raw", "--sync", "hardware"]);
    python("make_videos.py", &[&dir.path().join("walk.mcap"), dir.path(), Path::new("30")]);
    let recorded = tum_positions(&odometry(dir.path(), "recorded", "op = \"mcap.replay\"\npath = \"walk.mcap\""));
    let length = path_length(&recorded);
    assert!(length > 1.0, "the walk moved: {length} m");
    let sources = [
        ("pair", "op = \"video.replay\"\nleft = \"left.avi\"\nright = \"right.avi\"\ntimes = \"times.csv\""),
        ("sbs", "op = \"video.replay\"\nleft = \"sbs.avi\"\nlayout = \"side-by-side\""),
    ];
    for (name, source) in sources {
        let replayed = tum_positions(&odometry(dir.path(), name, source));
        assert_eq!(replayed.len(), recorded.len(), "{name}: a pose per frame");
        // Motion JPEG changes pixels a little; the odometry stays close to the recording's.
        let apart = distance(replayed.last().unwrap(), recorded.last().unwrap());
        assert!(apart < 0.05 * length, "{name} ends {apart:.3} m from the recording's odometry over {length:.1} m");
    }
    // With a times file the stamps are the capture times; without one, the frames' presentation times.
    let pair = tum_positions(&std::fs::read_to_string(dir.path().join("pair.tum")).unwrap());
    assert!(pair.iter().zip(&recorded).all(|(a, b)| (a[0] - b[0]).abs() < 1e-6), "capture times from times.csv");
    let sbs = tum_positions(&std::fs::read_to_string(dir.path().join("sbs.tum")).unwrap());
    assert!((sbs[1][0] - sbs[0][0] - 1.0 / 30.0).abs() < 1e-3, "30 fps presentation times: {:?}", &sbs[..2]);
}

#[test]
fn the_offline_graph_runs_on_videos_with_the_phones_recording() {
    // The dissertation's data: two camera videos and the phone's samples. The shipped
    // offline graph, its cameras swapped for video.replay; the phone still from the recording.
    if !python_mcap() || !python_has("cv2", "opencv-python-headless") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("graphs")).unwrap();
    std::fs::create_dir_all(dir.path().join("data")).unwrap();
    let sim = flow_in(
        dir.path(),
        &["sim", "parking-loop", "--seconds", "8", "--width", "640", "--height", "360", "--images", "raw"]
            .into_iter()
            .chain(["--calibration", "data/sample-rig.yaml", "-o", "data/sample.mcap", "-q"])
            .collect::<Vec<_>>(),
    );
    assert!(sim.status.success(), "{}", stderr(&sim));
    python("make_videos.py", &[&dir.path().join("data/sample.mcap"), &dir.path().join("data"), Path::new("30")]);
    let offline = std::fs::read_to_string(common::root().join("graphs/offline.toml")).unwrap();
    let cameras = "[nodes.cameras]\nop = \"video.replay\"\nleft = \"../data/left.avi\"\nright = \"../data/right.avi\"\n\
                   times = \"../data/times.csv\"\n\n[nodes.rectify]";
    let from_videos = offline.replacen("[nodes.rectify]", cameras, 1).replacen(
        "inputs.stereo = \"replay.stereo\"",
        "inputs.stereo = \"cameras.stereo\"",
        1,
    );
    assert!(from_videos.contains("cameras.stereo"), "the graph's rectify reads the replay");
    std::fs::write(dir.path().join("graphs/videos.toml"), from_videos).unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "graphs/videos.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let out = dir.path().join("out/offline");
    let lines = |name: &str| std::fs::read_to_string(out.join(name)).unwrap().lines().count();
    assert_eq!(lines("vo.tum"), 240, "a pose per video frame");
    let eval = flow_in(
        dir.path(),
        &[
            "eval",
            "--truth",
            "out/offline/truth.tum",
            "--anchor",
            "none",
            "--estimate",
            "weighted=out/offline/weighted.tum",
            "-o",
            "out/eval",
        ],
    );
    assert!(eval.status.success(), "{}", stderr(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out/eval/report.json")).unwrap()).unwrap();
    let weighted = report["trajectories"].as_array().unwrap().iter().find(|t| t[0] == "weighted").unwrap();
    let ate = weighted[1]["accuracy"]["ate_m"].as_f64().unwrap();
    assert!(ate < 1.0, "the weighted fusion on videos stays within a metre, as on the recording: {ate}");
}

#[test]
fn videos_that_cannot_be_read_are_errors_at_their_keys() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.avi"), "not a video").unwrap();
    let graph = "[nodes.missing]\nop = \"video.replay\"\nleft = \"nowhere.avi\"\nright = \"notes.avi\"\n\
                 [nodes.one]\nop = \"video.replay\"\nleft = \"notes.avi\"\n\
                 [nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"missing.stereo\"\ninputs.in1 = \"one.stereo\"\n";
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = flow_in(dir.path(), &["check", "g.toml"]);
    assert!(!output.status.success());
    let text = stderr(&output);
    assert!(text.contains("no video at") && text.contains("nowhere.avi"), "{text}");
    assert!(text.contains("cannot read") && text.contains("notes.avi"), "{text}");
    assert!(text.contains("side-by-side"), "one file without a layout says what to give: {text}");
}
