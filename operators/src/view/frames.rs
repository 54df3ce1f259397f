//! The transform tree viewers see, and poses in its conventions.
//!
//! ```text
//! enu ─▶ odom ─▶ base ─▶ camera_left
//!                    └─▶ camera_right
//! ```
//!
//! `enu` is the local east-north-up map; `odom` is where VO started, with
//! the rig's axes then (placed in `enu` by fusion); `base` is the rig, x
//! forward, y left, z up, at the left camera's optical centre;
//! `camera_left` and `camera_right` are the rectified cameras in optical
//! axes (x right, y down, z forward), the right one a baseline along x.
//!
//! flow's own poses keep the camera's optical axes (VO's `vo` frame is the
//! first left camera's). Viewers draw a pose's arrow along its +x, so in
//! recordings and the live view a pose is the `base`'s: forward is +x.

use std::collections::BTreeMap;

use flow_engine::payload::Pose;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};

/// The local east-north-up frame (the map).
pub const ENU: &str = "enu";
/// Where VO started, in the rig's axes.
pub const ODOM: &str = "odom";
/// The rig: x forward, y left, z up, at the left camera.
pub const BASE: &str = "base";
/// The left (rectified) camera, optical axes.
pub const CAMERA_LEFT: &str = "camera_left";
/// The right (rectified) camera, optical axes.
pub const CAMERA_RIGHT: &str = "camera_right";
/// The frame flow's VO poses are in: the first left camera's optical axes.
pub const VO: &str = "vo";
/// Where a pose's child is the rig (`base`), written in channel metadata.
pub const CHILD_KEY: &str = "child_frame_id";

/// The rig's axes from a camera's optical ones: `v_base = R v_optical`.
pub fn base_from_optical() -> UnitQuaternion<f64> {
    #[rustfmt::skip]
    let m = Matrix3::new(
        0.0, 0.0, 1.0,
        -1.0, 0.0, 0.0,
        0.0, -1.0, 0.0,
    );
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

fn optical_to_base() -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::identity(), base_from_optical())
}

/// A flow pose (of the left camera) as a viewer's: the frame it is in and
/// the `base`'s pose there. VO's `vo` frame becomes `odom`.
pub fn to_view(pose: &Pose) -> (String, Isometry3<f64>) {
    let rig = optical_to_base();
    if &*pose.frame == VO {
        (ODOM.into(), rig * pose.transform * rig.inverse())
    } else {
        (pose.frame.to_string(), pose.transform * rig.inverse())
    }
}

/// The inverse of [`to_view`]: the left camera's pose from the `base`'s.
pub fn from_view(frame_id: &str, base: Isometry3<f64>) -> Pose {
    let rig = optical_to_base();
    if frame_id == ODOM {
        Pose { transform: rig.inverse() * base * rig, frame: VO.into() }
    } else {
        Pose { transform: base * rig, frame: frame_id.into() }
    }
}

/// One edge of the tree: `child`'s pose in `parent`.
#[derive(Debug, Clone, PartialEq)]
pub struct Link {
    /// The parent frame.
    pub parent: &'static str,
    /// The child frame.
    pub child: &'static str,
    /// The child's pose in the parent.
    pub transform: Isometry3<f64>,
}

/// The fixed links: the cameras on the rig, the right one `baseline_m` to
/// the left camera's right.
pub fn camera_links(baseline_m: f64) -> [Link; 2] {
    let left = optical_to_base();
    let right = left * Isometry3::translation(baseline_m, 0.0, 0.0);
    [
        Link { parent: BASE, child: CAMERA_LEFT, transform: left },
        Link { parent: BASE, child: CAMERA_RIGHT, transform: right },
    ]
}

/// How many recent VO poses the tree keeps to place `odom` by fused poses
/// of the same instant (fusion emits later than VO).
const KEPT_ODOMETRY: usize = 256;

