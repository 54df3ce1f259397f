//! A corruption corpus: one small recording, cut short at many points, with
//! hundreds of seeded bit flips, zeroed chunks, corrupt lengths and CRCs.
//! Reading never panics or aborts, memory stays bounded, what is read is
//! what was recorded, and every loss is reported.

mod common;

use std::collections::HashSet;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::path::Path;

use flow_operators::mcap::read::{McapReader, ReadOptions};

/// A message's identity: topic, log time and a digest of its bytes.
fn identity(m: &mcap::Message<'_>) -> (String, u64, u64) {
    let mut hasher = DefaultHasher::new();
    m.data.hash(&mut hasher);
    (m.channel.topic.clone(), m.log_time, hasher.finish())
}

/// What reading a file gives: the messages, and whether any loss was reported.
fn read(path: &Path) -> (Vec<(String, u64, u64)>, bool) {
    let Ok(mut reader) = McapReader::open(path, ReadOptions::default()) else { return (Vec::new(), true) };
    let messages: Vec<_> = reader.by_ref().map(|l| identity(&l.message)).collect();
    let unread = reader.unread_by_topic().unwrap_or_default();
    let reported = !reader.damage().is_empty() || !reader.is_complete() || !unread.is_empty();
    (messages, reported)
}

/// A small deterministic generator, so the corpus is the same every run.
struct Seeded(u64);

impl Seeded {
    fn next(&mut self, below: usize) -> usize {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 33) % below as u64) as usize
    }
}

/// The offsets of the file's chunk records, walking the top-level records.
fn chunks(data: &[u8]) -> Vec<(usize, usize)> {
    let (mut found, mut pos) = (Vec::new(), 8);
    while pos + 9 <= data.len() {
        let length = u64::from_le_bytes(data[pos + 1..pos + 9].try_into().unwrap()) as usize;
        match data[pos] {
            0x06 => found.push((pos, 9 + length)),
            0x0F | 0x02 => break,
            _ => {}
        }
        pos += 9 + length;
    }
    found
}

fn max_rss_kib() -> i64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage writes into the struct it is given.
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) }, 0);
    usage.ru_maxrss
}

#[test]
fn damaged_recordings_read_safely_and_report_every_loss() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("g.toml"), common::sim_recording(64, 48, 3.0)).unwrap();
    let output = common::flow_in(dir.path(), &["run", "--quiet", "g.toml"]);
    assert!(output.status.success(), "{}", common::stderr(&output));
    let original = std::fs::read(dir.path().join("rec.mcap")).unwrap();
    let (whole, reported) = read(&dir.path().join("rec.mcap"));
    assert!(!reported && whole.len() > 200, "{} messages", whole.len());
    let known: HashSet<_> = whole.iter().cloned().collect();
    let chunks = chunks(&original);
    assert!(chunks.len() > 10, "small chunks: {}", chunks.len());

    let mut rng = Seeded(20);
    let mut corpus: Vec<(String, Vec<u8>)> = Vec::new();
    for i in 0..40 {
        let cut = 8 + rng.next(original.len() - 8);
        corpus.push((format!("truncated at {cut} ({i})"), original[..cut].to_vec()));
    }
    for i in 0..300 {
        let mut data = original.clone();
        let at = 8 + rng.next(original.len() - 16);
        data[at] ^= 1 << rng.next(8);
        corpus.push((format!("bit flip at {at} ({i})"), data));
    }
    for &(start, len) in chunks.iter().step_by(3) {
        let mut data = original.clone();
        data[start..start + len].fill(0);
        corpus.push((format!("zeroed chunk at {start}"), data));
    }
    for (i, &(start, _)) in chunks.iter().enumerate().take(12) {
        let mut data = original.clone();
        let length = [u64::MAX, 1 << 62, 6 << 30, (original.len() as u64) * 2, 0, 3][i % 6];
        data[start + 1..start + 9].copy_from_slice(&length.to_le_bytes());
        corpus.push((format!("chunk length {length} at {start}"), data));
        let mut data = original.clone();
        // The uncompressed size, then the CRC, in the chunk's header.
        data[start + 9 + 16..start + 9 + 24].copy_from_slice(&(6u64 << 30).to_le_bytes());
        corpus.push((format!("uncompressed size 6 GB at {start}"), data));
        let mut data = original.clone();
        data[start + 9 + 24] ^= 0xff;
        corpus.push((format!("chunk CRC at {start}"), data));
    }

    let path = dir.path().join("damaged.mcap");
    let mut read_short = 0;
    for (case, data) in &corpus {
        std::fs::write(&path, data).unwrap();
        let (messages, reported) = read(&path);
        assert!(messages.iter().all(|m| known.contains(m)), "{case}: a message was read that was never recorded");
        if messages.len() < whole.len() {
            read_short += 1;
            assert!(reported, "{case}: {} of {} messages read and no loss reported", messages.len(), whole.len());
        }
    }
    assert!(read_short > corpus.len() / 3, "the corpus damages messages: {read_short} of {}", corpus.len());
    assert!(max_rss_kib() < 1 << 20, "memory stayed bounded: {} KiB", max_rss_kib());

    // The command line on a sample of the corpus: an answer, never a crash.
    for (case, data) in corpus.iter().step_by(8) {
        std::fs::write(&path, data).unwrap();
        let info = common::flow_in(dir.path(), &["mcap-info", "--check", "damaged.mcap"]);
        assert!(matches!(info.status.code(), Some(0 | 1)), "{case}: {:?}\n{}", info.status, common::stderr(&info));
    }
}
