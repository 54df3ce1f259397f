//! `calibrate.stereo` on real chessboard sets: OpenCV's stereo sample images
//! (Debian's opencv-doc) and ../shared/data/mrpt_stereo_calib. The RMS must
//! match OpenCV's own stereoCalibrate (its Python bindings, an independent
//! build) on the same images with the same flags, within 0.01 px.

mod common;

use std::path::Path;
use std::process::Command;

use common::{flow_in, root, stderr};

/// Runs images.replay → calibrate.stereo; returns the YAML's report values.
fn calibrate(folder: &Path, left: &str, right: &str) -> std::collections::HashMap<String, f64> {
    let dir = tempfile::tempdir().unwrap();
    let graph = format!(
        "[nodes.images]\nop = \"images.replay\"\npath = {:?}\nleft = {left:?}\nright = {right:?}\n[nodes.calib]\nop = \"calibrate.stereo\"\npath = \"stereo.yaml\"\nsquare_m = 1.0\nmax_motion_px = 0.0\ninputs.stereo = \"images.stereo\"\n",
        folder.to_str().unwrap()
    );
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let yaml = std::fs::read_to_string(dir.path().join("stereo.yaml")).unwrap();
    for key in ["M1:", "D1:", "M2:", "D2:", "R:", "T:", "R1:", "R2:", "P1:", "P2:", "Q:", "image_width:"] {
        assert!(yaml.contains(key), "{key} missing from the calibration:\n{yaml}");
    }
    yaml.lines()
        .filter_map(|l| l.split_once(": "))
        .filter_map(|(k, v)| v.trim().parse::<f64>().ok().map(|v| (k.trim().to_string(), v)))
        .collect()
}

/// OpenCV's own RMS on the same images, if its Python bindings are installed.
fn opencv_rms(folder: &Path, left: &str, right: &str) -> Option<(f64, u64)> {
    let output = Command::new("python3")
        .arg(root().join("tests/calib/opencv_stereo_calibrate.py"))
        .args([folder.to_str().unwrap(), left, right, "9", "6"])
        .output()
        .ok()
        .filter(|o| o.status.success());
    let Some(output) = output else {
        eprintln!("skipped the OpenCV cross-check: pip install opencv-python-headless");
        return None;
    };
    let v: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    Some((v["rms"].as_f64().unwrap(), v["views"].as_u64().unwrap()))
}

#[test]
fn opencv_sample_images_calibrate_to_opencvs_own_rms() {
    let folder = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if !folder.join("left01.jpg").is_file() {
        eprintln!("skipped: install Debian's opencv-doc for OpenCV's stereo calibration images");
        return;
    }
    let report = calibrate(folder, "left??.jpg", "right??.jpg");
    let rms = report["rms"];
    assert!(rms > 0.0 && rms < 1.0, "rms {rms}");
    assert_eq!(report["views_used"], 13.0, "the 13 numbered pairs (there is no 10)");
    assert!(report["epipolar_error"] < 1.0);
    assert!((report["baseline"] - 3.34).abs() < 0.1, "baseline {} squares", report["baseline"]);
    if let Some((reference, views)) = opencv_rms(folder, "left??.jpg", "right??.jpg") {
        assert_eq!(views, 13);
        assert!((rms - reference).abs() < 0.01, "ours {rms:.5} px, OpenCV's {reference:.5} px");
    }
}

