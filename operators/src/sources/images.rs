//! `images.replay`: stereo pairs from two sets of image files.

use std::path::{Path, PathBuf};

use flow_engine::{BuildContext, BuildError, BuiltinOperator, NodeImpl, NodeKind, PortSpec, PortType};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::dataset::{DatasetSource, Event, Timeline};

/// Replays stereo pairs from image files in a folder: the files matching
/// `left` and `right` (shell patterns: `*` and `?`, in the folder or in
/// folders under it: `left/*.png`), sorted by name, paired in order and
/// stamped at `fps`. For calibration sets and still pairs.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ImagesReplay {
    /// The folder; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// File names of left images, a shell pattern, e.g. `left??.jpg` or `cam0/*.png` (a folder under `path`).
    pub left: String,
    /// File names of right images, e.g. `right*.jpg` or `cam1/*.png`.
    pub right: String,
    /// Pairs per second of the stamps.
    #[serde(default = "default_fps")]
    #[schemars(range(min = 0.001, max = 10000.0))]
    pub fps: f64,
}

fn default_fps() -> f64 {
    1.0
}

/// Whether `name` matches a shell-style `pattern` (`*` any run, `?` one character).
fn glob(pattern: &[u8], name: &[u8]) -> bool {
    match (pattern.first(), name.first()) {
        (None, None) => true,
        (Some(b'*'), _) => glob(&pattern[1..], name) || (!name.is_empty() && glob(pattern, &name[1..])),
        (Some(b'?'), Some(_)) => glob(&pattern[1..], &name[1..]),
        (Some(p), Some(n)) if p == n => glob(&pattern[1..], &name[1..]),
        _ => false,
    }
}

/// The regular files whose names match `pattern` in `dir`, or in the
/// folder under it that the pattern starts with (`cam0/*.png`), sorted (a
/// device or a folder that matches is not an image).
fn matching(dir: &Path, pattern: &str) -> Result<Vec<PathBuf>, BuildError> {
    let (dir, pattern) = match pattern.rsplit_once('/') {
        Some((folder, names)) => (dir.join(folder), names),
        None => (dir.to_path_buf(), pattern),
    };
    let dir = dir.as_path();
    let entries = std::fs::read_dir(dir)
        .map_err(|e| BuildError::param("path", format!("cannot read `{}`: {e}", dir.display())))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| glob(pattern.as_bytes(), n.as_bytes())))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    Ok(files)
}

impl ImagesReplay {
    fn pairs(&self, ctx: &BuildContext) -> Result<Vec<(PathBuf, PathBuf)>, BuildError> {
        let dir = ctx.resolve(&self.path);
        let (left, right) = (matching(&dir, &self.left)?, matching(&dir, &self.right)?);
        if left.is_empty() {
            return Err(BuildError::param("left", format!("no file in `{}` matches `{}`", dir.display(), self.left)));
        }
        if left.len() != right.len() {
            return Err(BuildError::param(
                "right",
                format!("{} left images but {} right ones", left.len(), right.len()),
            ));
        }
        Ok(left.into_iter().zip(right).collect())
    }
}

impl BuiltinOperator for ImagesReplay {
    const NAME: &'static str = "images.replay";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Gray stereo pairs")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        self.pairs(ctx).map(|_| ())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let events = self
            .pairs(ctx)?
            .into_iter()
            .enumerate()
            .map(|(i, (left, right))| ((i as f64 * 1e9 / self.fps) as i64, Event::Pair { port: 0, left, right }))
            .collect();
        Ok(NodeImpl::Source(Box::new(DatasetSource(Timeline::new(events)))))
    }
}

#[cfg(test)]
mod tests {
    use super::{glob, matching};

    #[test]
    fn patterns_may_name_a_folder_of_their_own() {
        let dir = tempfile::tempdir().unwrap();
        for (folder, name) in [("cam0", "2.png"), ("cam0", "1.png"), ("cam1", "1.png"), ("cam0", "notes.txt")] {
            std::fs::create_dir_all(dir.path().join(folder)).unwrap();
            std::fs::write(dir.path().join(folder).join(name), b"").unwrap();
        }
        let left = matching(dir.path(), "cam0/*.png").unwrap();
        assert_eq!(left, vec![dir.path().join("cam0/1.png"), dir.path().join("cam0/2.png")]);
        assert_eq!(matching(dir.path(), "cam1/*.png").unwrap().len(), 1);
        assert!(matching(dir.path(), "cam2/*.png").unwrap_err().to_string().contains("cam2"));
    }

    #[test]
    fn globs_match_like_a_shell() {
        assert!(glob(b"left??.jpg", b"left01.jpg"));
        assert!(!glob(b"left??.jpg", b"left.jpg"));
        assert!(glob(b"*_left.jpg", b"3_left.jpg"));
        assert!(!glob(b"*_left.jpg", b"3_right.jpg"));
    }
}
