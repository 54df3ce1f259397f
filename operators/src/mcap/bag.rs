//! rosbag2 directories: the MCAP files a recording path stands for.
//!
//! `ros2 bag record` writes a directory holding `metadata.yaml` and one file
//! per split (`NAME_0.mcap`, `NAME_1.mcap`, ...); the metadata lists them in
//! order. A path to a plain file stands for that file alone.

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Why a recording path names no MCAP files to read.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    /// A directory without rosbag2 metadata.
    #[error("`{}` is a directory without metadata.yaml; give an .mcap file or a rosbag2 bag directory", .0.display())]
    NotABag(PathBuf),
    /// The metadata cannot be read or parsed.
    #[error("cannot read the bag's metadata `{}`: {error}", path.display())]
    Metadata {
        /// The metadata file.
        path: PathBuf,
        /// What went wrong.
        error: String,
    },
    /// The bag is not stored as MCAP.
    #[error(
        "the bag `{}` is stored as `{storage}`; flow reads MCAP bags (convert it: `ros2 bag convert`, or `rosbags-convert`)",
        .path.display()
    )]
    Storage {
        /// The bag directory.
        path: PathBuf,
        /// Its storage plugin.
        storage: String,
    },
    /// A split the metadata lists is missing.
    #[error("the bag's metadata lists `{}`, which is missing", .0.display())]
    MissingSplit(PathBuf),
}

/// The part of rosbag2's metadata.yaml that says where the messages are.
#[derive(Debug, Deserialize)]
struct Metadata {
    rosbag2_bagfile_information: BagInformation,
}

#[derive(Debug, Deserialize)]
struct BagInformation {
    storage_identifier: String,
    relative_file_paths: Vec<String>,
}

/// The MCAP files `path` stands for, in the order they are read: the file
/// itself, or a rosbag2 directory's splits as its metadata lists them.
pub fn files(path: &Path) -> Result<Vec<PathBuf>, BagError> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let metadata_path = path.join("metadata.yaml");
    if !metadata_path.is_file() {
        return Err(BagError::NotABag(path.to_path_buf()));
    }
    let metadata_error = |error: String| BagError::Metadata { path: metadata_path.clone(), error };
    let text = flow_engine::files::read_text(&metadata_path, flow_engine::files::MAX_TEXT_BYTES)
        .map_err(|e| metadata_error(e.to_string()))?;
    let metadata: Metadata = serde_saphyr::from_str(&text).map_err(|e| metadata_error(e.to_string()))?;
    let information = metadata.rosbag2_bagfile_information;
    if information.storage_identifier != "mcap" {
        return Err(BagError::Storage { path: path.to_path_buf(), storage: information.storage_identifier });
    }
    if information.relative_file_paths.is_empty() {
        return Err(metadata_error("it lists no files".into()));
    }
    information
        .relative_file_paths
        .iter()
        .map(|relative| {
            // Older rosbag2 versions wrote the paths with the bag's own directory in front.
            let direct = path.join(relative);
            let by_name = Path::new(relative).file_name().map(|name| path.join(name));
            [Some(direct), by_name]
                .into_iter()
                .flatten()
                .find(|p| p.is_file())
                .ok_or_else(|| BagError::MissingSplit(path.join(relative)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const METADATA: &str = "rosbag2_bagfile_information:
  version: 8
  storage_identifier: mcap
  duration:
    nanoseconds: 3000000000
  relative_file_paths:
    - run_1.mcap
    - run_0.mcap
  topics_with_message_count: []
";

    #[test]
    fn a_bag_is_its_splits_in_the_metadatas_order() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("metadata.yaml"), METADATA).unwrap();
        for name in ["run_0.mcap", "run_1.mcap"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        assert_eq!(files(dir.path()).unwrap(), vec![dir.path().join("run_1.mcap"), dir.path().join("run_0.mcap")]);
        let file = dir.path().join("run_0.mcap");
        assert_eq!(files(&file).unwrap(), vec![file.clone()], "a file is itself");
    }

    #[test]
    fn bags_flow_cannot_read_say_why() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(files(dir.path()), Err(BagError::NotABag(_))));
        let metadata = dir.path().join("metadata.yaml");
        std::fs::write(&metadata, METADATA.replace("mcap\n", "sqlite3\n")).unwrap();
        let sqlite = files(dir.path()).unwrap_err().to_string();
        assert!(sqlite.contains("stored as `sqlite3`") && sqlite.contains("ros2 bag convert"), "{sqlite}");
        std::fs::write(&metadata, METADATA).unwrap();
        let missing = files(dir.path()).unwrap_err().to_string();
        assert!(missing.contains("run_1.mcap") && missing.contains("missing"), "{missing}");
        std::fs::write(&metadata, "rosbag2_bagfile_information: [").unwrap();
        assert!(matches!(files(dir.path()), Err(BagError::Metadata { .. })));
        // A metadata file far larger than any real one is refused, not read into memory.
        std::fs::File::create(&metadata).unwrap().set_len(1 << 30).unwrap();
        assert!(matches!(files(dir.path()), Err(BagError::Metadata { .. })));
    }
}
