//! Stereo matching on real pairs with ground truth: the Middlebury pairs in
//! ../shared/data/middlebury and Aloe from Debian's opencv-doc. Prints the
//! bad-pixel table of docs/stereo.md (`cargo test --test stereo -- --nocapture`).

mod common;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use flow_engine::payload::{Image, PixelFormat, StereoPair};
use flow_engine::{BuildContext, Header, Message, NodeImpl, Outputs, Payload, PortType, Timestamp};

fn gray(path: &Path) -> Image {
    let image = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).into_luma8();
    let (w, h) = image.dimensions();
    Image::packed(w, h, PixelFormat::Gray8, image.into_raw()).unwrap()
}

/// Runs a matcher operator on one pair; returns disparities in px (None: unmatched) and the density.
fn match_pair(op: &str, params: &str, left: &Image, right: &Image) -> (Vec<Option<f32>>, f32) {
    let registry = flow_operators::builtin_registry();
    let params: toml::Table = toml::from_str(params).unwrap();
    let ctx = BuildContext::standalone("test", std::path::Path::new("."));
    let NodeImpl::Transform(mut node) =
        registry.get(op).unwrap().factory.build(&params, &ctx).unwrap_or_else(|e| panic!("{e}"))
    else {
        panic!("{op} is a transform")
    };
    let pair = StereoPair { left: left.clone(), right: right.clone(), skew_ns: Some(0), geometry: None };
    let msg = Message {
        header: Header { stamp: Timestamp::dataset(0), seq: 0, origin_ns: 0 },
        payload: Payload::Stereo(Arc::new(pair)),
    };
    let mut out = Outputs::detached(&[PortType::Disparity]);
    node.process(0, &msg, &mut out).unwrap();
    let Payload::Disparity(d) = &out.captured()[0].1.payload else { panic!("a disparity") };
    let min_disparity: i32 = params.get("min_disparity").and_then(|v| v.as_integer()).unwrap_or(0) as i32;
    let values = d
        .map
        .data()
        .chunks_exact(2)
        .map(|p| {
            let v = i16::from_ne_bytes([p[0], p[1]]);
            (v as i32 >= min_disparity * 16).then_some(v as f32 / 16.0)
        })
        .collect();
    (values, d.density)
}

/// Share of ground-truth pixels whose estimate is off by more than 1 and 2 px (unmatched counts as bad).
fn bad_pixels(estimate: &[Option<f32>], truth: &[u8], scale: f32) -> (f64, f64) {
    let (mut total, mut bad1, mut bad2) = (0usize, 0usize, 0usize);
    for (e, t) in estimate.iter().zip(truth) {
        if *t == 0 {
            continue;
        }
        total += 1;
        let error = e.map_or(f32::INFINITY, |e| (e - *t as f32 / scale).abs());
        bad1 += (error > 1.0) as usize;
        bad2 += (error > 2.0) as usize;
    }
    (100.0 * bad1 as f64 / total as f64, 100.0 * bad2 as f64 / total as f64)
}

struct Scene {
    name: &'static str,
    left: PathBuf,
    right: PathBuf,
    truth: PathBuf,
    scale: f32,
}

