//! SIGINT and SIGTERM: the first stops the run (sources stop, queues drain,
//! sinks close); a second exits at once.
//!
//! The second exit is `_exit`: no exit-time destructors run, so a thread
//! still inside OpenCV or a file write cannot meet torn-down globals (a
//! plain `exit` there crashed about one time in three). What the sinks had
//! not finished stays beside their targets as `*.partial`.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use anyhow::Context;
use flow_engine::StopToken;
use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::iterator::Signals;

/// Which signal stopped the run, if one did, and the run it stops.
#[derive(Clone, Default)]
pub struct Interrupt(Arc<Shared>);

#[derive(Default)]
struct Shared {
    code: AtomicU8,
    /// The running graph's stop, once there is one: a signal that comes while
    /// the graph starts stops it as soon as it has started.
    stop: Mutex<Option<StopToken>>,
}

impl Interrupt {
    /// The exit code shells expect after the signal (128 + its number).
    pub fn exit_code(&self) -> Option<u8> {
        match self.0.code.load(Ordering::SeqCst) {
            0 => None,
            code => Some(code),
        }
    }

    /// Lets the first signal stop `stop`; stops it now if that signal came already.
    pub fn stops(&self, stop: StopToken) {
        let mut slot = self.0.stop.lock().unwrap_or_else(PoisonError::into_inner);
        if self.exit_code().is_some() {
            stop.stop();
        }
        *slot = Some(stop);
    }

    fn on_first_signal(&self) {
        if let Some(stop) = &*self.0.stop.lock().unwrap_or_else(PoisonError::into_inner) {
            stop.stop();
        }
    }
}

/// Handles SIGINT and SIGTERM for the rest of the process: the first stops
/// the run given to [`Interrupt::stops`], the second exits at once.
///
/// Installed before the graph starts, so that a signal while sources open
/// devices and sinks create files ends the run in order too.
pub fn install() -> anyhow::Result<Interrupt> {
    let mut signals = Signals::new([SIGINT, SIGTERM]).context("installing the SIGINT and SIGTERM handlers")?;
    let interrupt = Interrupt::default();
    let seen = interrupt.clone();
    std::thread::Builder::new()
        .name("flow:signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                let code = 128 + signal as u8;
                if seen.0.code.swap(code, Ordering::SeqCst) != 0 {
                    note!("\ninterrupted twice: exiting at once (unfinished outputs stay as `*.partial`)");
                    signal_hook::low_level::exit(code.into());
                }
                let name = if signal == SIGTERM { "SIGTERM" } else { "Ctrl-C" };
                note!("\n{name}: stopping, draining queues and closing sinks (again to exit at once)");
                seen.on_first_signal();
            }
        })
        .context("starting the signal thread")?;
    Ok(interrupt)
}
