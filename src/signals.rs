//! SIGINT and SIGTERM: the first stops the run (sources stop, queues drain,
//! sinks close); a second exits at once.
//!
//! The second exit is `_exit`: no exit-time destructors run, so a thread
//! still inside OpenCV or a file write cannot meet torn-down globals (a
//! plain `exit` there crashed about one time in three). What the sinks had
//! not finished stays beside their targets as `*.partial`.

use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

use anyhow::Context;
use flow_engine::StopToken;
use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::iterator::Signals;

/// Which signal stopped the run, if one did.
#[derive(Clone, Default)]
pub struct Interrupt(Arc<AtomicU8>);

impl Interrupt {
    /// The exit code shells expect after the signal (128 + its number).
    pub fn exit_code(&self) -> Option<u8> {
        match self.0.load(Ordering::SeqCst) {
            0 => None,
            code => Some(code),
        }
    }
}

/// Handles SIGINT and SIGTERM for the rest of the process: the first stops
/// `stop`, the second exits at once.
pub fn install(stop: StopToken) -> anyhow::Result<Interrupt> {
    let mut signals = Signals::new([SIGINT, SIGTERM]).context("installing the SIGINT and SIGTERM handlers")?;
    let interrupt = Interrupt::default();
    let seen = interrupt.clone();
    std::thread::Builder::new()
        .name("flow:signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                let code = 128 + signal as u8;
                if seen.0.swap(code, Ordering::SeqCst) != 0 {
                    note!("\ninterrupted twice: exiting at once (unfinished outputs stay as `*.partial`)");
                    signal_hook::low_level::exit(code.into());
                }
                let name = if signal == SIGTERM { "SIGTERM" } else { "Ctrl-C" };
                note!("\n{name}: stopping, draining queues and closing sinks (again to exit at once)");
                stop.stop();
            }
        })
        .context("starting the signal thread")?;
    Ok(interrupt)
}
