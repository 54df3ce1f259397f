//! How fast the simulator renders: `cargo bench --bench sim`.
//!
//! Renders the parking loop into a null sink at 640x360 and 1280x720 and
//! reports stereo frames per second (both images, distortion, noise and the
//! phone's samples), after the one-time texture generation.

use flow_engine::{GraphSpec, RunOptions, SourceFile, compile};

fn frames_per_second(width: u32, height: u32, seconds: f64) -> (f64, f64) {
    let graph = format!(
        "[nodes.sim]\nop = \"sim.rig\"\nscenario = \"parking-loop\"\nwidth = {width}\nheight = {height}\nduration_s = {seconds}\n[nodes.sink]\nop = \"null\"\ninputs.in = \"sim.stereo\"\n"
    );
    let registry = flow_operators::builtin_registry();
    let spec = GraphSpec::parse(SourceFile { path: "bench.toml".into(), text: graph }).unwrap();
    let plan = compile(spec, &registry).unwrap_or_else(|e| panic!("{e}"));
    let report = flow_engine::run(&plan, &RunOptions::default()).unwrap();
    let sim = report.node("sim").unwrap();
    let frames = report.node("sink").unwrap().messages_in as f64;
    // Busy time covers rendering; p50 of a call is a phone sample, so use the total.
    (frames / report.wall_s, sim.busy_ms / frames)
}

fn main() {
    // Warm up: textures are generated once per process.
    frames_per_second(64, 48, 0.1);
    println!("simulator: parking loop, stereo frames rendered per second (2 cores)\n");
    println!("{:>10} {:>12} {:>16}", "size", "frames/s", "ms per frame");
    for (w, h, s) in [(640, 360, 6.0), (1280, 720, 3.0)] {
        let (fps, ms) = frames_per_second(w, h, s);
        println!("{:>10} {fps:>12.1} {ms:>16.1}", format!("{w}x{h}"));
    }
}
