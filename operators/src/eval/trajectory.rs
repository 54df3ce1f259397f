//! Trajectories: the TUM, KITTI and CSV files, and the standard measures of
//! an estimate against ground truth (ATE, RPE, end-point drift, loop closure).

use std::io::Write;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::EvalError;

/// Trajectory file formats.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// TUM RGB-D: `stamp tx ty tz qx qy qz qw`.
    #[default]
    Tum,
    /// KITTI odometry: a row-major 3x4 `[R | t]` per line, no stamp.
    Kitti,
    /// CSV with a header: `stamp_s,x,y,z,qx,qy,qz,qw`.
    Csv,
}

impl Format {
    /// The header line, for formats that have one.
    pub fn header(&self) -> Option<&'static str> {
        matches!(self, Format::Csv).then_some("stamp_s,x,y,z,qx,qy,qz,qw")
    }
}

/// How an estimate is laid onto the truth before comparing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub enum Anchor {
    /// Both from their first compared pose (estimates in their own frame, e.g. raw VO).
    #[default]
    Pose,
    /// Shifted so the first positions coincide, not turned (dead reckoning in the truth's axes).
    Position,
    /// As they are (estimates already in the truth's frame, e.g. georeferenced fusion).
    None,
}

/// A pose at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped {
    /// Time, s.
    pub stamp_s: f64,
    /// Child (e.g. camera) to reference frame.
    pub pose: Isometry3<f64>,
}

/// Writes one pose as a line of `format`.
pub fn write_line(out: &mut impl Write, format: Format, s: &Stamped) -> std::io::Result<()> {
    let t = s.pose.translation.vector;
    let q = s.pose.rotation;
    match format {
        Format::Tum => writeln!(
            out,
            "{:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            s.stamp_s, t.x, t.y, t.z, q.i, q.j, q.k, q.w
        ),
        Format::Csv => writeln!(
            out,
            "{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9}",
            s.stamp_s, t.x, t.y, t.z, q.i, q.j, q.k, q.w
        ),
        Format::Kitti => {
            let r = s.pose.rotation.to_rotation_matrix();
            let m = r.matrix();
            writeln!(
                out,
                "{:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e}",
                m[(0, 0)],
                m[(0, 1)],
                m[(0, 2)],
                t.x,
                m[(1, 0)],
                m[(1, 1)],
                m[(1, 2)],
                t.y,
                m[(2, 0)],
                m[(2, 1)],
                m[(2, 2)],
                t.z
            )
        }
    }
}

/// The times file beside a KITTI poses file, as KITTI keeps `times.txt`
/// beside its poses: `vo.kitti` → `vo.times.txt`, one time in seconds a line.
pub fn kitti_times_path(poses: &Path) -> std::path::PathBuf {
    poses.with_extension("times.txt")
}

/// Reads a trajectory file: TUM or CSV (stamped), or KITTI (12 numbers a
/// line, stamped by its times file where there is one, else by line
/// number). The format is told by the content.
pub fn read(path: &Path) -> Result<Vec<Stamped>, EvalError> {
    let (mut poses, format) = read_lines(path)?;
    let times = kitti_times_path(path);
    if format == Format::Kitti && times.is_file() {
        let text = flow_engine::files::read_text(&times, flow_engine::files::MAX_TEXT_BYTES)
            .map_err(|e| EvalError::file(&times, e))?;
        let stamps: Vec<f64> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .map(|(i, l)| l.trim().parse().map_err(|_| EvalError::line(&times, i + 1, format!("not a time: `{l}`"))))
            .collect::<Result<_, _>>()?;
        if stamps.len() != poses.len() {
            return Err(EvalError::file(
                &times,
                format!("{} times for the {} poses of {}", stamps.len(), poses.len(), path.display()),
            ));
        }
        for (pose, stamp) in poses.iter_mut().zip(stamps) {
            pose.stamp_s = stamp;
        }
    }
    Ok(poses)
}

