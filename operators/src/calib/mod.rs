//! Stereo calibrations: the file format (OpenCV FileStorage YAML with the
//! keys of OpenCV's stereo sample) and `calibrate.stereo`.

pub mod imu;
pub mod stereo;

use std::path::Path;

use opencv::core::{
    CV_64F, FileNodeTraitConst, FileStorage, FileStorageTrait, FileStorageTraitConst, Mat, MatTraitConst,
};
use opencv::prelude::*;

/// Why a calibration file could not be read or written.
#[derive(Debug, thiserror::Error)]
#[error("calibration `{path}`: {message}")]
pub struct CalibrationError {
    path: String,
    message: String,
}

fn error(path: &Path, message: impl std::fmt::Display) -> CalibrationError {
    CalibrationError { path: path.display().to_string(), message: message.to_string() }
}

/// A stereo calibration, as OpenCV's stereo sample stores it: the two
/// cameras, and how `stereoRectify` rectifies them.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    /// The cameras (intrinsics, distortion, left-to-right transform).
    pub cameras: Cameras,
    /// Left rectification rotation (3x3).
    pub r1: Vec<f64>,
    /// Right rectification rotation.
    pub r2: Vec<f64>,
    /// Left rectified projection (3x4).
    pub p1: Vec<f64>,
    /// Right rectified projection.
    pub p2: Vec<f64>,
    /// Disparity-to-depth matrix (4x4).
    pub q: Vec<f64>,
    /// Accelerometer bias from a stationary stretch (`calibrate.imu`), m/s².
    pub accel_bias: Option<[f64; 3]>,
    /// How the calibration was made (rms, epipolar error, views, baseline, ...).
    pub report: Vec<(String, f64)>,
}

/// Scalar report keys kept when a calibration file is read and written again.
const REPORT_KEYS: [&str; 7] = [
    "rms",
    "epipolar_error",
    "views_used",
    "views_rejected_moving",
    "frames_without_board",
    "baseline",
    "accel_bias_samples",
];

/// A matrix's values, row-major, as f64.
pub(crate) fn values(mat: &Mat) -> opencv::Result<Vec<f64>> {
    let mut converted = Mat::default();
    mat.convert_to(&mut converted, CV_64F, 1.0, 0.0)?;
    let continuous = if converted.is_continuous() { converted } else { converted.try_clone()? };
    Ok(continuous.data_typed::<f64>()?.to_vec())
}

/// A matrix from row-major values.
pub(crate) fn matrix(values: &[f64], rows: i32) -> opencv::Result<Mat> {
    let flat = Mat::from_slice(values)?;
    flat.reshape(1, rows)?.try_clone()
}

/// One camera of a ROS `camera_info` YAML file.
struct CameraInfo {
    size: (u32, u32),
    k: Vec<f64>,
    d: Vec<f64>,
    r: Vec<f64>,
    p: Vec<f64>,
}

impl CameraInfo {
    /// The YAML ROS's camera_calibration_parsers reads and writes, for camera `name`.
    fn to_yaml(&self, name: &str) -> String {
        let list = |values: &[f64]| values.iter().map(|v| format!("{v:?}")).collect::<Vec<_>>().join(", ");
        let matrix = |key: &str, rows: usize, values: &[f64]| {
            let cols = values.len() / rows.max(1);
            format!("{key}:\n  rows: {rows}\n  cols: {cols}\n  data: [{}]\n", list(values))
        };
        // ROS names the models by their coefficients: 5 plumb_bob, 8 or more rational_polynomial.
        let model = if self.d.len() >= 8 { "rational_polynomial" } else { "plumb_bob" };
        format!(
            "image_width: {}\nimage_height: {}\ncamera_name: {name}\n{}distortion_model: {model}\n{}{}{}",
            self.size.0,
            self.size.1,
            matrix("camera_matrix", 3, &self.k),
            matrix("distortion_coefficients", 1, &self.d),
            matrix("rectification_matrix", 3, &self.r),
            matrix("projection_matrix", 3, &self.p),
        )
    }

