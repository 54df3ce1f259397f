//! OpenCV's bilinear remap with fixed-point maps, in Rust: `cv::remap` with
//! the `CV_16SC2` + `CV_16UC1` tables that `initUndistortRectifyMap` gives and
//! a constant black border, for gray images. The same integer arithmetic
//! gives the same pixels (the tests compare them with OpenCV's), in a quarter
//! of the time with AVX-512: OpenCV's takes about 5 ms for a 1280x720 gray
//! image on one core here, more than the rest of a pair's way to the matcher.

use std::ops::Range;

use opencv::core::{CV_16SC2, CV_16UC1, Mat, Vec2s};
use opencv::prelude::*;

use crate::block_match::GrayView;

/// Fraction bits of a map coordinate (OpenCV's `INTER_BITS`): 32 steps a pixel.
const FRACTION_BITS: u32 = 5;

/// Steps of a pixel in each direction.
const STEPS: u32 = 1 << FRACTION_BITS;

/// Bits of the weights. OpenCV scales them by 2^15, but each is a product of two
/// fractions of 32 steps, so 2^15 carries five zero bits: with its rounding half
/// added, the sum shifted by 15 equals the unscaled sum shifted by 10. (OpenCV's
/// table saturates the one weight of 2^15 to 2^15 - 1 and gives the lost unit to
/// the opposite corner, which moves the sum by under 2^8 and so never the result.)
const WEIGHT_BITS: u32 = 2 * FRACTION_BITS;

/// The four neighbours' weights at a `fraction` (its low bits across, its high bits
/// down): top left, top right, bottom left, bottom right, summing to `1 << WEIGHT_BITS`.
fn weights(fraction: u16) -> [u32; 4] {
    let (down, across) = (u32::from(fraction) / STEPS, u32::from(fraction) % STEPS);
    let (up, back) = (STEPS - down, STEPS - across);
    [up * back, up * across, down * back, down * across]
}

/// Rounds a weighted sum of pixels to a pixel.
fn rounded(sum: u32) -> u8 {
    ((sum + (1 << (WEIGHT_BITS - 1))) >> WEIGHT_BITS) as u8
}

/// A remap table: for every output pixel, the source pixel at or above and left
/// of where it samples, and the fraction of the way to the next ones.
pub(crate) struct BilinearMap {
    width: usize,
    height: usize,
    /// Source pixel (x, y) of each output pixel, row by row.
    whole: Vec<[i16; 2]>,
    /// Each output pixel's fraction ([`weights`]).
    fraction: Vec<u16>,
}

impl BilinearMap {
    /// Reads OpenCV's tables: `coordinates` `CV_16SC2`, `fractions` `CV_16UC1`, of one size.
    pub(crate) fn from_opencv(coordinates: &Mat, fractions: &Mat) -> opencv::Result<Self> {
        if coordinates.typ() != CV_16SC2 || fractions.typ() != CV_16UC1 || coordinates.size()? != fractions.size()? {
            let message = "expected CV_16SC2 and CV_16UC1 maps of one size";
            return Err(opencv::Error::new(opencv::core::StsBadArg, message));
        }
        let size = coordinates.size()?;
        let (width, height) = (size.width as usize, size.height as usize);
        // Whole tables, as `initUndistortRectifyMap` writes them (`data_typed` checks that).
        let whole = coordinates.data_typed::<Vec2s>()?.iter().map(|v| [v[0], v[1]]).collect();
        // OpenCV keeps the low bits only.
        let fraction = fractions.data_typed::<u16>()?.iter().map(|f| f & (STEPS * STEPS - 1) as u16).collect();
        Ok(Self { width, height, whole, fraction })
    }

    /// Samples `source` at every output pixel into `out` (packed rows). Neighbours
    /// outside the source count as black.
    pub(crate) fn apply(&self, source: GrayView<'_>, out: &mut [u8]) {
        assert_eq!(out.len(), self.width * self.height, "the output is the map's size");
        assert!(source.holds_its_rows(), "the source holds its rows");
        #[cfg(target_arch = "x86_64")]
        if avx512::runs(&source) {
            // SAFETY: the CPU has AVX-512 and the source fits its offsets (`runs`); the
            // output holds a byte for every pixel of the map (asserted above).
            unsafe { avx512::apply(self, &source, out) };
            return;
        }
        self.apply_to(0..self.whole.len(), source, out);
    }

