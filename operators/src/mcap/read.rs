//! Reading MCAP files without trusting them, for `mcap.replay` and
//! `flow mcap-info`.
//!
//! Every length is checked against the file (and a limit) before anything is
//! allocated or decompressed; chunk CRCs are verified; damage is skipped to
//! the next intact record, found by a scan that only accepts a chunk whose
//! header adds up; and what was lost is reported: byte ranges, log times,
//! and message counts per topic (from the message indexes that follow each
//! chunk, and from the summary's statistics where the file has them).
//! Record bodies are parsed by the `mcap` crate.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::fs::File;
use std::io::Read;
use std::path::Path;
use std::sync::Arc;

use mcap::records::{Record, op};

/// The 8 bytes every MCAP file starts (and ends) with.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// An opcode and a length.
const RECORD_HEADER: usize = 9;
/// A chunk's fixed header fields before the compression name.
const CHUNK_FIXED: usize = 8 + 8 + 8 + 4;

/// How much to trust a file.
#[derive(Debug, Clone, Copy)]
pub struct ReadOptions {
    /// Check chunk CRCs and the data section's CRC.
    pub verify_crcs: bool,
    /// The largest chunk (compressed or not) or record read, bytes.
    pub max_record_bytes: u64,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self { verify_crcs: true, max_record_bytes: 1 << 30 }
    }
}

/// Why a file cannot be read at all.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The file itself: missing, a folder, a device, unreadable.
    #[error(transparent)]
    File(#[from] flow_engine::files::FileError),
    /// It does not start with the MCAP magic.
    #[error("`{path}` is not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap {
        /// The file.
        path: String,
    },
}

/// A damaged part of a file, and what it held as far as can be known.
#[derive(Debug, Clone, PartialEq)]
pub struct Damage {
    /// Where the damaged part starts, bytes from the file's start.
    pub offset: u64,
    /// How long it is.
    pub bytes: u64,
    /// What is wrong with it.
    pub reason: String,
    /// The log times of the messages it held (from its chunk header).
    pub log_times: Option<(u64, u64)>,
    /// Messages lost per topic, from the message indexes after its chunk.
    pub lost: BTreeMap<String, u64>,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "bytes {}..{} ({} bytes): {}", self.offset, self.offset + self.bytes, self.bytes, self.reason)?;
        if let Some((start, end)) = self.log_times {
            write!(f, "; log times {:.3} s to {:.3} s", start as f64 / 1e9, end as f64 / 1e9)?;
        }
        if !self.lost.is_empty() {
            let lost: Vec<String> = self.lost.iter().map(|(topic, n)| format!("{n} on {topic}")).collect();
            write!(f, "; messages lost: {}", lost.join(", "))?;
        }
        Ok(())
    }
}

/// A message and where its record starts in the file (the chunk's offset
/// for a chunked message), for error messages.
pub struct Located {
    /// The message.
    pub message: mcap::Message<'static>,
    /// Byte offset of the record holding it.
    pub offset: u64,
}

/// The bytes of a file: mapped, or held (for fuzzing and tests).
enum Bytes {
    Mapped(memmap2::Mmap),
    Held(Vec<u8>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];

    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Mapped(map) => map,
            Bytes::Held(bytes) => bytes,
        }
    }
}

/// Messages in file order, with damage skipped and recorded.
pub struct McapReader {
    map: Bytes,
    options: ReadOptions,
    /// The summary section, where the file has an intact one.
    summary: Option<Summary>,
    offset: usize,
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    channels: HashMap<u16, Arc<mcap::Channel<'static>>>,
    pending: VecDeque<Located>,
    damage: Vec<Damage>,
    /// Damage already handed out by [`McapReader::new_damage`].
    reported: usize,
    /// The damage entry of the chunk just skipped, to which the message
    /// indexes that follow it add their counts.
    skipped_chunk: Option<usize>,
    /// Messages read per channel.
    read: BTreeMap<u16, u64>,
    /// The data section ended (a data-end record or the footer).
    finished: bool,
    /// The file ends with a footer and the closing magic.
    complete: bool,
    /// The compressions of the chunks met so far (`""` for none).
    compressions: BTreeSet<String>,
    /// The data section's CRC over the bytes read so far (`hashed` of
    /// them): hashed as each record is read, while its bytes are in the
    /// cache, rather than in a second pass over the whole file at its end.
    data_crc: crc32fast::Hasher,
    hashed: usize,
}

