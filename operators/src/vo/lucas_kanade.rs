//! Pyramidal Lucas-Kanade optical flow for gray images: OpenCV 4.6's
//! `calcOpticalFlowPyrLK`, point for point and bit for bit, in less time.
//!
//! It reads the pyramids OpenCV builds (`buildOpticalFlowPyramid`: each level
//! padded by the window, borders reflected) and computes each level's Scharr
//! gradients once per image ([`Gradient`]), where OpenCV computes them again
//! in every call: VO tracks from the current left image twice a frame, and the
//! previous left image's gradients are last frame's. The arithmetic is
//! OpenCV's: patches interpolated with 14-bit fixed-point weights, integer
//! products, and float sums added in the order OpenCV's 128-bit vector code
//! adds them. Each of its four lanes takes a pixel and the one four to its
//! right, block of eight after block of eight, and the pixels past the last
//! whole block go one at a time into a scalar sum. Float addition does not
//! reassociate, so that order is what keeps the points identical.

/// Fixed-point bits of the bilinear weights.
const WEIGHT_BITS: i32 = 14;
/// Patch values keep 5 fractional bits: 32 × gray level.
const PATCH_SHIFT: i32 = WEIGHT_BITS - 5;
/// The sums are scaled back by 2^-20: (32 × 32) for the patch times the derivative's 2^10 range.
const SUM_SCALE: f32 = 1.0 / (1 << 20) as f32;
/// Pixels per vector block in OpenCV's loops.
const BLOCK: usize = 8;

/// One pyramid level: `cols` x `rows` gray pixels inside a buffer that holds
/// `pad` more on every side, as OpenCV's pyramids do.
#[derive(Debug, Clone, Copy)]
pub struct Level<'a> {
    data: &'a [u8],
    origin: usize,
    step: usize,
    cols: usize,
    rows: usize,
    pad: usize,
}

impl<'a> Level<'a> {
    /// The level whose pixel (0, 0) is `data[origin]`, rows `step` bytes apart;
    /// None unless `data` holds the level and `pad` pixels around it.
    pub fn new(data: &'a [u8], origin: usize, step: usize, (cols, rows): (usize, usize), pad: usize) -> Option<Self> {
        let first = origin.checked_sub(pad * step + pad)?;
        let last = origin + (rows + pad).checked_sub(1)? * step + cols + pad;
        (step >= cols + 2 * pad && first <= last && last <= data.len()).then_some(Self {
            data,
            origin,
            step,
            cols,
            rows,
            pad,
        })
    }

    fn row(&self, y: usize) -> &'a [u8] {
        &self.data[self.origin + y * self.step..][..self.cols]
    }

    /// The buffer index of pixel (x, y), which may lie in the padding.
    fn index(&self, x: isize, y: isize) -> usize {
        (self.origin as isize + y * self.step as isize + x) as usize
    }
}

/// A level's Scharr gradients (x, y interleaved, 16 × the gray step at most),
/// zero outside the image, as `calcOpticalFlowPyrLK` pads them.
#[derive(Debug)]
pub struct Gradient {
    data: Vec<i16>,
    origin: usize,
    step: usize,
    size: (usize, usize),
}

impl Gradient {
    /// The gradients of `level`, with borders reflected as OpenCV's
    /// `calcScharrDeriv` reflects them (101).
    pub fn of(level: &Level) -> Self {
        let (cols, rows, pad) = (level.cols, level.rows, level.pad);
        let step = (cols + 2 * pad) * 2;
        let origin = pad * step + pad * 2;
        let mut data = vec![0i16; step * (rows + 2 * pad)];
        // Vertical sums with one reflected column on each side.
        let (mut smooth, mut rise) = (vec![0i16; cols + 2], vec![0i16; cols + 2]);
        let reflect = |i: usize, n: usize| if n > 1 { i } else { 0 };
        for y in 0..rows {
            let above = if y > 0 { y - 1 } else { reflect(1, rows) };
            let below = if y + 1 < rows { y + 1 } else { reflect(rows.saturating_sub(2), rows) };
            let (r0, r1, r2) = (level.row(above), level.row(y), level.row(below));
            for x in 0..cols {
                let (a, b, c) = (r0[x] as i16, r1[x] as i16, r2[x] as i16);
                smooth[x + 1] = (a + c) * 3 + b * 10;
                rise[x + 1] = c - a;
            }
            let (first, last) = (reflect(1, cols), reflect(cols.saturating_sub(2), cols));
            smooth[0] = smooth[first + 1];
            smooth[cols + 1] = smooth[last + 1];
            rise[0] = rise[first + 1];
            rise[cols + 1] = rise[last + 1];
            let out = &mut data[origin + y * step..][..cols * 2];
            for (x, pair) in out.chunks_exact_mut(2).enumerate() {
                pair[0] = smooth[x + 2] - smooth[x];
                pair[1] = (rise[x + 2] + rise[x]) * 3 + rise[x + 1] * 10;
            }
        }
        Self { data, origin, step, size: (cols, rows) }
    }

