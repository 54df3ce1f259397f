//! The frame-to-frame motion of a rectified stereo rig from points seen in
//! both frames: Gauss-Newton on the stereo reprojection error inside a
//! 3-point RANSAC (the estimator of Geiger, Ziegler and Stiller's StereoScan,
//! written from the paper).
//!
//! The right image of a pair need not be taken with the left one: two
//! free-running webcams pair images up to a frame apart. With constant
//! velocity over a frame interval, the right camera is then the left one
//! moved along the frame's motion by the pair's skew ([`Skew`]); every
//! projection and triangulation here puts it there ([`Frames`]), so skewed
//! pairs measure the motion as well as synchronised ones.

use nalgebra::{
    Isometry3, Matrix3, Matrix3x6, Matrix6, Point2, Point3, RowVector3, RowVector6, SMatrix, SVector, Translation3,
    UnitQuaternion, Vector3, Vector6,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Rectified stereo geometry in pixels and metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length, px.
    pub f: f64,
    /// Principal point, px.
    pub cu: f64,
    /// Principal point, px.
    pub cv: f64,
    /// Baseline, m.
    pub baseline: f64,
    /// What every measured disparity lacks, px: the right image's columns sit this far right of
    /// where the nominal geometry puts them (its principal point is off along the rows). A tenth
    /// of a pixel biases far points' depth by percents, and with it the scale of the motion.
    pub disparity_offset: f64,
    /// When the right images of the two frames were taken.
    pub skew: Skew,
}

/// When each pair's right image was taken: its skew (right capture time minus
/// left) as a fraction of the frame interval. 0 for pairs taken at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Skew {
    /// The previous pair's.
    pub before: f64,
    /// The previous frame's motion at this interval's rate, where known: an early previous
    /// right image (`before` < 0) lies along it, within that frame's interval, and a late one
    /// along this frame's motion.
    pub previous_motion: Option<Isometry3<f64>>,
    /// The current pair's right camera.
    pub now: RightNow,
}

/// Where the current pair's right camera is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RightNow {
    /// Moved along the motion by this fraction of the frame interval (0: with the left one).
    Along(f64),
    /// Not known: its skew is read off the next frame's rows, and only extrapolation could
    /// place it beyond the interval. The right image is left out of the motion's estimate.
    LeftOut,
    /// Where the next frame's motion put it (points from the left camera's axes to its axes
    /// at the right image's time): the right image counts, and does not move with this motion.
    Placed(Isometry3<f64>),
}

impl Default for Skew {
    fn default() -> Self {
        Self { before: 0.0, previous_motion: None, now: RightNow::Along(0.0) }
    }
}

impl Skew {
    /// The motion the previous pair's right camera lies along where it is not this frame's.
    fn before_along(&self) -> Option<&Isometry3<f64>> {
        self.previous_motion.as_ref().filter(|_| self.before < 0.0)
    }

    /// Takes points from the previous left camera's axes to its axes at the previous right
    /// image's time, with this frame's `motion`.
    pub fn right_before(&self, motion: &Isometry3<f64>) -> Isometry3<f64> {
        scaled(self.before_along().unwrap_or(motion), self.before)
    }
}

/// Where a point is seen in a rectified pair: left column, row, right column.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Left image column, px.
    pub ul: f64,
    /// Row (the same in both images), px.
    pub v: f64,
    /// Right image column, px.
    pub ur: f64,
}

impl Camera {
    /// The point a stereo observation triangulates to, in the left camera's axes.
    pub fn triangulate(&self, o: &Observation) -> Point3<f64> {
        let d = (o.ul - o.ur + self.disparity_offset).max(1e-3);
        let z = self.f * self.baseline / d;
        Point3::new((o.ul - self.cu) * z / self.f, (o.v - self.cv) * z / self.f, z)
    }

    /// Projects a point (left camera axes) into both images of a pair taken at one instant;
    /// `None` behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<Observation> {
        self.project_pair(p, p)
    }

    /// Projects a point into both images when the right camera sees it at `right` (the
    /// point in the axes of a left camera at the right image's time); `None` behind either.
    fn project_pair(&self, left: &Point3<f64>, right: &Point3<f64>) -> Option<Observation> {
        (left.z > 1e-6 && right.z > 1e-6).then(|| Observation {
            ul: self.f * left.x / left.z + self.cu,
            v: self.f * left.y / left.z + self.cv,
            ur: self.f * (right.x - self.baseline) / right.z + self.cu + self.disparity_offset,
        })
    }

    /// The point an observation triangulates to when its right camera was moved by `shift`
    /// (points in the left camera's axes to its axes at the right image's time).
    fn triangulate_shifted(&self, o: &Observation, shift: &Isometry3<f64>) -> Point3<f64> {
        // On the left ray z·r, the right camera's column fixes z (linear in z).
        let ray = Vector3::new((o.ul - self.cu) / self.f, (o.v - self.cv) / self.f, 1.0);
        let (turned, moved) = (shift.rotation * ray, shift.translation.vector);
        let u = (o.ur - self.cu - self.disparity_offset) / self.f;
        let z = (self.baseline + u * moved.z - moved.x) / (turned.x - u * turned.z).max(1e-3 / self.f);
        if z.is_finite() && z > 0.0 { Point3::from(ray * z) } else { self.triangulate(o) }
    }
}

/// `motion` scaled to `ratio` of itself (translation and rotation angle; for short steps).
pub fn scaled(motion: &Isometry3<f64>, ratio: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(motion.translation.vector * ratio),
        UnitQuaternion::from_scaled_axis(motion.rotation.scaled_axis() * ratio),
    )
}

/// The turn between two left images from where they show the same points (before and now,
/// px), as if every point were far: what is known of a frame's motion
/// before any velocity is (the first frame, or after a loss). Robust to mismatches and near
/// points, whose parallax is no turn: reweighted by their angular residual (Tukey). `None`
/// with fewer than 3 points.
pub fn turn_between(camera: &Camera, pairs: &[(Point2<f64>, Point2<f64>)]) -> Option<UnitQuaternion<f64>> {
    if pairs.len() < 3 {
        return None;
    }
    let bearing =
        |p: &Point2<f64>| Vector3::new((p.x - camera.cu) / camera.f, (p.y - camera.cv) / camera.f, 1.0).normalize();
    let bearings: Vec<(Vector3<f64>, Vector3<f64>)> = pairs.iter().map(|(b, n)| (bearing(b), bearing(n))).collect();
    let mut weights = vec![1.0; bearings.len()];
    let mut turn = UnitQuaternion::identity();
    for _ in 0..4 {
        // Wahba's problem: the rotation that best takes the weighed bearings before to those now.
        let correlation: Matrix3<f64> = bearings.iter().zip(&weights).map(|((b, n), w)| *w * n * b.transpose()).sum();
        let svd = correlation.svd(true, true);
        let (u, v_t) = (svd.u?, svd.v_t?);
        let handedness = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, (u * v_t).determinant().signum()));
        turn = UnitQuaternion::from_matrix(&(u * handedness * v_t));
        let residuals: Vec<f64> = bearings.iter().map(|(b, n)| (turn * b).angle(n)).collect();
        // A tenth of a pixel at least, so that a handful of agreeing points claim no perfect fit.
        let scale = super::skew::TUKEY * (1.4826 * super::skew::median(residuals.clone())?).max(0.1 / camera.f);
        weights = residuals.iter().map(|r| (1.0 - (r / scale).powi(2)).max(0.0).powi(2)).collect();
    }
    Some(turn)
}

