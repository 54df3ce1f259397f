//! The phone protocol's line parser must refuse, never panic on, any input.

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let line = String::from_utf8_lossy(data);
    let _ = flow_operators::phone::protocol::parse_line(&line);
});