    fn index(&self, x: isize, y: isize) -> usize {
        (self.origin as isize + y * self.step as isize + 2 * x) as usize
    }
}

/// Pyramids [`track`] cannot follow points between.
#[derive(Debug, thiserror::Error)]
pub enum LevelsError {
    /// The window reads up to its side past the image.
    #[error("a pyramid level is padded by {pad} px, less than the {window} px window")]
    Unpadded { pad: usize, window: usize },
    /// The images (or the gradients) differ in size.
    #[error("level {0} of the pyramids (or its gradients) differ in size")]
    Sizes(usize),
}

/// When to stop iterating, and when a patch is too flat to track.
#[derive(Debug, Clone, Copy)]
pub struct Criteria {
    /// Window side, px.
    pub window: usize,
    /// Iterations per level (OpenCV clamps them to 0..=100).
    pub max_iterations: usize,
    /// Stop once a step is this short, px (OpenCV clamps it to 0..=10).
    pub epsilon: f64,
    /// Smallest mean eigenvalue of a patch's gradient matrix.
    pub min_eigenvalue: f32,
}

/// Whether this CPU runs the vector path, the one faster than OpenCV's.
pub fn accelerated() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Tracks `points` from the image of `from` (its levels and their gradients)
/// into the image of `to`, starting from `next` (OpenCV's `OPTFLOW_USE_INITIAL_FLOW`),
/// coarsest level first; leaves where each went in `next` and whether it was
/// found in `found`. Points are split across `threads`. The levels must be
/// padded by the window, as OpenCV pads its pyramids.
pub fn track(
    (from, gradients): (&[Level], &[Gradient]),
    to: &[Level],
    criteria: Criteria,
    points: &[[f32; 2]],
    next: &mut [[f32; 2]],
    found: &mut [bool],
    threads: usize,
) -> Result<(), LevelsError> {
    let levels = from.len().min(to.len()).min(gradients.len());
    if levels == 0 {
        found.fill(false);
        return Ok(());
    }
    // The window reads up to its side past the image (OpenCV asserts the same).
    let unpadded = from[..levels].iter().chain(&to[..levels]).find(|l| l.pad < criteria.window);
    if let Some(level) = unpadded {
        return Err(LevelsError::Unpadded { pad: level.pad, window: criteria.window });
    }
    let same =
        |((a, b), g): ((&Level, &Level), &Gradient)| (a.cols, a.rows) == (b.cols, b.rows) && g.size == (a.cols, a.rows);
    if let Some(level) = from.iter().zip(to).zip(gradients).position(|l| !same(l)) {
        return Err(LevelsError::Sizes(level));
    }
    let tracker = Tracker {
        from: &from[..levels],
        gradients: &gradients[..levels],
        to: &to[..levels],
        window: criteria.window,
        max_iterations: criteria.max_iterations.min(100),
        epsilon2: criteria.epsilon.clamp(0.0, 10.0).powi(2),
        min_eigenvalue: criteria.min_eigenvalue,
        vector: accelerated(),
    };
    // Each point's levels depend on that point alone, so points can go in any
    // order and chunks of them run apart. Top to bottom, neighbouring windows
    // share the rows they read, which then come from the cache.
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| points[a][1].total_cmp(&points[b][1]).then(points[a][0].total_cmp(&points[b][0])));
    let sorted: Vec<[f32; 2]> = order.iter().map(|&i| points[i]).collect();
    let mut sorted_next: Vec<[f32; 2]> = order.iter().map(|&i| next[i]).collect();
    let mut sorted_found = vec![false; points.len()];
    let chunk = points.len().div_ceil(threads.max(1)).max(64);
    let mut chunks = sorted.chunks(chunk).zip(sorted_next.chunks_mut(chunk)).zip(sorted_found.chunks_mut(chunk));
    let first = chunks.next();
    std::thread::scope(|scope| {
        for ((points, next), found) in chunks {
            let tracker = &tracker;
            scope.spawn(move || tracker.run(points, next, found));
        }
        // The calling thread takes a chunk itself: with one thread, none is started.
        if let Some(((points, next), found)) = first {
            tracker.run(points, next, found);
        }
    });
    for (k, &i) in order.iter().enumerate() {
        (next[i], found[i]) = (sorted_next[k], sorted_found[k]);
    }
    Ok(())
}

