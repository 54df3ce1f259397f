//! Signals at any moment: SIGINT once or twice, SIGTERM, on a simulated rig,
//! on free-running cameras and on a stalled graph. Nothing crashes, every
//! run ends, and every recording is read by the official Python reader with
//! as many messages as flow says it wrote.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::root;

const CAMERAS: &str = r#"
[nodes.cams]
op = "test.cameras"
width = 160
height = 120
format = "MJPG"
[nodes.rec]
op = "mcap.record"
path = "rec.mcap"
chunk_kib = 16
inputs.stereo = "cams.stereo"
"#;

/// A counter blocked on a full queue into a merge that waits for a live
/// source ticking once in 1000 s, allowed a day's lateness: the counter's
/// stamps are later than the ticker's clock will reach, so nothing moves until
/// the stop's drain runs out.
const STALLED: &str = r#"
[nodes.c]
op = "test.counter"
count = 1000000
start_ns = 4000000000000000000
[nodes.tick]
op = "test.ticker"
rate_hz = 0.001
[nodes.log]
op = "debug.json"
path = "out.json"
inputs.in0 = { from = "c.out", capacity = 2 }
inputs.in1 = { from = "tick.out", lateness_ms = 86400000 }
"#;

/// A simulated rig recording for longer than any test waits.
fn sim() -> String {
    common::sim_recording(96, 64, 600.0)
}

fn start(dir: &Path, graph: &str) -> Child {
    std::fs::write(dir.join("g.toml"), graph).unwrap();
    Command::new(env!("CARGO_BIN_EXE_flow"))
        .args(["run", "--quiet", "--drain-s", "1", "g.toml"])
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .env("FLOW_LOG", "error")
        .spawn()
        .unwrap()
}

fn signal(child: &Child, signal: i32) {
    // SAFETY: kill(2) on a child this test started and has not reaped.
    assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0);
}

/// Waits until the file at `path` holds at least `len` bytes: the graph has
/// started (the sinks create their files as it starts, after the signal
/// handlers are in place), and with `len > 0` messages flow. A loaded machine
/// can take longer than any fixed sleep to get there.
fn wait_for_file(path: &Path, len: u64) {
    let started = Instant::now();
    while !std::fs::metadata(path).is_ok_and(|file| file.len() >= len) {
        assert!(started.elapsed() < Duration::from_secs(60), "{} had no {len} bytes within a minute", path.display());
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits until the recorder has begun writing (its buffered writer's first flush).
fn wait_for_recording(dir: &Path) {
    wait_for_file(&dir.join("rec.mcap.partial"), 1);
}

/// Waits for the run to end (a minute at most: a hang fails the test).
fn finish(mut child: Child) -> i32 {
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status.code().unwrap_or_else(|| panic!("flow died of a signal: {status:?}"));
        }
        if started.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            panic!("flow did not end within a minute of the signal");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// What the official reader finds: (messages, the summary's count, the error that ended the read).
fn python_count(path: &Path) -> Option<(u64, Option<u64>, Option<String>)> {
    let output = Command::new("python3").arg(root().join("tests/mcap/count_mcap.py")).arg(path).output().ok()?;
    if !output.status.success() {
        let why = String::from_utf8_lossy(&output.stderr);
        assert!(why.contains("ModuleNotFoundError"), "the Python reader failed on {}: {why}", path.display());
        eprintln!("skipped the Python check: pip install mcap");
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    Some((v["messages"].as_u64().unwrap(), v["summary"].as_u64(), v["error"].as_str().map(String::from)))
}

/// After one signal: the recording is whole, and every count agrees.
fn assert_whole(dir: &Path) {
    let path = dir.join("rec.mcap");
    assert!(path.exists() && !dir.join("rec.mcap.partial").exists(), "the recording was finished and renamed");
    let info = common::flow_in(dir, &["mcap-info", "--check", "rec.mcap"]);
    assert!(info.status.success(), "{}", common::stdout(&info));
    if let Some((messages, summary, error)) = python_count(&path) {
        assert_eq!(error, None);
        assert!(messages > 0);
        assert_eq!(summary, Some(messages), "the summary counts what the file holds");
    }
}

#[test]
fn sigint_or_sigterm_once_finishes_every_recording() {
    for (graph, sig, code) in
        [(sim(), libc::SIGINT, 130), (CAMERAS.to_string(), libc::SIGTERM, 143), (sim(), libc::SIGTERM, 143)]
    {
        let dir = tempfile::tempdir().unwrap();
        let child = start(dir.path(), &graph);
        wait_for_recording(dir.path());
        std::thread::sleep(Duration::from_millis(1000));
        signal(&child, sig);
        assert_eq!(finish(child), code, "exit code after signal {sig}");
        assert_whole(dir.path());
    }
}

#[test]
fn a_stalled_graph_stops_on_the_first_signal() {
    let dir = tempfile::tempdir().unwrap();
    let child = start(dir.path(), STALLED);
    wait_for_file(&dir.path().join("out.json.partial"), 0);
    std::thread::sleep(Duration::from_millis(500));
    signal(&child, libc::SIGINT);
    let output_code = finish(child);
    assert_eq!(output_code, 130);
    let log: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("out.json")).unwrap()).unwrap();
    assert!(log.len() < 10, "the stall let little through: {}", log.len());
}

#[test]
fn a_second_signal_exits_at_once_and_never_crashes() {
    // 30 runs, alternating rigs: the second SIGINT lands 10 ms after the first,
    // while capture threads decode JPEG and the recorder writes.
    for run in 0..30 {
        let dir = tempfile::tempdir().unwrap();
        let child = start(dir.path(), &if run % 2 == 0 { CAMERAS.to_string() } else { sim() });
        wait_for_recording(dir.path());
        std::thread::sleep(Duration::from_millis(300));
        signal(&child, libc::SIGINT);
        std::thread::sleep(Duration::from_millis(10));
        signal(&child, libc::SIGINT);
        assert_eq!(finish(child), 130, "run {run}");
        // Either the drain finished in time (a whole file) or the recording
        // stayed `.partial`; the official reader reads either up to its end.
        let (whole, partial) = (dir.path().join("rec.mcap"), dir.path().join("rec.mcap.partial"));
        let path = if whole.exists() { whole } else { partial };
        assert!(path.exists(), "run {run}: a recording is there");
        if let Some((_, _, Some(error))) = python_count(&path) {
            assert!(!error.to_lowercase().contains("crc"), "run {run}: only the end may be cut, not corrupt: {error}");
        }
    }
}
