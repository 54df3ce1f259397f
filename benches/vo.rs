//! Visual odometry cost per frame: `cargo bench --bench vo`.
//!
//! Runs `vo.stereo` on the KITTI 06 frames in ../shared/data (1226x370, when
//! present) and on a simulated 1280x720 walk rectified with its true
//! calibration, with one engine worker and with two, and reports the
//! operator's median and mean ms per frame, with flow's Lucas-Kanade (the
//! default) and with OpenCV's in the same run, and how many times faster. The engine shares the cores
//! between its workers and the nodes' own threads (OpenCV's pool, the native
//! matcher's bands): one worker on two cores gives each node two threads,
//! two workers one each. The full offline chain at 720p (rectify + StereoBM +
//! density filter + VO) is timed the same way, against the dissertation's
//! 3862.7 ms per frame.

use flow_engine::{GraphSpec, RunOptions, SourceFile, compile};

/// Median and mean ms per call of each named node, on `workers` engine
/// workers, and the first node's calls per second of the whole run.
fn run(graph: &str, nodes: &[&str], workers: usize) -> (Vec<(f64, f64)>, f64) {
    let registry = flow_operators::builtin_registry();
    let spec = GraphSpec::parse(SourceFile { path: "bench.toml".into(), text: graph.into() }).unwrap();
    let plan = compile(spec, &registry).unwrap_or_else(|e| panic!("{e}"));
    let report = flow_engine::run(&plan, &RunOptions { workers: Some(workers), ..RunOptions::default() }).unwrap();
    let times = nodes
        .iter()
        .map(|n| {
            let p = &report.node(n).unwrap().processing;
            (p.p50_us / 1e3, p.mean_us / 1e3)
        })
        .collect();
    let rate = nodes.first().map_or(0.0, |n| report.node(n).unwrap().processing.count as f64 / report.wall_s);
    (times, rate)
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    // A 4 s walk at 720p, hardware-synchronised, and its true calibration.
    let sim = flow_operators::sim::SimRig {
        scenario: "parking-loop".into(),
        width: Some(1280),
        height: Some(720),
        duration_s: Some(4.0),
        seed: None,
        skew: Some(flow_operators::sim::scenario::SkewMode::Hardware),
        max_skew_ms: None,
        min_skew_ms: None,
        skew_jitter_ms: None,
        skew_bias_ms: None,
    };
    let (scenario, truth) = flow_operators::sim::rig_truth(&sim).unwrap();
    let calibration = dir.path().join("rig.yaml");
    truth.calibration(&scenario).unwrap().write(&calibration, &[]).unwrap();
    // Rendered first into a raw recording, so rendering does not compete with what is timed.
    let recording = dir.path().join("walk.mcap");
    let record = format!(
        "[nodes.cam]\nop = \"sim.rig\"\nscenario = \"parking-loop\"\nwidth = 1280\nheight = 720\nduration_s = 4.0\nskew = \"hardware\"\n[nodes.rec]\nop = \"mcap.record\"\npath = {:?}\nimages = \"raw\"\ninputs.stereo = \"cam.stereo\"\n",
        recording.to_str().unwrap()
    );
    run(&record, &[], 1);
    let sim_node = format!(
        "[nodes.cam]\nop = \"mcap.replay\"\npath = {:?}\n[nodes.rectify]\nop = \"rectify\"\ncalibration = {:?}\ninputs.stereo = \"cam.stereo\"\n",
        recording.to_str().unwrap(),
        calibration.to_str().unwrap()
    );
    let vo = "[nodes.vo]\nop = \"vo.stereo\"\ninputs.stereo = \"STEREO\"\n[nodes.sink]\nop = \"null\"\ninputs.in = \"vo.pose\"\n";
    // The same VO with OpenCV's Lucas-Kanade, for the ratio.
    let with_opencv_flow =
        |graph: &str| graph.replace("op = \"vo.stereo\"\n", "op = \"vo.stereo\"\nengine = \"opencv\"\n");
    let chain = "[nodes.bm]\nop = \"stereo.bm\"\nnum_disparities = 64\nblock_size = 15\ninputs.stereo = \"rectify.stereo\"\n[nodes.filter]\nop = \"filter.density\"\ninputs.stereo = \"rectify.stereo\"\ninputs.disparity = \"bm.disparity\"\n";
    let kitti = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti06_0-50");
    println!("vo.stereo per frame, ms (median / mean), with flow's Lucas-Kanade and with OpenCV's (same run)\n");
    println!(
        "{:<28} {:>13} {:>13} {:>6} {:>13} {:>13} {:>6}",
        "", "1 worker", "OpenCV's LK", "ratio", "2 workers", "OpenCV's LK", "ratio"
    );
    let mut rows: Vec<(String, String, Vec<&str>)> = Vec::new();
    if kitti.is_dir() {
        let graph = format!(
            "[nodes.kitti]\nop = \"kitti.replay\"\npath = {:?}\n{}",
            kitti.to_str().unwrap(),
            vo.replace("STEREO", "kitti.stereo")
        );
        rows.push(("KITTI 06, 1226x370".into(), graph, vec!["vo"]));
    } else {
        println!("(KITTI 06 frames not found at {}: skipped)", kitti.display());
    }
    rows.push((
        "simulated walk, 1280x720".into(),
        format!("{sim_node}{}", vo.replace("STEREO", "rectify.stereo")),
        vec!["vo"],
    ));
    let full = format!("{sim_node}{chain}{}", vo.replace("STEREO", "filter.stereo"));
    for (name, graph, nodes) in &rows {
        let cells: Vec<String> = [1, 2]
            .map(|workers| {
                let (p50, mean) = run(graph, nodes, workers).0[0];
                let (cv_p50, cv_mean) = run(&with_opencv_flow(graph), nodes, workers).0[0];
                format!(
                    "{:>13} {:>13} {:>5.2}x",
                    format!("{p50:.1} / {mean:.1}"),
                    format!("{cv_p50:.1} / {cv_mean:.1}"),
                    cv_mean / mean
                )
            })
            .to_vec();
        println!("{name:<28} {} {}", cells[0], cells[1]);
    }
    println!("\noffline chain at 1280x720, ms per frame (mean), 1 / 2 workers:");
    for workers in [1, 2] {
        let (stages, fps) = run(&full, &["rectify", "bm", "filter", "vo"], workers);
        let total: f64 = stages.iter().map(|(_, mean)| mean).sum();
        let kept_note = "vo runs on kept frames only";
        println!(
            "  {workers} worker(s): rectify {:.1} + BM {:.1} + filter {:.2} + VO {:.1} = {total:.1} ms; {fps:.1} frames/s through the chain (dissertation 3862.7 ms, 0.26 fps; {kept_note})",
            stages[0].1, stages[1].1, stages[2].1, stages[3].1,
        );
    }
}