/// The four cameras of two frames under one motion: the left ones at their
/// frames' times, each right one moved along the motion by its pair's skew.
#[derive(Debug, Clone, Copy)]
pub struct Frames {
    camera: Camera,
    /// Takes points from the previous left camera's axes to the current one's.
    motion: Isometry3<f64>,
    /// Takes points from a left camera's axes to its axes at its right image's time;
    /// `None` for a pair taken at one instant.
    right_before: Option<Isometry3<f64>>,
    right_now: Option<Isometry3<f64>>,
}

/// A projection and how it moves: with the point (previous frame's axes) and
/// with a left perturbation (ω, τ) of the motion.
struct Sighting {
    observation: Observation,
    /// The left camera's depth.
    depth: f64,
    by_point: Matrix3<f64>,
    by_motion: Matrix3x6<f64>,
    /// How the right column moves with the disparity offset: 1, or 0 where it does not count.
    by_offset: f64,
    /// How the right column moves with the pair's skew (fraction of the frame interval).
    by_skew: f64,
}

impl Frames {
    /// The cameras under `motion`, placed by `camera`'s skew.
    pub fn new(camera: &Camera, motion: Isometry3<f64>) -> Self {
        let right_now = match camera.skew.now {
            RightNow::Along(fraction) => (fraction != 0.0).then(|| scaled(&motion, fraction)),
            RightNow::LeftOut => None,
            RightNow::Placed(placed) => Some(placed),
        };
        let right_before = (camera.skew.before != 0.0).then(|| camera.skew.right_before(&motion));
        Self { camera: *camera, motion, right_before, right_now }
    }

    /// Where the previous pair's observation `o` puts its point (the previous left camera's axes).
    pub fn triangulate(&self, o: &Observation) -> Point3<f64> {
        match &self.right_before {
            Some(shift) => self.camera.triangulate_shifted(o, shift),
            None => self.camera.triangulate(o),
        }
    }

    /// Where the current pair sees point `x` of the previous frame's axes; `None` behind a camera.
    pub fn now(&self, x: &Point3<f64>) -> Option<Observation> {
        let p = self.motion * x;
        self.camera.project_pair(&p, &self.right_now.map_or(p, |shift| shift * p))
    }

    /// [`Frames::now`] and its derivatives; with the current right image left out, the right
    /// column neither moves nor counts.
    fn sight_now(&self, x: &Point3<f64>) -> Option<Sighting> {
        let p = self.motion * x;
        let rotation = self.motion.rotation.to_rotation_matrix().into_inner();
        let fraction = match self.camera.skew.now {
            RightNow::Along(fraction) => fraction,
            RightNow::LeftOut | RightNow::Placed(_) => 0.0,
        };
        let mut sighting = self.sight(p, rotation, perturbation(&p), self.right_now.as_ref(), fraction, None)?;
        if self.camera.skew.now == RightNow::LeftOut {
            sighting.by_point.set_row(2, &RowVector3::zeros());
            sighting.by_motion.set_row(2, &RowVector6::zeros());
            (sighting.by_offset, sighting.by_skew) = (0.0, 0.0);
        }
        Some(sighting)
    }

    /// What the current pair's observation `o` differs from its sighting `q` by: the right
    /// column counts unless the right image is left out.
    fn residual_now(&self, o: &Observation, q: &Observation) -> Vector3<f64> {
        let mut r = residual(o, q);
        if self.camera.skew.now == RightNow::LeftOut {
            r[2] = 0.0;
        }
        r
    }

    /// Where the previous pair saw point `x`, and the derivatives: its right camera moves with
    /// the motion, unless taken early (along the motion before).
    fn sight_before(&self, x: &Point3<f64>) -> Option<Sighting> {
        let skew = &self.camera.skew;
        self.sight(
            *x,
            Matrix3::identity(),
            Matrix3x6::zeros(),
            self.right_before.as_ref(),
            skew.before,
            skew.before_along(),
        )
    }

    /// A pair's projection of a point its left camera sees at `p`, given how `p` moves with the
    /// point and the motion; its right camera sees `shift · p`, `shift` being `fraction` of the
    /// motion, or of `along` (which this motion does not move).
    fn sight(
        &self,
        p: Point3<f64>,
        p_by_point: Matrix3<f64>,
        p_by_motion: Matrix3x6<f64>,
        shift: Option<&Isometry3<f64>>,
        fraction: f64,
        along: Option<&Isometry3<f64>>,
    ) -> Option<Sighting> {
        let left = projection_jacobian(&self.camera, &p);
        let (mut by_point, mut by_motion) = (left * p_by_point, left * p_by_motion);
        // The right camera at skew s is (R(sω), s·t) of the motion (ω, t) it lies along (this
        // frame's unless `along` says otherwise): it moves by ω × (q - s·t) + t.
        let along_motion = along.unwrap_or(&self.motion);
        let (turn_axis, moved) = (along_motion.rotation.scaled_axis(), along_motion.translation.vector);
        let along_skew = |q: &Point3<f64>| turn_axis.cross(&(q.coords - fraction * moved)) + moved;
        // Only a right camera placed along this frame's motion moves with it.
        let with_motion = if along.is_some() { 0.0 } else { fraction };
        let (q, by_skew) = match shift {
            None => (p, (left.row(2) * along_skew(&p))[0]),
            Some(shift) => {
                let q = shift * p;
                let turn = shift.rotation.to_rotation_matrix().into_inner();
                // Perturbing the motion by δ perturbs its fraction by fraction·δ.
                let q_by_motion = turn * p_by_motion + with_motion * perturbation(&q);
                let right = projection_jacobian(&self.camera, &q).row(2).into_owned();
                by_point.set_row(2, &(right * turn * p_by_point));
                by_motion.set_row(2, &(right * q_by_motion));
                (q, (right * along_skew(&q))[0])
            }
        };
        let observation = self.camera.project_pair(&p, &q)?;
        Some(Sighting { observation, depth: p.z, by_point, by_motion, by_offset: 1.0, by_skew })
    }
}

