//! Features of a rectified stereo stream: FAST corners spread over a grid,
//! tracked into the next frame and across to the right image with
//! pyramidal Lucas-Kanade (flow's, OpenCV's to the bit, or OpenCV's), each
//! track checked both ways.

use std::sync::OnceLock;

use opencv::core::{KeyPoint, Mat, Point2f, Size, TermCriteria, TermCriteria_Type, ToInputArray, Vector};
use opencv::prelude::*;
use opencv::{features2d, video};

use super::lucas_kanade::{self, Criteria, Gradient, Level};
use crate::cv::gray_buffer;
use crate::stereo::Engine;

/// The lowest FAST threshold texture-poor images fall back to, gray levels:
/// below it, corners are mostly image noise.
const LEAST_FAST_THRESHOLD: i32 = 3;

/// Lucas-Kanade's iterations per level and the step it stops at, px.
const ITERATIONS: i32 = 30;
const EPSILON_PX: f64 = 0.01;
/// The smallest mean eigenvalue of a trackable patch's gradient matrix (OpenCV's default).
const MIN_EIGENVALUE: f64 = 1e-4;

/// How features are found and followed.
#[derive(Debug, Clone, Copy)]
pub struct TrackerConfig {
    /// FAST corner threshold (gray levels).
    pub fast_threshold: i32,
    /// Features wanted over the image: the grid's cells are sized for it.
    pub max_features: usize,
    /// Features kept per cell.
    pub per_bucket: usize,
    /// Lucas-Kanade window side, px.
    pub window_px: i32,
    /// Pyramid levels above the image.
    pub levels: i32,
    /// Largest forward-backward disagreement of a track, px.
    pub check_px: f32,
    /// Whose Lucas-Kanade runs: flow's where the CPU has its vector path, else OpenCV's.
    pub engine: Engine,
    /// Threads flow's Lucas-Kanade splits the points across.
    pub threads: usize,
}

/// An image pyramid for Lucas-Kanade, kept for the next frame, with the
/// gradients flow's Lucas-Kanade computes once the image is tracked from.
pub struct Pyramid {
    /// For OpenCV's Lucas-Kanade.
    levels: Vector<Mat>,
    /// The same levels (shared buffers, padding and all), to borrow pixels
    /// from: a Vector's Mats come out by value, and `Mat::clone` would copy
    /// the pixels without their padding, so this is the Vector's shallow copy.
    mats: Vec<Mat>,
    gradients: OnceLock<Vec<Gradient>>,
}

impl Pyramid {
    /// The levels' pixels, each padded by `pad`.
    fn views(&self, pad: usize) -> opencv::Result<Vec<Level<'_>>> {
        let bad = |e: String| opencv::Error::new(opencv::core::StsBadArg, e);
        self.mats
            .iter()
            .map(|mat| {
                let (cols, rows, step) = (mat.cols() as usize, mat.rows() as usize, mat.step1(0)?);
                let (data, origin) = gray_buffer(mat).map_err(|e| bad(e.to_string()))?;
                Level::new(data, origin, step, (cols, rows), pad)
                    .ok_or_else(|| bad(format!("a pyramid level padded by less than {pad} px")))
            })
            .collect()
    }

    /// [`TrackerConfig::flow`] from this pyramid by flow's Lucas-Kanade.
    fn flow_natively(
        &self,
        to: &Pyramid,
        config: &TrackerConfig,
        points: &[Point2f],
        guesses: &mut [Point2f],
    ) -> opencv::Result<Vec<bool>> {
        let window = config.window_px as usize;
        let levels = (config.levels + 1) as usize;
        let (from_levels, to_levels) = (self.views(window)?, to.views(window)?);
        let gradients = self.gradients.get_or_init(|| from_levels.iter().map(Gradient::of).collect());
        let criteria = Criteria {
            window,
            max_iterations: ITERATIONS as usize,
            epsilon: EPSILON_PX,
            min_eigenvalue: MIN_EIGENVALUE as f32,
        };
        let starts: Vec<[f32; 2]> = points.iter().map(|p| [p.x, p.y]).collect();
        let mut next: Vec<[f32; 2]> = guesses.iter().map(|p| [p.x, p.y]).collect();
        let mut found = vec![false; points.len()];
        let (from_levels, to_levels) =
            (&from_levels[..levels.min(from_levels.len())], &to_levels[..levels.min(to_levels.len())]);
        lucas_kanade::track(
            (from_levels, gradients),
            to_levels,
            criteria,
            &starts,
            &mut next,
            &mut found,
            config.threads,
        )
        .map_err(|e| opencv::Error::new(opencv::core::StsBadArg, e.to_string()))?;
        for (guess, [x, y]) in guesses.iter_mut().zip(next) {
            *guess = Point2f::new(x, y);
        }
        Ok(found)
    }
}

