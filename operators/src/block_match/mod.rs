//! A native StereoBM: OpenCV's block matcher (Konolige's SAD search, as in
//! OpenCV 4's `stereobm.cpp`) with the same integer arithmetic, so that every
//! output pixel equals OpenCV's.
//!
//! Two searches compute it. Where the CPU has AVX-512, [`avx512`] keeps
//! OpenCV's layout (one lane per disparity, 64 to a register of bytes) and
//! reduces across the lanes at every pixel. Everywhere else the portable
//! [`search`] sweeps each row once per disparity with one lane per *column*,
//! so that nothing is reduced across lanes and the same code fills 16-bit
//! lanes of any width (SSE, AVX2, NEON).
//!
//! Pure Rust, no OpenCV: the `stereo.bm` operator chooses between this and
//! OpenCV's with its `engine` parameter.

#[cfg(target_arch = "x86_64")]
mod avx512;
mod prefilter;
mod search;
mod speckle;

use std::ops::Range;

use thiserror::Error;

/// StereoBM's prefilter.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum PreFilter {
    /// Normalised response (PREFILTER_NORMALIZED_RESPONSE).
    NormalizedResponse,
    /// Horizontal Sobel (PREFILTER_XSOBEL), OpenCV's default.
    #[default]
    Xsobel,
}

/// The block matcher's parameters, with OpenCV's names and meanings.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockMatchParams {
    /// Smallest disparity searched.
    pub min_disparity: i32,
    /// Disparity search range, a positive multiple of 16.
    pub num_disparities: i32,
    /// Matched block side, odd, 5 to 255.
    pub block_size: i32,
    /// Prefilter.
    pub pre_filter: PreFilter,
    /// Prefilter window (normalised response only), odd, 5 to 255.
    pub pre_filter_size: i32,
    /// Prefilter output clip, 1 to 63.
    pub pre_filter_cap: i32,
    /// Minimum texture in a block for a match.
    pub texture_threshold: i32,
    /// Margin, percent, by which the best match must beat every other but its neighbours.
    pub uniqueness_ratio: i32,
    /// Largest speckle region (px) treated as noise; 0 disables speckle filtering.
    pub speckle_window_size: i32,
    /// Largest disparity variation (in 1/16 px) within a connected component.
    pub speckle_range: i32,
    /// Valid region of the left image [x, y, width, height] (all 0: whole image).
    pub roi1: [i32; 4],
    /// Valid region of the right image.
    pub roi2: [i32; 4],
}

/// Parameters or images the matcher cannot work with (OpenCV's own checks).
#[derive(Debug, Error, PartialEq)]
pub enum BlockMatchError {
    /// A parameter outside its range; names the parameter.
    #[error("`{name}` {rule}, got {value}")]
    Param {
        /// The parameter's name (the operator's spelling).
        name: &'static str,
        /// What it must be.
        rule: &'static str,
        /// What it was.
        value: i32,
    },
    /// The block does not fit in the image.
    #[error("`block_size` {block} must be smaller than the image's width and height ({width}x{height})")]
    BlockTooLarge {
        /// The block side.
        block: i32,
        /// Image width.
        width: usize,
        /// Image height.
        height: usize,
    },
    /// The images differ in size or their buffers are too short.
    #[error("the images must have the same size and hold their pixels ({0})")]
    Images(String),
}

/// An 8-bit gray image borrowed from its owner.
#[derive(Debug, Clone, Copy)]
pub struct GrayView<'a> {
    /// Rows of `stride` bytes, the first `width` of each used.
    pub data: &'a [u8],
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bytes from one row to the next.
    pub stride: usize,
}

impl GrayView<'_> {
    /// Whether `data` holds all its rows.
    pub fn holds_its_rows(&self) -> bool {
        self.stride >= self.width && self.data.len() >= (self.height.max(1) - 1) * self.stride + self.width
    }

    fn row(&self, y: usize) -> &[u8] {
        &self.data[y * self.stride..y * self.stride + self.width]
    }
}

impl BlockMatchParams {
    /// OpenCV's parameter checks, made before any image arrives.
    pub fn check(&self) -> Result<(), BlockMatchError> {
        let param = |name, rule, value| Err(BlockMatchError::Param { name, rule, value });
        let odd_in = |v: i32| (5..=255).contains(&v) && v % 2 == 1;
        if !odd_in(self.block_size) {
            return param("block_size", "must be odd and within 5..=255", self.block_size);
        }
        if !odd_in(self.pre_filter_size) {
            return param("pre_filter_size", "must be odd and within 5..=255", self.pre_filter_size);
        }
        if !(1..=63).contains(&self.pre_filter_cap) {
            return param("pre_filter_cap", "must be within 1..=63", self.pre_filter_cap);
        }
        if self.num_disparities <= 0 || self.num_disparities % 16 != 0 {
            return param("num_disparities", "must be a positive multiple of 16", self.num_disparities);
        }
        if self.texture_threshold < 0 {
            return param("texture_threshold", "must not be negative", self.texture_threshold);
        }
        if self.uniqueness_ratio < 0 {
            return param("uniqueness_ratio", "must not be negative", self.uniqueness_ratio);
        }
        // Beyond these, sums and disparities would leave the arithmetic's range.
        if self.min_disparity.unsigned_abs() > 1 << 14 || self.num_disparities > 1 << 14 {
            return param("min_disparity", "must be within ±16384", self.min_disparity);
        }
        Ok(())
    }

    /// The value of a pixel without a disparity: (min_disparity − 1) × 16.
    pub fn invalid(&self) -> i16 {
        ((self.min_disparity - 1) * 16) as i16
    }