/// A point seen in the previous frame and in the current one.
#[derive(Debug, Clone, Copy)]
pub struct Correspondence {
    /// Triangulated in the previous frame (its left camera's axes).
    pub point: Point3<f64>,
    /// Observed in the previous frame.
    pub before: Observation,
    /// Observed in the current frame.
    pub now: Observation,
}

impl Correspondence {
    /// A point seen `before` and `now`, placed where the previous pair saw it under `frames`' motion.
    pub fn new(frames: &Frames, before: Observation, now: Observation) -> Self {
        Self { point: frames.triangulate(&before), before, now }
    }
}

/// How the motion is estimated.
#[derive(Debug, Clone, Copy)]
pub struct Estimator {
    /// RANSAC samples of 3 points.
    pub iterations: usize,
    /// A correspondence is an inlier when its reprojection error (both images) is below this, px.
    pub inlier_px: f64,
    /// Seed of the sampling, for reproducible runs.
    pub seed: u64,
    /// Also estimate the disparity offset that fits this frame best (the motion keeps the camera's).
    pub measure_offset: bool,
    /// What becomes of the previous pair's skew.
    pub skew_before: SkewFit,
    /// How far from the prior's translation a hypothesis may lie, m (a sample of points
    /// placed far off can fit a motion of tens of metres); infinite: anywhere.
    pub surprise_m: f64,
}

/// What the motion's estimate does with the previous pair's skew.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SkewFit {
    /// Takes the camera's.
    Held,
    /// Takes the camera's, and measures it alongside from a prior (fraction of the frame
    /// interval, variance): to check the stamps that gave the camera's.
    Measured(f64, f64),
    /// Adjusts it with the motion from a prior (fraction, variance): the images' estimate.
    Adjusted(f64, f64),
}

impl SkewFit {
    /// The prior (fraction, variance) a skew that is adjusted starts from; `None` otherwise.
    fn adjusted_prior(&self) -> Option<(f64, f64)> {
        match *self {
            SkewFit::Adjusted(mean, variance) => Some((mean, variance)),
            _ => None,
        }
    }
}

/// The motion found and the correspondences that agree with it.
#[derive(Debug, Clone)]
pub struct Motion {
    /// Takes points from the previous camera's axes to the current camera's.
    pub transform: Isometry3<f64>,
    /// Indices of the inliers: the correspondences whose points, placed under the motion
    /// found, it projects within `inlier_px` of where they are seen now.
    pub inliers: Vec<usize>,
    /// With [`Estimator::measure_offset`]: this frame's disparity offset and its variance, px and px².
    pub disparity_offset: Option<(f64, f64)>,
    /// Unless [`SkewFit::Held`]: the previous pair's skew and its variance, fractions of this
    /// frame's interval.
    pub skew_before: Option<(f64, f64)>,
}

/// Squared reprojection error of a point (the previous frame's axes) seen `now`, under `frames`' motion.
fn error2(frames: &Frames, point: &Point3<f64>, now: &Observation) -> f64 {
    match frames.now(point) {
        Some(p) => frames.residual_now(now, &p).norm_squared(),
        None => f64::INFINITY,
    }
}

/// The derivative of a point's projection (ul, v, ur) with respect to the point.
fn projection_jacobian(camera: &Camera, p: &Point3<f64>) -> Matrix3<f64> {
    let (x, y, z) = (p.x, p.y, p.z);
    let fz = camera.f / z;
    Matrix3::new(fz, 0.0, -fz * x / z, 0.0, fz, -fz * y / z, fz, 0.0, -fz * (x - camera.baseline) / z)
}

/// How a left perturbation (ω, τ) of the motion that put a point at `p`
/// moves it: `P' = exp(ω, τ) P` moves it by `[-[P]×  I]`.
fn perturbation(p: &Point3<f64>) -> Matrix3x6<f64> {
    let mut dp = Matrix3x6::<f64>::zeros();
    dp.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-p.coords.cross_matrix()));
    dp.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
    dp
}

/// `t` after a Gauss-Newton step `delta` = (ω, τ) applied on the left; `None` when the step is not finite.
fn stepped(t: Isometry3<f64>, delta: &Vector6<f64>) -> Option<Isometry3<f64>> {
    if !delta.iter().all(|v| v.is_finite()) {
        return None;
    }
    let step = Isometry3::from_parts(
        Translation3::new(delta[3], delta[4], delta[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2])),
    );
    Some(step * t)
}

/// Residual: observed minus projected.
fn residual(o: &Observation, q: &Observation) -> Vector3<f64> {
    Vector3::new(o.ul - q.ul, o.v - q.v, o.ur - q.ur)
}

/// Huber weight of a residual.
fn huber(r: &Vector3<f64>, huber_px: f64) -> f64 {
    let norm = r.norm();
    if huber_px > 0.0 && norm > huber_px { huber_px / norm } else { 1.0 }
}

/// A step of the joint parameters: the motion's left perturbation (ω, τ), the disparity
/// offset, the previous pair's skew, the current right image's column shift.
type JointStep = SVector<f64, JOINT>;

/// The derivative of a projection (ul, v, ur) with respect to the joint parameters.
type JointJacobian = SMatrix<f64, 3, JOINT>;

/// A point's part of the normal equations: its 3x3 block inverted, its coupling to the joint parameters, its gradient.
type PointBlock = (Matrix3<f64>, JointJacobian, Vector3<f64>);

/// Where the disparity offset, the previous pair's skew and the current right image's column
/// shift sit among the joint parameters, and how many there are.
const OFFSET: usize = 6;
const SKEW_BEFORE: usize = 7;
const RIGHT_NOW_SHIFT: usize = 8;
const JOINT: usize = 9;

/// What a joint adjustment may change besides the motion and the points.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Freed {
    /// The camera's disparity offset.
    pub offset: bool,
    /// The previous pair's skew, from a prior (fraction of this frame's interval, variance):
    /// what its rows say.
    pub skew_before: Option<(f64, f64)>,
    /// A shift of the current right image's columns alone: placed by another motion, it is off
    /// by that motion's error, whose turn shifts its columns alike.
    pub right_now_shift: bool,
}

/// How much further off the adjustment's measurement of a pair's skew is than its residuals
/// say (standard deviations): against the simulator's true skews, 1.6-2.5 times (median over
/// a run). Constant velocity within the frame is a model error the residuals do not show.
const SKEW_ERROR_PER_RESIDUALS: f64 = 2.0;

/// What a joint adjustment found.
#[derive(Debug, Clone, Copy)]
pub struct Adjusted {
    /// The motion.
    pub transform: Isometry3<f64>,
    /// With the offset freed: the disparity offset that fits these two frames best and its variance, px and px².
    pub disparity_offset: Option<(f64, f64)>,
    /// With the skew freed: the previous pair's skew that fits best and its variance, fractions
    /// of this frame's interval.
    pub skew_before: Option<(f64, f64)>,
}