    fn read(path: &Path) -> Result<Self, CalibrationError> {
        let text =
            flow_engine::files::read_text(path, flow_engine::files::MAX_TEXT_BYTES).map_err(|e| error(path, e))?;
        // OpenCV's reader wants its YAML header, which ROS files lack.
        let fs = FileStorage::new(
            format!("%YAML:1.0\n{text}"),
            opencv::core::FileStorage_READ | opencv::core::FileStorage_MEMORY,
            "",
        )
        .map_err(|e| error(path, e))?;
        let list = |key: &str, len: usize| -> Result<Vec<f64>, CalibrationError> {
            let data = fs.get(key).and_then(|n| n.get("data")).map_err(|e| error(path, e))?;
            let count = data.size().map_err(|e| error(path, e))?;
            let values: Vec<f64> = (0..count as i32)
                .map(|i| data.at(i).and_then(|v| v.real()))
                .collect::<opencv::Result<_>>()
                .map_err(|e| error(path, e))?;
            if values.len() != len && len > 0 {
                return Err(error(path, format!("`{key}.data` has {} values, expected {len}", values.len())));
            }
            Ok(values)
        };
        let int = |key: &str| fs.get(key).and_then(|n| n.to_i32()).map_err(|e| error(path, e));
        Ok(Self {
            size: (int("image_width")? as u32, int("image_height")? as u32),
            k: list("camera_matrix", 9)?,
            d: list("distortion_coefficients", 0)?,
            r: list("rectification_matrix", 9)?,
            p: list("projection_matrix", 12)?,
        })
    }
}

/// Two calibrated cameras before rectification: what `stereoCalibrate` finds.
#[derive(Debug, Clone, PartialEq)]
pub struct Cameras {
    /// Image size (width, height).
    pub image_size: (u32, u32),
    /// Left camera matrix (3x3, row-major).
    pub m1: Vec<f64>,
    /// Left distortion coefficients.
    pub d1: Vec<f64>,
    /// Right camera matrix.
    pub m2: Vec<f64>,
    /// Right distortion coefficients.
    pub d2: Vec<f64>,
    /// Rotation taking left-camera coordinates to the right camera's (3x3).
    pub r: Vec<f64>,
    /// Translation of the same transform (3).
    pub t: Vec<f64>,
}

impl StereoCalibration {
    /// Rectifies two calibrated cameras with OpenCV's `stereoRectify`
    /// (zero disparity at infinity; `alpha` −1 for OpenCV's default crop,
    /// 0 for only valid pixels, 1 for all source pixels).
    pub fn rectify(cameras: Cameras, alpha: f64) -> opencv::Result<Self> {
        let size = opencv::core::Size::new(cameras.image_size.0 as i32, cameras.image_size.1 as i32);
        let (mut r1, mut r2, mut p1, mut p2, mut q) =
            (Mat::default(), Mat::default(), Mat::default(), Mat::default(), Mat::default());
        opencv::calib3d::stereo_rectify(
            &matrix(&cameras.m1, 3)?,
            &matrix(&cameras.d1, 1)?,
            &matrix(&cameras.m2, 3)?,
            &matrix(&cameras.d2, 1)?,
            size,
            &matrix(&cameras.r, 3)?,
            &matrix(&cameras.t, 3)?,
            &mut r1,
            &mut r2,
            &mut p1,
            &mut p2,
            &mut q,
            opencv::calib3d::CALIB_ZERO_DISPARITY,
            alpha,
            size,
            None,
            None,
        )?;
        Ok(Self {
            cameras,
            r1: values(&r1)?,
            r2: values(&r2)?,
            p1: values(&p1)?,
            p2: values(&p2)?,
            q: values(&q)?,
            accel_bias: None,
            report: Vec::new(),
        })
    }

    /// Reads a pair of ROS `camera_info` YAML files (left and right of a
    /// stereo pair calibrated by ROS's camera_calibration): R and T come from
    /// the rectification rotations and the right projection, Q as OpenCV's
    /// stereoRectify would give it.
    pub fn read_ros_pair(left: &Path, right: &Path) -> Result<Self, CalibrationError> {
        use nalgebra::{Matrix3, Vector3};
        let (l, r) = (CameraInfo::read(left)?, CameraInfo::read(right)?);
        if l.size != r.size {
            return Err(error(
                right,
                format!("the right camera is {}x{}, the left {}x{}", r.size.0, r.size.1, l.size.0, l.size.1),
            ));
        }
        // With X_r = R X + T and both rectified frames related by (tx, 0, 0):
        // R2 R = R1 and R2 T = (tx, 0, 0).
        let (r1, r2) = (Matrix3::from_row_slice(&l.r), Matrix3::from_row_slice(&r.r));
        let tx = r.p[3] / r.p[0];
        let rotation = r2.transpose() * r1;
        let translation = r2.transpose() * Vector3::new(tx, 0.0, 0.0);
        let (f, cx, cy, cx2) = (l.p[0], l.p[2], l.p[6], r.p[2]);
        let q = vec![1.0, 0.0, 0.0, -cx, 0.0, 1.0, 0.0, -cy, 0.0, 0.0, 0.0, f, 0.0, 0.0, -1.0 / tx, (cx - cx2) / tx];
        Ok(Self {
            cameras: Cameras {
                image_size: l.size,
                m1: l.k,
                d1: l.d,
                m2: r.k,
                d2: r.d,
                r: rotation.transpose().iter().copied().collect(),
                t: translation.iter().copied().collect(),
            },
            r1: l.r,
            r2: r.r,
            p1: l.p,
            p2: r.p,
            q,
            accel_bias: None,
            report: Vec::new(),
        })
    }

