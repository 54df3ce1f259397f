//! Errors that point at a place in a graph file, rendered like a compiler's.

use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use codespan_reporting::diagnostic::{Diagnostic as Report, Label};
use codespan_reporting::files::SimpleFile;
use codespan_reporting::term;

/// A graph file's path and text, kept so errors can quote it.
#[derive(Debug)]
pub struct SourceFile {
    /// The path as the user gave it.
    pub path: PathBuf,
    /// The whole file.
    pub text: String,
}

impl SourceFile {
    /// The folder relative paths in the graph resolve from.
    pub fn dir(&self) -> &Path {
        self.path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
    }

    /// 1-based line and column of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let before = &self.text[..offset.min(self.text.len())];
        let line = before.matches('\n').count() + 1;
        let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
        (line, col)
    }
}

/// One problem: what is wrong, where, and what to do about it.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostic {
    /// What is wrong, in one line.
    pub message: String,
    /// The bytes of the file it is about, if any.
    pub span: Option<Range<usize>>,
    /// A short note shown under the span.
    pub label: String,
    /// What to do about it.
    pub help: Option<String>,
}

impl Diagnostic {
    /// A problem at `span`.
    pub fn at(span: Range<usize>, message: impl Into<String>) -> Self {
        Self { message: message.into(), span: Some(span), label: String::new(), help: None }
    }

    /// A problem about the whole file.
    pub fn whole_file(message: impl Into<String>) -> Self {
        Self { message: message.into(), span: None, label: String::new(), help: None }
    }

    /// Adds the note shown under the span.
    pub fn label(mut self, label: impl Into<String>) -> Self {
        self.label = label.into();
        self
    }

    /// Adds what to do.
    pub fn help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }

    /// Renders the diagnostic against `file`, without colour.
    pub fn render(&self, file: &SourceFile) -> String {
        let files = SimpleFile::new(file.path.display().to_string(), file.text.as_str());
        let mut report = Report::error().with_message(&self.message);
        if let Some(span) = &self.span {
            report = report.with_labels(vec![Label::primary((), span.clone()).with_message(&self.label)]);
        }
        if let Some(help) = &self.help {
            report = report.with_notes(vec![format!("help: {help}")]);
        }
        let rendered = term::emit_into_string(&term::Config::default(), &files, &report);
        rendered.unwrap_or_else(|_| format!("error: {}\n", self.message))
    }
}

/// Every problem found in one graph file.
#[derive(Debug, Clone)]
pub struct Diagnostics {
    /// The file the problems are in.
    pub file: Arc<SourceFile>,
    /// The problems, in file order.
    pub items: Vec<Diagnostic>,
}

impl fmt::Display for Diagnostics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for item in &self.items {
            writeln!(f, "{}", item.render(&self.file).trim_end())?;
            writeln!(f)?;
        }
        let n = self.items.len();
        write!(f, "{} problem{} in {}", n, if n == 1 { "" } else { "s" }, self.file.path.display())
    }
}

impl std::error::Error for Diagnostics {}

/// The candidate closest to `name`, if any is close enough to be a likely typo.
pub fn nearest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .into_iter()
        .map(|c| (strsim::jaro_winkler(name, c), c))
        .filter(|(score, _)| *score >= 0.75)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c)
}

/// "did you mean `x`?" or the list of valid names when nothing is close.
pub fn suggestion<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str> + Clone) -> String {
    match nearest(name, candidates.clone()) {
        Some(near) => format!("did you mean `{near}`?"),
        None => {
            let all: Vec<String> = candidates.into_iter().map(|c| format!("`{c}`")).collect();
            if all.is_empty() {
                "there is nothing to choose from here".into()
            } else {
                format!("valid names: {}", all.join(", "))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_finds_typos_and_ignores_strangers() {
        let names = ["stereo.bm", "stereo.sgbm", "rectify"];
        assert_eq!(nearest("stereo.bn", names), Some("stereo.bm"));
        assert_eq!(nearest("rectfy", names), Some("rectify"));
        assert_eq!(nearest("zzz", names), None);
    }

    #[test]
    fn line_col_is_one_based() {
        let file = SourceFile { path: "g.toml".into(), text: "a = 1\nbc = 2\n".into() };
        assert_eq!(file.line_col(0), (1, 1));
        assert_eq!(file.line_col(7), (2, 2));
    }
}
