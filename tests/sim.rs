//! The simulator: deterministic, with the skew, ground truth and phone
//! sensors the scenarios describe, written by `flow sim` into MCAP.

mod common;

use std::path::Path;

use common::{flow_in, root, stderr, stdout};

fn run(dir: &Path, graph: &str) -> Vec<serde_json::Value> {
    std::fs::write(dir.join("g.toml"), graph).unwrap();
    let output = flow_in(dir, &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    serde_json::from_str(&std::fs::read_to_string(dir.join("out.json")).unwrap()).unwrap()
}

fn sim_graph(scenario: &str, extra: &str) -> String {
    format!(
        r#"
        [nodes.sim]
        op = "sim.rig"
        scenario = "{scenario}"
        width = 96
        height = 64
        {extra}
        [nodes.log]
        op = "debug.json"
        path = "out.json"
        inputs.in0 = "sim.stereo"
        inputs.in1 = "sim.truth"
        inputs.in2 = "sim.orientation"
        inputs.in3 = "sim.true_orientation"
        "#
    )
}

fn of<'a>(records: &'a [serde_json::Value], input: &str) -> Vec<&'a serde_json::Value> {
    records.iter().filter(|r| r["input"] == input).collect()
}

#[test]
fn the_same_seed_renders_the_same_recording() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let graph = sim_graph("parking-loop", "duration_s = 1.0");
    assert_eq!(run(a.path(), &graph), run(b.path(), &graph));
    let other = run(a.path(), &sim_graph("parking-loop", "duration_s = 1.0\nseed = 99"));
    let first = run(b.path(), &graph);
    assert_ne!(of(&other, "in0")[0]["value"]["left"]["digest"], of(&first, "in0")[0]["value"]["left"]["digest"]);
}

#[test]
fn software_sync_skews_up_to_a_frame_and_hardware_sync_not_at_all() {
    let dir = tempfile::tempdir().unwrap();
    let software = run(dir.path(), &sim_graph("parking-loop", "duration_s = 2.0"));
    let skews: Vec<i64> = of(&software, "in0").iter().map(|r| r["value"]["skew_ns"].as_i64().unwrap()).collect();
    assert_eq!(skews.len(), 60);
    assert!(skews.iter().all(|s| (0..=33_333_334).contains(s)), "{skews:?}");
    let mean = skews.iter().sum::<i64>() as f64 / skews.len() as f64;
    assert!((10e6..23e6).contains(&mean), "uniform over a frame has a mean near 16.7 ms, got {mean}");
    let hardware = run(dir.path(), &sim_graph("parking-loop", "duration_s = 1.0\nskew = \"hardware\""));
    assert!(of(&hardware, "in0").iter().all(|r| r["value"]["skew_ns"] == 0));
}

#[test]
fn nearest_frame_skews_go_both_ways_and_a_recording_keeps_them() {
    // Pairing each frame with the other camera's nearest: right images up to half a frame early or late.
    let dir = tempfile::tempdir().unwrap();
    let half_frame = ["--min-skew-ms", "-16.6", "--max-skew-ms", "16.6"];
    common::simulate(dir.path(), "parking-loop", "1", (96, 64), &half_frame);
    let replay = "[nodes.replay]\nop = \"mcap.replay\"\npath = \"walk.mcap\"\n\
                  [nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"replay.stereo\"\n";
    let replayed = run(dir.path(), replay);
    let skews: Vec<i64> = of(&replayed, "in0").iter().map(|r| r["value"]["skew_ns"].as_i64().unwrap()).collect();
    assert!(skews.iter().all(|s| (-16_600_000..=16_600_000).contains(s)), "{skews:?}");
    assert!(
        skews.iter().filter(|&&s| s < 0).count() >= 5 && skews.iter().filter(|&&s| s > 0).count() >= 5,
        "{skews:?}"
    );
    // The same skews as the simulator sent, the first pair's too: its early right image was
    // taken after the clock's zero, which is all a recording's stamps can hold.
    let simulated =
        run(dir.path(), &sim_graph("parking-loop", "duration_s = 1.0\nmin_skew_ms = -16.6\nmax_skew_ms = 16.6"));
    let sent: Vec<i64> = of(&simulated, "in0").iter().map(|r| r["value"]["skew_ns"].as_i64().unwrap()).collect();
    assert_eq!(skews, sent);
    for (extra, field) in [("min_skew_ms = 40.0", "min_skew_ms"), ("max_skew_ms = nan", "max_skew_ms")] {
        std::fs::write(dir.path().join("bad.toml"), sim_graph("parking-loop", extra)).unwrap();
        let output = flow_in(dir.path(), &["check", "bad.toml"]);
        assert!(!output.status.success() && stderr(&output).contains(field), "{extra}: {}", stderr(&output));
    }
}