impl McapReader {
    /// Opens a regular file that starts with the MCAP magic.
    pub fn open(path: &Path, options: ReadOptions) -> Result<Self, OpenError> {
        let (file, _) = flow_engine::files::open_regular(path, u64::MAX)?;
        Self::from_file(path, &file, options)
    }

    fn from_file(path: &Path, file: &File, options: ReadOptions) -> Result<Self, OpenError> {
        let io = |error| flow_engine::files::FileError::Io { path: path.display().to_string(), error };
        let mut magic = [0u8; 8];
        if (&*file).read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(OpenError::NotMcap { path: path.display().to_string() });
        }
        // SAFETY: the map is only read. A file truncated by another process
        // while mapped would fault; flow never truncates what it replays.
        let map = unsafe { memmap2::Mmap::map(file) }.map_err(io)?;
        Ok(Self::from_bytes(Bytes::Mapped(map), options))
    }

    /// Reads a file held in memory (the fuzz target's way in).
    pub fn from_memory(data: Vec<u8>, options: ReadOptions) -> Result<Self, OpenError> {
        if !data.starts_with(MAGIC) {
            return Err(OpenError::NotMcap { path: "(memory)".into() });
        }
        Ok(Self::from_bytes(Bytes::Held(data), options))
    }

    fn from_bytes(map: Bytes, options: ReadOptions) -> Self {
        let complete = map.len() >= 16 && map.ends_with(MAGIC);
        let mut summary = Summary::read(&map);
        let mut damage = Vec::new();
        if let Some(found) = summary.as_mut().filter(|s| options.verify_crcs && !s.crc_matches) {
            // A summary that fails its CRC is not used: its counts and channels could mislead.
            damage.push(Damage {
                offset: found.start as u64,
                bytes: (map.len() - found.start) as u64,
                reason: "summary section CRC mismatch: its counts and indexes are not used".into(),
                log_times: None,
                lost: BTreeMap::new(),
            });
            summary = None;
        }
        let definitions = summary.as_mut().map(|s| std::mem::take(&mut s.definitions)).unwrap_or_default();
        let mut reader = Self {
            map,
            options,
            summary,
            offset: MAGIC.len(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            pending: VecDeque::new(),
            damage,
            reported: 0,
            skipped_chunk: None,
            read: BTreeMap::new(),
            finished: false,
            complete,
            compressions: BTreeSet::new(),
            data_crc: crc32fast::Hasher::new(),
            hashed: 0,
        };
        // The summary repeats every schema and channel: with them known up
        // front, losing the chunk that first defined them loses only its messages.
        for (opcode, body) in definitions {
            let _ = reader.record(opcode, &body, 0);
        }
        reader
    }

    /// File size, bytes.
    pub fn size(&self) -> u64 {
        self.map.len() as u64
    }

    /// Every damaged part met so far.
    pub fn damage(&self) -> &[Damage] {
        &self.damage
    }

    /// Damage met since the last call.
    pub fn new_damage(&mut self) -> &[Damage] {
        let new = &self.damage[self.reported..];
        self.reported = self.damage.len();
        new
    }

    /// Whether the file ends properly (footer and closing magic): a file
    /// cut short by a crash does not.
    pub fn is_complete(&self) -> bool {
        self.complete
    }

    /// The compressions of the chunks read so far: `none`, `zstd`, `lz4`
    /// (or a name flow cannot read, whose chunks were skipped as damage).
    pub fn chunk_compressions(&self) -> Vec<&str> {
        self.compressions.iter().map(|c| if c.is_empty() { "none" } else { c.as_str() }).collect()
    }

    /// The topics known so far (at open: every topic the summary lists) with their schema names.
    pub fn topics(&self) -> BTreeMap<String, String> {
        self.channels
            .values()
            .map(|c| (c.topic.clone(), c.schema.as_ref().map_or_else(String::new, |s| s.name.clone())))
            .collect()
    }

    /// The topic of channel `id`, if known.
    pub fn topic(&self, id: u16) -> Option<&str> {
        self.channels.get(&id).map(|c| c.topic.as_str())
    }

    /// Messages the summary says each topic holds, less those read: what
    /// damage cost, when the file has a summary. Only meaningful once every
    /// message was read.
    pub fn unread_by_topic(&self) -> Option<BTreeMap<String, u64>> {
        let summary = self.summary.as_ref()?;
        let mut unread = BTreeMap::new();
        for (id, expected) in &summary.counts {
            let got = self.read.get(id).copied().unwrap_or(0);
            let topic = summary.topics.get(id).cloned().or_else(|| self.topic(*id).map(str::to_owned));
            if *expected > got {
                *unread.entry(topic.unwrap_or_else(|| format!("channel {id}"))).or_insert(0) += expected - got;
            }
        }
        Some(unread)
    }

    /// Messages per topic, from the summary's statistics, where the file has them.
    pub fn summary_counts(&self) -> Option<BTreeMap<String, u64>> {
        let summary = self.summary.as_ref()?;
        let mut counts = BTreeMap::new();
        for (id, count) in &summary.counts {
            let topic = summary.topics.get(id).cloned().unwrap_or_else(|| format!("channel {id}"));
            *counts.entry(topic).or_insert(0) += count;
        }
        Some(counts)
    }

    fn damaged(&mut self, offset: usize, bytes: usize, reason: impl Into<String>) -> usize {
        self.damage.push(Damage {
            offset: offset as u64,
            bytes: bytes as u64,
            reason: reason.into(),
            log_times: None,
            lost: BTreeMap::new(),
        });
        self.damage.len() - 1
    }

    /// Reads the next top-level record.
    fn step(&mut self) {
        let start = self.offset;
        let rest = self.map.len() - start;
        if rest == 0 {
            self.finished = true;
            return;
        }
        if rest < RECORD_HEADER {
            self.damaged(start, rest, "the file ends inside a record header (truncated)");
            self.finished = true;
            return;
        }
        let opcode = self.map[start];
        let length = u64::from_le_bytes(self.map[start + 1..start + 9].try_into().expect("8 bytes"));
        let fits = length <= (rest - RECORD_HEADER) as u64 && length <= self.options.max_record_bytes;
        if !fits {
            self.resync(start, length);
            return;
        }
        let end = start + RECORD_HEADER + length as usize;
        self.offset = end;
        // The data section's CRC covers everything before the data-end record.
        self.hash_through(if opcode == op::DATA_END { start } else { end });
        let skipped_chunk = self.skipped_chunk.take();
        match opcode {
            op::FOOTER | op::DATA_END => {
                if opcode == op::DATA_END {
                    self.check_data_crc(start, end);
                }
                self.finished = true;
            }
            op::CHUNK => self.read_chunk(start, end),
            op::ATTACHMENT => self.check_attachment(start, end),
            op::MESSAGE_INDEX => {
                self.skipped_chunk = skipped_chunk;
                if let Some(entry) = skipped_chunk {
                    self.count_lost(entry, start, end);
                }
            }
            _ => {
                let body = self.map[start + RECORD_HEADER..end].to_vec();
                if let Err(reason) = self.record(opcode, &body, start as u64) {
                    self.damaged(start, end - start, reason);
                }
            }
        }
    }

    /// Handles one record that is not a chunk: schemas, channels, messages.
    fn record(&mut self, opcode: u8, body: &[u8], offset: u64) -> Result<(), String> {
        if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
            return Ok(());
        }
        let record = mcap::parse_record(opcode, body).map_err(|e| format!("an unreadable record: {e}"))?;
        match record {
            Record::Schema { header, data } => {
                let schema = mcap::Schema {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data: Cow::Owned(data.into_owned()),
                };
                self.schemas.insert(header.id, Arc::new(schema));
            }
            Record::Channel(channel) => {
                let schema = match channel.schema_id {
                    0 => None,
                    id => Some(self.schemas.get(&id).cloned().ok_or_else(|| {
                        format!("channel `{}` names schema {id}, which the file has not defined", channel.topic)
                    })?),
                };
                let channel = mcap::Channel {
                    id: channel.id,
                    topic: channel.topic,
                    schema,
                    message_encoding: channel.message_encoding,
                    metadata: channel.metadata,
                };
                self.channels.insert(channel.id, Arc::new(channel));
            }
            Record::Message { header, data } => {
                let channel = self.channels.get(&header.channel_id).cloned().ok_or_else(|| {
                    format!("a message on channel {}, which the file has not defined", header.channel_id)
                })?;
                *self.read.entry(header.channel_id).or_insert(0) += 1;
                let message = mcap::Message {
                    channel,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: Cow::Owned(data.into_owned()),
                };
                self.pending.push_back(Located { message, offset });
            }
            _ => {}
        }
        Ok(())
    }

    /// Decompresses and verifies one chunk, then reads the records inside.
    fn read_chunk(&mut self, start: usize, end: usize) {
        let body = &self.map[start + RECORD_HEADER..end];
        let parsed = match mcap::parse_record(op::CHUNK, body) {
            Ok(Record::Chunk { header, data }) => Ok((header, data)),
            Ok(_) => Err("not a chunk".to_string()),
            Err(e) => Err(format!("an unreadable chunk header: {e}")),
        };
        let (header, data) = match parsed {
            Ok(parsed) => parsed,
            Err(reason) => {
                self.skipped_chunk = Some(self.damaged(start, end - start, reason));
                return;
            }
        };
        let times = (header.message_start_time, header.message_end_time);
        self.compressions.insert(header.compression.clone());
        let records = decompress(&header, &data, self.options);
        let records = records.and_then(|records| {
            let crc = header.uncompressed_crc;
            if self.options.verify_crcs && crc != 0 && crc32fast::hash(&records) != crc {
                return Err(format!(
                    "chunk CRC mismatch (stored {crc:08x}, computed {:08x}): its content is corrupt",
                    crc32fast::hash(&records)
                ));
            }
            Ok(records)
        });
        let records = match records {
            Ok(records) => records,
            Err(reason) => {
                let entry = self.damaged(start, end - start, reason);
                self.damage[entry].log_times = Some(times);
                self.skipped_chunk = Some(entry);
                return;
            }
        };
        // A bad record of known length is skipped; a bad length ends the chunk.
        let (mut bad, mut first_problem, mut pos) = (0, None, 0);
        while pos < records.len() {
            let rest = records.len() - pos;
            let length = records.get(pos + 1..pos + 9).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
            let Some(length) = length.filter(|&l| rest >= RECORD_HEADER && l <= (rest - RECORD_HEADER) as u64) else {
                bad += 1;
                first_problem.get_or_insert_with(|| "a record inside the chunk runs past the chunk's end".to_string());
                break;
            };
            let body = &records[pos + RECORD_HEADER..pos + RECORD_HEADER + length as usize];
            if let Err(reason) = self.record(records[pos], body, start as u64) {
                bad += 1;
                first_problem.get_or_insert(reason);
            }
            pos += RECORD_HEADER + length as usize;
        }
        if let Some(reason) = first_problem {
            let entry = self.damaged(
                start,
                end - start,
                format!("{bad} records in the chunk could not be read; the first: {reason}"),
            );
            self.damage[entry].log_times = Some(times);
        }
    }

    /// Verifies an attachment's CRC (of every field before it).
    fn check_attachment(&mut self, start: usize, end: usize) {
        let body = &self.map[start + RECORD_HEADER..end];
        let Some(split) = body.len().checked_sub(4).filter(|_| self.options.verify_crcs) else { return };
        let stored = u32::from_le_bytes(body[split..].try_into().expect("4 bytes"));
        if stored != 0 && crc32fast::hash(&body[..split]) != stored {
            self.damaged(start, end - start, "attachment CRC mismatch: the attached file is corrupt");
        }
    }

    /// Adds a message index's entries to the damage of the chunk it indexes.
    fn count_lost(&mut self, entry: usize, start: usize, end: usize) {
        let body = &self.map[start + RECORD_HEADER..end];
        if let Ok(Record::MessageIndex(index)) = mcap::parse_record(op::MESSAGE_INDEX, body) {
            let topic =
                self.topic(index.channel_id).map_or_else(|| format!("channel {}", index.channel_id), str::to_owned);
            *self.damage[entry].lost.entry(topic).or_insert(0) += index.records.len() as u64;
        }
    }

    /// Checks the data section's CRC at its data-end record, when nothing
    /// else was found wrong (it then says there is damage no chunk showed).
    fn check_data_crc(&mut self, start: usize, end: usize) {
        if !self.options.verify_crcs || !self.damage.is_empty() {
            return;
        }
        let Ok(Record::DataEnd(data_end)) = mcap::parse_record(op::DATA_END, &self.map[start + RECORD_HEADER..end])
        else {
            return;
        };
        let computed = self.data_crc.clone().finalize();
        if data_end.data_section_crc != 0 && data_end.data_section_crc != computed {
            self.damaged(
                0,
                start,
                format!(
                    "data section CRC mismatch (stored {:08x}, computed {computed:08x}): some bytes outside the chunks' content changed",
                    data_end.data_section_crc
                ),
            );
        }
    }

    /// Adds the bytes up to `end` (skipped ones too) to the data section's CRC.
    fn hash_through(&mut self, end: usize) {
        if self.options.verify_crcs && self.hashed < end {
            self.data_crc.update(&self.map[self.hashed..end]);
            self.hashed = end;
        }
    }

    /// After a record whose length cannot be right (past the end, or over
    /// the limit): skips to the next record that provably starts there.
    fn resync(&mut self, start: usize, length: u64) {
        let next = (start + 1..self.map.len()).find(|&p| self.plausible_record(p));
        let (bytes, reason) = match next {
            Some(p) => (
                p - start,
                format!("a record claims {length} bytes, which cannot be right; skipped to the next intact record"),
            ),
            None if length > self.options.max_record_bytes && length <= (self.map.len() - start) as u64 => (
                self.map.len() - start,
                format!("a record of {length} bytes, more than the limit of {} bytes", self.options.max_record_bytes),
            ),
            None => (self.map.len() - start, "the file ends inside a record (truncated)".to_string()),
        };
        let entry = self.damaged(start, bytes, reason);
        if let Some(times) = self.chunk_times(start) {
            self.damage[entry].log_times = Some(times);
        }
        match next {
            Some(p) => self.offset = p,
            None => {
                self.offset = self.map.len();
                self.finished = true;
            }
        }
    }

    /// The log times in the header of a chunk that starts at `start`, if its
    /// fixed fields are there (a chunk cut short by truncation still has them).
    fn chunk_times(&self, start: usize) -> Option<(u64, u64)> {
        let fields = self.map.get(start + RECORD_HEADER..start + RECORD_HEADER + 16)?;
        (self.map[start] == op::CHUNK).then(|| {
            (
                u64::from_le_bytes(fields[..8].try_into().expect("8")),
                u64::from_le_bytes(fields[8..].try_into().expect("8")),
            )
        })
    }

    /// Whether a record starts at `p` beyond reasonable doubt: a chunk whose
    /// header's lengths add up to its record length, a data-end record, or
    /// the footer before the closing magic.
    fn plausible_record(&self, p: usize) -> bool {
        let map = &self.map[..];
        let Some(length) = map.get(p + 1..p + 9).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))) else {
            return false;
        };
        let rest = (map.len() - p - RECORD_HEADER) as u64;
        match map[p] {
            op::CHUNK if length <= rest && length <= self.options.max_record_bytes => {
                let body = &map[p + RECORD_HEADER..p + RECORD_HEADER + length as usize];
                let Some(name_len) = body.get(CHUNK_FIXED..CHUNK_FIXED + 4) else { return false };
                let name_len = u32::from_le_bytes(name_len.try_into().expect("4 bytes")) as usize;
                if name_len > 8 {
                    return false;
                }
                let name = body.get(CHUNK_FIXED + 4..CHUNK_FIXED + 4 + name_len);
                let records = body.get(CHUNK_FIXED + 4 + name_len..CHUNK_FIXED + 12 + name_len);
                matches!(name, Some(b"" | b"zstd" | b"lz4"))
                    && records.is_some_and(|r| {
                        let records = u64::from_le_bytes(r.try_into().expect("8 bytes"));
                        records.checked_add((CHUNK_FIXED + 12 + name_len) as u64) == Some(length)
                    })
            }
            op::DATA_END => length == 4 && rest >= 4,
            op::FOOTER => length == 20 && rest == 20 + MAGIC.len() as u64 && map.ends_with(MAGIC),
            _ => false,
        }
    }
}