/// The poses, and whether they were KITTI lines (stamped by line number) or stamped ones.
fn read_lines(path: &Path) -> Result<(Vec<Stamped>, Format), EvalError> {
    let text = flow_engine::files::read_text(path, flow_engine::files::MAX_TEXT_BYTES << 4)
        .map_err(|e| EvalError::file(path, e))?;
    let mut poses = Vec::new();
    let mut format = Format::Tum;
    // EuRoC's CSV (its ground truth, and estimates in its layout): ns stamps, the quaternion w first.
    let mut euroc = false;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.starts_with('#') && line.contains("q_RS_w") {
            euroc = true;
        }
        if line.is_empty() || line.starts_with('#') || line.starts_with("stamp") {
            continue;
        }
        let values: Vec<f64> = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| EvalError::line(path, i + 1, format!("not a list of numbers: `{line}`")))?;
        let pose = match values.len() {
            8 | 17 if euroc || values.len() == 17 => Stamped {
                stamp_s: values[0] * 1e-9,
                pose: Isometry3::from_parts(
                    Translation3::new(values[1], values[2], values[3]),
                    UnitQuaternion::from_quaternion(Quaternion::new(values[4], values[5], values[6], values[7])),
                ),
            },
            8 => Stamped {
                stamp_s: values[0],
                pose: Isometry3::from_parts(
                    Translation3::new(values[1], values[2], values[3]),
                    UnitQuaternion::from_quaternion(Quaternion::new(values[7], values[4], values[5], values[6])),
                ),
            },
            12 => {
                format = Format::Kitti;
                let v = &values;
                let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
                Stamped {
                    stamp_s: poses.len() as f64,
                    pose: Isometry3::from_parts(
                        Translation3::new(v[3], v[7], v[11]),
                        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r)),
                    ),
                }
            }
            n => {
                return Err(EvalError::line(
                    path,
                    i + 1,
                    format!(
                        "{n} numbers; TUM and CSV lines have 8 (stamp x y z qx qy qz qw), KITTI lines 12, \
                         EuRoC's ground truth 17 (ns x y z qw qx qy qz ...)"
                    ),
                ));
            }
        };
        poses.push(pose);
    }
    if poses.is_empty() {
        return Err(EvalError::file(path, "no poses in the file"));
    }
    Ok((poses, format))
}

/// Length of the path through the positions, m.
pub fn distance(poses: &[Stamped]) -> f64 {
    poses.windows(2).map(|w| (w[1].pose.translation.vector - w[0].pose.translation.vector).norm()).sum()
}

/// Pairs each estimate with the ground-truth pose nearest in time (within `tolerance_s`).
pub fn associate<'a>(
    estimate: &'a [Stamped],
    truth: &'a [Stamped],
    tolerance_s: f64,
) -> Vec<(&'a Stamped, &'a Stamped)> {
    estimate
        .iter()
        .filter_map(|e| {
            let i = truth.partition_point(|t| t.stamp_s < e.stamp_s);
            let near = [i.checked_sub(1), Some(i)]
                .into_iter()
                .flatten()
                .filter_map(|k| truth.get(k))
                .min_by(|a, b| (a.stamp_s - e.stamp_s).abs().total_cmp(&(b.stamp_s - e.stamp_s).abs()))?;
            ((near.stamp_s - e.stamp_s).abs() <= tolerance_s).then_some((e, near))
        })
        .collect()
}

/// The rigid transform (Umeyama/Horn, no scale) that best lays `from` onto `to`.
pub fn align(from: &[Point3<f64>], to: &[Point3<f64>]) -> Isometry3<f64> {
    let n = from.len().max(1) as f64;
    let (ca, cb) = (
        from.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n,
        to.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n,
    );
    let covariance =
        from.iter().zip(to).fold(Matrix3::zeros(), |s, (a, b)| s + (b.coords - cb) * (a.coords - ca).transpose());
    let svd = covariance.svd(true, true);
    let (u, v_t) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(u * d * v_t));
    let translation = cb - rotation * ca;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// How far an estimated trajectory is from the truth.
#[derive(Debug, Clone, Serialize)]
pub struct Accuracy {
    /// Poses compared.
    pub poses: usize,
    /// Distance the ground truth travels over them, m.
    pub distance_m: f64,
    /// Distance the estimate travels, m.
    pub estimated_distance_m: f64,
    /// Absolute trajectory error (RMS position error after rigid alignment), m.
    pub ate_m: f64,
    /// Position error at the last pose, both starting at the same pose, m.
    pub end_error_m: f64,
    /// `end_error_m` over the distance travelled, percent.
    pub end_error_percent: f64,
    /// Relative pose error over `rpe_delta_m` of travel: RMS translation error, percent of the stretch.
    pub rpe_percent: Option<f64>,
    /// ... and RMS rotation error, degrees per metre.
    pub rpe_deg_per_m: Option<f64>,
    /// The stretch RPE is measured over, m.
    pub rpe_delta_m: f64,
    /// The relative pose error as evo computes it (`evo_rpe --delta D --delta_unit m
    /// --all_pairs`): pairs `rpe_delta_m` (±10%) apart along the estimate's path, each pose a
    /// start, RMS of the error's translation, m.
    pub rpe_evo_m: Option<f64>,
}