    /// [`BilinearMap::apply`] to the output pixels `pixels` only, one at a time.
    fn apply_to(&self, pixels: Range<usize>, source: GrayView<'_>, out: &mut [u8]) {
        let value = |x: i32, y: i32| -> u32 {
            let inside = x >= 0 && y >= 0 && (x as usize) < source.width && (y as usize) < source.height;
            if inside { u32::from(source.data[y as usize * source.stride + x as usize]) } else { 0 }
        };
        let maps = self.whole[pixels.clone()].iter().zip(&self.fraction[pixels.clone()]);
        for ((&[x, y], &fraction), pixel) in maps.zip(&mut out[pixels]) {
            let (x, y, w) = (i32::from(x), i32::from(y), weights(fraction));
            *pixel = rounded(
                value(x, y) * w[0] + value(x + 1, y) * w[1] + value(x, y + 1) * w[2] + value(x + 1, y + 1) * w[3],
            );
        }
    }
}

/// Whether flow's remap is faster than OpenCV's on this CPU (it has the AVX-512
/// path; one pixel at a time is not) for `source`.
pub(crate) fn accelerated(source: &GrayView<'_>) -> bool {
    #[cfg(target_arch = "x86_64")]
    return avx512::runs(source);
    #[cfg(not(target_arch = "x86_64"))]
    return false;
}

