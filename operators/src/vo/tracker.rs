//! Features of a rectified stereo stream: FAST corners spread over a grid,
//! tracked into the next frame and across to the right image with
//! pyramidal Lucas-Kanade (OpenCV), each track checked both ways.

use opencv::core::{KeyPoint, Mat, Point2f, Size, TermCriteria, TermCriteria_Type, ToInputArray, Vector};
use opencv::prelude::*;
use opencv::{features2d, video};

/// The lowest FAST threshold texture-poor images fall back to, gray levels:
/// below it, corners are mostly image noise.
const LEAST_FAST_THRESHOLD: i32 = 3;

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
}

/// An image pyramid for Lucas-Kanade, kept for the next frame.
pub struct Pyramid(Vector<Mat>);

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
        Ok(Pyramid(levels))
    }

    fn flow(
        &self,
        from: &Pyramid,
        to: &Pyramid,
        points: &Vector<Point2f>,
        guesses: &mut Vector<Point2f>,
    ) -> opencv::Result<Vec<bool>> {
        let (mut status, mut error) = (Vector::<u8>::new(), Vector::<f32>::new());
        let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 30, 0.01)?;
        video::calc_optical_flow_pyr_lk(
            &from.0,
            &to.0,
            points,
            guesses,
            &mut status,
            &mut error,
            Size::new(self.window_px, self.window_px),
            self.levels,
            criteria,
            video::OPTFLOW_USE_INITIAL_FLOW,
            1e-4,
        )?;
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
        let start: Vector<Point2f> = points.iter().copied().collect();
        let mut forward: Vector<Point2f> = guesses.iter().copied().collect();
        let found = self.flow(from, to, &start, &mut forward)?;
        let mut back = start.clone();
        let returned = if check { self.flow(to, from, &forward, &mut back)? } else { found.clone() };
        Ok((0..points.len())
            .map(|i| {
                let (p, f, b) = (start.get(i).ok()?, forward.get(i).ok()?, back.get(i).ok()?);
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
        };
        let mut at_threshold = Vector::<KeyPoint>::new();
        features2d::fast(&image, &mut at_threshold, config.fast_threshold, true).unwrap();
        assert!(at_threshold.is_empty(), "{} corners at 12", at_threshold.len());
        let found = config.detect(&image, &[]).unwrap();
        assert!(found.len() * 2 >= config.max_features, "{} corners", found.len());
    }
}
