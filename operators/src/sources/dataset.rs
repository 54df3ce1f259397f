//! What the public-dataset sources share: a timeline of events in stamp
//! order, image loading and pose parsing.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use flow_engine::payload::{Image, PixelFormat, Pose, StereoGeometry, StereoPair};
use flow_engine::{NodeError, Outputs, Payload, Source, SourceStatus, Timestamp};
use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion};

/// Something a dataset source emits at a stamp.
#[derive(Debug, Clone)]
pub(crate) enum Event {
    /// A stereo pair to load from two image files, for output `port`.
    Pair { port: usize, left: PathBuf, right: PathBuf },
    /// A ready payload (IMU sample, ground-truth pose) on an output port.
    Ready { port: usize, payload: Payload },
}

/// Events sorted by stamp (stable: equal stamps keep their insertion order).
#[derive(Debug, Default)]
pub(crate) struct Timeline {
    events: Vec<(i64, Event)>,
    next: usize,
    /// The pairs' geometry, for datasets of rectified pairs.
    geometry: Option<StereoGeometry>,
}

impl Timeline {
    pub(crate) fn new(mut events: Vec<(i64, Event)>) -> Self {
        events.sort_by_key(|(stamp, _)| *stamp);
        Self { events, next: 0, geometry: None }
    }

    /// The same events, their pairs rectified with `geometry`.
    pub(crate) fn rectified(self, geometry: StereoGeometry) -> Self {
        Self { geometry: Some(geometry), ..self }
    }

    fn len(&self) -> u64 {
        self.events.len() as u64
    }

    /// Emits the next event.
    fn emit_next(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        let Some((stamp, event)) = self.events.get(self.next).cloned() else { return Ok(SourceStatus::End) };
        self.next += 1;
        let stamp = Timestamp::dataset(stamp);
        match event {
            Event::Pair { port, left, right } => {
                let pair = StereoPair {
                    left: load_gray(&left)?,
                    right: load_gray(&right)?,
                    skew_ns: Some(0),
                    geometry: self.geometry,
                };
                out.send_at(port, stamp, Payload::Stereo(Arc::new(pair)))?;
            }
            Event::Ready { port, payload } => out.send_at(port, stamp, payload)?,
        }
        Ok(SourceStatus::Continue)
    }
}

/// Emits a dataset's timeline.
pub(crate) struct DatasetSource(pub(crate) Timeline);

impl Source for DatasetSource {
    fn produce(&mut self, out: &mut Outputs) -> Result<SourceStatus, NodeError> {
        self.0.emit_next(out)
    }

    fn expected_messages(&self) -> Option<u64> {
        Some(self.0.len())
    }
}

/// Why a dataset file could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub(crate) struct DatasetError {
    path: String,
    message: String,
}

pub(crate) fn dataset_error(path: &Path, message: impl Into<String>) -> DatasetError {
    DatasetError { path: path.display().to_string(), message: message.into() }
}

/// Reads a text file.
pub(crate) fn read_text(path: &Path) -> Result<String, DatasetError> {
    flow_engine::files::read_text(path, flow_engine::files::MAX_TEXT_BYTES << 4)
        .map_err(|e| dataset_error(path, e.to_string()))
}

/// Loads an image file as 8-bit gray.
pub(crate) fn load_gray(path: &Path) -> Result<Image, NodeError> {
    let image = image::open(path).map_err(|e| dataset_error(path, e.to_string()))?.into_luma8();
    let (w, h) = image.dimensions();
    Ok(Image::packed(w, h, PixelFormat::Gray8, image.into_raw())?)
}

/// The numbers on a line, parsed as f64 (separators: spaces, commas).
pub(crate) fn numbers(line: &str) -> Result<Vec<f64>, String> {
    line.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f64>().map_err(|_| format!("`{s}` is not a number")))
        .collect()
}

/// A pose from a row-major 3x4 [R | t] (KITTI), re-orthonormalised.
pub(crate) fn pose_from_3x4(values: &[f64], frame: &str) -> Pose {
    let r = Matrix3::new(
        values[0], values[1], values[2], values[4], values[5], values[6], values[8], values[9], values[10],
    );
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Pose {
        transform: Isometry3::from_parts(Translation3::new(values[3], values[7], values[11]), rotation),
        frame: frame.into(),
    }
}

/// A transform from translation and quaternion (w, x, y, z).
pub(crate) fn isometry_from_tq(t: [f64; 3], q: [f64; 4]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3])),
    )
}

/// The image files of a folder, sorted by name.
pub(crate) fn images_in(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let entries = std::fs::read_dir(dir).map_err(|e| dataset_error(dir, e.to_string()))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .is_some_and(|x| ["png", "jpg", "jpeg", "pgm"].contains(&x.to_string_lossy().to_lowercase().as_str()))
        })
        .collect();
    files.sort();
    Ok(files)
}
