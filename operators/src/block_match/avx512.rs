//! The search in AVX-512BW, in OpenCV's own layout: one lane per disparity.
//!
//! A pixel's 64 disparities fit one register of bytes, so a window column's
//! absolute differences for all of them take three instructions, and the
//! entering row's less the leaving row's fits the same bytes (both lie
//! within the prefilter's 0..=126). Widened to 16 bits, that change moves the
//! column's sums down a row; the window then slides along the row, adding
//! the entering column's sums and subtracting the leaving one's. The best
//! cost is found across the lanes (`phminposuw` finishes the reduction), its
//! lane by comparing them all with it, and the uniqueness test from the
//! lowest and highest lanes within the threshold. Nothing is kept per column
//! but the window columns' sums.
//!
//! The portable search has one lane per column instead, and pays for it in
//! the window's sums along the lanes. The same layout in these intrinsics
//! ran at 1.5× OpenCV's speed; this one pays a reduction per pixel instead
//! and runs at about 3× (`cargo bench --bench stereo`). The arithmetic is
//! the portable search's (the same costs, ties and [`Verdict`]), so the
//! disparities are the same.

use std::arch::x86_64::{
    __m512i, _mm_cvtsi128_si32, _mm_min_epu16, _mm_minpos_epu16, _mm256_castsi256_si128, _mm256_extracti128_si256,
    _mm256_min_epu16, _mm512_add_epi16, _mm512_broadcastw_epi16, _mm512_castsi512_si256, _mm512_cmpeq_epi16_mask,
    _mm512_cmple_epu16_mask, _mm512_cvtepi8_epi16, _mm512_cvtepu8_epi16, _mm512_extracti64x4_epi64, _mm512_loadu_si512,
    _mm512_max_epu8, _mm512_min_epu8, _mm512_min_epu16, _mm512_or_si512, _mm512_set1_epi8, _mm512_set1_epi16,
    _mm512_setzero_si512, _mm512_storeu_si512, _mm512_sub_epi8, _mm512_sub_epi16,
};
use std::ops::Range;

use super::BlockMatchParams;
use super::search::{Filtered, Match, ROW_PADDING, Verdict};

/// Disparities per register of bytes.
const CHUNK: usize = 64;

/// The most disparities searched here (four registers' worth).
const MOST: usize = 4 * CHUNK;

/// Whether this search runs for `params` here: a CPU with AVX-512 (BW, DQ and VL), no
/// negative minimum disparity (whose right-image clamping the portable search
/// handles), and at most [`MOST`] disparities.
pub(super) fn runs(params: &BlockMatchParams) -> bool {
    params.min_disparity >= 0
        && params.num_disparities as usize <= MOST
        && std::is_x86_feature_detected!("avx512bw")
        && std::is_x86_feature_detected!("avx512dq")
        && std::is_x86_feature_detected!("avx512vl")
}

/// One band's disparities: `out` holds the map's rows `rows`, whose
/// `columns` get a disparity.
pub(super) fn band(
    params: &BlockMatchParams,
    images: &Filtered,
    columns: &Range<usize>,
    rows: Range<usize>,
    out: &mut [i16],
) {
    match (params.num_disparities as usize).div_ceil(CHUNK) {
        1 => band_in::<1>(params, images, columns, rows, out),
        2 => band_in::<2>(params, images, columns, rows, out),
        3 => band_in::<3>(params, images, columns, rows, out),
        _ => band_in::<4>(params, images, columns, rows, out),
    }
}

/// [`band`] with `CHUNKS` registers of disparities per pixel.
fn band_in<const CHUNKS: usize>(
    params: &BlockMatchParams,
    images: &Filtered,
    columns: &Range<usize>,
    rows: Range<usize>,
    out: &mut [i16],
) {
    let half = params.block_size as usize / 2;
    let ndisp = params.num_disparities as usize;
    let (width, stride) = (images.width, images.stride);
    let max_d = params.min_disparity as usize + ndisp - 1;
    // Every read below is within the images: rows `rows` ± half; left columns
    // within the window columns; right ones from a window column less the
    // largest disparity to 64 × CHUNKS − 1 − max_d ≤ 48 bytes past it, within
    // the rows' padding.
    assert!(runs(params) && ndisp.div_ceil(CHUNK) == CHUNKS && columns.start >= half + max_d);
    assert!(columns.end + half <= width && rows.start >= half && rows.end + half <= images.left.len() / stride);
    assert!(images.right.len() == images.left.len() && stride >= width + ROW_PADDING && ROW_PADDING >= CHUNK);
    assert!(out.len() == rows.len() * width && ndisp <= MOST);
    let verdict = Verdict::new(params);
    // Lane g of chunk c is disparity max_d − 64c − g: lanes past the range are padding.
    let valid: [u64; CHUNKS] = std::array::from_fn(|c| {
        let lanes = ndisp.saturating_sub(c * CHUNK).min(CHUNK);
        if lanes == CHUNK { u64::MAX } else { (1 << lanes) - 1 }
    });
    let window_columns = columns.start - half..columns.end + half;
    let mut sums = vec![Lanes([0; 32]); window_columns.len() * CHUNKS * 2];
    let mut texture_sums = vec![0u32; window_columns.len()];
    let mut texture = vec![0i32; columns.len()];
    let mut found = Matches::new(columns.len());
    for (i, y) in rows.clone().enumerate() {
        let restart = y == rows.start;
        // SAFETY: the CPU has AVX-512 (asserted above).
        unsafe { texture_row(params, images, &window_columns, y, restart, &mut texture_sums, &mut texture) };
        let row = &mut out[i * width + columns.start..i * width + columns.end];
        let pass = Pass { params, images, verdict: &verdict, valid, first: window_columns.start, y, max_d };
        // SAFETY: the CPU has AVX-512, and the reads are within the images
        // and `sums` (asserted above).
        unsafe { pass.row(restart, &mut sums, &mut found) };
        // SAFETY: the CPU has AVX-512 (asserted above).
        unsafe { found.disparities(&verdict, &texture, row) };
    }
}