impl Iterator for McapReader {
    type Item = Located;

    fn next(&mut self) -> Option<Located> {
        loop {
            if let Some(message) = self.pending.pop_front() {
                return Some(message);
            }
            if self.finished {
                return None;
            }
            self.step();
        }
    }
}

/// A chunk's records, decompressed within the size its header states (and the limit).
fn decompress(header: &mcap::records::ChunkHeader, data: &[u8], options: ReadOptions) -> Result<Vec<u8>, String> {
    let size = header.uncompressed_size;
    if size > options.max_record_bytes {
        return Err(format!(
            "a chunk of {size} bytes uncompressed, more than the limit of {} bytes",
            options.max_record_bytes
        ));
    }
    let size = size as usize;
    let records = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => {
            zstd::bulk::decompress(data, size).map_err(|e| format!("the chunk does not decompress (zstd): {e}"))?
        }
        "lz4" => {
            let mut out = Vec::new();
            lz4_flex::frame::FrameDecoder::new(data)
                .take(size as u64 + 1)
                .read_to_end(&mut out)
                .map_err(|e| format!("the chunk does not decompress (lz4): {e}"))?;
            out
        }
        other => return Err(format!("the chunk uses compression `{other}`, which flow cannot read")),
    };
    if records.len() != size {
        return Err(format!("the chunk decompresses to {} bytes, its header says {size}", records.len()));
    }
    Ok(records)
}

