//! Reads a recording on a thread of its own, ahead of its replay.
//!
//! A paced replay must send each frame when it is due. Read in line, a page
//! fault on a file the page cache no longer holds, or a chunk's
//! decompression, holds the frame back by up to a second; the frames behind
//! it then arrive in a burst, and a `latest` input drops them. Read ahead,
//! the disk's stalls are absorbed by the messages already read.

use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender};

use super::info::loss_report;
use super::read::{Located, McapReader, OpenError, ReadOptions};

/// The most messages read ahead, however small: the byte budget alone
/// would let a file of tiny messages queue millions.
const MAX_MESSAGES_AHEAD: usize = 4096;

/// The messages of a recording's files, in file order, read by a thread
/// that stays up to a byte budget ahead of the consumer. Dropping it stops
/// the thread (and waits for it).
pub struct ReadAhead {
    messages: Receiver<Result<Located, OpenError>>,
    budget: Arc<Budget>,
    thread: Option<JoinHandle<()>>,
}

impl ReadAhead {
    /// Starts reading `files` one after the other (a bag's splits form one
    /// stream), holding at most `budget_bytes` of message data (and
    /// [`MAX_MESSAGES_AHEAD`] messages) unconsumed
    /// (a larger message still goes through, alone). Damage is logged as it
    /// is met and each file's losses when it ends, naming the file.
    pub fn start(files: Vec<PathBuf>, options: ReadOptions, budget_bytes: u64) -> std::io::Result<Self> {
        let budget = Arc::new(Budget { state: Mutex::default(), room: Condvar::new(), limit: budget_bytes });
        let (sender, messages) = crossbeam_channel::bounded(MAX_MESSAGES_AHEAD);
        let reader_budget = budget.clone();
        let thread = std::thread::Builder::new().name("flow:mcap-read".into()).spawn(move || {
            read_files(&files, options, &reader_budget, &sender);
            reader_budget.finish();
        })?;
        Ok(Self { messages, budget, thread: Some(thread) })
    }

    /// Waits until the thread has read its whole budget ahead (or every
    /// file): a paced replay that waits here before its first message does
    /// its burst of reading before the clock starts, not against the graph's
    /// first frames.
    pub fn fill(&self) {
        self.budget.wait_until_full(|| self.messages.is_full());
    }
}

impl Iterator for ReadAhead {
    type Item = Result<Located, OpenError>;

    /// The next message, waiting for the thread if it is behind; `None` once
    /// every file has been read (or a file could not be opened: then its error first).
    fn next(&mut self) -> Option<Self::Item> {
        let Ok(next) = self.messages.recv() else {
            // Every file is read, or the reader panicked (a bug): then the panic goes on
            // here, where the replay's node reports it, as when it read in line.
            if let Some(Err(panic)) = self.thread.take().map(JoinHandle::join) {
                std::panic::resume_unwind(panic);
            }
            return None;
        };
        if let Ok(located) = &next {
            self.budget.release(message_bytes(located));
        }
        Some(next)
    }
}

impl Drop for ReadAhead {
    fn drop(&mut self) {
        self.budget.close();
        // Disconnected, a send the thread is blocked in returns.
        drop(std::mem::replace(&mut self.messages, crossbeam_channel::never()));
        if let Some(thread) = self.thread.take() {
            // The thread returns at its next message: it waits for nothing but the disk.
            let _ = thread.join();
        }
    }
}

/// The thread's loop: every file's messages, in order, until the consumer leaves.
fn read_files(files: &[PathBuf], options: ReadOptions, budget: &Budget, sender: &Sender<Result<Located, OpenError>>) {
    for file in files {
        let mut reader = match McapReader::open(file, options) {
            Ok(reader) => reader,
            Err(error) => {
                let _ = sender.send(Err(error));
                return;
            }
        };
        loop {
            let next = reader.next();
            for damage in reader.new_damage() {
                tracing::warn!(file = %file.display(), "the recording is damaged at {damage}; replay goes on after it");
            }
            let Some(located) = next else { break };
            if !budget.take(message_bytes(&located)) || sender.send(Ok(located)).is_err() {
                return;
            }
        }
        let unread = reader.unread_by_topic().unwrap_or_default();
        let report = loss_report(reader.size(), reader.is_complete(), reader.damage(), &unread);
        if !report.is_empty() {
            tracing::warn!(file = %file.display(), "replay ended with losses:\n{}", report.trim_end());
        }
    }
}

fn message_bytes(located: &Located) -> u64 {
    located.message.data.len() as u64
}

/// The bytes read but not yet consumed, and whether the consumer has left.
struct Budget {
    state: Mutex<BudgetState>,
    room: Condvar,
    limit: u64,
}

#[derive(Default)]
struct BudgetState {
    held: u64,
    /// The reader has waited for room: the budget has been filled once.
    filled: bool,
    /// The reader has read everything (or stopped).
    finished: bool,
    /// The consumer has left.
    closed: bool,
}

impl Budget {
    /// Waits for room for `bytes` more; `false` if the consumer left meanwhile.
    fn take(&self, bytes: u64) -> bool {
        let mut state = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        while !state.closed && state.held > 0 && state.held + bytes > self.limit {
            if !state.filled {
                state.filled = true;
                self.room.notify_all();
            }
            state = self.room.wait(state).unwrap_or_else(PoisonError::into_inner);
        }
        state.held += bytes;
        !state.closed
    }