#[test]
fn the_reported_skew_errs_by_the_jitter_and_bias_asked_for_and_the_images_do_not() {
    let dir = tempfile::tempdir().unwrap();
    let pairs = |extra: &str| {
        let records = run(dir.path(), &sim_graph("parking-loop", &format!("duration_s = 1.0\n{extra}")));
        of(&records, "in0")
            .iter()
            .map(|r| (r["value"]["skew_ns"].as_i64().unwrap(), r["value"]["right"]["digest"].clone()))
            .collect::<Vec<_>>()
    };
    let (exact, late, jittered) = (pairs(""), pairs("skew_bias_ms = 5.0"), pairs("skew_jitter_ms = 1.0"));
    for ((truth, image), ((biased, late_image), (noisy, noisy_image))) in exact.iter().zip(late.iter().zip(&jittered)) {
        assert!((biased - truth - 5_000_000).abs() <= 1, "{biased} reported for {truth}");
        assert!((noisy - truth).abs() <= 1_000_000, "{noisy} reported for {truth}");
        assert!(image == late_image && image == noisy_image, "the right images keep the true skew");
    }
    assert!(exact.iter().zip(&jittered).filter(|(a, b)| a.0 != b.0).count() > 25, "jitter moves the skews");
    std::fs::write(dir.path().join("bad.toml"), sim_graph("parking-loop", "skew_jitter_ms = -1.0")).unwrap();
    let output = flow_in(dir.path(), &["check", "bad.toml"]);
    assert!(!output.status.success() && stderr(&output).contains("skew_jitter_ms"), "{}", stderr(&output));
}

#[test]
fn ground_truth_walks_the_loop_and_the_phone_points_to_magnetic_north() {
    let dir = tempfile::tempdir().unwrap();
    let records = run(dir.path(), &sim_graph("parking-loop", "duration_s = 20.0"));
    let truth: Vec<[f64; 3]> = of(&records, "in1")
        .iter()
        .map(|r| {
            let t = &r["value"]["translation"];
            [t[0].as_f64().unwrap(), t[1].as_f64().unwrap(), t[2].as_f64().unwrap()]
        })
        .collect();
    assert_eq!(truth.len(), 600);
    assert!((truth[0][2] - 1.5).abs() < 0.05, "the cameras are 1.5 m up: {:?}", truth[0]);
    let walked: f64 =
        truth.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt()).sum();
    assert!((walked - 28.0).abs() < 1.5, "20 s at 1.4 m/s is 28 m, walked {walked:.2}");
    // The rotation vector's heading differs from the truth by the declination
    // at Santa Maria (about -16°) plus a little drift.
    let yaw = |r: &serde_json::Value| {
        let q: Vec<f64> = r["value"]["rotation_wxyz"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3])).to_degrees()
    };
    let (measured, true_) = (of(&records, "in2"), of(&records, "in3"));
    assert_eq!(measured.len(), 2000, "100 Hz for 20 s");
    let offset = (yaw(measured[0]) - yaw(true_[0]) + 540.0) % 360.0 - 180.0;
    assert!((-19.0..-13.0).contains(&offset), "heading offset {offset:.2}°");
    assert!(
        measured[0]["stamp_ns"].as_i64().unwrap() >= 180_000_000,
        "phone samples are on the phone's clock, 180 ms ahead"
    );
    assert_eq!(measured[0]["clock"], serde_json::json!({ "device": 0 }));
}

