//! Stereo calibrations: the file format (OpenCV FileStorage YAML with the
//! keys of OpenCV's stereo sample) and `calibrate.stereo`.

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

/// A stereo calibration, as OpenCV's stereo sample stores it.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    /// Image size the calibration is for (width, height).
    pub image_size: (u32, u32),
    /// Left camera matrix (3x3, row-major).
    pub m1: Vec<f64>,
    /// Left distortion coefficients.
    pub d1: Vec<f64>,
    /// Right camera matrix.
    pub m2: Vec<f64>,
    /// Right distortion coefficients.
    pub d2: Vec<f64>,
    /// Rotation from the left to the right camera (3x3).
    pub r: Vec<f64>,
    /// Translation from the left to the right camera (3).
    pub t: Vec<f64>,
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
}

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

impl StereoCalibration {
    /// The rectified geometry: focal length, principal point (px) and baseline (m), from P1 and P2.
    pub fn rectified(&self) -> (f64, f64, f64, f64) {
        let f = self.p1[0];
        (f, self.p1[2], self.p1[6], -self.p2[3] / self.p2[0])
    }

    /// Reads an OpenCV FileStorage YAML (or XML) file with the stereo sample's keys.
    pub fn read(path: &Path) -> Result<Self, CalibrationError> {
        if !path.is_file() {
            return Err(error(path, "no such file; make one with `calibrate.stereo`"));
        }
        let fs = FileStorage::new(path, opencv::core::FileStorage_READ, "").map_err(|e| error(path, e))?;
        let mat = |key: &str| -> Result<Vec<f64>, CalibrationError> {
            let node = fs.get(key).map_err(|e| error(path, e))?;
            if node.empty().unwrap_or(true) {
                return Err(error(
                    path,
                    format!("the key `{key}` is missing (expected M1 D1 M2 D2 R T R1 R2 P1 P2 Q)"),
                ));
            }
            values(&node.mat().map_err(|e| error(path, e))?).map_err(|e| error(path, e))
        };
        let int = |key: &str| fs.get(key).and_then(|n| n.to_i32()).map_err(|e| error(path, e));
        let (width, height) = (int("image_width")?, int("image_height")?);
        if width <= 0 || height <= 0 {
            return Err(error(path, "`image_width` and `image_height` are missing"));
        }
        let bias = fs
            .get("accel_bias")
            .ok()
            .filter(|n| !n.empty().unwrap_or(true))
            .and_then(|n| n.mat().ok())
            .and_then(|m| values(&m).ok());
        let calibration = Self {
            image_size: (width as u32, height as u32),
            m1: mat("M1")?,
            d1: mat("D1")?,
            m2: mat("M2")?,
            d2: mat("D2")?,
            r: mat("R")?,
            t: mat("T")?,
            r1: mat("R1")?,
            r2: mat("R2")?,
            p1: mat("P1")?,
            p2: mat("P2")?,
            q: mat("Q")?,
            accel_bias: bias.filter(|b| b.len() == 3).map(|b| [b[0], b[1], b[2]]),
        };
        for (key, values, len) in [
            ("M1", &calibration.m1, 9),
            ("M2", &calibration.m2, 9),
            ("P1", &calibration.p1, 12),
            ("P2", &calibration.p2, 12),
            ("R1", &calibration.r1, 9),
            ("R2", &calibration.r2, 9),
        ] {
            if values.len() != len {
                return Err(error(path, format!("`{key}` has {} values, expected {len}", values.len())));
            }
        }
        Ok(calibration)
    }

    /// Writes the calibration (and any `report` lines as scalars) in OpenCV's FileStorage YAML.
    pub fn write(&self, path: &Path, report: &[(&str, f64)]) -> Result<(), CalibrationError> {
        let run = || -> opencv::Result<()> {
            let mut fs = FileStorage::new(path, opencv::core::FileStorage_WRITE, "")?;
            fs.write_i32("image_width", self.image_size.0 as i32)?;
            fs.write_i32("image_height", self.image_size.1 as i32)?;
            for (key, values, rows) in [
                ("M1", &self.m1, 3),
                ("D1", &self.d1, 1),
                ("M2", &self.m2, 3),
                ("D2", &self.d2, 1),
                ("R", &self.r, 3),
                ("T", &self.t, 3),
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
            for (key, value) in report {
                fs.write_f64(key, *value)?;
            }
            fs.release()
        };
        run().map_err(|e| error(path, e))
    }
}