#[test]
fn mrpt_pairs_calibrate_to_opencvs_own_rms() {
    let folder = std::env::var_os("FLOW_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
        .join("mrpt_stereo_calib");
    if !folder.is_dir() {
        eprintln!("skipped: {} is absent", folder.display());
        return;
    }
    let report = calibrate(&folder, "*_left.jpg", "*_right.jpg");
    assert_eq!(report["views_used"], 4.0);
    assert!(report["rms"] < 0.5, "rms {}", report["rms"]);
    if let Some((reference, _)) = opencv_rms(&folder, "*_left.jpg", "*_right.jpg") {
        assert!((report["rms"] - reference).abs() < 0.01, "ours {} px, OpenCV's {reference} px", report["rms"]);
    }
}

#[test]
fn a_pair_calibrated_with_fixed_intrinsics_keeps_them_and_ros_reads_the_camera_info() {
    use flow_operators::calib::StereoCalibration;
    let folder = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if !folder.join("left01.jpg").is_file() {
        eprintln!("skipped: install Debian's opencv-doc for OpenCV's stereo calibration images");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let graph = |path: &str, extra: &str| {
        format!(
            "[nodes.images]\nop = \"images.replay\"\npath = {:?}\nleft = \"left??.jpg\"\nright = \"right??.jpg\"\n\
             [nodes.calib]\nop = \"calibrate.stereo\"\npath = \"{path}\"\nsquare_m = 1.0\nmax_motion_px = 0.0\n{extra}\n\
             inputs.stereo = \"images.stereo\"\n",
            folder.to_str().unwrap()
        )
    };
    let run = |name: &str, text: String| {
        std::fs::write(dir.path().join(name), text).unwrap();
        let output = flow_in(dir.path(), &["run", "--quiet", name]);
        assert!(output.status.success(), "{name}: {}", stderr(&output));
    };
    run("free.toml", graph("stereo.yaml", ""));
    run("fixed.toml", graph("fixed.yaml", "flags = [\"fix_intrinsic\"]\nintrinsics = \"stereo.yaml\""));
    let free = StereoCalibration::read(&dir.path().join("stereo.yaml")).unwrap();
    let fixed = StereoCalibration::read(&dir.path().join("fixed.yaml")).unwrap();
    let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-9 * x.abs().max(1.0));
    assert!(close(&fixed.cameras.m1, &free.cameras.m1) && close(&fixed.cameras.d2, &free.cameras.d2), "kept as given");
    let baseline = |c: &StereoCalibration| c.cameras.t.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!((baseline(&fixed) - baseline(&free)).abs() < 0.05 * baseline(&free), "the same rig");
    // The camera_info files beside it: what ROS reads (a YAML parser of its own), and flow reads them back.
    let ros = Command::new("python3")
        .args(["-c", "import sys, yaml, json; print(json.dumps(yaml.safe_load(open(sys.argv[1]))))"])
        .arg(dir.path().join("stereo-left.yaml"))
        .output()
        .unwrap();
    if ros.status.success() {
        let info: serde_json::Value = serde_json::from_slice(&ros.stdout).unwrap();
        assert_eq!(info["image_width"], 640);
        assert_eq!(info["distortion_model"], "plumb_bob");
        let k: Vec<f64> =
            info["camera_matrix"]["data"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!(close(&k, &free.cameras.m1), "K is M1");
        assert_eq!(info["projection_matrix"]["cols"], 4);
    } else {
        eprintln!("skipped the YAML check: pip install pyyaml");
    }
    let back =
        StereoCalibration::read_ros_pair(&dir.path().join("stereo-left.yaml"), &dir.path().join("stereo-right.yaml"))
            .unwrap();
    assert!(close(&back.p2, &free.p2) && close(&back.cameras.m2, &free.cameras.m2));
    // A flag that needs intrinsics without them, and intrinsics without the flag, are errors at their keys.
    std::fs::write(dir.path().join("bad.toml"), graph("x.yaml", "flags = [\"use_intrinsic_guess\"]")).unwrap();
    let check = flow_in(dir.path(), &["check", "bad.toml"]);
    assert!(stderr(&check).contains("start from `intrinsics`"), "{}", stderr(&check));
    std::fs::write(dir.path().join("bad2.toml"), graph("x.yaml", "intrinsics = \"stereo.yaml\"")).unwrap();
    let check = flow_in(dir.path(), &["check", "bad2.toml"]);
    assert!(stderr(&check).contains("need `fix_intrinsic` or `use_intrinsic_guess`"), "{}", stderr(&check));
}

#[test]
fn rectify_reads_the_two_files_of_opencvs_stereo_sample() {
    if !common::python_has("cv2", "opencv-python-headless") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    common::simulate(dir.path(), "parking-loop", "1", (320, 180), &["--images", "raw"]);
    let split = Command::new("python3")
        .arg(root().join("tests/calib/split_opencv.py"))
        .arg(dir.path().join("rig.yaml"))
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(split.status.success(), "{}", String::from_utf8_lossy(&split.stderr));
    let rectified = |name: &str, calibration: &str| {
        let graph = format!(
            "[nodes.play]\nop = \"mcap.replay\"\npath = \"walk.mcap\"\n\
             [nodes.rectify]\nop = \"rectify\"\n{calibration}\ninputs.stereo = \"play.stereo\"\n\
             [nodes.log]\nop = \"debug.json\"\npath = \"{name}.json\"\ninputs.in0 = \"rectify.stereo\"\n"
        );
        std::fs::write(dir.path().join(format!("{name}.toml")), graph).unwrap();
        flow_in(dir.path(), &["run", "--quiet", &format!("{name}.toml")])
    };
    let one = rectified("one", "calibration = \"rig.yaml\"");
    assert!(one.status.success(), "{}", stderr(&one));
    let sizeless = rectified("sizeless", "calibration = \"intrinsics.yml\"\nextrinsics = \"extrinsics.yml\"");
    assert!(stderr(&sizeless).contains("image_size = [WIDTH, HEIGHT]"), "says what is missing: {}", stderr(&sizeless));
    let zero =
        rectified("zero", "calibration = \"intrinsics.yml\"\nextrinsics = \"extrinsics.yml\"\nimage_size = [0, 180]");
    assert!(stderr(&zero).contains("both above 0"), "{}", stderr(&zero));
    let two =
        rectified("two", "calibration = \"intrinsics.yml\"\nextrinsics = \"extrinsics.yml\"\nimage_size = [320, 180]");
    assert!(two.status.success(), "{}", stderr(&two));
    let read = |name: &str| std::fs::read_to_string(dir.path().join(format!("{name}.json"))).unwrap();
    assert_eq!(read("two"), read("one"), "the same rectification from either layout");
}

#[test]
fn too_few_views_is_a_clear_error() {
    let folder = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if !folder.join("left01.jpg").is_file() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let graph = format!(
        "[nodes.images]\nop = \"images.replay\"\npath = {:?}\nleft = \"left01.jpg\"\nright = \"right01.jpg\"\n[nodes.calib]\nop = \"calibrate.stereo\"\npath = \"s.yaml\"\nmax_motion_px = 0.0\ninputs.stereo = \"images.stereo\"\n",
        folder.to_str().unwrap()
    );
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert_eq!(output.status.code(), Some(1));
    assert!(
        stderr(&output).contains("only 1 usable views of the 9x6 board")
            && stderr(&output).contains("at least 3 are needed"),
        "{}",
        stderr(&output)
    );
}

#[test]
fn rectification_with_the_calibration_helps_block_matching() {
    let folder = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if !folder.join("left01.jpg").is_file() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let images = format!(
        "[nodes.images]\nop = \"images.replay\"\npath = {:?}\nleft = \"left??.jpg\"\nright = \"right??.jpg\"\n",
        folder.to_str().unwrap()
    );
    let calibrate = format!(
        "{images}[nodes.calib]\nop = \"calibrate.stereo\"\npath = \"stereo.yaml\"\nmax_motion_px = 0.0\ninputs.stereo = \"images.stereo\"\n"
    );
    let compare = format!(
        "{images}[nodes.rect]\nop = \"rectify\"\ncalibration = \"stereo.yaml\"\ninputs.stereo = \"images.stereo\"\n\
         [nodes.raw]\nop = \"stereo.bm\"\nblock_size = 15\ninputs.stereo = \"images.stereo\"\n\
         [nodes.bm]\nop = \"stereo.bm\"\nblock_size = 15\ninputs.stereo = \"rect.stereo\"\n\
         [nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"raw.disparity\"\ninputs.in1 = \"bm.disparity\"\n"
    );
    for (name, graph) in [("calibrate.toml", calibrate), ("compare.toml", compare)] {
        std::fs::write(dir.path().join(name), graph).unwrap();
        let output = flow_in(dir.path(), &["run", "--quiet", name]);
        assert!(output.status.success(), "{name}: {}", stderr(&output));
    }
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    let mean = |input: &str| {
        let d: Vec<f64> =
            records.iter().filter(|r| r["input"] == input).map(|r| r["value"]["density"].as_f64().unwrap()).collect();
        d.iter().sum::<f64>() / d.len() as f64
    };
    assert!(mean("in1") > mean("in0") + 3.0, "density raw {:.1}% vs rectified {:.1}%", mean("in0"), mean("in1"));
}

#[test]
fn the_accelerometer_bias_of_a_still_phone_joins_the_calibration() {
    let folder = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if !folder.join("left01.jpg").is_file() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let stereo = format!(
        "[nodes.images]\nop = \"images.replay\"\npath = {:?}\nleft = \"left??.jpg\"\nright = \"right??.jpg\"\n[nodes.calib]\nop = \"calibrate.stereo\"\npath = \"stereo.yaml\"\nmax_motion_px = 0.0\ninputs.stereo = \"images.stereo\"\n",
        folder.to_str().unwrap()
    );
    // The simulator's calibration scenario: a still phone with bias [0.03, -0.02, 0.05] m/s².
    let imu = "[nodes.sim]\nop = \"sim.rig\"\nscenario = \"calibration\"\nwidth = 32\nheight = 24\nduration_s = 5.0\n[nodes.imu]\nop = \"calibrate.imu\"\ncalibration = \"stereo.yaml\"\ninputs.acceleration = \"sim.acceleration\"\n";
    for (name, graph) in [("stereo.toml", stereo.as_str()), ("imu.toml", imu)] {
        std::fs::write(dir.path().join(name), graph).unwrap();
        let output = flow_in(dir.path(), &["run", "--quiet", name]);
        assert!(output.status.success(), "{name}: {}", stderr(&output));
    }
    let yaml = std::fs::read_to_string(dir.path().join("stereo.yaml")).unwrap();
    let bias_line = yaml
        .split("accel_bias:")
        .nth(1)
        .and_then(|rest| rest.split("data: [").nth(1))
        .and_then(|d| d.split(']').next())
        .unwrap();
    let bias: Vec<f64> = bias_line.split(',').map(|v| v.trim().parse().unwrap()).collect();
    for (estimate, truth) in bias.iter().zip([0.03, -0.02, 0.05]) {
        assert!((estimate - truth).abs() < 0.01, "bias {bias:?}");
    }
    assert!(yaml.contains("rms:") && yaml.contains("accel_bias_samples: 500."), "the stereo report is kept:\n{yaml}");
}

#[test]
fn a_simulated_calibration_recording_recovers_the_true_rig() {
    // The dissertation's path: a chessboard video recorded to a file, replayed
    // into calibrate.stereo, which keeps only the frames where the board was still.
    let dir = tempfile::tempdir().unwrap();
    let sim = flow_in(
        dir.path(),
        &[
            "sim",
            "calibration",
            "--seconds",
            "20",
            "--width",
            "640",
            "--height",
            "360",
            "--calibration",
            "truth.yaml",
            "-o",
            "recordings/calibration.mcap",
            "-q",
        ],
    );
    assert!(sim.status.success(), "{}", stderr(&sim));
    // The shipped graph, with the simulated board's 5 cm squares.
    let graph = std::fs::read_to_string(root().join("graphs/calibrate.toml")).unwrap();
    assert!(graph.contains("square_m = 0.025"), "graphs/calibrate.toml changed its board");
    std::fs::create_dir_all(dir.path().join("graphs")).unwrap();
    std::fs::write(dir.path().join("graphs/calibrate.toml"), graph.replace("square_m = 0.025", "square_m = 0.05"))
        .unwrap();
    let run = flow_in(dir.path(), &["run", "--quiet", "graphs/calibrate.toml"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let read = |name: &str| flow_operators::calib::StereoCalibration::read(&dir.path().join(name)).unwrap();
    let (estimate, truth) = (read("data/rig.yaml"), read("truth.yaml"));
    let report: std::collections::HashMap<&str, f64> = estimate.report.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    assert!(report["rms"] < 0.5, "rms {}", report["rms"]);
    assert!(report["views_rejected_moving"] > 0.0, "moving frames are rejected: {report:?}");
    for (name, e, t) in
        [("fx", estimate.cameras.m1[0], truth.cameras.m1[0]), ("right fx", estimate.cameras.m2[0], truth.cameras.m2[0])]
    {
        assert!((e / t - 1.0).abs() < 0.02, "{name}: {e:.1} vs the true {t:.1}");
    }
    let baseline = report["baseline"];
    assert!((baseline - 0.12).abs() < 0.12 * 0.02, "baseline {baseline:.4} m vs the true 0.12 m");
}
