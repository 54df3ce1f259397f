//! Helpers shared by the integration tests: running the `flow` binary.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A graph recording a simulated rig's pairs, rotation vector and GPS into
/// `rec.mcap` (raw images, 16 KiB chunks, so even short runs have many).
pub fn sim_recording(width: u32, height: u32, duration_s: f64) -> String {
    format!(
        "[nodes.sim]\nop = \"sim.rig\"\nscenario = \"parking-loop\"\nwidth = {width}\nheight = {height}\nduration_s = {duration_s:?}\n\
         [nodes.rec]\nop = \"mcap.record\"\npath = \"rec.mcap\"\nimages = \"raw\"\nchunk_kib = 16\n\
         inputs.stereo = \"sim.stereo\"\ninputs.orientation = \"sim.orientation\"\ninputs.gps = \"sim.gps\"\n"
    )
}

/// `flow sim SCENARIO --seconds S --width W --height H --calibration rig.yaml -o walk.mcap -q EXTRA`
/// in `dir`, which must succeed.
pub fn simulate(dir: &Path, scenario: &str, seconds: &str, size: (u32, u32), extra: &[&str]) {
    let (width, height) = (size.0.to_string(), size.1.to_string());
    let mut args = vec!["sim", scenario, "--seconds", seconds, "--width", &width, "--height", &height];
    args.extend(["--calibration", "rig.yaml", "-o", "walk.mcap", "-q"]);
    args.extend(extra);
    let sim = flow_in(dir, &args);
    assert!(sim.status.success(), "{}", stderr(&sim));
}

/// The repository root (tests run the binary from here, so paths in messages are relative).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `flow ARGS` run in `dir`.
pub fn flow_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(args)
        .current_dir(dir)
        .env("NO_COLOR", "1")
        .output()
        .expect("run flow")
}

/// `flow ARGS` run at the repository root.
pub fn flow(args: &[&str]) -> Output {
    flow_in(&root(), args)
}

/// A temporary folder holding a copy of `tests/graphs/good/NAME`, so runs
/// that write `out.json` beside the graph do not collide.
pub fn graph_copy(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join(name);
    std::fs::copy(root().join("tests/graphs/good").join(name), &path).expect("copy graph");
    (dir, path)
}

/// Standard error as text.
pub fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Standard output as text.
pub fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// A loopback port for test `n` of this process (processes differ by pid, so parallel runs do not collide).
pub fn test_port(n: u32) -> u16 {
    20000 + ((std::process::id() + n * 7919) % 20000) as u16
}

/// Connects to a server the test started on loopback `port`, retrying while it starts up (up to 30 s).
pub fn connect(port: u16) -> std::net::TcpStream {
    let started = std::time::Instant::now();
    loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            Ok(stream) => return stream,
            Err(_) if started.elapsed().as_secs() < 30 => std::thread::sleep(std::time::Duration::from_millis(50)),
            Err(e) => panic!("the server never listened on {port}: {e}"),
        }
    }
}

/// Whether the official Python MCAP packages are installed (scripts/setup installs them).
pub fn python_mcap() -> bool {
    python_has("mcap, mcap_protobuf, mcap_ros2", "mcap mcap-protobuf-support mcap-ros2-support")
}

/// Whether Python can import `modules` (comma-separated); says what to
/// install (`packages`, as scripts/setup does) if not.
pub fn python_has(modules: &str, packages: &str) -> bool {
    let ok =
        Command::new("python3").args(["-c", &format!("import {modules}")]).output().is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipped: the Python packages {packages} are missing (pip install {packages}, or scripts/setup)");
    }
    ok
}

/// Runs `tests/mcap/SCRIPT` with `args`; its standard output.
pub fn python(script: &str, args: &[&Path]) -> String {
    let output = Command::new("python3").arg(root().join("tests/mcap").join(script)).args(args).output().unwrap();
    assert!(output.status.success(), "{script} failed: {}", String::from_utf8_lossy(&output.stderr));
    String::from_utf8(output.stdout).unwrap()
}

/// Each pose of a TUM trajectory as (time, x, y, z).
pub fn tum_positions(tum: &str) -> Vec<[f64; 4]> {
    tum.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().take(4).map(|x| x.parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect()
}

/// The distance between two positions of [`tum_positions`], m.
pub fn distance(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    (1..4).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// The length of the path through [`tum_positions`], m.
pub fn path_length(positions: &[[f64; 4]]) -> f64 {
    positions.windows(2).map(|w| distance(&w[0], &w[1])).sum()
}

/// Sends SIGINT (as Ctrl-C) to a `flow run` and checks that it stopped in
/// order: the exit code shells expect after the signal (128 + 2).
pub fn interrupt(child: std::process::Child) {
    // SAFETY: kill(2) with a pid this test spawned and a valid signal number.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let output = child.wait_with_output().unwrap();
    assert_eq!(output.status.code(), Some(130), "{}", stderr(&output));
}
