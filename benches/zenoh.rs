//! Stereo pairs over Zenoh on loopback against an in-process edge, measured
//! in the same run: a simulated recording (raw images) replayed into
//! `null`, once in one process and once through `zenoh.publish` →
//! `zenoh.subscribe` in two, with raw and with JPEG images.
//!
//! - throughput: the replay as fast as it goes, frames/s from starting the
//!   processes to their end (so the split pays its second start-up and the
//!   connection, about 0.3 s), and CPU per frame (user + system time of
//!   every process);
//! - latency at 30 fps (`--realtime`): capture → sink p50/p99, from the
//!   sink's metrics;
//! - bandwidth: bytes per pair on the link (the subscriber's status).
//!
//! `cargo bench --bench zenoh` (1280x720; `-- 640 360` for another size).

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use serde_json::Value;

const PORT: u16 = 17931;

fn flow(dir: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_flow"));
    command.current_dir(dir).env("NO_COLOR", "1").stdout(Stdio::null()).stderr(Stdio::null());
    command
}

fn run(dir: &Path, args: &[&str]) {
    let status = flow(dir).args(args).status().expect("run flow");
    assert!(status.success(), "flow {args:?} failed");
}

fn wait(child: Child) {
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success(), "flow failed: {}", String::from_utf8_lossy(&output.stderr));
}

/// User + system CPU time of the terminated children so far, s.
fn children_cpu_s() -> f64 {
    // SAFETY: getrusage(2) fills the struct it is given.
    let usage = unsafe {
        let mut usage = std::mem::zeroed::<libc::rusage>();
        libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage);
        usage
    };
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    seconds(usage.ru_utime) + seconds(usage.ru_stime)
}

/// One way of moving the pairs.
#[derive(Clone, Copy)]
enum Edge {
    InProcess,
    Zenoh(&'static str),
}

impl Edge {
    fn name(self) -> String {
        match self {
            Edge::InProcess => "in-process edge".into(),
            Edge::Zenoh(images) => format!("Zenoh, {images}"),
        }
    }
}

/// What one run measured.
struct Measured {
    frames_per_s: f64,
    cpu_ms_per_frame: f64,
    latency_p50_ms: f64,
    latency_p99_ms: f64,
    bytes_per_pair: Option<f64>,
}

fn write_graphs(dir: &Path, edge: Edge) {
    let replay = "[nodes.replay]\nop = \"mcap.replay\"\npath = \"sim.mcap\"\n";
    let sink = |from: &str| format!("[nodes.sink]\nop = \"null\"\ninputs.in = \"{from}\"\n");
    match edge {
        Edge::InProcess => std::fs::write(dir.join("one.toml"), format!("{replay}{}", sink("replay.stereo"))).unwrap(),
        Edge::Zenoh(images) => {
            let endpoint = format!("[\"tcp/127.0.0.1:{PORT}\"]");
            let rig = format!(
                "{replay}[nodes.link]\nop = \"zenoh.publish\"\nprefix = \"bench\"\nlisten = {endpoint}\n\
                 images = \"{images}\"\nwait_for_subscriber_s = 30.0\ninputs.stereo = \"replay.stereo\"\n"
            );
            let base = format!(
                "[nodes.link]\nop = \"zenoh.subscribe\"\nprefix = \"bench\"\nconnect = {endpoint}\n{}\
                 [nodes.status]\nop = \"debug.json\"\npath = \"status.json\"\ninputs.in0 = \"link.status\"\n",
                sink("link.stereo")
            );
            std::fs::write(dir.join("rig.toml"), rig).unwrap();
            std::fs::write(dir.join("base.toml"), base).unwrap();
        }
    }
}

fn latency_ms(metrics: &Path) -> (f64, f64) {
    let metrics: Value = serde_json::from_str(&std::fs::read_to_string(metrics).unwrap()).unwrap();
    let sink = metrics["nodes"].as_array().unwrap().iter().find(|n| n["name"] == "sink").unwrap();
    (sink["latency"]["p50_us"].as_f64().unwrap() / 1e3, sink["latency"]["p99_us"].as_f64().unwrap() / 1e3)
}

/// Runs the graphs of `edge`; `realtime` paces the replay.
fn once(dir: &Path, edge: Edge, realtime: bool) -> f64 {
    let pace: &[&str] = if realtime { &["--realtime"] } else { &[] };
    let started = Instant::now();
    match edge {
        Edge::InProcess => run(dir, &[&["run", "--quiet", "--metrics", "m.json"], pace, &["one.toml"]].concat()),
        Edge::Zenoh(_) => {
            let base = flow(dir).args(["run", "--quiet", "--metrics", "m.json", "base.toml"]).spawn().unwrap();
            run(dir, &[&["run", "--quiet"], pace, &["rig.toml"]].concat());
            wait(base);
        }
    }
    started.elapsed().as_secs_f64()
}

fn measure(dir: &Path, edge: Edge, frames: u64) -> Measured {
    write_graphs(dir, edge);
    let cpu = children_cpu_s();
    let wall_s = once(dir, edge, false);
    let cpu_s = children_cpu_s() - cpu;
    once(dir, edge, true);
    let (p50, p99) = latency_ms(&dir.join("m.json"));
    let bytes_per_pair = matches!(edge, Edge::Zenoh(_)).then(|| {
        let records: Vec<Value> =
            serde_json::from_str(&std::fs::read_to_string(dir.join("status.json")).unwrap()).unwrap();
        let status = &records.last().unwrap()["value"]["json"];
        status["bytes"].as_f64().unwrap() / status["received"].as_f64().unwrap()
    });
    Measured {
        frames_per_s: frames as f64 / wall_s,
        cpu_ms_per_frame: cpu_s * 1e3 / frames as f64,
        latency_p50_ms: p50,
        latency_p99_ms: p99,
        bytes_per_pair,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let width: u32 = args.first().and_then(|a| a.parse().ok()).unwrap_or(1280);
    let height: u32 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(720);
    let seconds = 8;
    let frames = seconds * 30;
    let dir = tempfile::tempdir().unwrap();
    let (w, h, s) = (width.to_string(), height.to_string(), seconds.to_string());
    run(
        dir.path(),
        &[
            "sim",
            "parking-loop",
            "--seconds",
            &s,
            "--width",
            &w,
            "--height",
            &h,
            "--images",
            "raw",
            "-o",
            "sim.mcap",
            "-q",
        ],
    );
    println!(
        "{width}x{height} gray stereo pairs, {frames} frames of the simulated parking loop, replayed from raw images"
    );
    println!(
        "{:<18} {:>9} {:>13} {:>15} {:>15} {:>12} {:>14}",
        "edge", "frames/s", "× in-process", "CPU ms/frame", "p50 ms @30fps", "p99 ms", "MB/s @30fps"
    );
    let mut baseline = None;
    for edge in [Edge::InProcess, Edge::Zenoh("raw"), Edge::Zenoh("jpeg")] {
        let m = measure(dir.path(), edge, frames);
        let base = *baseline.get_or_insert(m.frames_per_s);
        let bandwidth = m.bytes_per_pair.map_or("-".into(), |b| format!("{:.1}", b * 30.0 / 1e6));
        println!(
            "{:<18} {:>9.1} {:>13.2} {:>15.2} {:>15.1} {:>12.1} {:>14}",
            edge.name(),
            m.frames_per_s,
            m.frames_per_s / base,
            m.cpu_ms_per_frame,
            m.latency_p50_ms,
            m.latency_p99_ms,
            bandwidth
        );
    }
}