    fn finish(&self) {
        self.state.lock().unwrap_or_else(PoisonError::into_inner).finished = true;
        self.room.notify_all();
    }

    /// Until the bytes fill the budget, the reader ends, or `messages_full`
    /// says the count did (which the reader's blocked send does not signal: checked every ms).
    fn wait_until_full(&self, messages_full: impl Fn() -> bool) {
        let mut state = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        while !state.filled && !state.finished && !messages_full() {
            let waited = self.room.wait_timeout(state, Duration::from_millis(1));
            state = waited.unwrap_or_else(PoisonError::into_inner).0;
        }
    }

    fn release(&self, bytes: u64) {
        let mut state = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        state.held = state.held.saturating_sub(bytes);
        self.room.notify_all();
    }

    fn close(&self) {
        self.state.lock().unwrap_or_else(PoisonError::into_inner).closed = true;
        self.room.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::fs::File;

    use super::*;

    /// A recording of `count` messages of `bytes` bytes each on one topic, in `dir`.
    fn recording(dir: &tempfile::TempDir, name: &str, count: u64, bytes: usize) -> PathBuf {
        let path = dir.path().join(name);
        let file = std::io::BufWriter::new(File::create(&path).expect("a file"));
        let mut writer = mcap::WriteOptions::new().create(file).expect("a writer");
        let channel = writer.add_channel(0, "/data", "raw", &BTreeMap::new()).expect("a channel");
        for i in 0..count {
            let header =
                mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: i, publish_time: i };
            writer.write_to_known_channel(&header, &vec![i as u8; bytes]).expect("a message");
        }
        writer.finish().expect("the file finished");
        path
    }

    #[test]
    fn reads_every_message_of_every_file_in_order_within_a_budget_smaller_than_the_files() {
        let dir = tempfile::tempdir().expect("a directory");
        let files = vec![recording(&dir, "a.mcap", 40, 1000), recording(&dir, "b.mcap", 30, 1000)];
        let ahead = ReadAhead::start(files, ReadOptions::default(), 5000).expect("a thread");
        let times: Vec<u64> = ahead.map(|m| m.expect("readable").message.log_time).collect();
        let expected: Vec<u64> = (0..40).chain(0..30).collect();
        assert_eq!(times, expected);
    }

    #[test]
    fn fill_returns_once_the_budget_is_full_or_the_files_are_read() {
        let dir = tempfile::tempdir().expect("a directory");
        let ahead = ReadAhead::start(vec![recording(&dir, "a.mcap", 100, 1000)], ReadOptions::default(), 10_000)
            .expect("a thread");
        ahead.fill();
        let held = ahead.budget.state.lock().expect("unpoisoned").held;
        assert!((9_000..=10_000).contains(&held), "{held} bytes read ahead");
        assert_eq!(ahead.count(), 100);

        let tiny = ReadAhead::start(
            vec![recording(&dir, "c.mcap", 2 * MAX_MESSAGES_AHEAD as u64, 1)],
            ReadOptions::default(),
            1 << 30,
        )
        .expect("a thread");
        tiny.fill(); // the count fills before the bytes
        assert_eq!(tiny.count(), 2 * MAX_MESSAGES_AHEAD);

        let short = ReadAhead::start(vec![recording(&dir, "b.mcap", 3, 1000)], ReadOptions::default(), 1 << 20)
            .expect("a thread");
        short.fill(); // the file ends before the budget fills
        assert_eq!(short.count(), 3);
    }

    #[test]
    fn a_message_larger_than_the_budget_still_goes_through() {
        let dir = tempfile::tempdir().expect("a directory");
        let ahead = ReadAhead::start(vec![recording(&dir, "a.mcap", 3, 10_000)], ReadOptions::default(), 100)
            .expect("a thread");
        assert_eq!(ahead.map(|m| m.expect("readable").message.data.len()).collect::<Vec<_>>(), [10_000; 3]);
    }

    #[test]
    fn dropped_early_it_stops_its_thread() {
        let dir = tempfile::tempdir().expect("a directory");
        let mut ahead = ReadAhead::start(vec![recording(&dir, "a.mcap", 1000, 1000)], ReadOptions::default(), 4000)
            .expect("a thread");
        assert!(ahead.next().is_some());
        drop(ahead); // joins the thread, which was waiting for room: a hang here fails the test by timeout
    }

    #[test]
    fn a_file_that_cannot_be_opened_is_an_error_after_the_files_before_it() {
        let dir = tempfile::tempdir().expect("a directory");
        let files = vec![recording(&dir, "a.mcap", 2, 10), PathBuf::from("/nonexistent/flow.mcap")];
        let read: Vec<_> = ReadAhead::start(files, ReadOptions::default(), 1 << 20).expect("a thread").collect();
        assert_eq!(read.len(), 3);
        assert!(read[..2].iter().all(Result::is_ok));
        assert!(
            read[2].as_ref().is_err_and(|e| e.to_string().contains("/nonexistent/flow.mcap")),
            "{:?}",
            read[2].as_ref().err()
        );
    }
}