    /// Both cameras as ROS camera_info YAML files, as camera_calibration
    /// writes them (what ROS drivers and `image_proc` load), at `left` and `right`.
    pub fn write_camera_info(&self, left: &Path, right: &Path) -> Result<(), CalibrationError> {
        let c = &self.cameras;
        let cameras = [
            (
                left,
                "left",
                CameraInfo {
                    size: c.image_size,
                    k: c.m1.clone(),
                    d: c.d1.clone(),
                    r: self.r1.clone(),
                    p: self.p1.clone(),
                },
            ),
            (
                right,
                "right",
                CameraInfo {
                    size: c.image_size,
                    k: c.m2.clone(),
                    d: c.d2.clone(),
                    r: self.r2.clone(),
                    p: self.p2.clone(),
                },
            ),
        ];
        for (path, name, info) in cameras {
            let partial = partial_name(path);
            std::fs::write(&partial, info.to_yaml(name)).map_err(|e| error(path, format!("cannot write it: {e}")))?;
            std::fs::rename(&partial, path).map_err(|e| error(path, format!("cannot replace it: {e}")))?;
        }
        Ok(())
    }

    /// Both cameras as viewers take them (camera_info's K, D, R, P).
    pub fn rig_model(&self) -> crate::view::calibration::RigModel {
        use crate::view::calibration::{CameraModel, RigModel};
        let array = |v: &[f64]| -> [f64; 9] { std::array::from_fn(|i| v.get(i).copied().unwrap_or(0.0)) };
        let projection = |v: &[f64]| -> [f64; 12] { std::array::from_fn(|i| v.get(i).copied().unwrap_or(0.0)) };
        let c = &self.cameras;
        RigModel {
            width: c.image_size.0,
            height: c.image_size.1,
            left: CameraModel { k: array(&c.m1), d: c.d1.clone(), r: array(&self.r1), p: projection(&self.p1) },
            right: CameraModel { k: array(&c.m2), d: c.d2.clone(), r: array(&self.r2), p: projection(&self.p2) },
            baseline_m: self.rectified().3,
        }
    }

    /// The rectified geometry: focal length, principal point (px) and baseline (m), from P1 and P2.
    pub fn rectified(&self) -> (f64, f64, f64, f64) {
        let f = self.p1[0];
        (f, self.p1[2], self.p1[6], -self.p2[3] / self.p2[0])
    }

    /// Reads an OpenCV FileStorage YAML (or XML) file with the stereo sample's keys.
    pub fn read(path: &Path) -> Result<Self, CalibrationError> {
        Self::read_split(path, path, None)
    }

