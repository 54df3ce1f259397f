//! Visual odometry against ground truth: KITTI 06's first 51 frames (real,
//! in ../shared/data; skipped with a message when absent) and a simulated
//! walk without skew, and ones with it (its skew measured, estimated, and its stamps off). Prints the measures (`cargo test --test vo -- --nocapture`).

mod common;

use std::path::Path;

use common::{flow_in, root, stderr, stdout};

/// Runs `graph` in `dir`, then `flow eval` of vo.tum against truth.tum; returns the VO's accuracy.
fn vo_accuracy(dir: &Path, graph: &str) -> serde_json::Value {
    std::fs::write(dir.join("vo.toml"), graph).unwrap();
    let run = flow_in(dir, &["run", "--quiet", "vo.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let eval = flow_in(dir, &["eval", "--truth", "truth.tum", "--estimate", "vo=vo.tum", "-o", "eval"]);
    assert!(eval.status.success(), "{}", stderr(&eval));
    println!("{}", stdout(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval/report.json")).unwrap()).unwrap();
    report["trajectories"].as_array().unwrap().iter().find(|t| t[0] == "vo").unwrap()[1]["accuracy"].clone()
}

const SINKS: &str = "[nodes.vo]\nop = \"vo.stereo\"\ninputs.stereo = \"STEREO\"\n[nodes.est]\nop = \"trajectory.write\"\npath = \"vo.tum\"\ninputs.pose = \"vo.pose\"\n[nodes.gt]\nop = \"trajectory.write\"\npath = \"truth.tum\"\ninputs.pose = \"TRUTH\"\n[nodes.kitti_format]\nop = \"trajectory.write\"\npath = \"vo.kitti\"\nformat = \"kitti\"\ninputs.pose = \"vo.pose\"\n";

#[test]
fn kitti_06_frames_0_to_50() {
    let kitti = root().join("../shared/data/kitti06_0-50");
    if !kitti.is_dir() {
        eprintln!("skipped: {} not found (see ../shared/data/README.md)", kitti.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let graph = format!(
        "[nodes.kitti]\nop = \"kitti.replay\"\npath = {:?}\n{}",
        kitti.to_str().unwrap(),
        SINKS.replace("STEREO", "kitti.stereo").replace("TRUTH", "kitti.truth")
    );
    let accuracy = vo_accuracy(dir.path(), &graph);
    let (ate, end) = (accuracy["ate_m"].as_f64().unwrap(), accuracy["end_error_percent"].as_f64().unwrap());
    // LIBVISO2 with its defaults: ATE 0.39 m, end-point 1.06% on these frames.
    assert!(ate < 0.06, "ATE {ate:.3} m");
    assert!(end < 0.9, "end-point error {end:.2}% of 59.9 m");
    // The online disparity-offset calibration takes out the scale error (0.7% without it).
    let (estimated, truth) =
        (accuracy["estimated_distance_m"].as_f64().unwrap(), accuracy["distance_m"].as_f64().unwrap());
    assert!((estimated / truth - 1.0).abs() < 0.002, "travelled {estimated:.2} m of {truth:.2} m");
    // From frame 12 on, where the truth's rotation stops being interpolated (docs/odometry.md).
    let eval = flow_in(
        dir.path(),
        &["eval", "--truth", "truth.tum", "--estimate", "vo=vo.tum", "--from", "1.2", "-o", "from12"],
    );
    assert!(eval.status.success(), "{}", stderr(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("from12/report.json")).unwrap()).unwrap();
    let from_12 = &report["trajectories"][1][1];
    assert_eq!(from_12["poses"], 39, "frames 12-50");
    let end = from_12["accuracy"]["end_error_percent"].as_f64().unwrap();
    assert!(end < 0.7, "end-point error {end:.2}% from frame 12");
    let past_the_end = flow_in(dir.path(), &["eval", "--truth", "truth.tum", "--estimate", "vo.tum", "--from", "100"]);
    assert!(!past_the_end.status.success());
    assert!(stderr(&past_the_end).contains("leaves no pose of vo.tum"), "{}", stderr(&past_the_end));
    // The KITTI file has a 3x4 matrix per frame, as the benchmark's tools read it.
    let kitti_lines = std::fs::read_to_string(dir.path().join("vo.kitti")).unwrap();
    assert_eq!(kitti_lines.lines().count(), 51);
    assert!(kitti_lines.lines().all(|l| l.split_whitespace().count() == 12));
    evo_reads(dir.path());
    same_trajectory_with_opencv_flow(dir.path());
}

/// Runs `dir`'s vo.toml again with OpenCV's Lucas-Kanade in `vo.stereo`: flow's gives the
/// same points to the bit, so the trajectory must be the same to the byte.
fn same_trajectory_with_opencv_flow(dir: &Path) {
    let graph = std::fs::read_to_string(dir.join("vo.toml")).unwrap();
    let opencv = graph
        .replace("op = \"vo.stereo\"\n", "op = \"vo.stereo\"\nengine = \"opencv\"\n")
        .replace("\"vo.tum\"", "\"vo-opencv.tum\"");
    assert_ne!(graph, opencv);
    std::fs::write(dir.join("vo-opencv.toml"), opencv).unwrap();
    let run = flow_in(dir, &["run", "--quiet", "vo-opencv.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let (ours, theirs) =
        (std::fs::read(dir.join("vo.tum")).unwrap(), std::fs::read(dir.join("vo-opencv.tum")).unwrap());
    assert!(
        !ours.is_empty() && ours == theirs,
        "vo.stereo's trajectory differs between flow's and OpenCV's Lucas-Kanade"
    );
}

/// evo (the public trajectory evaluation tool), when installed, reads our TUM files.
fn evo_reads(dir: &Path) {
    let Ok(output) =
        std::process::Command::new("evo_ape").args(["tum", "truth.tum", "vo.tum", "--align"]).current_dir(dir).output()
    else {
        eprintln!("skipped the evo check: `evo_ape` is not installed (pip install evo)");
        return;
    };
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "evo_ape failed: {text}{}", String::from_utf8_lossy(&output.stderr));
    assert!(text.contains("rmse"), "{text}");
}

/// evo's RPE (`evo_rpe --delta 10 --delta_unit m --all_pairs`) of vo.tum against
/// truth.tum in `dir`, if evo is installed: its RMSE, m.
fn evo_rpe_m(dir: &Path) -> Option<f64> {
    let output = std::process::Command::new("evo_rpe")
        .args(["tum", "truth.tum", "vo.tum", "--delta", "10", "--delta_unit", "m", "--all_pairs"])
        .current_dir(dir)
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "evo_rpe failed: {text}{}", String::from_utf8_lossy(&output.stderr));
    let line = text.lines().find(|l| l.trim_start().starts_with("rmse"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Simulates `seconds` of `scenario` with hardware-synchronised cameras and returns the VO's accuracy.
fn simulated_without_skew(scenario: &str, seconds: &str) -> serde_json::Value {
    simulated_without_skew_in(&tempfile::tempdir().unwrap(), scenario, seconds)
}

/// [`simulated_without_skew`], its files in `dir`.
fn simulated_without_skew_in(dir: &tempfile::TempDir, scenario: &str, seconds: &str) -> serde_json::Value {
    common::simulate(dir.path(), scenario, seconds, (640, 360), &["--sync", "hardware"]);
    let graph = format!(
        "[nodes.replay]\nop = \"mcap.replay\"\npath = \"walk.mcap\"\n[nodes.rectify]\nop = \"rectify\"\ncalibration = \"rig.yaml\"\ninputs.stereo = \"replay.stereo\"\n{}",
        SINKS.replace("STEREO", "rectify.stereo").replace("TRUTH", "replay.truth")
    );
    vo_accuracy(dir.path(), &graph)
}

#[test]
fn a_simulated_walk_without_skew_drifts_little() {
    let dir = tempfile::tempdir().unwrap();
    let accuracy = simulated_without_skew_in(&dir, "parking-loop", "20");
    let end = accuracy["end_error_percent"].as_f64().unwrap();
    assert!(end < 0.5, "end-point error {end:.2}% over {:.1} m", accuracy["distance_m"]);
    // The evo-compatible RPE is evo's own, to 0.1%.
    let ours = accuracy["rpe_evo_m"].as_f64().expect("an RPE over 10 m pairs");
    match evo_rpe_m(dir.path()) {
        Some(evo) => assert!((ours - evo).abs() <= 1e-3 * evo.max(1e-9), "flow {ours:.6} m, evo {evo:.6} m"),
        None => eprintln!("skipped the evo RPE check: `evo_rpe` is not installed (pip install evo)"),
    }
    same_trajectory_with_opencv_flow(dir.path());
}

/// A graph replaying `walk.mcap` through rectify into one `vo.stereo` per `(name, skew)`, each
/// writing `NAME.tum` and its statuses to `status.json` (input `inN` for the Nth), and the truth.
/// A name starting `filtered` takes the pairs the density filter keeps instead of all.
fn skew_graph(variants: &[(&str, &str)]) -> String {
    let mut graph = String::from(
        "[nodes.replay]\nop = \"mcap.replay\"\npath = \"walk.mcap\"\n\
         [nodes.rectify]\nop = \"rectify\"\ncalibration = \"rig.yaml\"\ninputs.stereo = \"replay.stereo\"\n\
         [nodes.truth]\nop = \"trajectory.write\"\npath = \"truth.tum\"\ninputs.pose = \"replay.truth\"\n\
         [nodes.log]\nop = \"debug.json\"\npath = \"status.json\"\n",
    );
    for (i, (name, _)) in variants.iter().enumerate() {
        graph += &format!("inputs.in{i} = \"{name}.status\"\n");
    }
    if variants.iter().any(|(name, _)| name.starts_with("filtered")) {
        graph += "[nodes.bm]\nop = \"stereo.bm\"\ninputs.stereo = \"rectify.stereo\"\n\
                  [nodes.filter]\nop = \"filter.density\"\ninputs.stereo = \"rectify.stereo\"\n\
                  inputs.disparity = \"bm.disparity\"\n";
    }
    for (name, skew) in variants {
        let pairs = if name.starts_with("filtered") { "filter.stereo" } else { "rectify.stereo" };
        graph += &format!(
            "[nodes.{name}]\nop = \"vo.stereo\"\nskew = \"{skew}\"\ninputs.stereo = \"{pairs}\"\n\
             [nodes.{name}_tum]\nop = \"trajectory.write\"\npath = \"{name}.tum\"\ninputs.pose = \"{name}.pose\"\n"
        );
    }
    graph
}

/// Each variant's statuses (in frame order) from `status.json`, by its input's index.
fn statuses(dir: &Path, variants: usize) -> Vec<Vec<serde_json::Value>> {
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("status.json")).unwrap()).unwrap();
    (0..variants)
        .map(|i| {
            let input = format!("in{i}");
            rows.iter().filter(|r| r["input"] == input.as_str()).map(|r| r["value"]["json"].clone()).collect()
        })
        .collect()
}

/// Runs `variants` over `dir`'s walk ([`skew_graph`]; the first three evaluated: measured,
/// estimated, ignored) and checks that VO with the skew measured or estimated is at least 3×
/// closer to the true distance than VO taking the pairs as synchronised.
fn at_least_triple_the_distance_accuracy(dir: &Path, variants: &[(&str, &str)]) {
    std::fs::write(dir.join("vo.toml"), skew_graph(variants)).unwrap();
    let run = flow_in(dir, &["run", "--quiet", "vo.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let mut args = vec!["eval", "--truth", "truth.tum", "-o", "eval"];
    let estimates: Vec<String> = variants[..3].iter().map(|(name, _)| format!("{name}={name}.tum")).collect();
    for estimate in &estimates {
        args.extend(["--estimate", estimate]);
    }
    let eval = flow_in(dir, &args);
    assert!(eval.status.success(), "{}", stderr(&eval));
    println!("{}", stdout(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("eval/report.json")).unwrap()).unwrap();
    let distance_error = |name: &str| {
        let t = report["trajectories"].as_array().unwrap().iter().find(|t| t[0] == name).unwrap();
        let accuracy = &t[1]["accuracy"];
        (accuracy["estimated_distance_m"].as_f64().unwrap() / accuracy["distance_m"].as_f64().unwrap() - 1.0).abs()
    };
    let blind = distance_error(variants[2].0);
    for (name, _) in &variants[..2] {
        let error = distance_error(name);
        assert!(
            error * 3.0 <= blind && error < 0.01,
            "distance error {:.2}% {name}, {:.2}% as if synchronised",
            error * 100.0,
            blind * 100.0
        );
    }
}

#[test]
fn skew_aware_vo_on_software_synced_pairs_at_least_triples_the_distance_accuracy_with_the_skew_measured_or_estimated() {
    // Free-running cameras: every pair's right image up to a frame late. The same frames,
    // none dropped, through VO with each pair's skew from its stamps, read off the images,
    // and as if synchronised.
    let dir = tempfile::tempdir().unwrap();
    common::simulate(dir.path(), "parking-loop", "20", (640, 360), &["--sync", "software"]);
    let variants = [("aware", "measured"), ("estimated", "estimated"), ("blind", "ignored"), ("filtered", "measured")];
    at_least_triple_the_distance_accuracy(dir.path(), &variants);
    // The images' estimate of each pair's skew, against the true one (the simulator's stamps
    // are exact here): the estimated VO uses every frame.
    let [aware, estimated, _, filtered] = <[_; 4]>::try_from(statuses(dir.path(), 4)).unwrap();
    let errors: Vec<f64> = estimated
        .iter()
        .skip(1)
        .zip(&aware)
        .map(|(now, previous)| {
            now["previous_skew_estimated_ms"].as_f64().unwrap() - previous["skew_ms"].as_f64().unwrap()
        })
        .collect();
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    println!("estimated skew: {rms:.2} ms RMS off the truth over {} pairs", errors.len());
    assert!(rms < 2.0, "the estimated skew is {rms:.2} ms RMS off the truth");
    let lost = estimated.iter().filter(|s| s["status"] != "ok").count();
    assert!(lost * 50 <= estimated.len(), "{lost} of {} frames lost with the skew estimated", estimated.len());
    // The first pair has no flow to predict its late right image's rows by: it must still keep
    // its corners, or the second frame's motion (a 0.9° turn here) is lost for good.
    for (name, status) in [("measured", &aware), ("estimated", &estimated)] {
        assert_eq!(status[1]["status"], "ok", "the second frame's motion, skew {name}: {}", status[1]);
    }
    // The density filter's drops space the frames unevenly; the images' estimate must still
    // agree with the exact stamps (+0.81 ms when it took the frames as evenly spaced).
    let disagreement = filtered.last().unwrap()["skew_disagreement_ms"].as_f64().unwrap();
    println!("disagreement on {} filtered frames: {disagreement:+.2} ms", filtered.len());
    assert!(filtered.len() < aware.len() && disagreement.abs() < 0.5, "{disagreement:+.2} ms on exact stamps");
}

#[test]
fn a_car_on_nearest_frame_pairs_keeps_its_distance_with_right_images_early_and_late() {
    // Each frame paired with the other camera's nearest: right images up to half a frame early
    // or late. An early one was taken within the interval before, and lies along its motion
    // (placed along the next one, the car's 20 s came out 1.2% long).
    let dir = tempfile::tempdir().unwrap();
    common::simulate(dir.path(), "car-loop", "10", (640, 360), &["--min-skew-ms", "-16.6", "--max-skew-ms", "16.6"]);
    at_least_triple_the_distance_accuracy(
        dir.path(),
        &[("aware", "measured"), ("estimated", "estimated"), ("blind", "ignored")],
    );
}

#[test]
fn a_constant_offset_of_the_stamps_shows_as_their_disagreement_with_the_images() {
    // Stamps 5 ms off (the true skews unchanged): the measured-skew VO reports what the images say.
    let dir = tempfile::tempdir().unwrap();
    common::simulate(dir.path(), "parking-loop", "6", (640, 360), &["--sync", "software", "--skew-bias-ms", "5"]);
    std::fs::write(dir.path().join("vo.toml"), skew_graph(&[("aware", "measured")])).unwrap();
    let run = flow_in(dir.path(), &["run", "--quiet", "vo.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    assert!(stderr(&run).contains("disagrees with the images'"), "no warning: {}", stderr(&run));
    let status = &statuses(dir.path(), 1)[0];
    let disagreement = status.last().unwrap()["skew_disagreement_ms"].as_f64().unwrap();
    assert!((disagreement - 5.0).abs() < 1.0, "disagreement {disagreement:.2} ms for stamps 5 ms off");
}

#[test]
fn an_open_field_with_little_texture_drifts_little() {
    // Grass to the horizon: few corners pass FAST's usual threshold, so detection lowers it
    // (with the fixed threshold this stretch ended 6.2% off).
    let accuracy = simulated_without_skew("open-field", "30");
    let end = accuracy["end_error_percent"].as_f64().unwrap();
    assert!(end < 1.0, "end-point error {end:.2}% over {:.1} m", accuracy["distance_m"]);
}