fn scenes() -> Vec<Scene> {
    let mut scenes = Vec::new();
    let middlebury = std::env::var_os("FLOW_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| common::root().join("../shared/data"))
        .join("middlebury");
    if middlebury.is_dir() {
        for (name, l, r, gt, scale) in [
            ("tsukuba", "im3.png", "im4.png", "disp3.pgm", 16.0),
            ("venus", "im2.png", "im6.png", "disp2.pgm", 8.0),
            ("teddy", "im2.png", "im6.png", "disp2.png", 4.0),
            ("cones", "im2.png", "im6.png", "disp2.png", 4.0),
        ] {
            let dir = middlebury.join(name);
            scenes.push(Scene { name, left: dir.join(l), right: dir.join(r), truth: dir.join(gt), scale });
        }
    } else {
        eprintln!("skipped Middlebury: {} is absent", middlebury.display());
    }
    let doc = Path::new("/usr/share/doc/opencv-doc/examples/data");
    if doc.join("aloeGT.png").is_file() {
        scenes.push(Scene {
            name: "aloe",
            left: doc.join("aloeL.jpg"),
            right: doc.join("aloeR.jpg"),
            truth: doc.join("aloeGT.png"),
            scale: 1.0,
        });
    } else {
        eprintln!("skipped Aloe: install Debian's opencv-doc");
    }
    scenes
}

#[test]
fn bm_and_sgbm_bad_pixel_rates_on_middlebury_and_aloe() {
    let scenes = scenes();
    if scenes.is_empty() {
        return;
    }
    println!("| scene | matcher | bad > 1 px | bad > 2 px | density |\n|---|---|---|---|---|");
    for scene in scenes {
        let (left, right) = (gray(&scene.left), gray(&scene.right));
        let truth = image::open(&scene.truth).unwrap().into_luma8().into_raw();
        let max = *truth.iter().max().unwrap() as f32 / scene.scale;
        let range = ((max as i32 + 16) / 16) * 16;
        let bm = format!(
            "num_disparities = {range}\nblock_size = 9\nspeckle_window_size = 100\nspeckle_range = 32\nuniqueness_ratio = 10\n"
        );
        let sgbm = format!(
            "num_disparities = {range}\nblock_size = 5\np1 = 200\np2 = 800\nuniqueness_ratio = 10\nspeckle_window_size = 100\nspeckle_range = 32\ndisp12_max_diff = 1\n"
        );
        for (op, params) in [("stereo.bm", &bm), ("stereo.sgbm", &sgbm)] {
            let (estimate, density) = match_pair(op, params, &left, &right);
            let (bad1, bad2) = bad_pixels(&estimate, &truth, scene.scale);
            println!("| {} | {op} | {bad1:.1}% | {bad2:.1}% | {density:.1}% |", scene.name);
            assert!(density > 20.0, "{} {op}: density {density}", scene.name);
            // Generous bounds: a regression (wrong disparity scale, a copy gone
            // wrong, swapped images) sends these towards 100%.
            assert!(bad2 < 60.0, "{} {op}: {bad2:.1}% of pixels off by more than 2 px", scene.name);
        }
    }
}

#[test]
fn sgbm_beats_bm_where_texture_is_poor() {
    let Some(scene) = scenes().into_iter().find(|s| s.name == "teddy") else { return };
    let (left, right) = (gray(&scene.left), gray(&scene.right));
    let truth = image::open(&scene.truth).unwrap().into_luma8().into_raw();
    let (bm, _) = match_pair("stereo.bm", "num_disparities = 64\nblock_size = 9\n", &left, &right);
    let (sgbm, _) =
        match_pair("stereo.sgbm", "num_disparities = 64\nblock_size = 5\np1 = 200\np2 = 800\n", &left, &right);
    assert!(bad_pixels(&sgbm, &truth, 4.0).1 < bad_pixels(&bm, &truth, 4.0).1);
}

#[test]
fn parameters_opencv_would_reject_are_caught_by_check() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("g.toml"),
        "[nodes.cam]\nop = \"test.pattern\"\n[nodes.bm]\nop = \"stereo.bm\"\nnum_disparities = 60\nblock_size = 8\ninputs.stereo = \"cam.stereo\"\n[nodes.sgbm]\nop = \"stereo.sgbm\"\np1 = 10\np2 = 5\ninputs.stereo = \"cam.stereo\"\n[nodes.a]\nop = \"null\"\ninputs.in = \"bm.disparity\"\n[nodes.b]\nop = \"null\"\ninputs.in = \"sgbm.disparity\"\n",
    )
    .unwrap();
    let output = common::flow_in(dir.path(), &["check", "g.toml"]);
    let text = common::stderr(&output);
    assert!(text.contains("must be a multiple of 16") && text.contains("`p2` must be at least `p1`"), "{text}");
}

#[test]
fn the_density_filter_drops_the_more_skewed_pairs() {
    // test.pattern's right image is taken up to 33 ms late, and the pattern
    // moves meanwhile: the more skew, the worse BM matches.
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("g.toml"),
        r#"
        [nodes.cam]
        op = "test.pattern"
        width = 320
        height = 240
        frames = 120
        max_skew_ms = 33.3
        [nodes.bm]
        op = "stereo.bm"
        num_disparities = 32
        block_size = 15
        inputs.stereo = "cam.stereo"
        [nodes.filter]
        op = "filter.density"
        inputs.stereo = "cam.stereo"
        inputs.disparity = "bm.disparity"
        [nodes.log]
        op = "debug.json"
        path = "out.json"
        inputs.in0 = "filter.verdict"
        inputs.in1 = "filter.stereo"
        inputs.in2 = "cam.stereo"
        "#,
    )
    .unwrap();
    let output = common::flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", common::stderr(&output));
    let records: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    let verdicts: Vec<&serde_json::Value> = records.iter().filter(|r| r["input"] == "in0").collect();
    let skews: Vec<i64> =
        records.iter().filter(|r| r["input"] == "in2").map(|r| r["value"]["skew_ns"].as_i64().unwrap()).collect();
    assert_eq!(verdicts.len(), 120, "a verdict for every frame");
    let kept = records.iter().filter(|r| r["input"] == "in1").count();
    assert_eq!(
        kept,
        verdicts.iter().filter(|v| v["value"]["json"]["kept"] == true).count(),
        "kept pairs are passed on"
    );
    let mean = |keep: bool| {
        let s: Vec<i64> =
            verdicts.iter().zip(&skews).filter(|(v, _)| v["value"]["json"]["kept"] == keep).map(|(_, s)| *s).collect();
        s.iter().sum::<i64>() as f64 / s.len().max(1) as f64 / 1e6
    };
    assert!(kept > 10 && kept < 120, "{kept} kept");
    assert!(
        mean(true) < mean(false),
        "kept pairs average {:.1} ms of skew, dropped ones {:.1} ms",
        mean(true),
        mean(false)
    );
}