#[test]
fn gps_errors_stay_within_what_the_phone_reports() {
    let dir = tempfile::tempdir().unwrap();
    let graph = r#"
        [nodes.sim]
        op = "sim.rig"
        scenario = "open-field"
        width = 32
        height = 24
        duration_s = 60.0
        [nodes.log]
        op = "debug.json"
        path = "out.json"
        inputs.in0 = "sim.gps"
        inputs.in1 = "sim.true_gps"
    "#;
    let records = run(dir.path(), graph);
    let (fixes, truth) = (of(&records, "in0"), of(&records, "in1"));
    assert_eq!(fixes.len(), 60, "1 Hz for 60 s");
    let metres = |a: &serde_json::Value, b: &serde_json::Value| {
        let lat =
            (a["value"]["latitude_deg"].as_f64().unwrap() - b["value"]["latitude_deg"].as_f64().unwrap()).to_radians();
        let lon = (a["value"]["longitude_deg"].as_f64().unwrap() - b["value"]["longitude_deg"].as_f64().unwrap())
            .to_radians();
        6_371_008.8 * (lat.powi(2) + (lon * (-29.72f64).to_radians().cos()).powi(2)).sqrt()
    };
    let errors: Vec<f64> = fixes.iter().zip(&truth).map(|(f, t)| metres(f, t)).collect();
    let accuracies: Vec<f64> = fixes.iter().map(|f| f["value"]["accuracy_m"].as_f64().unwrap()).collect();
    assert!(accuracies.iter().all(|a| (3.0..=12.0).contains(a)), "{accuracies:?}");
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    assert!((1.0..20.0).contains(&rms), "GPS error rms {rms:.1} m");
    assert!(
        errors.windows(2).filter(|w| (w[1] - w[0]).abs() < 5.0).count() > 45,
        "the error is correlated from fix to fix"
    );
}

#[test]
fn flow_sim_writes_every_stream_and_the_true_rig_into_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let output = flow_in(
        dir.path(),
        &["sim", "car-loop", "--seconds", "2", "--width", "64", "--height", "48", "-o", "car.mcap", "-q"],
    );
    assert!(output.status.success(), "{}", stderr(&output));
    let info = stdout(&flow_in(dir.path(), &["mcap-info", "car.mcap"]));
    for topic in [
        "/camera/left/image",
        "/camera/right/image",
        "/ground_truth/pose",
        "/phone/rotation_vector",
        "/phone/linear_acceleration",
        "/phone/gps",
        "/ground_truth/rotation_vector",
        "/ground_truth/linear_acceleration",
        "/ground_truth/gps",
    ] {
        assert!(info.contains(topic), "{topic} missing:\n{info}");
    }
    let text = String::from_utf8_lossy(&std::fs::read(dir.path().join("car.mcap")).unwrap()).into_owned();
    assert!(text.contains("flow.rig") && text.contains("declination_deg") && text.contains("left_fx_fy_cx_cy"));
    // Every simulated stream replays, true values included.
    std::fs::write(
        dir.path().join("play.toml"),
        "[nodes.play]\nop = \"mcap.replay\"\npath = \"car.mcap\"\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"play.true_gps\"\ninputs.in1 = \"play.gps\"\ninputs.in2 = \"play.true_acceleration\"\ninputs.in3 = \"play.truth\"\n",
    )
    .unwrap();
    let records = run(dir.path(), &std::fs::read_to_string(dir.path().join("play.toml")).unwrap());
    assert_eq!((of(&records, "in0").len(), of(&records, "in1").len()), (2, 2));
    assert_eq!((of(&records, "in2").len(), of(&records, "in3").len()), (200, 60));
}

