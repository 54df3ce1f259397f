//! Output files of sinks: checked before a run, written beside their target
//! as `NAME.partial`, and renamed to the target when the sink finishes. A
//! run that failed renames only where no earlier result is in the way: it
//! never replaces earlier results, and a killed run leaves its output under a
//! name that says so.

use std::fs::File;
use std::path::{Path, PathBuf};

use flow_engine::{BuildContext, BuildError, StopToken};

/// What partial outputs are called: the target's name with this appended.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// Checks that the `path` parameter names a file that can be created.
pub fn check(ctx: &BuildContext, path: &Path, example: &str) -> Result<(), BuildError> {
    let path = ctx.resolve(path);
    if path.is_dir() {
        return Err(BuildError::param("path", format!("`{}` is a folder", path.display()))
            .help(format!("name a file to write, e.g. `{example}`")));
    }
    if path.exists() && !path.is_file() {
        return Err(BuildError::param(
            "path",
            format!("`{}` is not a regular file (a device or a pipe)", path.display()),
        )
        .help(format!("name a file to write, e.g. `{example}`")));
    }
    // The nearest existing ancestor must be a folder to create things in.
    match path.ancestors().skip(1).find(|a| a.exists()) {
        Some(existing) if !existing.is_dir() => Err(BuildError::param(
            "path",
            format!("`{}` is a file, so `{}` cannot be created", existing.display(), path.display()),
        )
        .help("choose a path whose folders are folders")),
        _ => Ok(()),
    }
}

/// Where a sink's file is written, and what becomes of it at the end.
#[derive(Debug)]
pub struct OutputFile {
    target: PathBuf,
    written: PathBuf,
    stop: StopToken,
    finished: bool,
}

impl OutputFile {
    /// Creates `TARGET.partial` for the `path` parameter (and its missing
    /// folders); the target itself is untouched until [`OutputFile::finish`].
    pub fn create(ctx: &BuildContext, path: &Path) -> Result<(Self, File), BuildError> {
        let target = ctx.resolve(path);
        let mut name = target.file_name().unwrap_or_default().to_owned();
        name.push(PARTIAL_SUFFIX);
        Self::open(ctx, target.with_file_name(name), target)
    }

    /// Writes straight into the target, for recordings that must be
    /// recoverable after a crash under their final name.
    pub fn create_in_place(ctx: &BuildContext, path: &Path) -> Result<(Self, File), BuildError> {
        let target = ctx.resolve(path);
        Self::open(ctx, target.clone(), target)
    }

    fn open(ctx: &BuildContext, written: PathBuf, target: PathBuf) -> Result<(Self, File), BuildError> {
        if let Some(dir) = target.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| BuildError::param("path", format!("cannot create folder `{}`: {e}", dir.display())))?;
        }
        let file = File::create(&written)
            .map_err(|e| BuildError::param("path", format!("cannot create `{}`: {e}", written.display())))?;
        Ok((Self { target, written, stop: ctx.stop.clone(), finished: false }, file))
    }

    /// The file the sink writes to, for messages.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Ends the output once `file` holds everything: syncs it, then renames
    /// it to the target, unless the run failed and the target holds an
    /// earlier result (then both stay: the target and this run's `.partial`).
    pub fn finish(&mut self, file: &File) -> std::io::Result<()> {
        self.finished = true;
        file.sync_all()?;
        if self.written == self.target {
            return Ok(());
        }
        if self.stop.has_failed() && self.target.exists() {
            tracing::warn!(
                kept = %self.written.display(),
                "the run failed: `{}` is left as it was, and this run's output is kept beside it",
                self.target.display()
            );
            return Ok(());
        }
        std::fs::rename(&self.written, &self.target)
    }
}

impl Drop for OutputFile {
    fn drop(&mut self) {
        if self.finished {
            return;
        }
        if !self.stop.has_started() {
            // Another node could not be built: nothing ran, nothing to keep.
            let _ = std::fs::remove_file(&self.written);
        } else if self.written != self.target {
            tracing::warn!(kept = %self.written.display(), "a sink ended without finishing its file");
        }
    }
}