/// Two-frame bundle adjustment: the motion and every chosen point together,
/// so both frames' observations count alike (holding the points where the
/// previous frame triangulated them biases the motion by that frame's
/// disparity noise, which is largest for far points). The points' blocks are
/// eliminated (Schur complement), so a step costs O(points).
///
/// Freed, the camera's disparity offset is adjusted too. It is observable
/// because it biases depth by how far a point is: only the right offset lets
/// near and far points tell the same motion. So is the previous pair's skew:
/// it moves that pair's right camera along the motion, which shifts the
/// disparities by the turn (alike for every point) and by the advance (more
/// for near points), and only the right skew lets the disparities agree with
/// the left images' parallax.
pub fn refine_jointly(
    camera: &Camera,
    all: &[Correspondence],
    chosen: &[usize],
    start: Isometry3<f64>,
    steps: usize,
    huber_px: f64,
    freed: Freed,
) -> Option<Adjusted> {
    let (mut t, mut camera) = (start, *camera);
    let mut points: Vec<InverseDepth> = chosen.iter().map(|&i| InverseDepth::of(&all[i].point)).collect();
    let held: Vec<usize> =
        [(OFFSET, freed.offset), (SKEW_BEFORE, freed.skew_before.is_some()), (RIGHT_NOW_SHIFT, freed.right_now_shift)]
            .into_iter()
            .filter_map(|(index, free)| (!free).then_some(index))
            .collect();
    let mut variances = JointStep::from_element(f64::NAN);
    let mut right_now_shift = 0.0;
    for _ in 0..steps {
        let mut s = SMatrix::<f64, JOINT, JOINT>::zeros();
        let mut b = JointStep::zeros();
        let (mut squared, mut used, mut coordinates) = (0.0, 0usize, 0usize);
        let mut blocks: Vec<Option<PointBlock>> = Vec::with_capacity(points.len());
        let frames = Frames::new(&camera, t);
        for (k, &i) in chosen.iter().enumerate() {
            let (x, c) = (points[k].point(), &all[i]);
            let (Some(before), Some(now)) = (frames.sight_before(&x), frames.sight_now(&x)) else {
                blocks.push(None);
                continue;
            };
            let (r0, mut r1) =
                (residual(&c.before, &before.observation), frames.residual_now(&c.now, &now.observation));
            r1[2] -= now.by_offset * right_now_shift;
            let (w0, w1) = (huber(&r0, huber_px), huber(&r1, huber_px));
            (squared, used) = (squared + w0 * r0.norm_squared() + w1 * r1.norm_squared(), used + 1);
            coordinates += if camera.skew.now == RightNow::LeftOut { 5 } else { 6 };
            let by_parameters = points[k].jacobian();
            let (j0, j1) = (before.by_point * by_parameters, now.by_point * by_parameters);
            let (jt0, jt1) = (joint_jacobian(&before, true), joint_jacobian(&now, false));
            let hpp = w0 * j0.transpose() * j0 + w1 * j1.transpose() * j1;
            let hpt = w0 * j0.transpose() * jt0 + w1 * j1.transpose() * jt1;
            let gp = w0 * j0.transpose() * r0 + w1 * j1.transpose() * r1;
            s += w0 * jt0.transpose() * jt0 + w1 * jt1.transpose() * jt1;
            b += w0 * jt0.transpose() * r0 + w1 * jt1.transpose() * r1;
            let inverse = hpp.try_inverse()?;
            s -= hpt.transpose() * inverse * hpt;
            b -= hpt.transpose() * inverse * gp;
            blocks.push(Some((inverse, hpt, gp)));
        }
        // Residual variance per coordinate: each point's coordinates less its 3 and the shared ones.
        let dof = coordinates.saturating_sub(3 * used + JOINT - held.len()).max(1) as f64;
        let noise2 = squared / dof;
        if let Some((mean, variance)) = freed.skew_before {
            // The prior weighs against the adjustment's own measurement of the skew, whose error
            // is the residuals' noise scaled by SKEW_ERROR_PER_RESIDUALS.
            let weight = SKEW_ERROR_PER_RESIDUALS.powi(2) * noise2 / variance;
            s[(SKEW_BEFORE, SKEW_BEFORE)] += weight;
            b[SKEW_BEFORE] += weight * (mean - camera.skew.before);
        }
        // A held parameter's row says only that it stays.
        for &index in &held {
            s.set_row(index, &SMatrix::<f64, 1, JOINT>::zeros());
            s.set_column(index, &JointStep::zeros());
            s[(index, index)] = 1.0;
            b[index] = 0.0;
        }
        let cholesky = s.cholesky()?;
        let delta = cholesky.solve(&b);
        variances = cholesky.inverse().diagonal() * noise2;
        variances[SKEW_BEFORE] *= SKEW_ERROR_PER_RESIDUALS.powi(2);
        t = stepped(t, &delta.fixed_rows::<6>(0).into_owned())?;
        camera.disparity_offset += delta[OFFSET];
        camera.skew.before += delta[SKEW_BEFORE];
        right_now_shift += delta[RIGHT_NOW_SHIFT];
        for (x, block) in points.iter_mut().zip(&blocks) {
            if let Some((inverse, hpt, gp)) = block {
                x.step(&(inverse * (gp - hpt * delta)));
            }
        }
        if delta.norm() < 1e-10 {
            break;
        }
    }
    Some(Adjusted {
        transform: t,
        disparity_offset: freed.offset.then_some((camera.disparity_offset, variances[OFFSET])),
        skew_before: freed.skew_before.map(|_| (camera.skew.before, variances[SKEW_BEFORE])),
    })
}

/// A point as the two-frame adjustment moves it: its left ray (x/z, y/z) and its inverse
/// depth 1/z. A disparity is linear in 1/z, so a far point's depth is as well posed as a near
/// one's; moved in metres, a point near infinity ran off to 10⁶-10¹² m and lost the frame.
#[derive(Debug, Clone, Copy)]
struct InverseDepth(Vector3<f64>);

/// The least inverse depth, 1/m: a point pushed past infinity stays this far.
const LEAST_INVERSE_DEPTH: f64 = 1e-6;

impl InverseDepth {
    fn of(x: &Point3<f64>) -> Self {
        Self(Vector3::new(x.x / x.z, x.y / x.z, 1.0 / x.z))
    }

    fn point(&self) -> Point3<f64> {
        Point3::new(self.0.x, self.0.y, 1.0) / self.0.z
    }

    /// How the point moves with the ray and the inverse depth.
    fn jacobian(&self) -> Matrix3<f64> {
        let z = 1.0 / self.0.z;
        Matrix3::new(z, 0.0, -self.0.x * z * z, 0.0, z, -self.0.y * z * z, 0.0, 0.0, -z * z)
    }

