//! The public-dataset sources on the real samples in ../shared/data (or
//! $FLOW_DATA); each test skips with a message where the data is absent.

mod common;

use std::path::PathBuf;

use common::{flow_in, stderr};

fn data(folder: &str) -> Option<PathBuf> {
    let base =
        std::env::var_os("FLOW_DATA").map(PathBuf::from).unwrap_or_else(|| common::root().join("../shared/data"));
    let path = base.join(folder);
    if !path.is_dir() {
        eprintln!("skipped: {} is absent (set FLOW_DATA to the folder holding {folder})", path.display());
        return None;
    }
    Some(path)
}

fn run(graph: &str) -> Vec<serde_json::Value> {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("g.toml"), graph).unwrap();
    let output = flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", stderr(&output));
    serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap()
}

fn path_length(translations: &[[f64; 3]]) -> f64 {
    translations.windows(2).map(|w| ((0..3).map(|i| (w[1][i] - w[0][i]).powi(2)).sum::<f64>()).sqrt()).sum()
}

fn translation(record: &serde_json::Value) -> [f64; 3] {
    let t = &record["value"]["translation"];
    [t[0].as_f64().unwrap(), t[1].as_f64().unwrap(), t[2].as_f64().unwrap()]
}

#[test]
fn kitti_sequence_replays_pairs_and_ground_truth_in_order() {
    let Some(kitti) = data("kitti06_0-50") else { return };
    let records = run(&format!(
        "[nodes.kitti]\nop = \"kitti.replay\"\npath = {:?}\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"kitti.stereo\"\ninputs.in1 = \"kitti.truth\"\n",
        kitti.to_str().unwrap()
    ));
    let pairs: Vec<_> = records.iter().filter(|r| r["input"] == "in0").collect();
    let truth: Vec<_> = records.iter().filter(|r| r["input"] == "in1").collect();
    assert_eq!((pairs.len(), truth.len()), (51, 51));
    assert_eq!(
        (pairs[0]["value"]["left"]["width"].as_u64(), pairs[0]["value"]["left"]["height"].as_u64()),
        (Some(1226), Some(370))
    );
    assert_eq!(pairs[1]["stamp_ns"], 100_000_000, "10 Hz without times.txt");
    let translations: Vec<[f64; 3]> = truth.iter().map(|r| translation(r)).collect();
    assert_eq!(translations[0], [0.0, -1.110223e-16, 2.220446e-16]);
    let length = path_length(&translations);
    assert!((length - 59.9).abs() < 0.5, "ground truth path is {length:.2} m; the README says 59.9 m");
}

#[test]
fn euroc_sequence_replays_pairs_accelerometer_and_camera_ground_truth() {
    let Some(euroc) = data("euroc_v101_micro") else { return };
    let records = run(&format!(
        "[nodes.euroc]\nop = \"euroc.replay\"\npath = {:?}\ntruth = {:?}\n[nodes.log]\nop = \"debug.json\"\npath = \"out.json\"\ninputs.in0 = \"euroc.stereo\"\ninputs.in1 = \"euroc.acceleration\"\ninputs.in2 = \"euroc.truth\"\n",
        euroc.to_str().unwrap(),
        euroc.join("groundtruth_openvins/V1_01_easy.txt").to_str().unwrap()
    ));
    let count = |input: &str| records.iter().filter(|r| r["input"] == input).count();
    assert_eq!(count("in0"), 95);
    let accel = count("in1");
    assert!((900..1000).contains(&accel), "{accel} IMU samples over 4.9 s at 200 Hz");
    assert!(count("in2") >= 90);
    let stamps: Vec<i64> = records.iter().map(|r| r["stamp_ns"].as_i64().unwrap()).collect();
    assert!(stamps.windows(2).all(|w| w[0] <= w[1]), "images, IMU and truth are merged in time order");
    let truth: Vec<[f64; 3]> = records.iter().filter(|r| r["input"] == "in2").map(translation).collect();
    assert!(path_length(&truth) < 0.1, "the MAV sits still in these frames");
}

#[test]
fn a_folder_that_is_not_a_dataset_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("g.toml"),
        "[nodes.k]\nop = \"kitti.replay\"\npath = \"nowhere\"\n[nodes.e]\nop = \"euroc.replay\"\npath = \"nowhere\"\n[nodes.a]\nop = \"null\"\ninputs.in = \"k.stereo\"\n[nodes.b]\nop = \"null\"\ninputs.in = \"e.stereo\"\n",
    )
    .unwrap();
    let output = flow_in(dir.path(), &["check", "g.toml"]);
    assert_eq!(output.status.code(), Some(1));
    let text = stderr(&output);
    assert!(
        text.contains("is not a KITTI sequence folder") && text.contains("mav0/cam0/data.csv` is missing"),
        "{text}"
    );
    assert!(text.contains("2 problems"), "{text}");
}
