//! Reading the files a graph names (graphs, scenarios, calibrations,
//! attachments): regular files only, and never more than a stated size, so
//! `/dev/zero`, a folder or a FIFO gives a clear error instead of filling memory.

use std::fs::File;
use std::io::Read;
use std::path::Path;

/// The largest graph file flow reads.
pub const MAX_GRAPH_BYTES: u64 = 16 << 20;
/// The largest text file (a scenario, a calibration) an operator reads by default.
pub const MAX_TEXT_BYTES: u64 = 16 << 20;

/// Why a file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// It does not exist.
    #[error("`{path}`: no such file")]
    Missing {
        /// The path.
        path: String,
    },
    /// It is a folder.
    #[error("`{path}` is a folder, not a file")]
    Folder {
        /// The path.
        path: String,
    },
    /// It is a device, a pipe or a socket.
    #[error("`{path}` is not a regular file (a device, pipe or socket); flow reads only regular files")]
    NotRegular {
        /// The path.
        path: String,
    },
    /// It is larger than the limit.
    #[error("`{path}` is {size} bytes, more than the {limit} bytes flow reads for such a file")]
    TooLarge {
        /// The path.
        path: String,
        /// Its size.
        size: u64,
        /// The limit.
        limit: u64,
    },
    /// The OS refused.
    #[error("cannot read `{path}`: {error}")]
    Io {
        /// The path.
        path: String,
        /// The OS error.
        error: std::io::Error,
    },
    /// It is not UTF-8 text.
    #[error("`{path}` is not UTF-8 text")]
    NotText {
        /// The path.
        path: String,
    },
}

/// Opens `path` for reading if it is a regular file of at most `limit` bytes.
pub fn open_regular(path: &Path, limit: u64) -> Result<(File, u64), FileError> {
    let shown = || path.display().to_string();
    let meta = std::fs::metadata(path).map_err(|error| match error.kind() {
        std::io::ErrorKind::NotFound => FileError::Missing { path: shown() },
        _ => FileError::Io { path: shown(), error },
    })?;
    if meta.is_dir() {
        return Err(FileError::Folder { path: shown() });
    }
    if !meta.is_file() {
        return Err(FileError::NotRegular { path: shown() });
    }
    if meta.len() > limit {
        return Err(FileError::TooLarge { path: shown(), size: meta.len(), limit });
    }
    let file = File::open(path).map_err(|error| FileError::Io { path: shown(), error })?;
    Ok((file, meta.len()))
}

/// Reads a regular file of at most `limit` bytes (a file that grows while
/// being read is cut at the limit and refused).
pub fn read_limited(path: &Path, limit: u64) -> Result<Vec<u8>, FileError> {
    let (file, size) = open_regular(path, limit)?;
    let mut data = Vec::with_capacity(size as usize);
    file.take(limit + 1)
        .read_to_end(&mut data)
        .map_err(|error| FileError::Io { path: path.display().to_string(), error })?;
    if data.len() as u64 > limit {
        return Err(FileError::TooLarge { path: path.display().to_string(), size: data.len() as u64, limit });
    }
    Ok(data)
}

/// Reads a regular UTF-8 text file of at most `limit` bytes.
pub fn read_text(path: &Path, limit: u64) -> Result<String, FileError> {
    String::from_utf8(read_limited(path, limit)?).map_err(|_| FileError::NotText { path: path.display().to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_devices_folders_and_large_files() {
        assert!(matches!(read_limited(Path::new("/dev/zero"), 1024), Err(FileError::NotRegular { .. })));
        assert!(matches!(read_limited(Path::new("/"), 1024), Err(FileError::Folder { .. })));
        assert!(matches!(read_limited(Path::new("/no/such/file"), 1024), Err(FileError::Missing { .. })));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big");
        std::fs::write(&path, vec![b'x'; 2048]).unwrap();
        assert!(matches!(read_limited(&path, 1024), Err(FileError::TooLarge { size: 2048, .. })));
        assert_eq!(read_limited(&path, 4096).unwrap().len(), 2048);
        std::fs::write(&path, [0xff, 0xfe]).unwrap();
        assert!(matches!(read_text(&path, 16), Err(FileError::NotText { .. })));
    }
}