    /// Reads the stereo sample's two files, `intrinsics` (M1 D1 M2 D2) and
    /// `extrinsics` (R T R1 R2 P1 P2 Q); the image size from either, else `size`.
    pub fn read_split(
        intrinsics: &Path,
        extrinsics: &Path,
        size: Option<(u32, u32)>,
    ) -> Result<Self, CalibrationError> {
        let (inner, outer) = (Storage::open(intrinsics)?, Storage::open(extrinsics)?);
        let (fs, path) = (&outer.fs, extrinsics);
        let image_size = match (inner.size()?, outer.size()?, size) {
            (Some(found), _, _) | (None, Some(found), _) | (None, None, Some(found)) => found,
            (None, None, None) => {
                return Err(error(
                    intrinsics,
                    "`image_width` and `image_height` are missing (OpenCV's stereo sample does not store them: \
                     give `image_size = [WIDTH, HEIGHT]`)",
                ));
            }
        };
        let [m1, d1, m2, d2] = inner.intrinsics()?;
        let mat = |key: &str| outer.mat(key);
        let bias = fs
            .get("accel_bias")
            .ok()
            .filter(|n| !n.empty().unwrap_or(true))
            .and_then(|n| n.mat().ok())
            .and_then(|m| values(&m).ok());
        let calibration = Self {
            cameras: Cameras { image_size, m1, d1, m2, d2, r: mat("R")?, t: mat("T")? },
            r1: mat("R1")?,
            r2: mat("R2")?,
            p1: mat("P1")?,
            p2: mat("P2")?,
            q: mat("Q")?,
            accel_bias: bias.filter(|b| b.len() == 3).map(|b| [b[0], b[1], b[2]]),
            report: REPORT_KEYS
                .iter()
                .filter_map(|key| {
                    let node = fs.get(key).ok().filter(|n| !n.empty().unwrap_or(true))?;
                    node.real().ok().map(|v| (key.to_string(), v))
                })
                .collect(),
        };
        for (key, values, len, file) in [
            ("M1", &calibration.cameras.m1, 9, intrinsics),
            ("M2", &calibration.cameras.m2, 9, intrinsics),
            ("P1", &calibration.p1, 12, path),
            ("P2", &calibration.p2, 12, path),
            ("R1", &calibration.r1, 9, path),
            ("R2", &calibration.r2, 9, path),
        ] {
            if values.len() != len {
                return Err(error(file, format!("`{key}` has {} values, expected {len}", values.len())));
            }
        }
        Ok(calibration)
    }

    /// Writes the calibration, its report and any `more` report lines in OpenCV's FileStorage YAML.
    pub fn write(&self, path: &Path, more: &[(&str, f64)]) -> Result<(), CalibrationError> {
        let mut report: Vec<(&str, f64)> = self.report.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        for (key, value) in more {
            report.retain(|(k, _)| k != key);
            report.push((key, *value));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| error(path, format!("cannot create its folder: {e}")))?;
        }
        // Written beside the target and renamed over it, so a crash never
        // leaves half a calibration. OpenCV picks the format by the
        // extension, which the temporary name keeps.
        let partial = partial_name(path);
        // OpenCV's own message for an unwritable file is about a null emitter.
        std::fs::File::create(&partial).map_err(|e| error(path, format!("cannot create it: {e}")))?;
        let run = || -> opencv::Result<()> {
            let mut fs = FileStorage::new(&partial, opencv::core::FileStorage_WRITE, "")?;
            let cameras = &self.cameras;
            fs.write_i32("image_width", cameras.image_size.0 as i32)?;
            fs.write_i32("image_height", cameras.image_size.1 as i32)?;
            for (key, values, rows) in [
                ("M1", &cameras.m1, 3),
                ("D1", &cameras.d1, 1),
                ("M2", &cameras.m2, 3),
                ("D2", &cameras.d2, 1),
                ("R", &cameras.r, 3),
                ("T", &cameras.t, 3),
                ("R1", &self.r1, 3),
                ("R2", &self.r2, 3),
                ("P1", &self.p1, 3),
                ("P2", &self.p2, 3),
                ("Q", &self.q, 4),
            ] {
                fs.write_mat(key, &matrix(values, rows)?)?;
            }
            if let Some(bias) = self.accel_bias {
                fs.write_mat("accel_bias", &matrix(&bias, 3)?)?;
            }
            for (key, value) in &report {
                fs.write_f64(key, *value)?;
            }
            fs.release()
        };
        run().map_err(|e| error(path, e))?;
        std::fs::rename(&partial, path).map_err(|e| error(path, format!("cannot replace it: {e}")))
    }
}

/// An OpenCV FileStorage file open for reading, with the keys flow reads.
struct Storage {
    fs: FileStorage,
    path: std::path::PathBuf,
}

impl Storage {
    fn open(path: &Path) -> Result<Self, CalibrationError> {
        match flow_engine::files::open_regular(path, flow_engine::files::MAX_TEXT_BYTES) {
            Err(flow_engine::files::FileError::Missing { .. }) => {
                return Err(error(path, "no such file; make one with `calibrate.stereo`"));
            }
            Err(other) => return Err(error(path, other)),
            Ok(_) => {}
        }
        let fs = FileStorage::new(path, opencv::core::FileStorage_READ, "").map_err(|e| error(path, e))?;
        Ok(Self { fs, path: path.to_path_buf() })
    }

    /// Matrix `key`'s values, row-major.
    fn mat(&self, key: &str) -> Result<Vec<f64>, CalibrationError> {
        let path = &self.path;
        let node = self.fs.get(key).map_err(|e| error(path, e))?;
        if node.empty().unwrap_or(true) {
            return Err(error(path, format!("the key `{key}` is missing (expected M1 D1 M2 D2 R T R1 R2 P1 P2 Q)")));
        }
        values(&node.mat().map_err(|e| error(path, e))?).map_err(|e| error(path, e))
    }

