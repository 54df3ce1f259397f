//! Camera models as viewers take them: `foxglove.CameraCalibration`, in
//! ROS's camera_info meaning (K and D of the raw image, R the rectifying
//! rotation, P the rectified projection).

use flow_engine::payload::{StereoGeometry, StereoPair};
use foxglove::messages::CameraCalibration;

use super::frames::{CAMERA_LEFT, CAMERA_RIGHT};
use crate::mcap::foxglove_time;

/// One camera's model, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// The raw image's intrinsics.
    pub k: [f64; 9],
    /// Its distortion (OpenCV's k1 k2 p1 p2 k3 ...); empty: none.
    pub d: Vec<f64>,
    /// The rotation that rectifies it.
    pub r: [f64; 9],
    /// The rectified projection.
    pub p: [f64; 12],
}

const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

impl CameraModel {
    /// The same camera after rectification: K from P, no distortion, no rotation.
    pub fn rectified(&self) -> Self {
        let p = &self.p;
        Self { k: [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]], d: Vec::new(), r: IDENTITY, p: self.p }
    }
}

/// A stereo rig's two cameras and the image size they are for.
#[derive(Debug, Clone, PartialEq)]
pub struct RigModel {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// The left camera.
    pub left: CameraModel,
    /// The right camera.
    pub right: CameraModel,
    /// The right camera's offset along the rectified x axis, m.
    pub baseline_m: f64,
}

impl RigModel {
    /// The model of rectified images with this geometry.
    pub fn of_rectified(geometry: &StereoGeometry, width: u32, height: u32) -> Self {
        let StereoGeometry { focal_px: f, cu, cv, baseline_m } = *geometry;
        let k = [f, 0.0, cu, 0.0, f, cv, 0.0, 0.0, 1.0];
        let p = |tx: f64| [f, 0.0, cu, tx, 0.0, f, cv, 0.0, 0.0, 0.0, 1.0, 0.0];
        Self {
            width,
            height,
            left: CameraModel { k, d: Vec::new(), r: IDENTITY, p: p(0.0) },
            right: CameraModel { k, d: Vec::new(), r: IDENTITY, p: p(-f * baseline_m) },
            baseline_m,
        }
    }

    /// The model of a pair's cameras: a rectified pair's own geometry, else
    /// the calibration file's (`calibrated`), else none.
    pub fn of_pair(pair: &StereoPair, calibrated: Option<&RigModel>) -> Option<Self> {
        match &pair.geometry {
            Some(geometry) => Some(Self::of_rectified(geometry, pair.left.width(), pair.left.height())),
            None => calibrated.cloned(),
        }
    }

    /// The rig of a calibration file (flow's OpenCV YAML).
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        #[cfg(feature = "opencv")]
        {
            crate::calib::StereoCalibration::read(path).map(|c| c.rig_model()).map_err(|e| e.to_string())
        }
        #[cfg(not(feature = "opencv"))]
        {
            Err(format!(
                "cannot read {}: reading a calibration needs flow built with its `opencv` feature",
                path.display()
            ))
        }
    }

    /// The same rig for rectified images.
    pub fn rectified(&self) -> Self {
        Self { left: self.left.rectified(), right: self.right.rectified(), ..self.clone() }
    }

    /// Both cameras' `foxglove.CameraCalibration`, stamped.
    pub fn calibrations(&self, stamp_ns: i64) -> [CameraCalibration; 2] {
        let one = |camera: &CameraModel, frame_id: &str| CameraCalibration {
            timestamp: Some(foxglove_time(stamp_ns)),
            frame_id: frame_id.into(),
            width: self.width,
            height: self.height,
            distortion_model: if camera.d.len() > 5 { "rational_polynomial" } else { "plumb_bob" }.into(),
            d: camera.d.clone(),
            k: camera.k.to_vec(),
            r: camera.r.to_vec(),
            p: camera.p.to_vec(),
        };
        [one(&self.left, CAMERA_LEFT), one(&self.right, CAMERA_RIGHT)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rectified_geometry_projects_with_the_baseline() {
        let geometry = StereoGeometry { focal_px: 700.0, cu: 320.0, cv: 180.0, baseline_m: 0.12 };
        let rig = RigModel::of_rectified(&geometry, 640, 360);
        let [left, right] = rig.calibrations(5);
        assert_eq!(left.k, vec![700.0, 0.0, 320.0, 0.0, 700.0, 180.0, 0.0, 0.0, 1.0]);
        assert_eq!(right.p[3], -700.0 * 0.12);
        assert_eq!((left.frame_id.as_str(), right.frame_id.as_str()), (CAMERA_LEFT, CAMERA_RIGHT));
        assert_eq!(rig.rectified(), rig);
    }
}