struct Tracker<'a> {
    from: &'a [Level<'a>],
    gradients: &'a [Gradient],
    to: &'a [Level<'a>],
    window: usize,
    max_iterations: usize,
    epsilon2: f64,
    min_eigenvalue: f32,
    vector: bool,
}

/// The window's top-left pixel and bilinear weights at a point.
#[derive(Debug, Clone, Copy)]
struct Sample {
    x: isize,
    y: isize,
    weights: [i32; 4],
}

impl Sample {
    /// The window whose top-left corner is at `corner` (sub-pixel); None when
    /// it is further than a window outside a `cols` x `rows` image.
    fn at([x, y]: [f32; 2], window: usize, (cols, rows): (usize, usize)) -> Option<Self> {
        let w = window as f32;
        // floor(x) ≥ −w exactly when x ≥ −w, and floor(x) < cols when x < cols.
        // NaN fails these too, as it does in OpenCV (whose floor of NaN is INT_MIN).
        if !(x >= -w && x < cols as f32 && y >= -w && y < rows as f32) {
            return None;
        }
        let (fx, fy) = (floor(x), floor(y));
        let (a, b) = (x - fx as f32, y - fy as f32);
        let unit = (1 << WEIGHT_BITS) as f32;
        let w00 = round((1.0 - a) * (1.0 - b) * unit);
        let w01 = round(a * (1.0 - b) * unit);
        let w10 = round((1.0 - a) * b * unit);
        let w11 = (1 << WEIGHT_BITS) - w00 - w01 - w10;
        Some(Self { x: fx as isize, y: fy as isize, weights: [w00, w01, w10, w11] })
    }

    fn blend(&self, [p00, p01, p10, p11]: [i32; 4], shift: i32) -> i32 {
        let [w00, w01, w10, w11] = self.weights;
        (p00 * w00 + p01 * w01 + p10 * w10 + p11 * w11 + (1 << (shift - 1))) >> shift
    }
}

/// `v.floor()` for |v| < 2^31, without the library call x86-64's baseline
/// (no SSE4.1 rounding) makes of it.
fn floor(v: f32) -> i32 {
    let truncated = v as i32;
    truncated - i32::from(truncated as f32 > v)
}

/// `v.round_ties_even()` for 0 ≤ v < 2^23: adding 2^23 leaves no fraction
/// bits, so the sum rounds to the nearest integer, ties to even.
fn round(v: f32) -> i32 {
    const UNIT: f32 = (1 << 23) as f32;
    ((v + UNIT) - UNIT) as i32
}

/// The first image's window at a point: values (32 × gray) and gradients,
/// rows `stride` apart (whole blocks, zero past the window).
struct Patch {
    stride: usize,
    values: Vec<i32>,
    dx: Vec<i32>,
    dy: Vec<i32>,
}

/// A patch's gradient matrix [[a11, a12], [a12, a22]].
struct Hessian {
    a11: f32,
    a12: f32,
    a22: f32,
}

/// Float lanes as OpenCV's 128-bit loops fill them, with the scalar sum of the pixels past them.
#[derive(Default, Clone, Copy)]
struct LaneSum {
    lanes: [f32; 4],
    rest: f32,
}

impl LaneSum {
    /// OpenCV's `v_reduce_sum` after the lanes: (l0 + l2) + (l1 + l3), added to the rest.
    fn total(&self) -> f32 {
        let [l0, l1, l2, l3] = self.lanes;
        self.rest + ((l0 + l2) + (l1 + l3))
    }
}

impl Patch {
    fn new(window: usize) -> Self {
        let stride = window.div_ceil(BLOCK) * BLOCK;
        let cells = stride * window;
        Self { stride, values: vec![0; cells], dx: vec![0; cells], dy: vec![0; cells] }
    }