impl Accuracy {
    /// Compares an estimate with the truth, laid onto it by `anchor`.
    pub fn new(
        estimate: &[Stamped],
        truth: &[Stamped],
        tolerance_s: f64,
        rpe_delta_m: f64,
        anchor: Anchor,
    ) -> Option<Self> {
        let pairs = associate(estimate, truth, tolerance_s);
        if pairs.len() < 2 {
            return None;
        }
        let shift = anchor_transform(pairs[0].0.pose, pairs[0].1.pose, anchor);
        let est: Vec<Isometry3<f64>> = pairs.iter().map(|(e, _)| shift * e.pose).collect();
        let tru: Vec<Isometry3<f64>> = pairs.iter().map(|(_, t)| t.pose).collect();
        let position = |p: &Isometry3<f64>| Point3::from(p.translation.vector);
        let (pe, pt): (Vec<Point3<f64>>, Vec<Point3<f64>>) =
            (est.iter().map(position).collect(), tru.iter().map(position).collect());
        let path = |ps: &[Point3<f64>]| ps.windows(2).map(|w| (w[1] - w[0]).norm()).sum::<f64>();
        let distance_m = path(&pt);
        let alignment = align(&pe, &pt);
        let ate_m =
            (pe.iter().zip(&pt).map(|(e, t)| (alignment * e - t).norm_squared()).sum::<f64>() / pe.len() as f64).sqrt();
        let end_error_m = (pe[pe.len() - 1] - pt[pt.len() - 1]).norm();
        let relative_error = |i: usize, j: usize| (tru[i].inverse() * tru[j]).inverse() * (est[i].inverse() * est[j]);
        // RPE: from each pose, the first later pose `rpe_delta_m` further along the true path.
        let along = accumulated(&pt);
        let (mut translation2, mut rotation2, mut count) = (0.0, 0.0, 0usize);
        for i in 0..pt.len() {
            let Some(j) = (i..pt.len()).find(|&j| along[j] - along[i] >= rpe_delta_m) else { break };
            let stretch = along[j] - along[i];
            let error = relative_error(i, j);
            translation2 += (error.translation.vector.norm() / stretch * 100.0).powi(2);
            rotation2 += (error.rotation.angle().to_degrees() / stretch).powi(2);
            count += 1;
        }
        let rms = |s: f64| (count > 0).then(|| (s / count as f64).sqrt());
        // evo's: from each pose, the pose whose distance along the estimate's path is nearest
        // `rpe_delta_m`, if within 10% of it (evo's default tolerance).
        let along_estimate = accumulated(&pe);
        let evo_squares: Vec<f64> = (0..pe.len().saturating_sub(1))
            .filter_map(|i| {
                let off = |j: usize| (along_estimate[j] - along_estimate[i] - rpe_delta_m).abs();
                let j = (i + 1..pe.len()).min_by(|&a, &b| off(a).total_cmp(&off(b)))?;
                (off(j) <= 0.1 * rpe_delta_m).then(|| relative_error(i, j).translation.vector.norm_squared())
            })
            .collect();
        let rpe_evo_m =
            (!evo_squares.is_empty()).then(|| (evo_squares.iter().sum::<f64>() / evo_squares.len() as f64).sqrt());
        Some(Self {
            poses: pairs.len(),
            distance_m,
            estimated_distance_m: path(&pe),
            ate_m,
            end_error_m,
            end_error_percent: 100.0 * end_error_m / distance_m.max(1e-9),
            rpe_percent: rms(translation2),
            rpe_deg_per_m: rms(rotation2),
            rpe_delta_m,
            rpe_evo_m,
        })
    }
}