/// The texture of each searched column of row `y`: the window's sum of
/// |left − cap|, from column sums over the window's rows that are moved
/// down a row (or summed afresh with `restart`).
#[target_feature(enable = "avx512f,avx512bw")]
fn texture_row(
    params: &BlockMatchParams,
    images: &Filtered,
    window_columns: &Range<usize>,
    y: usize,
    restart: bool,
    sums: &mut [u32],
    texture: &mut [i32],
) {
    let (half, stride) = (params.block_size as usize / 2, images.stride);
    let cap = params.pre_filter_cap as u8;
    let row = |yy: usize| &images.left[yy * stride + window_columns.start..yy * stride + window_columns.end];
    if restart {
        sums.fill(0);
        for yy in y - half..=y + half {
            sums.iter_mut().zip(row(yy)).for_each(|(s, &p)| *s += u32::from(p.abs_diff(cap)));
        }
    } else {
        for ((s, &enter), &leave) in sums.iter_mut().zip(row(y + half)).zip(row(y - half - 1)) {
            *s = *s + u32::from(enter.abs_diff(cap)) - u32::from(leave.abs_diff(cap));
        }
    }
    // Column by column across the window, one pass each: the passes vectorise,
    // where a running sum along the row would wait on itself at every pixel.
    texture.fill(0);
    for j in 0..params.block_size as usize {
        texture.iter_mut().zip(&sums[j..]).for_each(|(t, &s)| *t += s as i32);
    }
}

/// One row's search, with what stays the same along it.
struct Pass<'a, const CHUNKS: usize> {
    params: &'a BlockMatchParams,
    images: &'a Filtered<'a>,
    verdict: &'a Verdict,
    /// Each chunk's lanes within the disparity range.
    valid: [u64; CHUNKS],
    /// The first window column.
    first: usize,
    y: usize,
    max_d: usize,
}

