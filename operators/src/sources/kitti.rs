//! `kitti.replay`: a KITTI odometry sequence folder.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use flow_engine::payload::StereoGeometry;
use flow_engine::{
    BuildContext, BuildError, BuiltinOperator, NodeError, NodeImpl, NodeKind, Payload, PortSpec, PortType, Ports,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::dataset::{DatasetSource, Event, Timeline, dataset_error, images_in, numbers, pose_from_3x4, read_text};

/// Replays a KITTI odometry sequence: `image_0/` and `image_1/` (or
/// `image_l/` and `image_r/`) of rectified gray images, `calib.txt`, optional
/// `times.txt`, and ground-truth poses (`poses.txt` in the folder, or the
/// file named by `poses`) on the `truth` output, in stamp order.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct KittiReplay {
    /// The sequence folder; relative paths resolve from the graph file's folder.
    pub path: PathBuf,
    /// Ground-truth poses in KITTI format; empty: `poses.txt` in the folder, if any.
    #[serde(default)]
    pub poses: PathBuf,
    /// Frame rate used when the folder has no `times.txt` (KITTI records at about 10 Hz).
    #[serde(default = "default_fps")]
    #[schemars(range(min = 0.001, max = 1000.0))]
    pub fps: f64,
}

fn default_fps() -> f64 {
    10.0
}

/// Reads the rectified geometry from P0 and P1 of a `calib.txt` (with or
/// without `P0:` labels); the baseline is P1's `-fx * baseline` term over fx.
pub fn read_calib(path: &Path) -> Result<StereoGeometry, NodeError> {
    let text = read_text(path)?;
    let rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .take(2)
        .map(|l| numbers(l.split_once(':').map_or(l, |(_, rest)| rest)))
        .collect::<Result<_, _>>()
        .map_err(|e| dataset_error(path, e))?;
    let [p0, p1] = rows.as_slice() else { return Err(dataset_error(path, "expected the P0 and P1 lines").into()) };
    if p0.len() != 12 || p1.len() != 12 {
        return Err(dataset_error(path, "P0 and P1 must have 12 numbers each").into());
    }
    Ok(StereoGeometry { focal_px: p0[0], cu: p0[2], cv: p0[6], baseline_m: -p1[3] / p1[0] })
}

/// The sequence's left and right image folders.
fn image_dirs(root: &Path) -> Option<(PathBuf, PathBuf)> {
    [("image_0", "image_1"), ("image_l", "image_r")]
        .iter()
        .map(|(l, r)| (root.join(l), root.join(r)))
        .find(|(l, r)| l.is_dir() && r.is_dir())
}

flow_engine::ports! {
    /// What `kitti.replay` sends.
    enum Out {
        Stereo => PortSpec::new("stereo", PortType::Stereo, "Rectified gray stereo pairs"),
        Truth => PortSpec::new("truth", PortType::Pose, "Ground-truth pose of the left camera, in the first frame's axes"),
    }
}

impl BuiltinOperator for KittiReplay {
    const NAME: &'static str = "kitti.replay";
    const KIND: NodeKind = NodeKind::Source { live: false };

    fn outputs() -> Vec<PortSpec> {
        Out::specs()
    }

    fn check(&self, ctx: &BuildContext) -> Result<(), BuildError> {
        let root = ctx.resolve(&self.path);
        if image_dirs(&root).is_none() {
            return Err(BuildError::param("path", format!("`{}` is not a KITTI sequence folder", root.display()))
                .help("it needs image_0/ and image_1/ (or image_l/ and image_r/) and calib.txt"));
        }
        read_calib(&root.join("calib.txt")).map_err(|e| BuildError::param("path", e.to_string()))?;
        Ok(())
    }

    fn build(self, ctx: &BuildContext) -> Result<NodeImpl, BuildError> {
        let root = ctx.resolve(&self.path);
        let timeline = timeline(&root, &self, ctx).map_err(|e| BuildError::param("path", e.to_string()))?;
        Ok(NodeImpl::Source(Box::new(DatasetSource(timeline))))
    }
}

fn timeline(root: &Path, config: &KittiReplay, ctx: &BuildContext) -> Result<Timeline, NodeError> {
    let (left_dir, right_dir) = image_dirs(root).ok_or_else(|| dataset_error(root, "no image folders"))?;
    let (left, right) = (images_in(&left_dir)?, images_in(&right_dir)?);
    if left.len() != right.len() {
        return Err(dataset_error(root, format!("{} left images but {} right ones", left.len(), right.len())).into());
    }
    let times_file = root.join("times.txt");
    let times: Vec<i64> = if times_file.is_file() {
        read_text(&times_file)?
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| {
                l.trim()
                    .parse::<f64>()
                    .map(|s| (s * 1e9).round() as i64)
                    .map_err(|_| dataset_error(&times_file, format!("`{l}` is not a time")))
            })
            .collect::<Result<_, _>>()?
    } else {
        (0..left.len()).map(|i| (i as f64 * 1e9 / config.fps).round() as i64).collect()
    };
    if times.len() < left.len() {
        return Err(dataset_error(&times_file, format!("{} times for {} frames", times.len(), left.len())).into());
    }
    let mut events: Vec<(i64, Event)> = left
        .into_iter()
        .zip(right)
        .zip(&times)
        .map(|((left, right), t)| (*t, Event::Pair { port: Out::Stereo.index(), left, right }))
        .collect();
    let poses_file =
        if config.poses.as_os_str().is_empty() { root.join("poses.txt") } else { ctx.resolve(&config.poses) };
    if poses_file.is_file() {
        for (line, t) in read_text(&poses_file)?.lines().filter(|l| !l.trim().is_empty()).zip(&times) {
            let values = numbers(line).map_err(|e| dataset_error(&poses_file, e))?;
            if values.len() != 12 {
                return Err(dataset_error(&poses_file, "a KITTI pose line has 12 numbers").into());
            }
            events.push((
                *t,
                Event::Ready {
                    port: Out::Truth.index(),
                    payload: Payload::Pose(Arc::new(pose_from_3x4(&values, "world"))),
                },
            ));
        }
    }
    Ok(Timeline::new(events).rectified(read_calib(&root.join("calib.txt"))?))
}
