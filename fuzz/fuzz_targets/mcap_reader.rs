//! The MCAP reader must read any bytes without panicking or allocating
//! beyond the input: damage is skipped and reported, never trusted.

#![no_main]

use flow_operators::mcap::read::{McapReader, ReadOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // Inputs need the magic to get past the first check; prepend it half the time.
    let mut bytes = Vec::with_capacity(data.len() + 8);
    if data.first().is_some_and(|b| b & 1 == 1) {
        bytes.extend_from_slice(flow_operators::mcap::read::MAGIC);
    }
    bytes.extend_from_slice(data);
    let options = ReadOptions { max_record_bytes: 1 << 24, ..ReadOptions::default() };
    if let Ok(mut reader) = McapReader::from_memory(bytes, options) {
        for located in reader.by_ref() {
            assert!(located.offset < data.len() as u64 + 8);
        }
        let _ = reader.unread_by_topic();
        let _ = reader.summary_counts();
    }
});