impl<const CHUNKS: usize> Pass<'_, CHUNKS> {
    /// Row `y`'s best matches into `found` (its searched columns); `sums` holds
    /// each window column's sums for every disparity, moved down to `y` here
    /// (or summed afresh with `restart`).
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn row(&self, restart: bool, sums: &mut [Lanes], found: &mut Matches) {
        let (half, block) = (self.params.block_size as usize / 2, self.params.block_size as usize);
        let (stride, column_len) = (self.images.stride, CHUNKS * CHUNK);
        // The loads below are within the images and `sums` (see `band_in`'s
        // asserts): pointers are offset with `wrapping_add`, and only these
        // closures dereference them. Row yy's window columns start at
        // `left(yy)`, and the right pixels at the largest disparity from them at `right(yy)`.
        let left = |yy: usize| self.images.left.as_ptr().wrapping_add(yy * stride + self.first);
        let right = |yy: usize| self.images.right.as_ptr().wrapping_add(yy * stride + self.first - self.max_d);
        // |left − right| of window column i, whose row starts are `left` and
        // `right`, for chunk c's 64 disparities.
        let differences = |(left, right): (*const u8, *const u8), i: usize, c: usize| {
            // SAFETY: a pixel of the left image, and 64 of the right's padded row.
            let (l, r) = unsafe {
                (
                    _mm512_set1_epi8(*left.wrapping_add(i) as i8),
                    _mm512_loadu_si512(right.wrapping_add(i + c * CHUNK).cast()),
                )
            };
            _mm512_sub_epi8(_mm512_max_epu8(l, r), _mm512_min_epu8(l, r))
        };
        let sums = sums.as_mut_ptr().cast::<u16>();
        // SAFETY: 32 sums within `sums` or a local array.
        let load = |at: *const u16| unsafe { _mm512_loadu_si512(at.cast::<__m512i>()) };
        // SAFETY: as `load`; nothing else refers to them while this runs.
        let store = |at: *mut u16, v: __m512i| unsafe { _mm512_storeu_si512(at.cast::<__m512i>(), v) };
        let widen = |bytes: __m512i, signed: bool| {
            let (low, high) = (_mm512_castsi512_si256(bytes), _mm512_extracti64x4_epi64::<1>(bytes));
            if signed {
                [_mm512_cvtepi8_epi16(low), _mm512_cvtepi8_epi16(high)]
            } else {
                [_mm512_cvtepu8_epi16(low), _mm512_cvtepu8_epi16(high)]
            }
        };
        // First every window column's sums are moved down to row y (or summed
        // afresh), then the window slides along them.
        let columns = found.cost.len() + block - 1;
        if restart {
            for i in 0..columns {
                for c in 0..CHUNKS {
                    let mut column = [_mm512_setzero_si512(); 2];
                    for yy in self.y - half..=self.y + half {
                        let [low, high] = widen(differences((left(yy), right(yy)), i, c), false);
                        column = [_mm512_add_epi16(column[0], low), _mm512_add_epi16(column[1], high)];
                    }
                    let at = sums.wrapping_add(i * column_len + c * CHUNK);
                    store(at, column[0]);
                    store(at.wrapping_add(32), column[1]);
                }
            }
        } else {
            let (entering, leaving) =
                ((left(self.y + half), right(self.y + half)), (left(self.y - half - 1), right(self.y - half - 1)));
            for i in 0..columns {
                for c in 0..CHUNKS {
                    // Entering less leaving: both within 0..=126, so the change fits a byte.
                    let change = _mm512_sub_epi8(differences(entering, i, c), differences(leaving, i, c));
                    let [low, high] = widen(change, true);
                    let at = sums.wrapping_add(i * column_len + c * CHUNK);
                    store(at, _mm512_add_epi16(load(at), low));
                    store(at.wrapping_add(32), _mm512_add_epi16(load(at.wrapping_add(32)), high));
                }
            }
        }
        let enter = |window: &mut [[__m512i; 2]; CHUNKS], i: usize| {
            for (c, w) in window.iter_mut().enumerate() {
                let at = sums.wrapping_add(i * column_len + c * CHUNK);
                *w = [_mm512_add_epi16(w[0], load(at)), _mm512_add_epi16(w[1], load(at.wrapping_add(32)))];
            }
        };
        // Window column i, left behind: its sums were stored `block` columns ago.
        let leave = |window: &mut [[__m512i; 2]; CHUNKS], i: usize| {
            for (c, w) in window.iter_mut().enumerate() {
                let at = sums.wrapping_add(i * column_len + c * CHUNK);
                *w = [_mm512_sub_epi16(w[0], load(at)), _mm512_sub_epi16(w[1], load(at.wrapping_add(32)))];
            }
        };
        // The window's sums, two registers of 16-bit costs per chunk; padding lanes are set to u16::MAX.
        let padding: [[__m512i; 2]; CHUNKS] = std::array::from_fn(|c| {
            let lanes: [u16; CHUNK] = std::array::from_fn(|g| if self.valid[c] >> g & 1 == 1 { 0 } else { u16::MAX });
            [load(lanes.as_ptr()), load(lanes[32..].as_ptr())]
        });
        let padded = self.valid.iter().any(|&v| v != u64::MAX);
        let mut window = [[_mm512_setzero_si512(); 2]; CHUNKS];
        for i in 0..block - 1 {
            enter(&mut window, i);
        }
        let mut costs = [0u16; MOST + 1];
        let Matches { cost, k, below, above, ambiguous } = found;
        let slots = cost.iter_mut().zip(k.iter_mut()).zip(below.iter_mut().zip(above.iter_mut())).zip(ambiguous);
        for (x, (((cost, k), (below, above)), ambiguous)) in slots.enumerate() {
            enter(&mut window, x + block - 1);
            let mut lanes = window;
            if padded {
                for (chunk, pad) in lanes.iter_mut().zip(&padding) {
                    *chunk = [_mm512_or_si512(chunk[0], pad[0]), _mm512_or_si512(chunk[1], pad[1])];
                }
            }
            let (best, unsure) = self.best(&lanes, &mut costs);
            (*cost, *k, *below, *above) = (best.cost as u16, best.k, best.below as u16, best.above as u16);
            *ambiguous = unsure;
            leave(&mut window, x);
        }
    }

    /// The best match of a column whose window costs are `lanes` (lane g of
    /// chunk c being disparity max_d − 64c − g), and whether another is as
    /// good; `costs` is room to spill them in.
    #[target_feature(enable = "avx512f,avx512bw")]
    fn best(&self, lanes: &[[__m512i; 2]; CHUNKS], costs: &mut [u16; MOST + 1]) -> (Match, bool) {
        let mut least = _mm512_min_epu16(lanes[0][0], lanes[0][1]);
        for chunk in &lanes[1..] {
            least = _mm512_min_epu16(least, _mm512_min_epu16(chunk[0], chunk[1]));
        }
        let least = _mm256_min_epu16(_mm512_castsi512_si256(least), _mm512_extracti64x4_epi64::<1>(least));
        let least = _mm_min_epu16(_mm256_castsi256_si128(least), _mm256_extracti128_si256::<1>(least));
        let least = _mm_minpos_epu16(least);
        // Broadcast within the vector unit: a round trip through a scalar register takes longer.
        let (best, broadcast) = ((_mm_cvtsi128_si32(least) & 0xffff) as i32, _mm512_broadcastw_epi16(least));
        let chunk_mask =
            |c: usize, test: &dyn Fn(__m512i) -> u32| u64::from(test(lanes[c][0])) | u64::from(test(lanes[c][1])) << 32;
        // Ties go to the larger disparity: the first lane.
        let (mut g, mut c) = (0, 0);
        while c < CHUNKS {
            let equal = chunk_mask(c, &|v| _mm512_cmpeq_epi16_mask(v, broadcast));
            if equal != 0 {
                g = c * CHUNK + equal.trailing_zeros() as usize;
                break;
            }
            c += 1;
        }
        // Another match is as good where a lane beyond the best's neighbours is
        // within the threshold: the lowest and highest such lanes tell.
        let ambiguous = self.verdict.unique && {
            let threshold = self.verdict.threshold(best);
            let mut within = self.valid;
            match threshold {
                ..0 => within = [0; CHUNKS],
                0..=0xfffe => {
                    let bound = _mm512_set1_epi16(threshold as u16 as i16);
                    for (c, w) in within.iter_mut().enumerate() {
                        // Padding lanes hold u16::MAX, above the bound.
                        *w = chunk_mask(c, &|v| _mm512_cmple_epu16_mask(v, bound));
                    }
                }
                _ => {}
            }
            let lowest = (0..CHUNKS).find(|&c| within[c] != 0).map(|c| c * CHUNK + within[c].trailing_zeros() as usize);
            let highest = (0..CHUNKS)
                .rev()
                .find(|&c| within[c] != 0)
                .map(|c| c * CHUNK + 63 - within[c].leading_zeros() as usize);
            lowest.is_some_and(|l| l + 1 < g) || highest.is_some_and(|h| h > g + 1)
        };
        for (c, chunk) in lanes.iter().enumerate() {
            for (h, &v) in chunk.iter().enumerate() {
                // SAFETY: 32 costs within `costs`.
                unsafe { _mm512_storeu_si512(costs.as_mut_ptr().wrapping_add(c * CHUNK + h * 32).cast(), v) };
            }
        }
        // A neighbour beyond the range is read but never used (see `Verdict::disparity`).
        let found = Match {
            cost: best,
            k: (self.params.num_disparities as usize - 1 - g) as u16,
            below: i32::from(costs[g + 1]),
            above: i32::from(costs[g.saturating_sub(1)]),
        };
        (found, ambiguous)
    }
}

