//! What is in an MCAP file, and how much of it is intact: `flow mcap-info`.

use std::collections::BTreeMap;
use std::path::Path;

use super::read::{Damage, McapReader, OpenError, ReadOptions};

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
    /// File size, bytes.
    pub size: u64,
    /// Topics by name.
    pub topics: BTreeMap<String, TopicInfo>,
    /// Whether the file ends with its footer (a crashed recording does not).
    pub complete: bool,
    /// Every damaged part, in file order.
    pub damage: Vec<Damage>,
    /// Messages the summary lists but the file did not give, per topic.
    pub unread: BTreeMap<String, u64>,
    /// The compressions its chunks use (`none`, `zstd`, `lz4`).
    pub compressions: Vec<String>,
}

impl FileInfo {
    /// Whether anything was lost: damage, or a file cut short.
    pub fn is_intact(&self) -> bool {
        self.damage.is_empty() && self.complete
    }

    /// The report `flow mcap-info` prints.
    pub fn render(&self, path: &Path) -> String {
        let span = self.topics.values().filter_map(|t| t.span).reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)));
        let mut out = format!("{}: {} bytes", path.display(), self.size);
        if let Some((start, end)) = span {
            out += &format!(
                ", {:.3} s from {:.3} s to {:.3} s",
                (end - start) as f64 / 1e9,
                start as f64 / 1e9,
                end as f64 / 1e9
            );
        }
        if !self.compressions.is_empty() {
            out += &format!(", chunks: {}", self.compressions.join(", "));
        }
        out += "\n";
        let mut table = comfy_table::Table::new();
        table.load_preset(comfy_table::presets::UTF8_BORDERS_ONLY).set_header([
            "topic",
            "schema",
            "encoding",
            "messages",
            "rate Hz",
            "mcap.replay reads it as",
        ]);
        for (name, t) in &self.topics {
            let rate = match t.span {
                Some((a, b)) if b > a && t.messages > 1 => {
                    format!("{:.1}", (t.messages - 1) as f64 * 1e9 / (b - a) as f64)
                }
                _ => "-".into(),
            };
            let read_as = super::topics::by_name(name).map_or("-", replay_output);
            table.add_row([
                name.clone(),
                t.schema.clone(),
                t.encoding.clone(),
                t.messages.to_string(),
                rate,
                read_as.to_string(),
            ]);
        }
        out += &format!("{table}\n");
        out += &loss_report(self.size, self.complete, &self.damage, &self.unread);
        out
    }
}

/// The `mcap.replay` output a topic of flow's table feeds by default.
fn replay_output(topic: &super::topics::Topic) -> &'static str {
    use super::topics::{Carries, LEFT, RIGHT};
    match topic.carries {
        _ if *topic == LEFT || *topic == RIGHT => "stereo",
        Carries::Transform | Carries::Verdict => "-",
        _ => topic.param,
    }
}

/// Reads every message of a file (damaged or truncated ones too, as far as
/// they go) and counts them per topic.
pub fn info(path: &Path, options: ReadOptions) -> Result<FileInfo, OpenError> {
    let mut reader = McapReader::open(path, options)?;
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    for located in reader.by_ref() {
        let m = located.message;
        let topic = topics.entry(m.channel.topic.clone()).or_insert_with(|| TopicInfo {
            schema: m.channel.schema.as_ref().map_or(String::new(), |s| s.name.clone()),
            encoding: m.channel.message_encoding.clone(),
            ..TopicInfo::default()
        });
        topic.messages += 1;
        topic.span = Some(topic.span.map_or((m.log_time, m.log_time), |(a, b)| (a.min(m.log_time), b.max(m.log_time))));
    }
    Ok(FileInfo {
        size: reader.size(),
        complete: reader.is_complete(),
        unread: reader.unread_by_topic().unwrap_or_default(),
        damage: reader.damage().to_vec(),
        compressions: reader.chunk_compressions().into_iter().map(str::to_string).collect(),
        topics,
    })
}

/// What a reader could not read, in words: one line per damaged part, the
/// bytes lost in all, and the messages the summary says are missing.
pub fn loss_report(size: u64, complete: bool, damage: &[Damage], unread: &BTreeMap<String, u64>) -> String {
    let mut out = String::new();
    if !complete {
        out += "warning: the file does not end with its footer: a recording cut short (killed mid-write) or still being written\n";
    }
    let lost: u64 = damage.iter().map(|d| d.bytes).sum();
    if !damage.is_empty() {
        out += &format!(
            "warning: {} damaged part(s), {lost} of {size} bytes ({:.1}%) unreadable:\n",
            damage.len(),
            100.0 * lost as f64 / size.max(1) as f64
        );
        for d in damage {
            out += &format!("  - {d}\n");
        }
    }
    if !unread.is_empty() {
        let topics: Vec<String> = unread.iter().map(|(topic, n)| format!("{n} on {topic}")).collect();
        out += &format!("warning: the summary lists messages that could not be read: {}\n", topics.join(", "));
    }
    out
}