#[test]
fn the_main_graph_runs_the_whole_pipeline_on_a_simulated_sample() {
    // The README's main command on 8 s of the parking loop: every fusion
    // mode's trajectory, the verdicts and the map come out, and `flow eval` reads them.
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("graphs")).unwrap();
    std::fs::copy(root().join("graphs/offline.toml"), dir.path().join("graphs/offline.toml")).unwrap();
    let sim = flow_in(
        dir.path(),
        &[
            "sim",
            "parking-loop",
            "--seconds",
            "8",
            "--width",
            "640",
            "--height",
            "360",
            "--calibration",
            "data/sample-rig.yaml",
            "-o",
            "data/sample.mcap",
            "-q",
        ],
    );
    assert!(sim.status.success(), "{}", stderr(&sim));
    let output = flow_in(dir.path(), &["run", "--quiet", "graphs/offline.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    let out = dir.path().join("out/offline");
    let lines = |name: &str| std::fs::read_to_string(out.join(name)).unwrap().lines().count();
    assert_eq!(lines("truth.tum"), 240);
    assert_eq!(lines("vo.tum"), 240, "unfiltered VO has a pose per frame");
    assert_eq!(lines("verdicts.csv"), 241, "a verdict per frame, and the header");
    let kept = lines("vo_filtered.tum");
    assert!(kept > 20 && kept < 240 && lines("vo_rotation.tum") == kept, "eq. 4.2 has a pose per kept frame: {kept}");
    assert_eq!(lines("weighted.tum"), 240, "the weighted fusion has a pose per frame (on every frame's VO)");
    assert_eq!(lines("gps.tum"), 8, "one GPS pose per fix");
    let ply = std::fs::read(out.join("map.ply")).unwrap();
    assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0\n"), "a binary PLY map");
    let estimates: Vec<String> = ["vo", "vo_filtered", "vo_rotation", "vo_sensors", "weighted", "gps"]
        .iter()
        .flat_map(|m| ["--estimate".to_string(), format!("{m}=out/offline/{m}.tum")])
        .collect();
    let mut args = vec!["eval", "--truth", "out/offline/truth.tum", "--anchor", "none", "-o", "out/eval"];
    args.extend(estimates.iter().map(String::as_str));
    let eval = flow_in(dir.path(), &args);
    assert!(eval.status.success(), "{}", stderr(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out/eval/report.json")).unwrap()).unwrap();
    let ate = |name: &str| {
        let t = report["trajectories"].as_array().unwrap().iter().find(|t| t[0] == name).unwrap();
        t[1]["accuracy"]["ate_m"].as_f64().unwrap()
    };
    assert!(ate("weighted") < 1.0, "the weighted fusion stays within a metre: {}", ate("weighted"));
    assert!(ate("gps") > ate("weighted"), "GPS alone is worse than the fusion");
    assert!(std::fs::read_to_string(dir.path().join("out/eval/trajectories.svg")).unwrap().contains("polyline"));
}

#[test]
fn a_scenario_file_of_ones_own_runs_and_a_bad_one_is_explained() {
    let dir = tempfile::tempdir().unwrap();
    let own =
        std::fs::read_to_string(root().join("scenarios/parking-loop.toml")).unwrap().replace("parking-loop", "my-loop");
    std::fs::write(dir.path().join("mine.toml"), own).unwrap();
    let records = run(dir.path(), &sim_graph("mine.toml", "duration_s = 0.5"));
    assert_eq!(of(&records, "in0").len(), 15);
    std::fs::write(dir.path().join("bad.toml"), "[scenario]\nname = \"bad\"\n").unwrap();
    std::fs::write(dir.path().join("g.toml"), sim_graph("bad.toml", "")).unwrap();
    let output = flow_in(dir.path(), &["check", "g.toml"]);
    assert_eq!(output.status.code(), Some(1));
    assert!(stderr(&output).contains("scenario `bad.toml`: missing field `latitude_deg`"), "{}", stderr(&output));
}
