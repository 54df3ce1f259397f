//! `video.replay`: stereo pairs from video files, the way the dissertation
//! recorded its data: two files, one per camera, or one file of both views.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use flow_engine::payload::{Image, PixelFormat, StereoPair};
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, Outputs, Payload, PortSpec, PortType,
    Problems, Source, SourceStatus, Timestamp,
};
use opencv::core::Mat;
use opencv::imgproc::{COLOR_BGR2GRAY, cvt_color_def};
use opencv::prelude::{MatTraitConst, MatTraitConstManual, VideoCaptureTrait, VideoCaptureTraitConst};
use opencv::videoio::{CAP_FFMPEG, CAP_PROP_FRAME_COUNT, CAP_PROP_POS_MSEC, VideoCapture};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::layout::Layout;

/// Replays stereo video: two files (`left`, `right`), or one file holding
/// both views (`layout = "side-by-side"` or `"top-bottom"`, pairs with skew
/// 0), in any container and codec OpenCV's FFmpeg backend reads. Frames are
/// stamped with their presentation times, or with the capture times of a
/// `times` file; the n-th left frame is paired with the n-th right one,
/// the difference of their times being the pair's skew.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VideoReplay {
    /// The left camera's video, or the one video of both views; relative paths resolve from the graph file's folder.
    pub left: PathBuf,
    /// The right camera's video (none when `layout` puts both views in `left`).
    #[serde(default)]
    pub right: Option<PathBuf>,
    /// How the views are stored: `separate` files, or one `side-by-side` / `top-bottom` video.
    #[serde(default)]
    pub layout: Layout,
    /// Capture times, one line per frame: `LEFT_NS` or `LEFT_NS,RIGHT_NS` (ns on any one clock; `#` comments).
    #[serde(default)]
    pub times: Option<PathBuf>,
    /// Decode to BGR instead of gray.
    #[serde(default)]
    pub color: bool,
}

impl VideoReplay {
    fn files(&self, ctx: &BuildContext) -> Result<Vec<(&'static str, PathBuf)>, BuildError> {
        let mut files = vec![("left", ctx.resolve(&self.left))];
        match (&self.right, self.layout) {
            (Some(right), Layout::Separate) => files.push(("right", ctx.resolve(right))),
            (None, Layout::Separate) => {
                return Err(BuildError::param(
                    "right",
                    "give the right camera's video, or `layout = \"side-by-side\"` for one video of both views",
                ));
            }
            (Some(_), _) => {
                return Err(BuildError::param(
                    "right",
                    "a side-by-side or top-bottom video holds both views: drop `right`",
                ));
            }
            (None, _) => {}
        }
        Ok(files)
    }

    fn times(&self, ctx: &BuildContext) -> Result<Option<Vec<(i64, i64)>>, BuildError> {
        let Some(path) = &self.times else { return Ok(None) };
        let path = ctx.resolve(path);
        let text = flow_engine::files::read_text(&path, flow_engine::files::MAX_TEXT_BYTES)
            .map_err(|e| BuildError::param("times", format!("cannot read `{}`: {e}", path.display())))?;
        parse_times(&text).map(Some).map_err(|e| BuildError::param("times", format!("{}: {e}", path.display())))
    }
}

/// Capture times from a `times` file: per frame (left, right) ns.
fn parse_times(text: &str) -> Result<Vec<(i64, i64)>, String> {
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty() && !line.trim_start().starts_with('#'))
        .map(|(i, line)| {
            let fields: Result<Vec<i64>, _> =
                line.split([',', ' ', '\t']).filter(|f| !f.is_empty()).map(str::parse).collect();
            match fields.as_deref() {
                Ok([left]) => Ok((*left, *left)),
                Ok([left, right]) => Ok((*left, *right)),
                _ => Err(format!("line {}: expected `LEFT_NS` or `LEFT_NS,RIGHT_NS` (integers), got `{line}`", i + 1)),
            }
        })
        .collect()
}

/// A video opened through OpenCV's FFmpeg backend.
fn open(path: &Path) -> Result<VideoCapture, String> {
    if !path.is_file() {
        return Err(format!("no video at `{}`", path.display()));
    }
    let capture = VideoCapture::from_file(path, CAP_FFMPEG).map_err(|e| e.to_string())?;
    if !capture.is_opened().map_err(|e| e.to_string())? {
        return Err(format!(
            "OpenCV's FFmpeg backend cannot read `{}` (not a video, or a codec it lacks)",
            path.display()
        ));
    }
    Ok(capture)
}