    fn step(&mut self, delta: &Vector3<f64>) {
        self.0 += delta;
        self.0.z = self.0.z.max(LEAST_INVERSE_DEPTH);
    }
}

/// A sighting's derivative with respect to the joint parameters; the offset moves every right
/// column that counts alike, the previous pair's skew only that pair's.
fn joint_jacobian(sighting: &Sighting, previous_pair: bool) -> JointJacobian {
    let mut j = JointJacobian::zeros();
    j.fixed_view_mut::<3, 6>(0, 0).copy_from(&sighting.by_motion);
    j[(2, OFFSET)] = sighting.by_offset;
    if previous_pair {
        j[(2, SKEW_BEFORE)] = sighting.by_skew;
    } else {
        j[(2, RIGHT_NOW_SHIFT)] = sighting.by_offset;
    }
    j
}

/// Gauss-Newton from `start` over the chosen correspondences; each step
/// perturbs the transform on the left. `huber_px` > 0 down-weights large
/// residuals. `None` when the system is degenerate or diverges.
pub fn refine(
    camera: &Camera,
    all: &[Correspondence],
    chosen: &[usize],
    start: Isometry3<f64>,
    steps: usize,
    huber_px: f64,
) -> Option<Isometry3<f64>> {
    let mut t = start;
    for _ in 0..steps {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        let frames = Frames::new(camera, t);
        for &i in chosen {
            let c = &all[i];
            let Some(now) = frames.sight_now(&c.point).filter(|now| now.depth >= 1e-3) else { continue };
            let (j, r) = (now.by_motion, frames.residual_now(&c.now, &now.observation));
            let w = huber(&r, huber_px);
            h += w * j.transpose() * j;
            g += w * j.transpose() * r;
        }
        let delta = h.cholesky()?.solve(&g);
        t = stepped(t, &delta)?;
        if delta.norm() < 1e-10 {
            break;
        }
    }
    Some(t)
}

impl Estimator {
    /// Whether `motion` lands within [`Estimator::surprise_m`] of `prior`'s translation.
    pub fn admits(&self, motion: &Isometry3<f64>, prior: &Isometry3<f64>) -> bool {
        (motion.translation.vector - prior.translation.vector).norm() <= self.surprise_m
    }

    /// The previous frame's motion, `found` without its pair's right image (which lay beyond
    /// that frame's interval), again with the image placed by this frame's motion
    /// (`right_now`): a two-frame adjustment on the same inliers, with the skew fit that
    /// frame's estimate had. `None` where the adjustment fails or lands outside the gate.
    pub fn revise(
        &self,
        camera: &Camera,
        all: &[Correspondence],
        inliers: &[usize],
        found: Isometry3<f64>,
        right_now: Isometry3<f64>,
    ) -> Option<Isometry3<f64>> {
        let camera = Camera { skew: Skew { now: RightNow::Placed(right_now), ..camera.skew }, ..*camera };
        // This motion's turn error shifts the right image's columns alike: free, it does not pass on.
        // An adjusted skew of the previous pair is adjusted again: in a turn it shifts that pair's
        // right columns alike, which the points' depths absorbed while this image was left out.
        let freed = Freed { right_now_shift: true, skew_before: self.skew_before.adjusted_prior(), ..Freed::default() };
        refine_jointly(&camera, all, inliers, found, 6, self.inlier_px, freed)
            .map(|adjusted| adjusted.transform)
            .filter(|revised| self.admits(revised, &found))
    }