/// 32 column sums, aligned so that loading them never splits a cache line.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Lanes([u16; 32]);

/// A row's best matches, column by column, for [`Verdict`] to judge in one
/// pass that the compiler vectorises (its division above all).
struct Matches {
    // 16 bits each, as the costs here are: half the bytes to write and read back.
    cost: Vec<u16>,
    k: Vec<u16>,
    below: Vec<u16>,
    above: Vec<u16>,
    ambiguous: Vec<bool>,
}

impl Matches {
    fn new(columns: usize) -> Self {
        Self {
            cost: vec![0; columns],
            k: vec![0; columns],
            below: vec![0; columns],
            above: vec![0; columns],
            ambiguous: vec![false; columns],
        }
    }

    /// Each column's disparity into `out`, in whole vectors (the division's above all).
    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl")]
    fn disparities(&self, verdict: &Verdict, texture: &[i32], out: &mut [i16]) {
        let lanes = out
            .iter_mut()
            .zip(texture.iter().zip(&self.ambiguous))
            .zip(self.cost.iter().zip(&self.k).zip(self.below.iter().zip(&self.above)));
        for ((o, (&texture, &ambiguous)), ((&cost, &k), (&below, &above))) in lanes {
            let (cost, below, above) = (i32::from(cost), i32::from(below), i32::from(above));
            *o = verdict.disparity(texture, ambiguous, Match { cost, k, below, above });
        }
    }
}