impl BuiltinOperator for VideoReplay {
    const NAME: &'static str = "video.replay";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        vec![PortSpec::new("stereo", PortType::Stereo, "Stereo pairs (gray, or BGR with `color`)")]
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let mut problems = Problems::default();
        match self.files(ctx) {
            Ok(files) => {
                for (param, path) in files {
                    if let Err(e) = open(&path) {
                        problems.push(BuildError::param(param, e));
                    }
                }
            }
            Err(e) => problems.push(e),
        }
        if let Err(e) = self.times(ctx) {
            problems.push(e);
        }
        problems.finish()
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let videos = self
            .files(ctx)?
            .into_iter()
            .map(|(param, path)| open(&path).map(|video| (path, video)).map_err(|e| BuildError::param(param, e)))
            .collect::<Result<Vec<_>, _>>()?;
        let frames = videos.iter().map(|(_, v)| v.get(CAP_PROP_FRAME_COUNT).unwrap_or(0.0).max(0.0) as u64).min();
        Ok(NodeImpl::Source(Box::new(VideoSource {
            times: self.times(ctx)?,
            config: self,
            videos,
            frames,
            next: 0,
            last_stamp: i64::MIN,
        })))
    }
}

struct VideoSource {
    config: VideoReplay,
    /// The videos (one, or left and right) with their paths.
    videos: Vec<(PathBuf, VideoCapture)>,
    /// Frames in the shortest video, as the container says.
    frames: Option<u64>,
    times: Option<Vec<(i64, i64)>>,
    next: usize,
    last_stamp: i64,
}

impl VideoSource {
    /// The next frame of video `index` and its presentation time, ns; `None` at its end.
    fn read(&mut self, index: usize) -> Result<Option<(Image, i64)>, NodeError> {
        let (path, video) = &mut self.videos[index];
        let mut frame = Mat::default();
        if !video.read(&mut frame)? || frame.empty() {
            return Ok(None);
        }
        let shown_ns = (video.get(CAP_PROP_POS_MSEC)? * 1e6) as i64;
        let (pixels, format) = if self.config.color {
            (frame, PixelFormat::Bgr8)
        } else {
            let mut gray = Mat::default();
            cvt_color_def(&frame, &mut gray, COLOR_BGR2GRAY)?;
            (gray, PixelFormat::Gray8)
        };
        let data = pixels.data_bytes().map_err(|e| format!("{}: {e}", path.display()))?.to_vec();
        Ok(Some((Image::packed(pixels.cols() as u32, pixels.rows() as u32, format, data)?, shown_ns)))
    }
}

impl Source for VideoSource {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let Some((left, left_ns)) = self.read(0)? else { return Ok(SourceStatus::End) };
        let (left, right, shown) = match self.config.layout.split(&left)? {
            Some((l, r)) => (l, r, (left_ns, left_ns)),
            None => {
                let Some((right, right_ns)) = self.read(1)? else {
                    tracing::warn!(video = %self.videos[0].0.display(), "the left video is longer than the right one; its last frames were not replayed");
                    return Ok(SourceStatus::End);
                };
                (left, right, (left_ns, right_ns))
            }
        };
        let (left_ns, right_ns) = match &self.times {
            Some(times) => *times.get(self.next).ok_or_else(|| {
                format!("the times file has {} lines, the video more frames: give one line per frame", times.len())
            })?,
            None => shown,
        };
        self.next += 1;
        // Stamps never go back (downstream merges need order), even if a container's do.
        self.last_stamp = self.last_stamp.max(left_ns);
        let pair = StereoPair { left, right, skew_ns: Some(right_ns - left_ns), geometry: None };
        out.send_at(0, Timestamp::dataset(self.last_stamp), Payload::Stereo(Arc::new(pair)))?;
        Ok(SourceStatus::Continue)
    }

    fn expected_messages(&self) -> Option<u64> {
        self.frames.filter(|n| *n > 0)
    }
}

#[cfg(test)]
mod tests {
    use super::parse_times;

    #[test]
    fn times_files_give_one_or_two_stamps_per_line() {
        assert_eq!(parse_times("# left,right\n10,12\n\n20 23\n30\n").unwrap(), vec![(10, 12), (20, 23), (30, 30)]);
        let bad = parse_times("10,x\n").unwrap_err();
        assert!(bad.contains("line 1"), "{bad}");
    }
}