/// Gray images sixteen pixels at a time. A rectification's sixteen
/// neighbouring pixels sample a source window under 64 pixels wide and two
/// rows tall: three 64-byte row loads and three byte permutes fetch every
/// pixel's neighbours above and below. Other windows take two gathers (which
/// cost several times as much here). The weights are computed from the
/// fractions, two to a 32-bit lane, for one multiply-add per row of neighbours.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{BilinearMap, FRACTION_BITS, GrayView, STEPS, WEIGHT_BITS};

    /// Whether this CPU runs [`apply`], and its 32-bit offsets reach all of `source`.
    pub(super) fn runs(source: &GrayView<'_>) -> bool {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512vbmi")
            && i32::try_from(source.data.len()).is_ok()
            && source.width >= 2
            && source.height >= 2
            && source.data.len() >= source.stride + 4
    }

    /// [`BilinearMap::apply`] of a `source` that [`runs`].
    ///
    /// # Safety
    /// The CPU has AVX-512F, BW and VBMI; `out` holds the map's pixels; `source`'s data
    /// holds its rows and fits in 32-bit offsets.
    #[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
    pub(super) unsafe fn apply(map: &BilinearMap, source: &GrayView<'_>, out: &mut [u8]) {
        let n = map.whole.len();
        // Gathers read four bytes from a pixel's offset and its offset a row on.
        let last_offset = (source.data.len() - source.stride - 4) as i32;
        let (last_x, last_y) =
            (_mm512_set1_epi32(source.width as i32 - 2), _mm512_set1_epi32(source.height as i32 - 2));
        let (stride, steps) = (_mm512_set1_epi32(source.stride as i32), _mm512_set1_epi32(STEPS as i32));
        let (low_fraction, round) = (_mm512_set1_epi32(STEPS as i32 - 1), _mm512_set1_epi32(1 << (WEIGHT_BITS - 1)));
        // Each 32-bit lane's first two bytes spread to 16-bit halves (indices within 128 bits).
        let pattern: [u8; 64] = std::array::from_fn(|b| match b % 4 {
            0 => (b % 16) as u8,
            2 => (b % 16 - 1) as u8,
            _ => 0x80,
        });
        // SAFETY: 64 bytes.
        let spread = unsafe { _mm512_loadu_si512(pattern.as_ptr().cast()) };
        let mut i = 0;
        while i + 16 <= n {
            // SAFETY: 16 coordinate pairs (64 bytes) and fractions (32 bytes) from `i`, within the map.
            let (xy, fraction) = unsafe {
                (
                    _mm512_loadu_si512(map.whole.as_ptr().add(i).cast()),
                    _mm512_cvtepu16_epi32(_mm256_loadu_si256(map.fraction.as_ptr().add(i).cast())),
                )
            };
            let x = _mm512_srai_epi32::<16>(_mm512_slli_epi32::<16>(xy));
            let y = _mm512_srai_epi32::<16>(xy);
            let offset = _mm512_add_epi32(_mm512_mullo_epi32(y, stride), x);
            // Unsigned: a negative coordinate is beyond every limit.
            let inside = _mm512_cmple_epu32_mask(x, last_x)
                & _mm512_cmple_epu32_mask(y, last_y)
                & _mm512_cmple_epu32_mask(offset, _mm512_set1_epi32(last_offset));
            if inside != u16::MAX {
                map.apply_to(i..i + 16, *source, out);
                i += 16;
                continue;
            }
            let (left, right) = (_mm512_reduce_min_epi32(x), _mm512_reduce_max_epi32(x));
            let (first, last) = (_mm512_reduce_min_epi32(y), _mm512_reduce_max_epi32(y));
            // Every lane is inside the source, so its coordinates are non-negative.
            let window_end = (last as usize + 1) * source.stride + left as usize + 64;
            let (top, bottom) = if right - left < 63 && last - first <= 1 && window_end <= source.data.len() {
                let row = |y: i32| {
                    // SAFETY: 64 bytes from (left, y), y at most `last + 1`: within the data (above).
                    unsafe {
                        _mm512_loadu_si512(source.data.as_ptr().add(y as usize * source.stride + left as usize).cast())
                    }
                };
                // Each lane's neighbour and the next, as the 16-bit halves of its 32 bits.
                let column = _mm512_sub_epi32(x, _mm512_set1_epi32(left));
                let index =
                    _mm512_or_si512(column, _mm512_slli_epi32::<16>(_mm512_add_epi32(column, _mm512_set1_epi32(1))));
                let pick = |row| _mm512_maskz_permutexvar_epi8(0x5555_5555_5555_5555, index, row);
                let (upper, middle, lower) = (pick(row(first)), pick(row(first + 1)), pick(row(last + 1)));
                let below_first = _mm512_cmpneq_epi32_mask(y, _mm512_set1_epi32(first));
                (
                    _mm512_mask_blend_epi32(below_first, upper, middle),
                    _mm512_mask_blend_epi32(below_first, middle, lower),
                )
            } else {
                // SAFETY: every lane's offset and the offset a row on leave four bytes of the data.
                let (top, bottom) = unsafe {
                    (
                        _mm512_i32gather_epi32::<1>(offset, source.data.as_ptr().cast()),
                        _mm512_i32gather_epi32::<1>(_mm512_add_epi32(offset, stride), source.data.as_ptr().cast()),
                    )
                };
                (_mm512_shuffle_epi8(top, spread), _mm512_shuffle_epi8(bottom, spread))
            };
            let across = _mm512_and_si512(fraction, low_fraction);
            let down = _mm512_srli_epi32::<FRACTION_BITS>(fraction);
            // (back, across) in 16-bit halves: times (up) and (down) it gives each row's pair.
            let columns = _mm512_or_si512(_mm512_sub_epi32(steps, across), _mm512_slli_epi32::<16>(across));
            let upper = _mm512_mullo_epi32(_mm512_sub_epi32(steps, down), columns);
            let lower = _mm512_mullo_epi32(down, columns);
            let sum = _mm512_add_epi32(_mm512_madd_epi16(top, upper), _mm512_madd_epi16(bottom, lower));
            let pixels = _mm512_cvtepi32_epi8(_mm512_srli_epi32::<WEIGHT_BITS>(_mm512_add_epi32(sum, round)));
            // SAFETY: 16 bytes of `out` from `i`, which holds a byte a map pixel.
            unsafe { _mm_storeu_si128(out.as_mut_ptr().add(i).cast(), pixels) };
            i += 16;
        }
        map.apply_to(i..n, *source, out);
    }
}

#[cfg(test)]
mod tests {
    use opencv::core::{BORDER_CONSTANT, CV_8UC1, Scalar, Size};
    use opencv::{calib3d, imgproc};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::calib::matrix;