/// The distance along a path of positions to each of them, m.
fn accumulated(positions: &[Point3<f64>]) -> Vec<f64> {
    std::iter::once(0.0)
        .chain(positions.windows(2).scan(0.0, |s, w| {
            *s += (w[1] - w[0]).norm();
            Some(*s)
        }))
        .collect()
}

/// What moves an estimate whose first pose is `e0` onto a truth at `t0`.
fn anchor_transform(e0: Isometry3<f64>, t0: Isometry3<f64>, anchor: Anchor) -> Isometry3<f64> {
    match anchor {
        Anchor::Pose => t0 * e0.inverse(),
        Anchor::Position => Translation3::from(t0.translation.vector - e0.translation.vector).into(),
        Anchor::None => Isometry3::identity(),
    }
}

/// The estimate laid onto the truth by `anchor` (for plotting together).
pub fn anchored(estimate: &[Stamped], truth: &[Stamped], anchor: Anchor) -> Vec<Stamped> {
    let Some((e0, t0)) = associate(estimate, truth, f64::INFINITY).first().map(|(e, t)| (e.pose, t.pose)) else {
        return estimate.to_vec();
    };
    let shift = anchor_transform(e0, t0, anchor);
    estimate.iter().map(|s| Stamped { stamp_s: s.stamp_s, pose: shift * s.pose }).collect()
}

/// RMS distance of the positions between `start_s` and `end_s` from their
/// best straight line (horizontal, least squares), percent of the stretch's length.
pub fn straightness(poses: &[Stamped], start_s: f64, end_s: f64) -> Option<f64> {
    let points: Vec<Vector3<f64>> = poses
        .iter()
        .filter(|p| p.stamp_s >= start_s && p.stamp_s <= end_s)
        .map(|p| p.pose.translation.vector)
        .collect();
    if points.len() < 3 {
        return None;
    }
    let (a, b) = ground_plane(&points);
    let flat: Vec<[f64; 2]> = points.iter().map(|p| [p[a], p[b]]).collect();
    let n = flat.len() as f64;
    let mean = flat.iter().fold([0.0, 0.0], |s, p| [s[0] + p[0] / n, s[1] + p[1] / n]);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &flat {
        let (dx, dy) = (p[0] - mean[0], p[1] - mean[1]);
        (sxx, sxy, syy) = (sxx + dx * dx, sxy + dx * dy, syy + dy * dy);
    }
    // The line's direction is the principal axis; the residual is the smaller eigenvalue.
    let half_trace = (sxx + syy) / 2.0;
    let spread = (((sxx - syy) / 2.0).powi(2) + sxy * sxy).sqrt();
    let rms = ((half_trace - spread).max(0.0) / n).sqrt();
    let length = (points[points.len() - 1] - points[0]).norm();
    (length > 0.0).then(|| 100.0 * rms / length)
}

/// The two axes spanning the ground: the ones the positions spread most along.
pub fn ground_plane(points: &[Vector3<f64>]) -> (usize, usize) {
    let extent = |k: usize| {
        let (lo, hi) =
            points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[k]), hi.max(p[k])));
        hi - lo
    };
    let up = (0..3).min_by(|&a, &b| extent(a).total_cmp(&extent(b))).unwrap_or(2);
    match up {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    }
}