    /// Fills the patch from `image` and `gradient` at `at` and sums its gradient matrix.
    fn fill(&mut self, image: &Level, gradient: &Gradient, at: Sample, window: usize, vector: bool) -> Hessian {
        #[cfg(target_arch = "x86_64")]
        if vector {
            let (right, below) = (at.x + (window.div_ceil(BLOCK) * BLOCK) as isize, at.y + window as isize);
            if image.index(right, below) < image.data.len() && gradient.index(right, below) + 1 < gradient.data.len() {
                // SAFETY: AVX2 was detected (`vector`), and the furthest bytes read are in both buffers.
                return unsafe { self.fill_avx2(image, gradient, at, window) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = vector;
        let blocks = window / BLOCK;
        let (mut a11, mut a12, mut a22) = (LaneSum::default(), LaneSum::default(), LaneSum::default());
        for y in 0..window {
            let top = image.index(at.x, at.y + y as isize);
            let (above, below) = (&image.data[top..], &image.data[top + image.step..]);
            let top = gradient.index(at.x, at.y + y as isize);
            let (upper, lower) = (&gradient.data[top..], &gradient.data[top + gradient.step..]);
            let row = y * self.stride;
            for x in 0..window {
                let pixels = [above[x], above[x + 1], below[x], below[x + 1]].map(i32::from);
                self.values[row + x] = at.blend(pixels, PATCH_SHIFT);
                for (axis, out) in [&mut self.dx, &mut self.dy].into_iter().enumerate() {
                    let (i, j) = (2 * x + axis, 2 * x + 2 + axis);
                    let slopes = [upper[i], upper[j], lower[i], lower[j]].map(i32::from);
                    out[row + x] = at.blend(slopes, WEIGHT_BITS);
                }
            }
            for x in 0..window {
                let (gx, gy) = (self.dx[row + x], self.dy[row + x]);
                // The products are exact in f32 (under 2^24), as OpenCV's multiply-add takes them.
                if x < blocks * BLOCK {
                    let lane = x % 4;
                    a11.lanes[lane] += (gx * gx) as f32;
                    a12.lanes[lane] += (gx * gy) as f32;
                    a22.lanes[lane] += (gy * gy) as f32;
                } else {
                    a11.rest += (gx * gx) as f32;
                    a12.rest += (gx * gy) as f32;
                    a22.rest += (gy * gy) as f32;
                }
            }
        }
        Hessian { a11: a11.total() * SUM_SCALE, a12: a12.total() * SUM_SCALE, a22: a22.total() * SUM_SCALE }
    }

    /// Σ (J − I)·∇I over the window, with J sampled from `image` at `at`.
    fn mismatch(&self, image: &Level, at: Sample, window: usize, vector: bool) -> [f32; 2] {
        #[cfg(target_arch = "x86_64")]
        if vector {
            let last = image.index(at.x + (window.div_ceil(BLOCK) * BLOCK) as isize, at.y + window as isize);
            if last < image.data.len() {
                // SAFETY: AVX2 was detected (`vector`), and the furthest byte read is `last`.
                return unsafe { self.mismatch_avx2(image, at, window) };
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = vector;
        let blocks = window / BLOCK;
        let (mut bx, mut by) = (LaneSum::default(), LaneSum::default());
        for y in 0..window {
            let top = image.index(at.x, at.y + y as isize);
            let (above, below) = (&image.data[top..], &image.data[top + image.step..]);
            let row = y * self.stride;
            let diff = |x: usize| {
                let pixels = [above[x], above[x + 1], below[x], below[x + 1]].map(i32::from);
                at.blend(pixels, PATCH_SHIFT) - self.values[row + x]
            };
            for block in 0..blocks {
                for lane in 0..4 {
                    // Integer pairs: a pixel and the one four to its right.
                    let (x0, x1) = (block * BLOCK + lane, block * BLOCK + lane + 4);
                    let (d0, d1) = (diff(x0), diff(x1));
                    bx.lanes[lane] += (d0 * self.dx[row + x0] + d1 * self.dx[row + x1]) as f32;
                    by.lanes[lane] += (d0 * self.dy[row + x0] + d1 * self.dy[row + x1]) as f32;
                }
            }
            for x in blocks * BLOCK..window {
                let d = diff(x);
                bx.rest += (d * self.dx[row + x]) as f32;
                by.rest += (d * self.dy[row + x]) as f32;
            }
        }
        // OpenCV's lanes hold x and y sums alternately; the x lanes it adds are these.
        [bx.total(), by.total()].map(|b| b * SUM_SCALE)
    }

    /// [`Patch::fill`] with 8 pixels to a vector.
    ///
    /// # Safety
    /// The CPU has AVX2, and `image` and `gradient` hold every pixel up to the
    /// one `window` rows below and a whole number of blocks right of `at`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn fill_avx2(&mut self, image: &Level, gradient: &Gradient, at: Sample, window: usize) -> Hessian {
        use std::arch::x86_64::*;
        let [w00, w01, w10, w11] = at.weights;
        let upper = _mm256_set1_epi32((w00 & 0xffff) | (w01 << 16));
        let lower = _mm256_set1_epi32((w10 & 0xffff) | (w11 << 16));
        let round_value = _mm256_set1_epi32(1 << (PATCH_SHIFT - 1));
        let round_slope = _mm256_set1_epi32(1 << (WEIGHT_BITS - 1));
        let (blocks, chunks) = (window / BLOCK, window.div_ceil(BLOCK));
        let mut lanes = [_mm_setzero_ps(); 3];
        let mut rest = [0f32; 3];
        let (pixels, slopes) = (image.data.as_ptr(), gradient.data.as_ptr());
        for y in 0..window {
            let top = image.index(at.x, at.y + y as isize);
            let upper_slopes = gradient.index(at.x, at.y + y as isize);
            let row = y * self.stride;
            for chunk in 0..chunks {
                let x = chunk * BLOCK;
                // SAFETY: the caller vouches for both buffers.
                let (above, below, [gx_above, gy_above], [gx_below, gy_below]) = unsafe {
                    (
                        pairs(pixels.add(top + x)),
                        pairs(pixels.add(top + image.step + x)),
                        slope_pairs(slopes.add(upper_slopes + 2 * x)),
                        slope_pairs(slopes.add(upper_slopes + gradient.step + 2 * x)),
                    )
                };
                let blend = |a: __m256i, b: __m256i, round: __m256i, shift: i32| {
                    let sum = _mm256_add_epi32(
                        _mm256_add_epi32(_mm256_madd_epi16(a, upper), round),
                        _mm256_madd_epi16(b, lower),
                    );
                    _mm256_sra_epi32(sum, _mm_cvtsi32_si128(shift))
                };
                let values = blend(above, below, round_value, PATCH_SHIFT);
                let gx = blend(gx_above, gx_below, round_slope, WEIGHT_BITS);
                let gy = blend(gy_above, gy_below, round_slope, WEIGHT_BITS);
                // SAFETY: the patch rows hold `chunks` blocks.
                unsafe {
                    _mm256_storeu_si256(self.values.as_mut_ptr().add(row + x) as *mut __m256i, values);
                    _mm256_storeu_si256(self.dx.as_mut_ptr().add(row + x) as *mut __m256i, gx);
                    _mm256_storeu_si256(self.dy.as_mut_ptr().add(row + x) as *mut __m256i, gy);
                }
                let (fx, fy) = (_mm256_cvtepi32_ps(gx), _mm256_cvtepi32_ps(gy));
                // Exact products (under 2^24), as OpenCV's multiply-add takes them.
                let products = [_mm256_mul_ps(fx, fx), _mm256_mul_ps(fx, fy), _mm256_mul_ps(fy, fy)];
                for (sum, (lanes, rest)) in products.into_iter().zip(lanes.iter_mut().zip(&mut rest)) {
                    if chunk < blocks {
                        // A pixel, then the one four to its right.
                        *lanes = _mm_add_ps(*lanes, _mm256_castps256_ps128(sum));
                        *lanes = _mm_add_ps(*lanes, _mm256_extractf128_ps(sum, 1));
                    } else {
                        let mut tail = [0f32; BLOCK];
                        // SAFETY: the array holds the eight lanes.
                        unsafe { _mm256_storeu_ps(tail.as_mut_ptr(), sum) };
                        for value in &tail[..window - x] {
                            *rest += value;
                        }
                    }
                }
            }
        }
        let [a11, a12, a22] = std::array::from_fn(|i| {
            let mut sum = LaneSum { lanes: [0.0; 4], rest: rest[i] };
            // SAFETY: the array holds the four lanes.
            unsafe { _mm_storeu_ps(sum.lanes.as_mut_ptr(), lanes[i]) };
            sum.total() * SUM_SCALE
        });
        Hessian { a11, a12, a22 }
    }

    /// [`Patch::mismatch`] with 8 pixels to a vector.
    ///
    /// # Safety
    /// The CPU has AVX2, and `image.data` holds every byte up to the one
    /// `window` rows below and a whole number of blocks right of `at`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn mismatch_avx2(&self, image: &Level, at: Sample, window: usize) -> [f32; 2] {
        use std::arch::x86_64::*;
        let [w00, w01, w10, w11] = at.weights;
        let upper = _mm256_set1_epi32((w00 & 0xffff) | (w01 << 16));
        let lower = _mm256_set1_epi32((w10 & 0xffff) | (w11 << 16));
        let round = _mm256_set1_epi32(1 << (PATCH_SHIFT - 1));
        let (blocks, chunks) = (window / BLOCK, window.div_ceil(BLOCK));
        let (mut lanes_x, mut lanes_y) = (_mm_setzero_ps(), _mm_setzero_ps());
        let (mut rest_x, mut rest_y) = (0f32, 0f32);
        let base = image.data.as_ptr();
        for y in 0..window {
            let top = image.index(at.x, at.y + y as isize);
            let row = y * self.stride;
            for chunk in 0..chunks {
                let x = chunk * BLOCK;
                // SAFETY: the caller vouches for the image bytes; the patch rows hold `chunks` blocks.
                let (above, below, values, dx, dy) = unsafe {
                    (
                        pairs(base.add(top + x)),
                        pairs(base.add(top + image.step + x)),
                        _mm256_loadu_si256(self.values.as_ptr().add(row + x) as *const __m256i),
                        _mm256_loadu_si256(self.dx.as_ptr().add(row + x) as *const __m256i),
                        _mm256_loadu_si256(self.dy.as_ptr().add(row + x) as *const __m256i),
                    )
                };
                let blended = _mm256_add_epi32(
                    _mm256_add_epi32(_mm256_madd_epi16(above, upper), round),
                    _mm256_madd_epi16(below, lower),
                );
                let diff = _mm256_sub_epi32(_mm256_srai_epi32(blended, PATCH_SHIFT), values);
                let (px, py) = (_mm256_mullo_epi32(diff, dx), _mm256_mullo_epi32(diff, dy));
                if chunk < blocks {
                    lanes_x = _mm_add_ps(lanes_x, fold(px));
                    lanes_y = _mm_add_ps(lanes_y, fold(py));
                } else {
                    let (mut fx, mut fy) = ([0f32; BLOCK], [0f32; BLOCK]);
                    // SAFETY: each array holds the eight lanes.
                    unsafe {
                        _mm256_storeu_ps(fx.as_mut_ptr(), _mm256_cvtepi32_ps(px));
                        _mm256_storeu_ps(fy.as_mut_ptr(), _mm256_cvtepi32_ps(py));
                    }
                    for k in 0..window - x {
                        rest_x += fx[k];
                        rest_y += fy[k];
                    }
                }
            }
        }
        let (mut lx, mut ly) = ([0f32; 4], [0f32; 4]);
        // SAFETY: each array holds the four lanes.
        unsafe {
            _mm_storeu_ps(lx.as_mut_ptr(), lanes_x);
            _mm_storeu_ps(ly.as_mut_ptr(), lanes_y);
        }
        let sums = [LaneSum { lanes: lx, rest: rest_x }, LaneSum { lanes: ly, rest: rest_y }];
        sums.map(|s| s.total() * SUM_SCALE)
    }
}

/// Eight pixels from `at` and their right neighbours, as (p, p') 16-bit pairs.
///
/// # Safety
/// The CPU has AVX2, and 9 bytes from `at` can be read.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn pairs(at: *const u8) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    // SAFETY: the caller's 9 bytes.
    let (here, right) =
        unsafe { (_mm_loadl_epi64(at as *const __m128i), _mm_loadl_epi64(at.add(1) as *const __m128i)) };
    let (here, right) = (_mm256_cvtepu8_epi32(here), _mm256_cvtepu8_epi32(right));
    _mm256_or_si256(here, _mm256_slli_epi32(right, 16))
}

/// Eight pixels' gradients from `at` (interleaved x, y) with their right
/// neighbours', as (g, g') 16-bit pairs: x's, then y's.
///
/// # Safety
/// The CPU has AVX2, and 18 values from `at` can be read.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn slope_pairs(at: *const i16) -> [std::arch::x86_64::__m256i; 2] {
    use std::arch::x86_64::*;
    // SAFETY: the caller's 18 values.
    let (here, right) =
        unsafe { (_mm256_loadu_si256(at as *const __m256i), _mm256_loadu_si256(at.add(2) as *const __m256i)) };
    // Each 32-bit lane holds a pixel's (x, y); keep one axis of this pixel low and of the next high.
    let x = _mm256_blend_epi16(here, _mm256_slli_epi32(right, 16), 0b1010_1010);
    let y = _mm256_blend_epi16(_mm256_srli_epi32(here, 16), right, 0b1010_1010);
    [x, y]
}

/// OpenCV's integer lanes of a block: each pixel's product plus the product four to its right, as floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn fold(products: std::arch::x86_64::__m256i) -> std::arch::x86_64::__m128 {
    use std::arch::x86_64::*;
    _mm_cvtepi32_ps(_mm_add_epi32(_mm256_castsi256_si128(products), _mm256_extracti128_si256(products, 1)))
}

