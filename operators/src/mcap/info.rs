//! What is in an MCAP file, and how much of it is intact: `flow mcap-info`,
//! and the truncation warning of `mcap.replay`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// The 8 bytes every MCAP file starts (and ends) with.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// The footer record's opcode.
const FOOTER: u8 = 0x02;

/// Why a file could not be read as MCAP.
#[derive(Debug, thiserror::Error)]
pub enum InfoError {
    /// The OS could not read it.
    #[error("cannot read `{path}`: {error}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        error: std::io::Error,
    },
    /// It does not start with the MCAP magic.
    #[error("`{path}` is not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap {
        /// The file.
        path: String,
    },
}

/// How much of a file is whole records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Integrity {
    /// File size, bytes.
    pub total_bytes: u64,
    /// Bytes up to the end of the last complete record.
    pub intact_bytes: u64,
    /// Whether the file ends with a footer and the closing magic.
    pub finished: bool,
}

impl Integrity {
    /// Bytes after the last complete record.
    pub fn lost_bytes(&self) -> u64 {
        self.total_bytes - self.intact_bytes
    }
}

/// Walks the records' headers (opcode and length) without reading their
/// bodies, to find where the intact part of a file ends.
pub fn integrity(path: &Path) -> Result<Integrity, InfoError> {
    let io = |error| InfoError::Io { path: path.display().to_string(), error };
    let mut file = BufReader::new(File::open(path).map_err(io)?);
    let total_bytes = file.get_ref().metadata().map_err(io)?.len();
    let mut magic = [0u8; 8];
    if file.read_exact(&mut magic).is_err() || &magic != MAGIC {
        return Err(InfoError::NotMcap { path: path.display().to_string() });
    }
    let mut offset = 8u64;
    let mut finished = false;
    loop {
        let mut header = [0u8; 9];
        if offset + 9 > total_bytes || file.read_exact(&mut header).is_err() {
            break;
        }
        let length = u64::from_le_bytes(header[1..9].try_into().expect("8 bytes"));
        let end = offset.saturating_add(9).saturating_add(length);
        if end > total_bytes {
            break;
        }
        file.seek(SeekFrom::Start(end)).map_err(io)?;
        offset = end;
        if header[0] == FOOTER {
            let mut closing = [0u8; 8];
            finished = file.read_exact(&mut closing).is_ok() && &closing == MAGIC;
            if finished {
                offset += 8;
            }
            break;
        }
    }
    Ok(Integrity { total_bytes, intact_bytes: offset, finished })
}

/// One topic's line in `flow mcap-info`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TopicInfo {
    /// Schema name.
    pub schema: String,
    /// Message encoding.
    pub encoding: String,
    /// Messages.
    pub messages: u64,
    /// First and last log time, ns.
    pub span: Option<(u64, u64)>,
}

/// What `flow mcap-info` prints.
#[derive(Debug, Clone)]
pub struct FileInfo {
    /// Topics by name.
    pub topics: BTreeMap<String, TopicInfo>,
    /// How much is intact.
    pub integrity: Integrity,
    /// The reading error that ended a damaged file, if any.
    pub damage: Option<String>,
}

/// Reads every message of a file (also of a truncated one) and counts them per topic.
pub fn info(path: &Path) -> Result<FileInfo, InfoError> {
    let integrity = integrity(path)?;
    let file = File::open(path).map_err(|error| InfoError::Io { path: path.display().to_string(), error })?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut damage = None;
    for message in mcap::io::MessageReader::new(BufReader::new(file)) {
        match message {
            Ok(m) => {
                let topic = topics.entry(m.channel.topic.clone()).or_insert_with(|| TopicInfo {
                    schema: m.channel.schema.as_ref().map_or(String::new(), |s| s.name.clone()),
                    encoding: m.channel.message_encoding.clone(),
                    ..TopicInfo::default()
                });
                topic.messages += 1;
                topic.span =
                    Some(topic.span.map_or((m.log_time, m.log_time), |(a, b)| (a.min(m.log_time), b.max(m.log_time))));
            }
            Err(e) => {
                damage = Some(e.to_string());
                break;
            }
        }
    }
    Ok(FileInfo { topics, integrity, damage })
}

impl FileInfo {
    /// The report `flow mcap-info` prints.
    pub fn render(&self, path: &Path) -> String {
        let span = self.topics.values().filter_map(|t| t.span).reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)));
        let mut out = format!("{}: {} bytes", path.display(), self.integrity.total_bytes);
        if let Some((start, end)) = span {
            out += &format!(
                ", {:.3} s from {:.3} s to {:.3} s",
                (end - start) as f64 / 1e9,
                start as f64 / 1e9,
                end as f64 / 1e9
            );
        }
        out += "\n";
        let mut table = comfy_table::Table::new();
        table
            .load_preset(comfy_table::presets::UTF8_BORDERS_ONLY)
            .set_header(["topic", "schema", "encoding", "messages", "rate Hz"]);
        for (name, t) in &self.topics {
            let rate = match t.span {
                Some((a, b)) if b > a && t.messages > 1 => {
                    format!("{:.1}", (t.messages - 1) as f64 * 1e9 / (b - a) as f64)
                }
                _ => "-".into(),
            };
            table.add_row([name.clone(), t.schema.clone(), t.encoding.clone(), t.messages.to_string(), rate]);
        }
        out += &format!("{table}\n");
        if !self.integrity.finished {
            out += &format!(
                "warning: the file is truncated (a recording killed mid-write): {} of {} bytes are intact records, {} bytes after them are lost; the counts above cover the intact chunks\n",
                self.integrity.intact_bytes,
                self.integrity.total_bytes,
                self.integrity.lost_bytes()
            );
        }
        if let Some(damage) = &self.damage {
            out += &format!("reading stopped at: {damage}\n");
        }
        out
    }
}