    /// The image size, where the file has one.
    fn size(&self) -> Result<Option<(u32, u32)>, CalibrationError> {
        let int = |key: &str| self.fs.get(key).and_then(|n| n.to_i32()).map_err(|e| error(&self.path, e));
        let (width, height) = (int("image_width")?, int("image_height")?);
        Ok((width > 0 && height > 0).then_some((width as u32, height as u32)))
    }

    /// Both cameras' matrices and distortions: M1 D1 M2 D2.
    fn intrinsics(&self) -> Result<[Vec<f64>; 4], CalibrationError> {
        Ok([self.mat("M1")?, self.mat("D1")?, self.mat("M2")?, self.mat("D2")?])
    }
}

/// Both cameras' intrinsics (M1 D1 M2 D2) from an OpenCV FileStorage file:
/// a stereo calibration, or the stereo sample's intrinsics.yml.
pub fn read_intrinsics(path: &Path) -> Result<[Vec<f64>; 4], CalibrationError> {
    let intrinsics = Storage::open(path)?.intrinsics()?;
    for (key, values) in [("M1", &intrinsics[0]), ("M2", &intrinsics[2])] {
        if values.len() != 9 {
            return Err(error(path, format!("`{key}` has {} values, expected 9", values.len())));
        }
    }
    Ok(intrinsics)
}

/// `calib.partial.yaml` for `calib.yaml`.
fn partial_name(path: &Path) -> std::path::PathBuf {
    let stem = path.file_stem().unwrap_or_default().to_string_lossy();
    match path.extension() {
        Some(ext) => path.with_file_name(format!("{stem}.partial.{}", ext.to_string_lossy())),
        None => path.with_file_name(format!("{stem}.partial")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEFT: &str = "image_width: 640\nimage_height: 360\ncamera_name: left\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [500.0, 0.0, 320.0, 0.0, 500.0, 180.0, 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.1, 0.01, 0.0, 0.0, 0.0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: [480.0, 0.0, 318.0, 0.0, 0.0, 480.0, 181.0, 0.0, 0.0, 0.0, 1.0, 0.0]\n";

    #[test]
    fn a_ros_camera_info_pair_gives_the_stereo_geometry() {
        let dir = std::env::temp_dir().join(format!("flow-ros-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let right = LEFT
            .replace("camera_name: left", "camera_name: right")
            .replace("318.0, 0.0, 0.0, 480.0", "318.0, -57.6, 0.0, 480.0");
        std::fs::write(dir.join("left.yaml"), LEFT).unwrap();
        std::fs::write(dir.join("right.yaml"), right).unwrap();
        let c = StereoCalibration::read_ros_pair(&dir.join("left.yaml"), &dir.join("right.yaml")).unwrap();
        assert_eq!(c.cameras.image_size, (640, 360));
        let (f, cu, cv, baseline) = c.rectified();
        assert_eq!((f, cu, cv), (480.0, 318.0, 181.0));
        assert!((baseline - 0.12).abs() < 1e-12, "baseline {baseline}");
        assert!((c.cameras.t[0] + 0.12).abs() < 1e-12 && c.cameras.t[1].abs() < 1e-12, "T {:?}", c.cameras.t);
        assert_eq!(c.q[11], 480.0);
        assert!((c.q[14] - 1.0 / 0.12).abs() < 1e-9, "Q {:?}", c.q);
        // It survives a round trip through OpenCV's format.
        c.write(&dir.join("stereo.yaml"), &[]).unwrap();
        let again = StereoCalibration::read(&dir.join("stereo.yaml")).unwrap();
        assert!((again.cameras.t[0] - c.cameras.t[0]).abs() < 1e-12 && again.p2 == c.p2);
        // And through ROS's: written as camera_info, read back the same.
        c.write_camera_info(&dir.join("l.yaml"), &dir.join("r.yaml")).unwrap();
        let written = std::fs::read_to_string(dir.join("l.yaml")).unwrap();
        assert_eq!(written, LEFT, "the layout camera_calibration_parsers writes");
        let back = StereoCalibration::read_ros_pair(&dir.join("l.yaml"), &dir.join("r.yaml")).unwrap();
        assert_eq!(
            (back.cameras.m2.clone(), back.p2.clone(), back.rectified()),
            (c.cameras.m2.clone(), c.p2.clone(), c.rectified())
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