impl TrackerConfig {
    /// Builds the pyramid of a gray image.
    pub fn pyramid(&self, image: &(impl ToInputArray + MatTraitConst)) -> opencv::Result<Pyramid> {
        let mut levels = Vector::<Mat>::new();
        let size = Size::new(self.window_px, self.window_px);
        video::build_optical_flow_pyramid(
            image,
            &mut levels,
            size,
            self.levels,
            false,
            opencv::core::BORDER_REFLECT_101,
            opencv::core::BORDER_CONSTANT,
            false,
        )?;
        let mats = levels.to_vec();
        Ok(Pyramid { levels, mats, gradients: OnceLock::new() })
    }

    /// Moves `guesses` to where `points` of `from` went in `to`; whether each was found.
    fn flow(
        &self,
        from: &Pyramid,
        to: &Pyramid,
        points: &[Point2f],
        guesses: &mut [Point2f],
    ) -> opencv::Result<Vec<bool>> {
        if self.engine == Engine::Native && lucas_kanade::accelerated() {
            return from.flow_natively(to, self, points, guesses);
        }
        let (mut status, mut error) = (Vector::<u8>::new(), Vector::<f32>::new());
        let criteria =
            TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, ITERATIONS, EPSILON_PX)?;
        let mut next: Vector<Point2f> = guesses.iter().copied().collect();
        video::calc_optical_flow_pyr_lk(
            &from.levels,
            &to.levels,
            &points.iter().copied().collect::<Vector<Point2f>>(),
            &mut next,
            &mut status,
            &mut error,
            Size::new(self.window_px, self.window_px),
            self.levels,
            criteria,
            video::OPTFLOW_USE_INITIAL_FLOW,
            MIN_EIGENVALUE,
        )?;
        for (guess, found) in guesses.iter_mut().zip(next.iter()) {
            *guess = found;
        }
        Ok(status.iter().map(|s| s != 0).collect())
    }

    /// Tracks `points` from one image to another, starting at `guesses`;
    /// with `check`, a track counts only when tracking it back lands within
    /// `check_px` of where it started.
    pub fn track(
        &self,
        from: &Pyramid,
        to: &Pyramid,
        points: &[Point2f],
        guesses: &[Point2f],
        check: bool,
    ) -> opencv::Result<Vec<Option<Point2f>>> {
        let check = check && self.check_px > 0.0;
        // OpenCV rejects an empty point list.
        if points.is_empty() {
            return Ok(Vec::new());
        }
        let mut forward = guesses.to_vec();
        let found = self.flow(from, to, points, &mut forward)?;
        let mut back = points.to_vec();
        let returned = if check { self.flow(to, from, &forward, &mut back)? } else { found.clone() };
        Ok((0..points.len())
            .map(|i| {
                let (p, f, b) = (points[i], forward[i], back[i]);
                let agrees = !check || ((p.x - b.x).powi(2) + (p.y - b.y).powi(2)).sqrt() < self.check_px;
                (found[i] && returned[i] && agrees).then_some(f)
            })
            .collect())
    }

    /// The grid's cell side for `max_features` over a `width` x `height` image.
    pub fn cell_px(&self, width: u32, height: u32) -> u32 {
        let area = width as f64 * height as f64 * self.per_bucket as f64 / self.max_features.max(1) as f64;
        (area.sqrt().round() as u32).max(4)
    }

    /// New FAST corners, the strongest per grid cell, in cells holding fewer
    /// than `per_bucket` of the `existing` points; none within a window of the
    /// border. Texture-poor images (grass to the horizon, a blank wall) have
    /// few corners above the threshold: while fewer than a quarter of
    /// `max_features` would be tracked, the threshold is halved (down to 3),
    /// since weak corners track better than none.
    pub fn detect(
        &self,
        image: &(impl ToInputArray + MatTraitConst),
        existing: &[Point2f],
    ) -> opencv::Result<Vec<Point2f>> {
        let mut threshold = self.fast_threshold;
        loop {
            let found = self.corners(image, existing, threshold)?;
            if (existing.len() + found.len()) * 2 >= self.max_features || threshold <= LEAST_FAST_THRESHOLD {
                return Ok(found);
            }
            threshold = (threshold / 2).max(LEAST_FAST_THRESHOLD);
        }
    }

    /// [`TrackerConfig::detect`] at one FAST threshold.
    fn corners(
        &self,
        image: &(impl ToInputArray + MatTraitConst),
        existing: &[Point2f],
        threshold: i32,
    ) -> opencv::Result<Vec<Point2f>> {
        let (width, height) = (image.cols() as u32, image.rows() as u32);
        let cell = self.cell_px(width, height);
        let (cols, rows) = (width.div_ceil(cell) as usize, height.div_ceil(cell) as usize);
        let index = |p: &Point2f| (p.y as u32 / cell) as usize * cols + (p.x as u32 / cell) as usize;
        let mut filled = vec![0usize; cols * rows];
        for p in existing {
            if let Some(count) = filled.get_mut(index(p)) {
                *count += 1;
            }
        }
        let mut keypoints = Vector::<KeyPoint>::new();
        features2d::fast(image, &mut keypoints, threshold, true)?;
        let margin = self.window_px as f32;
        let mut candidates: Vec<(f32, Point2f)> = keypoints
            .iter()
            .map(|k| (k.response(), k.pt()))
            .filter(|(_, p)| {
                p.x >= margin && p.y >= margin && p.x < width as f32 - margin && p.y < height as f32 - margin
            })
            .collect();
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
        let mut found = Vec::new();
        for (_, p) in candidates {
            let count = &mut filled[index(&p)];
            if *count < self.per_bucket {
                *count += 1;
                found.push(p);
            }
        }
        Ok(found)
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// Smoothed noise, and the same scene moved by a small rotation and shift.
    fn scene(seed: u64, (width, height): (i32, i32)) -> (Mat, Mat) {
        use opencv::core::{BORDER_REFLECT_101, Point2f as P};
        use opencv::imgproc;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise: Vec<u8> = (0..width * height).map(|_| rng.random_range(0..=255u8)).collect();
        let noise = Mat::from_slice(&noise).unwrap().reshape(1, height).unwrap().try_clone().unwrap();
        let mut first = Mat::default();
        imgproc::gaussian_blur_def(&noise, &mut first, Size::new(3, 3), 0.6).unwrap();
        let turn = imgproc::get_rotation_matrix_2d(P::new(width as f32 / 2.0, height as f32 / 3.0), 2.0, 1.01).unwrap();
        let mut turn = turn;
        *turn.at_2d_mut::<f64>(0, 2).unwrap() += 3.7;
        *turn.at_2d_mut::<f64>(1, 2).unwrap() -= 1.3;
        let mut second = Mat::default();
        imgproc::warp_affine(
            &first,
            &mut second,
            &turn,
            first.size().unwrap(),
            imgproc::INTER_LINEAR,
            BORDER_REFLECT_101,
            opencv::core::Scalar::default(),
        )
        .unwrap();
        (first, second)
    }

    #[test]
    fn flows_lucas_kanade_as_opencv_does_to_the_bit() {
        if !lucas_kanade::accelerated() {
            eprintln!("skipped: this CPU has no AVX2, so vo.stereo runs OpenCV's Lucas-Kanade");
            return;
        }
        // Windows with a tail past the 8-pixel blocks, none, and only a tail; one to four levels.
        for (window_px, levels, size) in
            [(11, 3, (320, 240)), (16, 2, (203, 157)), (21, 1, (160, 120)), (7, 0, (99, 64))]
        {
            let (first, second) = scene(window_px as u64, size);
            let config = |engine| TrackerConfig {
                fast_threshold: 20,
                max_features: 400,
                per_bucket: 2,
                window_px,
                levels,
                check_px: 0.5,
                engine,
                threads: 2,
            };
            let native = config(Engine::Native);
            let (from, to) = (native.pyramid(&first).unwrap(), native.pyramid(&second).unwrap());
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let (w, h) = (size.0 as f32, size.1 as f32);
            // Corners, and anywhere: on the border, off the image, guesses far off.
            let mut points = native.detect(&first, &[]).unwrap();
            points.extend(
                (0..200).map(|_| Point2f::new(rng.random_range(-15.0..w + 15.0), rng.random_range(-15.0..h + 15.0))),
            );
            points.extend([Point2f::new(0.0, 0.0), Point2f::new(w - 1.0, h - 1.0), Point2f::new(f32::NAN, 3.0)]);
            let guesses: Vec<Point2f> = points
                .iter()
                .map(|p| Point2f::new(p.x + rng.random_range(-6.0..6.0), p.y + rng.random_range(-6.0..6.0)))
                .collect();
            let (mut ours, mut theirs) = (guesses.clone(), guesses.clone());
            let found = native.flow(&from, &to, &points, &mut ours).unwrap();
            let expected = config(Engine::Opencv).flow(&from, &to, &points, &mut theirs).unwrap();
            let tracked = expected.iter().filter(|&&f| f).count();
            assert!(tracked * 3 > points.len(), "window {window_px}: only {tracked} of {} tracked", points.len());
            for i in 0..points.len() {
                let bits = |p: Point2f| (p.x.to_bits(), p.y.to_bits());
                assert_eq!(
                    (found[i], bits(ours[i])),
                    (expected[i], bits(theirs[i])),
                    "window {window_px}, levels {levels}, point {i} at {:?} from {:?}: ours {:?}, OpenCV's {:?}",
                    points[i],
                    guesses[i],
                    ours[i],
                    theirs[i],
                );
            }
        }
    }

    #[test]
    fn a_texture_poor_image_still_gives_corners() {
        // Faint texture: under 12 gray levels of contrast, below FAST's usual threshold.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let pixels: Vec<u8> = (0..640 * 360).map(|_| 128 + rng.random_range(0..12u8)).collect();
        let image = Mat::from_slice(&pixels).unwrap().reshape(1, 360).unwrap().try_clone().unwrap();
        let config = TrackerConfig {
            fast_threshold: 12,
            max_features: 400,
            per_bucket: 2,
            window_px: 11,
            levels: 3,
            check_px: 0.5,
            engine: Engine::Native,
            threads: 1,
        };
        let mut at_threshold = Vector::<KeyPoint>::new();
        features2d::fast(&image, &mut at_threshold, config.fast_threshold, true).unwrap();
        assert!(at_threshold.is_empty(), "{} corners at 12", at_threshold.len());
        let found = config.detect(&image, &[]).unwrap();
        assert!(found.len() * 2 >= config.max_features, "{} corners", found.len());
    }
}