/// What a file's summary section says, read within bounds.
struct Summary {
    /// Messages per channel, from the statistics record.
    counts: BTreeMap<u16, u64>,
    /// Channel topics, from the summary's channel records.
    topics: HashMap<u16, String>,
    /// The summary's schema and channel records (opcode, body), in order.
    definitions: Vec<(u8, Vec<u8>)>,
    /// Where the summary section starts.
    start: usize,
    /// Whether the footer's CRC of the summary matches (or is 0: not computed).
    crc_matches: bool,
}

impl Summary {
    fn read(map: &[u8]) -> Option<Self> {
        // The footer: its record (9 + 20 bytes) just before the closing magic.
        let footer_at = map.len().checked_sub(MAGIC.len() + RECORD_HEADER + 20)?;
        if !map.ends_with(MAGIC) || map[footer_at] != op::FOOTER {
            return None;
        }
        let Ok(Record::Footer(footer)) =
            mcap::parse_record(op::FOOTER, &map[footer_at + RECORD_HEADER..footer_at + 29])
        else {
            return None;
        };
        let start = usize::try_from(footer.summary_start).ok().filter(|&s| s >= MAGIC.len() && s <= footer_at)?;
        // The CRC covers the summary and the footer's fields before it.
        let computed = crc32fast::hash(&map[start..footer_at + RECORD_HEADER + 16]);
        let crc_matches = footer.summary_crc == 0 || footer.summary_crc == computed;
        let mut summary =
            Summary { counts: BTreeMap::new(), topics: HashMap::new(), definitions: Vec::new(), start, crc_matches };
        let mut pos = start;
        while pos + RECORD_HEADER <= footer_at {
            let opcode = map[pos];
            let length =
                usize::try_from(u64::from_le_bytes(map[pos + 1..pos + 9].try_into().expect("8 bytes"))).ok()?;
            let end = pos.checked_add(RECORD_HEADER)?.checked_add(length).filter(|&e| e <= footer_at)?;
            let body = &map[pos + RECORD_HEADER..end];
            match mcap::parse_record(opcode, body) {
                Ok(Record::Statistics(stats)) => summary.counts = stats.channel_message_counts,
                Ok(Record::Channel(channel)) => {
                    summary.topics.insert(channel.id, channel.topic);
                    summary.definitions.push((opcode, body.to_vec()));
                }
                Ok(Record::Schema { .. }) => summary.definitions.push((opcode, body.to_vec())),
                _ => {}
            }
            pos = end;
        }
        Some(summary)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// A small file: `chunks` chunks of `per_chunk` messages on two topics.
    fn recording(dir: &Path, chunks: usize, per_chunk: usize) -> std::path::PathBuf {
        let path = dir.join("test.mcap");
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(None)
            .create(std::io::BufWriter::new(File::create(&path).unwrap()))
            .unwrap();
        let schema = writer.add_schema("test", "jsonschema", b"{}").unwrap();
        let a = writer.add_channel(schema, "/a", "json", &BTreeMap::new()).unwrap();
        let b = writer.add_channel(schema, "/b", "json", &BTreeMap::new()).unwrap();
        let mut t = 0;
        for _ in 0..chunks {
            for i in 0..per_chunk {
                let channel = if i % 2 == 0 { a } else { b };
                let header =
                    mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: t, publish_time: t };
                writer.write_to_known_channel(&header, format!("{{\"i\":{t}}}").as_bytes()).unwrap();
                t += 1_000_000;
            }
            writer.flush().unwrap();
        }
        writer.finish().unwrap();
        path
    }