/// Loop-closure error: the distance between a trajectory's first and last positions.
pub fn loop_closure(poses: &[Stamped]) -> f64 {
    match (poses.first(), poses.last()) {
        (Some(a), Some(b)) => (b.pose.translation.vector - a.pose.translation.vector).norm(),
        _ => 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(n: usize, step: f64, yaw_per_step: f64) -> Vec<Stamped> {
        let mut pose = Isometry3::identity();
        (0..n)
            .map(|i| {
                let s = Stamped { stamp_s: i as f64 * 0.1, pose };
                pose *= Isometry3::from_parts(
                    Translation3::new(0.0, 0.0, step),
                    UnitQuaternion::from_euler_angles(0.0, yaw_per_step, 0.0),
                );
                s
            })
            .collect()
    }

    #[test]
    fn a_perfect_estimate_has_no_error_and_a_scaled_one_drifts_by_its_scale() {
        let truth = straight(51, 1.2, 0.0);
        let perfect = Accuracy::new(&truth, &truth, 0.01, 10.0, Anchor::Pose).unwrap();
        assert!(perfect.ate_m < 1e-9 && perfect.end_error_m < 1e-9 && perfect.rpe_percent.unwrap() < 1e-9);
        assert!((perfect.distance_m - 60.0).abs() < 1e-9);
        let long = straight(51, 1.2 * 1.01, 0.0);
        let drifted = Accuracy::new(&long, &truth, 0.01, 10.0, Anchor::Pose).unwrap();
        assert!((drifted.end_error_percent - 1.0).abs() < 1e-6, "{}", drifted.end_error_percent);
        assert!((drifted.rpe_percent.unwrap() - 1.0).abs() < 0.05, "{:?}", drifted.rpe_percent);
    }

    #[test]
    fn alignment_removes_a_rigid_offset() {
        let truth = straight(30, 1.0, 0.02);
        let offset =
            Isometry3::from_parts(Translation3::new(3.0, -1.0, 2.0), UnitQuaternion::from_euler_angles(0.1, 0.5, -0.2));
        let (a, b): (Vec<Point3<f64>>, Vec<Point3<f64>>) = truth
            .iter()
            .map(|s| (offset * Point3::from(s.pose.translation.vector), Point3::from(s.pose.translation.vector)))
            .unzip();
        let found = align(&a, &b);
        assert!(a.iter().zip(&b).all(|(p, q)| (found * p - q).norm() < 1e-9));
    }

    #[test]
    fn kitti_poses_take_their_stamps_from_the_times_file_beside_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("vo.kitti");
        let mut out = Vec::new();
        for p in straight(3, 0.5, 0.1) {
            write_line(&mut out, Format::Kitti, &p).unwrap();
        }
        std::fs::write(&path, out).unwrap();
        assert_eq!(read(&path).unwrap().iter().map(|p| p.stamp_s).collect::<Vec<_>>(), [0.0, 1.0, 2.0]);
        std::fs::write(kitti_times_path(&path), "0.5\n0.7\n1.25\n").unwrap();
        assert_eq!(read(&path).unwrap().iter().map(|p| p.stamp_s).collect::<Vec<_>>(), [0.5, 0.7, 1.25]);
        std::fs::write(kitti_times_path(&path), "0.5\n").unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("1 times for the 3 poses"));
    }

    #[test]
    fn euroc_csv_is_read_in_its_own_order() {
        let dir = tempfile::tempdir().unwrap();
        let truth = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], \
                     v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], \
                     b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n\
                     1403636579758555392,4.688,-1.786,0.783,0.534,-0.153,-0.827,-0.082,-0.027,0.033,-0.808,-0.003,0.021,0.078,-0.025,0.136,0.076\n";
        std::fs::write(dir.path().join("data.csv"), truth).unwrap();
        let poses = read(&dir.path().join("data.csv")).unwrap();
        assert!((poses[0].stamp_s - 1_403_636_579.758_555_4).abs() < 1e-6);
        assert_eq!(poses[0].pose.translation.vector.x, 4.688);
        let q = poses[0].pose.rotation.quaternion();
        assert!(
            (q.w - 0.534 / (0.534f64.powi(2) + 0.153f64.powi(2) + 0.827f64.powi(2) + 0.082f64.powi(2)).sqrt()).abs()
                < 1e-9
        );
    }

    #[test]
    fn tum_and_kitti_lines_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let poses = straight(5, 0.5, 0.1);
        for (name, format) in [("a.tum", Format::Tum), ("a.kitti", Format::Kitti), ("a.csv", Format::Csv)] {
            let path = dir.path().join(name);
            let mut out = Vec::new();
            if let Some(h) = format.header() {
                writeln!(out, "{h}").unwrap();
            }
            for p in &poses {
                write_line(&mut out, format, p).unwrap();
            }
            std::fs::write(&path, out).unwrap();
            let back = read(&path).unwrap();
            assert_eq!(back.len(), 5);
            assert!(
                back.iter()
                    .zip(&poses)
                    .all(|(a, b)| (a.pose.translation.vector - b.pose.translation.vector).norm() < 1e-6
                        && a.pose.rotation.angle_to(&b.pose.rotation) < 1e-6),
                "{name}"
            );
        }
        std::fs::write(dir.path().join("bad.tum"), "0 1 2 3\n").unwrap();
        let error = read(&dir.path().join("bad.tum")).unwrap_err().to_string();
        assert!(error.contains("bad.tum:1: 4 numbers"), "{error}");
    }
}