    /// The pixels that get a disparity: OpenCV's valid disparity ROI (from
    /// `roi1`/`roi2`, each clipped to the image) within the columns its search
    /// covers, as (columns, rows); `None` when no pixel does. Everything
    /// outside is [`invalid`](Self::invalid).
    pub fn searched(&self, width: usize, height: usize) -> Option<(Range<usize>, Range<usize>)> {
        let (w, h) = (width as i64, height as i64);
        let clip = |r: [i32; 4]| {
            let [x, y, rw, rh] = r.map(i64::from);
            if rw * rh <= 0 {
                return (0, 0, w, h);
            }
            let (x0, y0) = (x.clamp(0, w), y.clamp(0, h));
            (x0, y0, (x + rw).clamp(0, w), (y + rh).clamp(0, h))
        };
        let (l, r) = (clip(self.roi1), clip(self.roi2));
        let half = i64::from(self.block_size / 2);
        let (min_d, max_d) = (i64::from(self.min_disparity), i64::from(self.min_disparity + self.num_disparities - 1));
        // OpenCV 4.6's getValidDisparityROI (later versions also subtract the minimum from x1)...
        let (mut x0, mut x1) = (l.0.max(r.0 + max_d) + half, l.2.min(r.2) - half);
        let (y0, y1) = (l.1.max(r.1) + half, l.3.min(r.3) - half);
        // ...and the columns its search loop visits.
        let ndisp = i64::from(self.num_disparities);
        let lofs = (ndisp - 1 + min_d).max(0);
        let rofs = -(ndisp - 1 + min_d).min(0);
        x0 = x0.max(lofs);
        x1 = x1.min(w - rofs - ndisp + 1 + lofs).min(w);
        (x0 < x1 && y0 < y1).then_some((x0 as usize..x1 as usize, y0 as usize..y1 as usize))
    }
}

/// A block matcher: [`compute`](Self::compute) turns a rectified gray pair
/// into OpenCV's 16-bit fixed-point disparity map (× 16). Holds its buffers
/// from one pair to the next.
#[derive(Debug)]
pub struct BlockMatcher {
    params: BlockMatchParams,
    threads: usize,
    portable: bool,
    filtered: [Vec<u8>; 2],
}

impl BlockMatcher {
    /// A matcher with checked parameters, splitting each image into `threads`
    /// row bands computed in parallel (1: on the calling thread only).
    pub fn new(params: BlockMatchParams, threads: usize) -> Result<Self, BlockMatchError> {
        params.check()?;
        Ok(Self { params, threads: threads.max(1), portable: false, filtered: [Vec::new(), Vec::new()] })
    }

    /// Keeps to the portable search even where this CPU has a faster one
    /// (AVX-512), to compare the two: their results are the same.
    pub fn portable(mut self) -> Self {
        self.portable = true;
        self
    }

    /// The parameters.
    pub fn params(&self) -> &BlockMatchParams {
        &self.params
    }

    /// Fills `disparity` (width × height, row-major) with the disparity of
    /// every left pixel, [`BlockMatchParams::invalid`] where there is none.
    pub fn compute(&mut self, left: GrayView, right: GrayView, disparity: &mut [i16]) -> Result<(), BlockMatchError> {
        let (width, height) = (left.width, left.height);
        if (right.width, right.height) != (width, height) || !left.holds_its_rows() || !right.holds_its_rows() {
            return Err(BlockMatchError::Images(format!(
                "left {width}x{height}, right {}x{}, disparity of {} pixels",
                right.width,
                right.height,
                disparity.len()
            )));
        }
        if disparity.len() != width * height {
            return Err(BlockMatchError::Images(format!(
                "disparity of {} pixels for {width}x{height}",
                disparity.len()
            )));
        }
        let block = self.params.block_size;
        if block as usize >= width.min(height) {
            return Err(BlockMatchError::BlockTooLarge { block, width, height });
        }
        let invalid = self.params.invalid();
        let Some((columns, rows)) = self.params.searched(width, height) else {
            disparity.fill(invalid);
            return Ok(());
        };
        // The search writes every searched pixel: only the rest is filled here.
        disparity[..rows.start * width].fill(invalid);
        disparity[rows.end * width..].fill(invalid);
        for row in disparity[rows.start * width..rows.end * width].chunks_exact_mut(width) {
            row[..columns.start].fill(invalid);
            row[columns.end..].fill(invalid);
        }

        let [fl, fr] = &mut self.filtered;
        // Padded rows: the search reads whole vectors past the last column.
        let stride = width + search::ROW_PADDING;
        let cap = self.params.pre_filter_cap;
        for (view, out) in [(&left, &mut *fl), (&right, &mut *fr)] {
            // The prefilters write every row's `width` pixels; the padding past
            // them is read only by search lanes whose results are discarded.
            if out.len() != height * stride {
                out.clear();
                out.resize(height * stride, cap as u8);
            }
            match self.params.pre_filter {
                PreFilter::Xsobel => prefilter::xsobel(view, cap as u8, out, stride),
                PreFilter::NormalizedResponse => {
                    prefilter::normalized(view, self.params.pre_filter_size as usize, cap, out, stride)
                }
            }
        }
        let images = search::Filtered { left: fl, right: fr, width, stride };
        search::run(&self.params, &images, columns, rows, (self.threads, self.portable), disparity);

        if self.params.speckle_window_size > 0 && self.params.speckle_range >= 0 {
            let size = self.params.speckle_window_size as usize;
            speckle::filter(disparity, width, invalid, size, self.params.speckle_range);
        }
        Ok(())
    }
}