/// The moving links, from the poses as they come: VO poses move `base` in
/// `odom`; fused poses (in `enu`) place `odom` in `enu` so that `base`
/// lands where fusion put it. Without VO poses, `odom` is `enu` and fused
/// poses move `base`.
#[derive(Debug, Default)]
pub struct Tree {
    /// Recent `base` poses in `odom`, by stamp.
    odometry: BTreeMap<i64, Isometry3<f64>>,
}

impl Tree {
    /// The links a pose at `stamp` moves; none for poses in other frames
    /// (ground truth, datasets' worlds).
    pub fn links(&mut self, stamp: i64, pose: &Pose) -> Vec<Link> {
        let (frame, base) = to_view(pose);
        if frame == ODOM {
            self.odometry.insert(stamp, base);
            while self.odometry.len() > KEPT_ODOMETRY {
                self.odometry.pop_first();
            }
            return vec![Link { parent: ODOM, child: BASE, transform: base }];
        }
        if frame != ENU {
            return Vec::new();
        }
        // The VO pose of the same frame, else the newest before it.
        match self.odometry.range(..=stamp).next_back().or_else(|| self.odometry.iter().next()) {
            Some((_, odom_base)) => vec![Link { parent: ENU, child: ODOM, transform: base * odom_base.inverse() }],
            None => vec![
                Link { parent: ENU, child: ODOM, transform: Isometry3::identity() },
                Link { parent: ODOM, child: BASE, transform: base },
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Vector3};

    fn close(a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
        (a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-12
    }

    #[test]
    fn the_optical_axis_is_the_rigs_forward() {
        let r = base_from_optical();
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-12, "forward");
        assert!((r * Vector3::x() + Vector3::y()).norm() < 1e-12, "right is -y");
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-12, "down is -z");
    }

    #[test]
    fn views_round_trip() {
        let camera = Isometry3::new(Vector3::new(1.0, -2.0, 3.0), Vector3::new(0.1, 0.7, -0.3));
        for frame in [VO, ENU, "world"] {
            let pose = Pose { transform: camera, frame: frame.into() };
            let (id, base) = to_view(&pose);
            let back = from_view(&id, base);
            assert_eq!(&*back.frame, frame);
            assert!(close(&back.transform, &camera), "{frame}");
        }
    }

    #[test]
    fn a_camera_moving_forward_moves_the_base_along_x() {
        // VO: the camera moved 2 m along its optical axis.
        let pose = Pose { transform: Isometry3::translation(0.0, 0.0, 2.0), frame: VO.into() };
        let (frame, base) = to_view(&pose);
        assert_eq!(frame, ODOM);
        assert!((base.translation.vector - Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn fused_poses_place_odom_so_the_base_lands_where_fusion_put_it() {
        let mut tree = Tree::default();
        let vo = Pose {
            transform: Isometry3::new(Vector3::new(0.2, 0.0, 5.0), Vector3::new(0.0, 0.1, 0.0)),
            frame: VO.into(),
        };
        let fused = Pose {
            transform: Isometry3::new(Vector3::new(4.0, 3.0, 1.5), Vector3::new(-1.5, 0.0, 0.2)),
            frame: ENU.into(),
        };
        let odom = tree.links(10, &vo);
        let map = tree.links(10, &fused);
        assert_eq!((map[0].parent, map[0].child), (ENU, ODOM));
        let chained = map[0].transform * odom[0].transform;
        assert!(close(&chained, &to_view(&fused).1));
        // The left camera through the tree is the fused camera pose.
        let camera = chained * camera_links(0.1)[0].transform;
        assert!(close(&camera, &fused.transform));
        let right = chained * camera_links(0.1)[1].transform * Point3::origin();
        assert!((right - fused.transform * Point3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn without_odometry_fused_poses_move_the_base() {
        let mut tree = Tree::default();
        let fused = Pose { transform: Isometry3::translation(1.0, 2.0, 3.0), frame: ENU.into() };
        let links = tree.links(0, &fused);
        assert_eq!(links.len(), 2);
        assert!(close(&(links[0].transform * links[1].transform), &to_view(&fused).1));
        assert!(tree.links(0, &Pose { transform: Isometry3::identity(), frame: "world".into() }).is_empty());
    }
}
