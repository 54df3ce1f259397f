//! Output files of sinks: checked before a run, created (with their folders) at build.

use std::fs::File;
use std::path::{Path, PathBuf};

use flow_engine::{BuildContext, BuildError};

/// Checks that the `path` parameter names a file that can be created.
pub fn check(ctx: &BuildContext, path: &Path, example: &str) -> Result<(), BuildError> {
    let path = ctx.resolve(path);
    if path.is_dir() {
        return Err(BuildError::param("path", format!("`{}` is a folder", path.display()))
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

/// Creates the file named by the `path` parameter, and its missing folders.
pub fn create(ctx: &BuildContext, path: &Path) -> Result<(PathBuf, File), BuildError> {
    let path = ctx.resolve(path);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| BuildError::param("path", format!("cannot create folder `{}`: {e}", dir.display())))?;
    }
    let file = File::create(&path)
        .map_err(|e| BuildError::param("path", format!("cannot create `{}`: {e}", path.display())))?;
    Ok((path, file))
}
