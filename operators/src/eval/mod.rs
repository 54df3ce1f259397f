//! Evaluating a run: the density filter against the true skew, and (with
//! `flow eval`) reports and plots people can read.

pub mod filter;
#[cfg(feature = "plots")]
pub mod plot;
pub mod report;
pub mod trajectory;

use std::path::Path;

/// Why an evaluation input could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{path}{}: {message}", line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct EvalError {
    path: String,
    line: Option<usize>,
    message: String,
}

impl EvalError {
    /// An error about a whole file.
    pub fn file(path: &Path, message: impl std::fmt::Display) -> Self {
        Self { path: path.display().to_string(), line: None, message: message.to_string() }
    }

    /// An error about one line (1-based) of a file.
    pub fn line(path: &Path, line: usize, message: impl std::fmt::Display) -> Self {
        Self { path: path.display().to_string(), line: Some(line), message: message.to_string() }
    }
}

/// The mean of some values (`None` when there are none).
pub fn mean(values: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.into_iter().fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}