    fn chunk_offsets(path: &Path) -> Vec<usize> {
        let map = std::fs::read(path).unwrap();
        let mut offsets = Vec::new();
        let mut pos = 8;
        while pos + 9 <= map.len() {
            let length = u64::from_le_bytes(map[pos + 1..pos + 9].try_into().unwrap()) as usize;
            if map[pos] == op::CHUNK {
                offsets.push(pos);
            }
            if map[pos] == op::FOOTER {
                break;
            }
            pos += 9 + length;
        }
        offsets
    }

    fn read_all(path: &Path) -> (usize, Vec<Damage>, Option<BTreeMap<String, u64>>) {
        let mut reader = McapReader::open(path, ReadOptions::default()).unwrap();
        let count = reader.by_ref().count();
        (count, reader.damage().to_vec(), reader.unread_by_topic())
    }

    fn patch(path: &Path, at: usize, bytes: &[u8]) {
        let mut data = std::fs::read(path).unwrap();
        data[at..at + bytes.len()].copy_from_slice(bytes);
        std::fs::File::create(path).unwrap().write_all(&data).unwrap();
    }

    #[test]
    fn an_intact_file_reads_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 3, 10);
        let (count, damage, unread) = read_all(&path);
        assert_eq!((count, damage), (30, vec![]));
        assert_eq!(unread, Some(BTreeMap::new()));
    }

    #[test]
    fn a_changed_byte_outside_the_chunks_fails_the_data_sections_crc() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 3, 10);
        // The last byte before the second chunk: the first chunk's message index.
        let second = chunk_offsets(&path)[1];
        let mut data = std::fs::read(&path).unwrap();
        data[second - 1] ^= 0x01;
        std::fs::write(&path, data).unwrap();
        let (count, damage, _) = read_all(&path);
        assert_eq!(count, 30, "every message is still read");
        assert_eq!(damage.len(), 1, "{damage:?}");
        assert!(damage[0].reason.starts_with("data section CRC mismatch"), "{}", damage[0].reason);
    }

    #[test]
    fn a_flipped_bit_in_a_chunk_loses_that_chunk_only_and_says_what_it_held() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 3, 10);
        let second = chunk_offsets(&path)[1];
        let mut data = std::fs::read(&path).unwrap();
        // The last byte of the chunk's compressed records.
        let length = u64::from_le_bytes(data[second + 1..second + 9].try_into().unwrap()) as usize;
        data[second + 9 + length - 1] ^= 0x10;
        std::fs::write(&path, data).unwrap();
        let (count, damage, unread) = read_all(&path);
        assert_eq!(count, 20);
        assert_eq!(damage.len(), 1, "{damage:?}");
        assert_eq!(damage[0].offset, second as u64);
        assert_eq!(damage[0].log_times, Some((10_000_000, 19_000_000)));
        assert_eq!(damage[0].lost, BTreeMap::from([("/a".into(), 5), ("/b".into(), 5)]));
        assert_eq!(unread, Some(BTreeMap::from([("/a".into(), 5), ("/b".into(), 5)])));
    }

    #[test]
    fn a_corrupt_record_length_is_skipped_to_the_next_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 3, 10);
        let first = chunk_offsets(&path)[0];
        patch(&path, first + 1, &u64::MAX.to_le_bytes());
        let (count, damage, _) = read_all(&path);
        assert_eq!(count, 20);
        assert_eq!(damage.len(), 1);
        assert!(damage[0].reason.contains("cannot be right"), "{}", damage[0]);
        assert_eq!(damage[0].log_times, Some((0, 9_000_000)));
    }

    #[test]
    fn a_huge_uncompressed_size_is_refused_before_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 2, 4);
        let first = chunk_offsets(&path)[0];
        patch(&path, first + 9 + 16, &(6u64 << 30).to_le_bytes());
        let (count, damage, _) = read_all(&path);
        assert_eq!(count, 4);
        assert!(damage[0].reason.contains("more than the limit"), "{}", damage[0]);
    }

    #[test]
    fn a_truncated_file_reads_up_to_its_last_whole_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 3, 10);
        let third = chunk_offsets(&path)[2];
        let data = std::fs::read(&path).unwrap();
        std::fs::write(&path, &data[..third + 40]).unwrap();
        let mut reader = McapReader::open(&path, ReadOptions::default()).unwrap();
        assert_eq!(reader.by_ref().count(), 20);
        assert!(!reader.is_complete());
        assert_eq!(reader.damage().len(), 1);
        assert!(reader.damage()[0].reason.contains("truncated"));
        assert_eq!(reader.damage()[0].log_times, Some((20_000_000, 29_000_000)));
    }

    #[test]
    fn a_corrupt_summary_is_reported_and_not_trusted() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 2, 4);
        let data = std::fs::read(&path).unwrap();
        let summary_start = u64::from_le_bytes(data[data.len() - 28..data.len() - 20].try_into().unwrap()) as usize;
        // The statistics record's message count, the summary's first record after the schemas and channels.
        patch(&path, summary_start + 9, &[0xff]);
        let (count, damage, unread) = read_all(&path);
        assert_eq!(count, 8, "every message is still read");
        assert!(damage.iter().any(|d| d.reason.contains("summary section CRC mismatch")), "{damage:?}");
        assert_eq!(unread, None, "its counts are not used");
    }

    #[test]
    fn a_fuzzed_chunk_header_whose_lengths_overflow_is_not_a_chunk() {
        // Found by fuzz/fuzz_targets/mcap_reader.rs: a records length near
        // 2^64 made the resync's sum of lengths overflow.
        let mut data = MAGIC.to_vec();
        // A record whose length cannot be right, so the reader scans...
        data.push(0xff);
        data.extend_from_slice(&u64::MAX.to_le_bytes());
        // ...and meets a chunk header claiming 2^64 - 1 bytes of records.
        data.push(op::CHUNK);
        data.extend_from_slice(&40u64.to_le_bytes());
        data.extend_from_slice(&[0; 28]);
        data.extend_from_slice(&0u32.to_le_bytes());
        data.extend_from_slice(&u64::MAX.to_le_bytes());
        let mut reader = McapReader::from_memory(data, ReadOptions::default()).unwrap();
        assert_eq!(reader.by_ref().count(), 0);
        assert!(!reader.damage().is_empty());
    }

    #[test]
    fn not_mcap_and_special_files_are_refused() {
        assert!(matches!(McapReader::open(Path::new("/dev/zero"), ReadOptions::default()), Err(OpenError::File(_))));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        std::fs::write(&path, b"hello").unwrap();
        assert!(matches!(McapReader::open(&path, ReadOptions::default()), Err(OpenError::NotMcap { .. })));
    }
}