#[test]
fn kitti_frames_make_a_coloured_map_in_a_valid_ply() {
    let kitti = std::env::var_os("FLOW_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| common::root().join("../shared/data"))
        .join("kitti06_0-50");
    if !kitti.is_dir() {
        eprintln!("skipped: {} is absent", kitti.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let graph = format!(
        r#"
        [nodes.kitti]
        op = "kitti.replay"
        path = {:?}
        [nodes.bm]
        op = "stereo.bm"
        num_disparities = 96
        block_size = 15
        inputs.stereo = "kitti.stereo"
        [nodes.points]
        op = "pointcloud"
        f = 707.0912
        cu = 601.8873
        cv = 183.1104
        baseline_m = 0.5372
        step = 4
        inputs.pose = "kitti.truth"
        inputs.disparity = "bm.disparity"
        [nodes.map]
        op = "ply.write"
        path = "map.ply"
        voxel_m = 0.2
        inputs.cloud = "points.cloud"
        "#,
        kitti.to_str().unwrap()
    );
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = common::flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", common::stderr(&output));
    let ply = std::fs::read(dir.path().join("map.ply")).unwrap();
    let end = ply.windows(11).position(|w| w == b"end_header\n").expect("a PLY header") + 11;
    let header = String::from_utf8_lossy(&ply[..end]).into_owned();
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"), "{header}");
    let vertices: usize = header.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().parse().unwrap();
    assert!(vertices > 5_000, "{vertices} points");
    assert_eq!(ply.len() - end, vertices * 15, "3 floats and 3 bytes per vertex");
    // The car drives 60 m forward (+z): the map spans about that, not more.
    let z: Vec<f32> = ply[end..].chunks_exact(15).map(|v| f32::from_le_bytes([v[8], v[9], v[10], v[11]])).collect();
    let (min, max) = z.iter().fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    assert!(min > -5.0 && max < 100.0 && max - min > 40.0, "z from {min} to {max}");
}

#[test]
fn a_simulated_walk_reproduces_table_4_1() {
    // The shipped study graph on a short simulated walk with known skews,
    // rectified with the simulator's true calibration.
    let dir = tempfile::tempdir().unwrap();
    let sim = common::flow_in(
        dir.path(),
        &[
            "sim",
            "parking-loop",
            "--seconds",
            "6",
            "--width",
            "640",
            "--height",
            "360",
            "--calibration",
            "rig.yaml",
            "-o",
            "study.mcap",
            "-q",
        ],
    );
    assert!(sim.status.success(), "{}", common::stderr(&sim));
    let graph = std::fs::read_to_string(common::root().join("graphs/density-study.toml"))
        .unwrap()
        .replace("../data/study.mcap", "study.mcap")
        .replace("../data/study-rig.yaml", "rig.yaml")
        .replace("../out/study/", "");
    std::fs::write(dir.path().join("study.toml"), graph).unwrap();
    let run = common::flow_in(dir.path(), &["run", "--quiet", "study.toml"]);
    assert!(run.status.success(), "{}", common::stderr(&run));
    let eval =
        common::flow_in(dir.path(), &["eval", "--verdicts", "bm=bm.csv", "--verdicts", "sgbm=sgbm.csv", "-o", "eval"]);
    assert!(eval.status.success(), "{}", common::stderr(&eval));
    println!("{}", common::stdout(&eval));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("eval/report.json")).unwrap()).unwrap();
    let filter = |name: &str| report["filters"].as_array().unwrap().iter().find(|f| f[0] == name).unwrap()[1].clone();
    let (bm, sgbm) = (filter("bm"), filter("sgbm"));
    assert_eq!(bm["frames"], 180);
    let variation =
        |f: &serde_json::Value| f["density_synced"].as_f64().unwrap() / f["density_desynced"].as_f64().unwrap();
    assert!(variation(&bm) > 1.1, "BM loses density when the cameras drift apart: {bm}");
    assert!(variation(&bm) > variation(&sgbm), "BM is the more sensitive matcher, as in Table 4.1");
    let class = &bm["classification"];
    assert!(class["precision"].as_f64().unwrap() > 0.8, "dropped frames are mostly desynchronised: {class}");
    assert!(class["recall"].as_f64().unwrap() > 0.3, "{class}");
    assert!(bm["density_kept"].as_f64() > bm["density"].as_f64(), "filtering raises the mean density (Table 5.1)");
    let svg = std::fs::read_to_string(dir.path().join("eval/density.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("polyline"), "a density plot");
}