    #[test]
    fn every_fraction_weighs_one_pixel_in_all() {
        assert!((0..1024).all(|f| weights(f).iter().sum::<u32>() == 1 << WEIGHT_BITS));
        // A 32nd of a pixel to the right: nearly all the top left, a 32nd of the top right.
        assert_eq!(weights(1), [992, 32, 0, 0]);
        // Half a pixel down: the top and bottom left alike.
        assert_eq!(weights(16 * 32), [512, 0, 512, 0]);
    }

    /// OpenCV's fixed-point tables undistorting a `width` x `height` image with radial
    /// distortion `k1`, rotated by `angle` rad about the optical axis and the vertical (a
    /// rectification), into an image `zoom` times as large: the corners sample outside.
    fn maps(width: i32, height: i32, k1: f64, angle: f64, zoom: f64) -> (Mat, Mat) {
        let (f, cu, cv) = (0.8 * f64::from(width), f64::from(width) / 2.0 - 0.3, f64::from(height) / 2.0 + 0.7);
        let camera = [f, 0.0, cu, 0.0, f, cv, 0.0, 0.0, 1.0];
        let (c, s) = (angle.cos(), angle.sin());
        let rotation = [c, -s * c, s * s, s, c * c, -c * s, 0.0, s, c];
        let projection = [f * zoom, 0.0, cu, 0.0, 0.0, f * zoom, cv, 0.0, 0.0, 0.0, 1.0, 0.0];
        let (mut coordinates, mut fractions) = (Mat::default(), Mat::default());
        calib3d::init_undistort_rectify_map(
            &matrix(&camera, 3).unwrap(),
            &matrix(&[k1, 0.02, 0.001, -0.0005, 0.0], 1).unwrap(),
            &matrix(&rotation, 3).unwrap(),
            &matrix(&projection, 3).unwrap(),
            Size::new(width, height),
            CV_16SC2,
            &mut coordinates,
            &mut fractions,
        )
        .unwrap();
        (coordinates, fractions)
    }

    #[test]
    fn remaps_as_opencv_does_pixel_for_pixel() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let cases = [(64, 48, -0.3, 0.05, 1.0), (1280, 720, -0.18, 0.02, 1.1), (333, 101, 0.25, -0.2, 0.7)];
        for (width, height, k1, angle, zoom) in cases {
            let (coordinates, fractions) = maps(width, height, k1, angle, zoom);
            let map = BilinearMap::from_opencv(&coordinates, &fractions).unwrap();
            // Packed rows, and rows padded past their pixels, as a camera's buffers can be.
            for padding in [0, 5] {
                let stride = width as usize + padding;
                let pixels: Vec<u8> = (0..stride * height as usize).map(|_| rng.random()).collect();
                let source = GrayView { data: &pixels, width: width as usize, height: height as usize, stride };
                let mut ours = vec![0; width as usize * height as usize];
                map.apply(source, &mut ours);
                let mut one_at_a_time = vec![0; ours.len()];
                map.apply_to(0..ours.len(), source, &mut one_at_a_time);

                let mut image = Mat::new_rows_cols_with_default(height, width, CV_8UC1, Scalar::all(0.0)).unwrap();
                for (y, packed) in image.data_bytes_mut().unwrap().chunks_exact_mut(width as usize).enumerate() {
                    packed.copy_from_slice(&pixels[y * stride..][..width as usize]);
                }
                let mut theirs = Mat::default();
                imgproc::remap(
                    &image,
                    &mut theirs,
                    &coordinates,
                    &fractions,
                    imgproc::INTER_LINEAR,
                    BORDER_CONSTANT,
                    Scalar::all(0.0),
                )
                .unwrap();
                let theirs = theirs.data_bytes().unwrap();
                for (name, pixels) in [("vectors", &ours), ("one at a time", &one_at_a_time)] {
                    let differing = pixels.iter().zip(theirs).filter(|(a, b)| a != b).count();
                    assert_eq!(differing, 0, "{width}x{height}, padding {padding}, {name}: {differing} pixels differ");
                }
                assert!(ours.contains(&0) && ours.iter().any(|&v| v > 200), "borders and pixels");
            }
        }
    }
}