impl Tracker<'_> {
    fn run(&self, points: &[[f32; 2]], next: &mut [[f32; 2]], found: &mut [bool]) {
        found.fill(true);
        let mut patch = Patch::new(self.window);
        let top = self.from.len() - 1;
        for level in (0..self.from.len()).rev() {
            let scale = 1.0 / (1u32 << level) as f32;
            for k in 0..points.len() {
                if let Some(ahead) = points.get(k + 1) {
                    let guess =
                        if level == top { next[k + 1].map(|v| v * scale) } else { next[k + 1].map(|v| v * 2.0) };
                    self.prefetch(level, ahead.map(|v| v * scale), guess);
                }
                let start = points[k].map(|v| v * scale);
                next[k] = if level == top { next[k].map(|v| v * scale) } else { next[k].map(|v| v * 2.0) };
                let ok = self.follow(level, start, &mut next[k], &mut patch);
                if level == 0 && !ok {
                    found[k] = false;
                }
            }
        }
    }

    /// Asks the cache for the rows the next point's windows will read, while
    /// this one's are computed: scattered windows otherwise wait on memory.
    fn prefetch(&self, level: usize, start: [f32; 2], guess: [f32; 2]) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
            let (from, to, gradient) = (&self.from[level], &self.to[level], &self.gradients[level]);
            let (half, window) = ((self.window - 1) as f32 * 0.5, self.window);
            let corner =
                |p: [f32; 2], level: &Level| Sample::at([p[0] - half, p[1] - half], window, (level.cols, level.rows));
            let rows = 0..=window as isize;
            let fetch = |base: *const i8, at: usize| {
                // SAFETY: prefetching never faults; wrapping_add keeps the addresses mere numbers.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(at)) }
            };
            if let Some(at) = corner(start, from) {
                for y in rows.clone() {
                    let (pixels, slopes) = (from.index(at.x, at.y + y), gradient.index(at.x, at.y + y));
                    fetch(from.data.as_ptr().cast(), pixels);
                    fetch(from.data.as_ptr().cast(), pixels + window);
                    fetch(gradient.data.as_ptr().cast(), 2 * slopes);
                    fetch(gradient.data.as_ptr().cast(), 2 * (slopes + 2 * window) + 3);
                }
            }
            if let Some(at) = corner(guess, to) {
                for y in rows {
                    let pixels = to.index(at.x, at.y + y);
                    fetch(to.data.as_ptr().cast(), pixels);
                    fetch(to.data.as_ptr().cast(), pixels + window);
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (level, start, guess);
    }

    /// One level of one point: moves `next` toward where the patch at `start`
    /// went; false when it was lost (left the image or too flat).
    fn follow(&self, level: usize, start: [f32; 2], next: &mut [f32; 2], patch: &mut Patch) -> bool {
        let (from, to, window) = (&self.from[level], &self.to[level], self.window);
        let half = (window - 1) as f32 * 0.5;
        let Some(at) = Sample::at([start[0] - half, start[1] - half], window, (from.cols, from.rows)) else {
            return false;
        };
        let Hessian { a11, a12, a22 } = patch.fill(from, &self.gradients[level], at, window, self.vector);
        let det = a11 * a22 - a12 * a12;
        let spread = ((a11 - a22) * (a11 - a22) + 4.0 * a12 * a12).sqrt();
        let min_eigenvalue = (a22 + a11 - spread) / (2 * window * window) as f32;
        if min_eigenvalue < self.min_eigenvalue || det < f32::EPSILON {
            return false;
        }
        let inverse = 1.0 / det;
        let mut corner = [next[0] - half, next[1] - half];
        let mut previous = [0f32; 2];
        for iteration in 0..self.max_iterations {
            let Some(at) = Sample::at(corner, window, (to.cols, to.rows)) else {
                return false;
            };
            let [b1, b2] = patch.mismatch(to, at, window, self.vector);
            let delta = [(a12 * b2 - a22 * b1) * inverse, (a12 * b1 - a11 * b2) * inverse];
            corner = [corner[0] + delta[0], corner[1] + delta[1]];
            *next = [corner[0] + half, corner[1] + half];
            if (delta[0] as f64).powi(2) + (delta[1] as f64).powi(2) <= self.epsilon2 {
                break;
            }
            // Oscillating between two places: settle half way.
            let back = |i: usize| ((delta[i] + previous[i]).abs() as f64) < 0.01;
            if iteration > 0 && back(0) && back(1) {
                *next = [next[0] - delta[0] * 0.5, next[1] - delta[1] * 0.5];
                break;
            }
            previous = delta;
        }
        // OpenCV checks the last place once more where it measures the error.
        level > 0 || Sample::at([next[0] - half, next[1] - half], window, (to.cols, to.rows)).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CRITERIA: Criteria = Criteria { window: 5, max_iterations: 30, epsilon: 0.01, min_eigenvalue: 1e-4 };

    /// A `cols` x `rows` image padded by `pad`, its pixels a ramp with some texture.
    fn padded(cols: usize, rows: usize, pad: usize) -> Vec<u8> {
        let step = cols + 2 * pad;
        (0..step * (rows + 2 * pad))
            .map(|i| ((i % step) * 7 + (i / step) * 13) as u8 ^ (i as u8).rotate_left(3))
            .collect()
    }

    #[test]
    fn a_level_without_its_padding_is_refused() {
        let data = padded(20, 10, 3);
        let step = 26;
        assert!(Level::new(&data, 3 * step + 3, step, (20, 10), 3).is_some());
        // Asking for more padding than the buffer holds, above or below.
        assert!(Level::new(&data, 3 * step + 3, step, (20, 10), 4).is_none());
        assert!(Level::new(&data, 3 * step + 3, step, (20, 11), 3).is_none());
        assert!(Level::new(&data, 3 * step + 3, 20, (20, 10), 3).is_none());
    }

    #[test]
    fn levels_padded_by_less_than_the_window_are_an_error() {
        let data = padded(20, 10, 3);
        let level = Level::new(&data, 3 * 26 + 3, 26, (20, 10), 3).unwrap();
        let gradient = Gradient::of(&level);
        let (mut next, mut found) = (vec![[10.0, 5.0]], vec![true]);
        let tracked = track((&[level], &[gradient]), &[level], CRITERIA, &[[10.0, 5.0]], &mut next, &mut found, 1);
        assert!(matches!(tracked, Err(LevelsError::Unpadded { pad: 3, window: 5 })), "{tracked:?}");
        // No levels at all: nothing is found.
        track((&[], &[]), &[], CRITERIA, &[[10.0, 5.0]], &mut next, &mut found, 1).unwrap();
        assert_eq!(found, [false]);
    }

    #[test]
    fn a_point_tracked_into_its_own_image_stays_put() {
        let data = padded(40, 30, 6);
        let level = Level::new(&data, 6 * 52 + 6, 52, (40, 30), 6).unwrap();
        let gradient = Gradient::of(&level);
        let points = [[20.0, 15.0], [f32::NAN, 2.0], [-30.0, 4.0]];
        let (mut next, mut found) = (points.to_vec(), vec![false; 3]);
        track((&[level], &[gradient]), &[level], CRITERIA, &points, &mut next, &mut found, 2).unwrap();
        assert_eq!(found, [true, false, false]);
        assert!((next[0][0] - 20.0).abs() < 1e-3 && (next[0][1] - 15.0).abs() < 1e-3, "{:?}", next[0]);
    }

    #[test]
    fn floor_and_round_are_the_library_s() {
        for v in [-11.0f32, -10.5, -0.25, -0.0, 0.0, 0.5, 1.5, 2.5, 3.75, 1279.999, 16383.5, 16384.0] {
            assert_eq!(floor(v), v.floor() as i32, "floor {v}");
            if v >= 0.0 {
                assert_eq!(round(v), v.round_ties_even() as i32, "round {v}");
            }
        }
    }
}