    /// The motion that most correspondences agree with, refined on all of
    /// them; `prior` (e.g. the last frame's motion) seeds every sample.
    pub fn estimate(&self, camera: &Camera, all: &[Correspondence], prior: Isometry3<f64>) -> Option<Motion> {
        if all.len() < 3 {
            return None;
        }
        let threshold2 = self.inlier_px * self.inlier_px;
        let inliers_of = |t: &Isometry3<f64>| -> Vec<usize> {
            let frames = Frames::new(camera, *t);
            (0..all.len()).filter(|&i| error2(&frames, &all[i].point, &all[i].now) < threshold2).collect()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut best: Vec<usize> = inliers_of(&prior);
        let mut best_t = prior;
        let mut needed = self.iterations;
        let mut done = 0;
        while done < needed {
            done += 1;
            let sample = loop {
                let s = [0; 3].map(|_| rng.random_range(0..all.len()));
                if s[0] != s[1] && s[1] != s[2] && s[0] != s[2] {
                    break s;
                }
            };
            let Some(t) = refine(camera, all, &sample, prior, 12, 0.0).filter(|t| self.admits(t, &prior)) else {
                continue;
            };
            let inliers = inliers_of(&t);
            if inliers.len() > best.len() {
                (best, best_t) = (inliers, t);
                // Stop once an all-inlier sample would have been drawn with 99.9% probability.
                let ratio = best.len() as f64 / all.len() as f64;
                let all_inlier = ratio.powi(3).clamp(1e-9, 1.0 - 1e-12);
                needed = needed.min(((0.001f64).ln() / (1.0 - all_inlier).ln()).ceil().max(8.0) as usize);
            }
        }
        if best.len() < 3 {
            return None;
        }
        // Refine on every inlier, then adjust motion and points together on the inliers of that.
        let mut t = refine(camera, all, &best, best_t, 10, self.inlier_px)?;
        let mut inliers = inliers_of(&t);
        let (mut disparity_offset, mut skew_before) = (None, None);
        if inliers.len() >= 3 {
            let adjusted_skew = self.skew_before.adjusted_prior();
            let adjust = |skew_before| {
                refine_jointly(camera, all, &inliers, t, 6, self.inlier_px, Freed { skew_before, ..Freed::default() })
            };
            // Where the skew cannot be told (the adjustment degenerate), it is held; where the
            // adjustment diverges (a far point's step throws the rest behind the cameras), the
            // motion alone stands.
            if let Some(adjusted) = adjust(adjusted_skew).or_else(|| adjust(None)) {
                (t, skew_before) = (adjusted.transform, adjusted.skew_before);
                inliers = inliers_of(&t);
            }
            let measured = |freed| refine_jointly(camera, all, &inliers, t, 6, self.inlier_px, freed);
            if self.measure_offset && inliers.len() >= 3 {
                disparity_offset =
                    measured(Freed { offset: true, ..Freed::default() }).and_then(|a| a.disparity_offset);
            }
            if let SkewFit::Measured(mean, variance) = self.skew_before
                && inliers.len() >= 3
            {
                skew_before = measured(Freed { skew_before: Some((mean, variance)), ..Freed::default() })
                    .and_then(|a| a.skew_before);
            }
        }
        // The tracks kept are those that fit the motion found with their points placed under it
        // (a skewed pair's points were placed under the prior).
        let placed = Frames::new(camera, t);
        let inliers = all
            .iter()
            .enumerate()
            .filter(|(_, c)| error2(&placed, &placed.triangulate(&c.before), &c.now) < threshold2);
        let inliers = inliers.map(|(i, _)| i).collect();
        Some(Motion { transform: t, inliers, disparity_offset, skew_before })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The estimator the tests vary: 100 samples, a 2 px inlier threshold, no gate.
    const ESTIMATOR: Estimator = Estimator {
        iterations: 100,
        inlier_px: 2.0,
        seed: 1,
        measure_offset: false,
        skew_before: SkewFit::Held,
        surprise_m: f64::INFINITY,
    };

    const CAMERA: Camera = Camera {
        f: 700.0,
        cu: 600.0,
        cv: 180.0,
        baseline: 0.54,
        disparity_offset: 0.0,
        skew: Skew { before: 0.0, previous_motion: None, now: RightNow::Along(0.0) },
    };

    /// 1 m forward and a 2° turn: the previous frame's points come 1 m closer.
    fn car_like_motion() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.02, -0.01, -1.0),
            UnitQuaternion::from_euler_angles(0.001, 2f64.to_radians(), 0.0),
        )
    }

    /// 200 points seen by `truth` before and after `motion`, placed by [`CAMERA`]'s geometry.
    fn scene_through(truth: &Camera, motion: &Isometry3<f64>, outliers: usize) -> Vec<Correspondence> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        (0..200)
            .map(|i| {
                let point = Point3::new(
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(4.0..60.0),
                );
                let mut now = truth.project(&(motion * point)).unwrap();
                // Quarter-pixel noise, and some gross mismatches.
                now.ul += rng.random_range(-0.25..0.25);
                now.ur += rng.random_range(-0.25..0.25);
                now.v += rng.random_range(-0.25..0.25);
                if i < outliers {
                    now.ul += rng.random_range(5.0..40.0);
                    now.ur += rng.random_range(5.0..40.0);
                }
                Correspondence::new(&Frames::new(&CAMERA, Isometry3::identity()), truth.project(&point).unwrap(), now)
            })
            .collect()
    }

    fn scene(motion: &Isometry3<f64>, outliers: usize) -> Vec<Correspondence> {
        scene_through(&CAMERA, motion, outliers)
    }

    #[test]
    fn triangulation_inverts_projection() {
        let p = Point3::new(1.5, -0.4, 12.0);
        let back = CAMERA.triangulate(&CAMERA.project(&p).unwrap());
        assert!((back - p).norm() < 1e-9, "{back}");
    }

    #[test]
    fn recovers_a_car_like_motion_despite_outliers() {
        let motion = car_like_motion();
        let all = scene(&motion, 40);
        let estimator = ESTIMATOR;
        let found = estimator.estimate(&CAMERA, &all, Isometry3::identity()).unwrap();
        let error = found.transform * motion.inverse();
        assert!(error.translation.vector.norm() < 0.01, "translation error {}", error.translation.vector.norm());
        assert!(error.rotation.angle() < 1e-3, "rotation error {}", error.rotation.angle());
        assert!(found.inliers.iter().all(|&i| i >= 40), "no outlier is an inlier");
        assert!(found.inliers.len() > 150, "{} inliers", found.inliers.len());
    }

    #[test]
    fn a_motion_far_from_the_prior_is_no_hypothesis() {
        // 80 matches tell the car's 0.3 m; 120 points placed far off (as a skewed pair's can
        // be) fit a 2 m leap better. Only the gate around the prediction keeps the car's.
        let (motion, leap) = (scaled(&car_like_motion(), 0.3), Isometry3::translation(0.0, 0.0, -2.0));
        let all: Vec<Correspondence> =
            scene(&motion, 0).into_iter().take(80).chain(scene(&leap, 0).into_iter().skip(80)).collect();
        let prior = scaled(&motion, 0.9);
        let found = |surprise_m| {
            let estimator = Estimator { surprise_m, ..ESTIMATOR };
            estimator.estimate(&CAMERA, &all, prior).unwrap()
        };
        let (gated, free) = (found(0.5 + prior.translation.vector.norm()), found(f64::INFINITY));
        let error = |m: &Motion| (m.transform * motion.inverse()).translation.vector.norm();
        assert!(error(&gated) < 0.01, "{} m off with the gate", error(&gated));
        let car = gated.inliers.iter().filter(|&&i| i < 80).count();
        assert!(car >= 75, "{car} of the car's 80 matches are inliers");
        assert!(error(&free) > 1.0, "without the gate the leap wins ({} m off): the test's premise", error(&free));
    }

    /// 200 points seen by pairs whose right images were taken `skew` of the frame interval
    /// after their left ones, while the rig moved by `motion` in each interval.
    fn skewed_scene(motion: &Isometry3<f64>, skew: Skew) -> Vec<(Observation, Observation)> {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let truth = Frames::new(&Camera { skew, ..CAMERA }, *motion);
        std::iter::repeat_with(|| {
            let point =
                Point3::new(rng.random_range(-10.0..10.0), rng.random_range(-2.0..2.0), rng.random_range(4.0..60.0));
            let before = truth.sight_before(&point).unwrap().observation;
            let mut now = truth.now(&point).unwrap();
            now.ul += rng.random_range(-0.25..0.25);
            now.ur += rng.random_range(-0.25..0.25);
            (before, now)
        })
        .take(200)
        .collect()
    }

    /// The correspondences of `observed` with their points placed by `camera` under `motion`.
    fn placed(observed: &[(Observation, Observation)], camera: &Camera, motion: Isometry3<f64>) -> Vec<Correspondence> {
        let expected = Frames::new(camera, motion);
        observed.iter().map(|(b, n)| Correspondence::new(&expected, *b, *n)).collect()
    }

    #[test]
    fn the_skew_of_unsynchronised_pairs_costs_no_accuracy_once_modelled() {
        // Right images 40% and 70% of a frame late while a car drives 0.3 m a frame (9 m/s at 30 fps).
        let (motion, skew) =
            (scaled(&car_like_motion(), 0.3), Skew { before: 0.4, previous_motion: None, now: RightNow::Along(0.7) });
        let observed = skewed_scene(&motion, skew);
        let estimator = ESTIMATOR;
        // The prediction VO starts from: the last frame's motion, 10% off.
        let prior = scaled(&motion, 0.9);
        let error_with = |camera: Camera| {
            let all = placed(&observed, &camera, prior);
            let found = estimator.estimate(&camera, &all, prior).unwrap();
            (found.transform * motion.inverse()).translation.vector.norm()
        };
        let (blind, aware) = (error_with(CAMERA), error_with(Camera { skew, ..CAMERA }));
        assert!(aware < 0.005, "translation error {aware} m with the skew modelled");
        assert!(aware * 10.0 < blind, "{aware} m modelled, {blind} m as if synchronised");
        // The current skew not known yet: its right image left out, the left one still pins the motion.
        let unseen = error_with(Camera { skew: Skew { now: RightNow::LeftOut, ..skew }, ..CAMERA });
        assert!(unseen < 0.01, "translation error {unseen} m without the current right image");
    }

    #[test]
    fn an_early_right_image_lies_along_the_motion_of_the_interval_it_was_taken_in() {
        // A walker's step after one turning otherwise (the gait); the previous pair's right
        // image 40% of a frame early, so taken within that earlier step.
        let motion = Isometry3::from_parts(
            Translation3::new(0.002, -0.003, -0.05),
            UnitQuaternion::from_euler_angles(0.004, 0.003, -0.002),
        );
        let previous =
            Isometry3::from_parts(motion.translation, UnitQuaternion::from_euler_angles(-0.004, -0.003, 0.002));
        let skew = Skew { before: -0.4, previous_motion: Some(previous), now: RightNow::Along(0.0) };
        let observed = skewed_scene(&motion, skew);
        let error_with = |skew: Skew| {
            let camera = Camera { skew, ..CAMERA };
            let found = ESTIMATOR.estimate(&camera, &placed(&observed, &camera, motion), motion).unwrap();
            (found.transform * motion.inverse()).translation.vector.norm()
        };
        let (own, this) = (error_with(skew), error_with(Skew { previous_motion: None, ..skew }));
        println!("translation error {own} m placed along its own step, {this} m along this one");
        assert!(own < 0.001 && own * 3.0 < this, "{own} m along its own step, {this} m along this one");
        // A late right image still lies along this frame's motion, whatever the one before.
        let late = Skew { before: 0.4, ..skew };
        assert_eq!(late.right_before(&motion), scaled(&motion, 0.4));
    }

    #[test]
    fn the_next_motion_places_the_right_image_the_estimate_left_out() {
        // A walker's step, and the next frame turning otherwise (the gait): the current right
        // image, 70% of a frame late, lies in the next interval.
        let motion = Isometry3::from_parts(
            Translation3::new(0.002, -0.003, -0.05),
            UnitQuaternion::from_euler_angles(0.004, 0.003, -0.002),
        );
        let next = Isometry3::from_parts(motion.translation, UnitQuaternion::from_euler_angles(-0.004, -0.003, 0.002));
        let right_now = scaled(&next, 0.7);
        let observed =
            skewed_scene(&motion, Skew { before: 0.4, previous_motion: None, now: RightNow::Placed(right_now) });
        let camera = Camera { skew: Skew { before: 0.4, previous_motion: None, now: RightNow::LeftOut }, ..CAMERA };
        let all = placed(&observed, &camera, motion);
        let found = ESTIMATOR.estimate(&camera, &all, motion).unwrap();
        let revise = |right_now| ESTIMATOR.revise(&camera, &all, &found.inliers, found.transform, right_now).unwrap();
        let error = |t: Isometry3<f64>| (t * motion.inverse()).translation.vector.norm();
        let (revised, misplaced) = (error(revise(right_now)), error(revise(scaled(&motion, 0.7))));
        assert!(revised < 0.001, "translation error {revised} m revised");
        // The right image counts: placed by this motion rather than the next, it pulls the motion off.
        assert!(misplaced > 3.0 * revised, "{misplaced} m misplaced, {revised} m placed by the next motion");
        // The next motion's turn 3 mrad off: its column shift is freed, so the revised turn
        // takes little of it.
        let turned_off =
            Isometry3::from_parts(next.translation, UnitQuaternion::from_euler_angles(0.0, 0.003, 0.0) * next.rotation);
        let placed_off = scaled(&turned_off, 0.7);
        let turn_error = |t: Isometry3<f64>| (t * motion.inverse()).rotation.angle();
        let freed = turn_error(revise(placed_off));
        let camera_off = Camera { skew: Skew { now: RightNow::Placed(placed_off), ..camera.skew }, ..camera };
        let held = refine_jointly(
            &camera_off,
            &all,
            &found.inliers,
            found.transform,
            6,
            ESTIMATOR.inlier_px,
            Freed::default(),
        );
        let held = turn_error(held.unwrap().transform);
        assert!(freed * 2.0 < held, "turn error {freed} rad with the shift freed, {held} rad held");
    }

    #[test]
    fn the_revision_adjusts_the_previous_pairs_skew_again() {
        // A car turning 0.7° a frame, the previous right image half a frame late and taken as
        // 3% of a frame (1 ms) later still: in a turn that shifts its columns alike.
        let motion = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, -0.27),
            UnitQuaternion::from_euler_angles(0.0, 0.7f64.to_radians(), 0.0),
        );
        let right_now = scaled(&motion, 0.6);
        let observed =
            skewed_scene(&motion, Skew { before: 0.5, previous_motion: None, now: RightNow::Placed(right_now) });
        let camera = Camera { skew: Skew { before: 0.53, previous_motion: None, now: RightNow::LeftOut }, ..CAMERA };
        let all = placed(&observed, &camera, motion);
        let found = ESTIMATOR.estimate(&camera, &all, motion).unwrap();
        let revised = |skew_before| {
            let estimator = Estimator { skew_before, ..ESTIMATOR };
            estimator.revise(&camera, &all, &found.inliers, found.transform, right_now).unwrap()
        };
        let error = |t: Isometry3<f64>| (t * motion.inverse()).translation.vector.norm();
        // What the rows said, as loosely as a vibrating rig's: 0.53 ± 0.05 of a frame.
        let (held, adjusted) = (error(revised(SkewFit::Held)), error(revised(SkewFit::Adjusted(0.53, 0.05 * 0.05))));
        assert!(adjusted * 2.0 < held, "translation error {adjusted} m adjusted again, {held} m held");
    }

    #[test]
    fn the_previous_pairs_skew_is_read_off_the_disparities() {
        // Right images 40% of a frame late while a car drives 0.3 m and turns 0.6° a frame; the
        // rows put the previous pair's skew at 30%, give or take 20%.
        let (motion, truth) =
            (scaled(&car_like_motion(), 0.3), Skew { before: 0.4, previous_motion: None, now: RightNow::Along(0.7) });
        let observed = skewed_scene(&motion, truth);
        let camera = Camera { skew: Skew { before: 0.3, previous_motion: None, now: RightNow::LeftOut }, ..CAMERA };
        let all = placed(&observed, &camera, motion);
        let estimator = |skew_before| Estimator { skew_before, ..ESTIMATOR };
        let translation_error = |found: &Motion| (found.transform * motion.inverse()).translation.vector.norm();
        let held = estimator(SkewFit::Held).estimate(&camera, &all, motion).unwrap();
        assert_eq!(held.skew_before, None);
        let (fraction, variance) = (0.3, 0.2 * 0.2);
        for fit in [SkewFit::Measured(fraction, variance), SkewFit::Adjusted(fraction, variance)] {
            let found = estimator(fit).estimate(&camera, &all, motion).unwrap();
            let (skew, variance) = found.skew_before.unwrap();
            assert!((skew - 0.4).abs() < 0.01 && variance.sqrt() < 0.01, "{fit:?}: skew {skew} ± {}", variance.sqrt());
            match fit {
                // Measured alongside, the motion is the held skew's.
                SkewFit::Measured(..) => assert_eq!(found.transform, held.transform),
                _ => assert!(
                    translation_error(&found) * 3.0 < translation_error(&held),
                    "{} m adjusted, {} m held",
                    translation_error(&found),
                    translation_error(&held)
                ),
            }
        }
    }

    #[test]
    fn points_near_infinity_do_not_lose_the_frame() {
        // A third of the points 1-5 km away: their disparity (0.1-0.4 px) is within the noise,
        // so the previous pair may even put them beyond infinity.
        let motion = scaled(&car_like_motion(), 0.3);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let all: Vec<Correspondence> = (0..150)
            .map(|i| {
                let far = i % 3 == 0;
                let z = if far { rng.random_range(1e3..5e3) } else { rng.random_range(4.0..60.0) };
                let point = Point3::new(rng.random_range(-0.3..0.3) * z, rng.random_range(-0.1..0.1) * z, z);
                let (mut before, mut now) =
                    (CAMERA.project(&point).unwrap(), CAMERA.project(&(motion * point)).unwrap());
                for o in [&mut before, &mut now] {
                    o.ul += rng.random_range(-0.25..0.25);
                    o.ur += rng.random_range(-0.25..0.25);
                }
                Correspondence::new(&Frames::new(&CAMERA, motion), before, now)
            })
            .collect();
        let chosen: Vec<usize> = (0..all.len()).collect();
        let adjusted = refine_jointly(&CAMERA, &all, &chosen, motion, 6, 2.0, Freed::default()).expect("a motion");
        let error = adjusted.transform * motion.inverse();
        assert!(error.translation.vector.norm() < 0.01, "translation error {} m", error.translation.vector.norm());
        assert!(error.rotation.angle() < 1e-3, "rotation error {}", error.rotation.angle());
    }

    #[test]
    fn the_left_images_tell_the_turn() {
        // A car's frame: 0.3 m on and 1.2° round, 40 points near and far, 5 of them mismatched.
        let motion = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, -0.3),
            UnitQuaternion::from_euler_angles(0.002, 1.2f64.to_radians(), 0.0),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let seen: Vec<(Point2<f64>, Point2<f64>)> = (0..40)
            .map(|i| {
                let z = rng.random_range(8.0..200.0);
                let point = Point3::new(rng.random_range(-0.5..0.5) * z, rng.random_range(-0.3..0.3) * z, z);
                let (before, mut now) = (CAMERA.project(&point).unwrap(), CAMERA.project(&(motion * point)).unwrap());
                if i < 5 {
                    now.ul += 30.0;
                }
                (Point2::new(before.ul, before.v), Point2::new(now.ul, now.v))
            })
            .collect();
        let turn = turn_between(&CAMERA, &seen).unwrap();
        let error = (turn * motion.rotation.inverse()).angle().to_degrees();
        assert!(error < 0.15, "{error}° off a 1.2° turn");
        assert_eq!(turn_between(&CAMERA, &seen[..2]), None);
    }

    #[test]
    fn a_wild_skew_gives_a_finite_motion_or_none() {
        // A driver's stamp seconds off: the skew is thousands of frame intervals.
        let observed = skewed_scene(
            &scaled(&car_like_motion(), 0.3),
            Skew { before: 0.4, previous_motion: None, now: RightNow::Along(0.7) },
        );
        let camera = Camera { skew: Skew { before: 3e3, previous_motion: None, now: RightNow::Along(-3e3) }, ..CAMERA };
        let all = placed(&observed, &camera, Isometry3::identity());
        let estimator = Estimator { measure_offset: true, ..ESTIMATOR };
        if let Some(found) = estimator.estimate(&camera, &all, Isometry3::identity()) {
            assert!(found.transform.to_homogeneous().iter().all(|v| v.is_finite()), "{}", found.transform);
        }
    }

    #[test]
    fn a_shifted_right_camera_triangulates_where_it_projects() {
        let shift = scaled(&car_like_motion(), 0.6);
        let p = Point3::new(1.5, -0.4, 12.0);
        let seen = CAMERA.project_pair(&p, &(shift * p)).unwrap();
        let back = CAMERA.triangulate_shifted(&seen, &shift);
        assert!((back - p).norm() < 1e-9, "{back}");
    }

    #[test]
    fn too_few_points_is_no_motion() {
        let all = scene(&Isometry3::identity(), 0);
        let estimator = Estimator { iterations: 10, ..ESTIMATOR };
        assert!(estimator.estimate(&CAMERA, &all[..2], Isometry3::identity()).is_none());
    }

    #[test]
    fn measures_the_disparity_offset_that_biases_the_scale() {
        // The right image sits 0.3 px right of the nominal geometry: every disparity is 0.3 px short.
        let truth = Camera { disparity_offset: 0.3, ..CAMERA };
        let motion = car_like_motion();
        let all = scene_through(&truth, &motion, 0);
        let estimator = Estimator { measure_offset: true, ..ESTIMATOR };
        let found = estimator.estimate(&CAMERA, &all, Isometry3::identity()).unwrap();
        let (offset, variance) = found.disparity_offset.unwrap();
        assert!(
            (offset - 0.3).abs() < 3.0 * variance.sqrt() && variance.sqrt() < 0.1,
            "{offset} ± {}",
            variance.sqrt()
        );
        // With the offset known, the distance comes out right.
        let known = Camera { disparity_offset: offset, ..CAMERA };
        let unmoved = Frames::new(&known, Isometry3::identity());
        let corrected: Vec<Correspondence> =
            all.iter().map(|c| Correspondence::new(&unmoved, c.before, c.now)).collect();
        let distance_error = |camera: &Camera, correspondences: &[Correspondence]| {
            let found = estimator.estimate(camera, correspondences, Isometry3::identity()).unwrap();
            (found.transform.translation.vector.norm() - motion.translation.vector.norm()).abs()
        };
        let (biased, fixed) = (distance_error(&CAMERA, &all), distance_error(&known, &corrected));
        assert!(fixed < biased / 2.0, "distance error {fixed} m with the offset, {biased} m without");
    }
}
