//! The search for 16-bit costs in AVX-512BW: the same arithmetic as the
//! portable search (so the same disparities), arranged for the cache.
//!
//! The portable search keeps one row of column sums per disparity across
//! the whole image width (ndisp × width costs, far beyond the L1 cache) and
//! passes over each several times per row. Here the image is cut into
//! strips of [`STRIP`] columns, each swept down its whole band before the
//! next, so that a strip's column sums stay in L1; and for each vector of 32
//! columns every disparity's column sums are moved down a row, summed across
//! the window and folded into the search state, which never leaves the
//! registers.

use std::arch::x86_64::{
    __m256i, __m512i, _mm256_loadu_si256, _mm512_abs_epi16, _mm512_add_epi16, _mm512_cmpeq_epi16_mask,
    _mm512_cmple_epu16_mask, _mm512_cvtepu8_epi16, _mm512_loadu_si512, _mm512_mask_blend_epi16,
    _mm512_maskz_permutexvar_epi16, _mm512_min_epu16, _mm512_permutexvar_epi16, _mm512_set1_epi16,
    _mm512_setzero_si512, _mm512_storeu_si512, _mm512_sub_epi16,
};
use std::ops::Range;

use super::BlockMatchParams;
use super::search::{Filtered, Found, ROW_PADDING};

/// Columns per register.
const LANES: usize = 32;

/// Output columns per strip: with the window's margins, 65 disparities' column
/// sums take about 24 KiB, within any AVX-512 core's 32-48 KiB L1.
const STRIP: usize = 4 * LANES;

/// Whether this search runs for `params` here: a CPU with AVX-512BW, and no
/// negative minimum disparity (whose right-image clamping the portable search
/// handles).
pub(super) fn runs(params: &BlockMatchParams) -> bool {
    params.min_disparity >= 0 && std::is_x86_feature_detected!("avx512bw")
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
    let half = params.block_size as usize / 2;
    let ndisp = params.num_disparities as usize;
    let (width, stride) = (images.width, images.stride);
    // Every read below is within the images: rows `rows` ± half, columns from
    // `columns.start − half − max disparity` to `columns.end + half` plus whole
    // vectors, which the rows' padding holds.
    assert!(runs(params) && columns.start >= half + (params.min_disparity + params.num_disparities - 1) as usize);
    assert!(columns.end + half <= width && rows.start >= half && rows.end + half <= images.left.len() / stride);
    assert!(images.right.len() == images.left.len() && stride >= width + ROW_PADDING && ROW_PADDING >= 3 * LANES);
    assert!(out.len() == rows.len() * width && ndisp <= 1 << 14);
    for start in columns.clone().step_by(STRIP) {
        let strip = start..(start + STRIP).min(columns.end);
        let vectors = (strip.len() + 2 * half).div_ceil(LANES);
        let mut buffers = Buffers {
            sums: vec![0; (ndisp + 1) * vectors * LANES],
            prefix: vec![0; (ndisp + 1) * (vectors + 1) * LANES],
            carried: vec![[0; LANES]; ndisp + 1],
            rows: std::array::from_fn(|_| vec![0; (vectors + 1) * LANES + ndisp]),
        };
        for (i, y) in rows.clone().enumerate() {
            let row = &mut out[i * width + strip.start..i * width + strip.end];
            let (window, restart) = ((strip.start - half, vectors), y == rows.start);
            // SAFETY: the CPU has AVX-512BW, and the reads are within the images
            // and the buffers (asserted above).
            unsafe { strip_row(params, images, window, (y, restart), &mut buffers, row) };
        }
    }
}

/// One strip's buffers.
struct Buffers {
    /// Column sums: one run of the strip's vectors per disparity, then the texture's.
    sums: Vec<u16>,
    /// Their running totals along the row: one vector more per run, starting
    /// at 0, so that any window's sum is one subtraction.
    prefix: Vec<u16>,
    /// Each run's running total so far, in every lane.
    carried: Vec<[u16; LANES]>,
    /// The entering and leaving rows, left and right, as 16-bit pixels.
    rows: [Vec<u16>; 4],
}

/// Row `y` of one strip: window columns from `c0`, `vectors` of them; the
/// column sums are moved down to `y` (or summed afresh with `restart`).
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn strip_row(
    params: &BlockMatchParams,
    images: &Filtered,
    (c0, vectors): (usize, usize),
    (y, restart): (usize, bool),
    buffers: &mut Buffers,
    out: &mut [i16],
) {
    let (half, block) = (params.block_size as usize / 2, params.block_size as usize);
    let ndisp = params.num_disparities as usize;
    let stride = images.stride;
    let run = vectors * LANES;
    let cap = _mm512_set1_epi16(params.pre_filter_cap as i16);
    // Every load and store below is within its buffer (see `band`'s asserts
    // and the lengths in `Buffers`): pointers are offset with `wrapping_add`,
    // and only these four closures dereference them.
    let pixels = |image: &[u8], y: usize, x: usize| {
        let at = image.as_ptr().wrapping_add(y * stride + x).cast::<__m256i>();
        // SAFETY: 32 pixels of a row within the image's padded rows.
        _mm512_cvtepu8_epi16(unsafe { _mm256_loadu_si256(at) })
    };
    // |left − right at disparity index k| (k = ndisp: |left − cap|, the texture) for 32 window columns.
    let difference = |y: usize, x: usize, k: usize| {
        let left = pixels(images.left, y, c0 + x);
        let right = if k < ndisp { pixels(images.right, y, c0 + x - params.min_disparity as usize - k) } else { cap };
        _mm512_abs_epi16(_mm512_sub_epi16(left, right))
    };
    // The entering and leaving rows widened once, not once per disparity: the
    // left window columns, and the right ones from the largest disparity's.
    let max_d = (params.min_disparity + params.num_disparities - 1) as usize;
    let [enter_left, enter_right, leave_left, leave_right] = &mut buffers.rows;
    if !restart {
        let (left, right) = (run, run + ndisp);
        for (wide, image, row, from) in [
            (&mut enter_left[..left], images.left, y + half, c0),
            (&mut enter_right[..right], images.right, y + half, c0 - max_d),
            (&mut leave_left[..left], images.left, y - half - 1, c0),
            (&mut leave_right[..right], images.right, y - half - 1, c0 - max_d),
        ] {
            let pixels = &image[row * stride + from..][..wide.len()];
            wide.iter_mut().zip(pixels).for_each(|(w, &p)| *w = u16::from(p));
        }
    }
    let rows = [&enter_left[..], &enter_right[..], &leave_left[..], &leave_right[..]].map(|r| r.as_ptr());
    let widened = |row: usize, at: usize| {
        // SAFETY: 32 pixels within a widened row (`run` left, `run + ndisp` right).
        unsafe { _mm512_loadu_si512(rows[row].wrapping_add(at).cast::<__m512i>()) }
    };
    // |left − right| of the entering (0) or leaving (2) row at disparity index k (the texture at ndisp).
    let moved = |row: usize, x: usize, k: usize| {
        let right = if k < ndisp { widened(row + 1, x + ndisp - 1 - k) } else { cap };
        _mm512_abs_epi16(_mm512_sub_epi16(widened(row, x), right))
    };
    buffers.carried.fill([0; LANES]);
    let (sums, prefix) = (buffers.sums.as_mut_ptr(), buffers.prefix.as_mut_ptr());
    let carried = buffers.carried.as_mut_ptr().cast::<u16>();
    // SAFETY: 32 costs within `sums`, `prefix` or `carried`, or a local array.
    let load = |at: *const u16| unsafe { _mm512_loadu_si512(at.cast::<__m512i>()) };
    // SAFETY: as `load`; nothing else refers to the buffers while this runs.
    let store = |at: *mut u16, v: __m512i| unsafe { _mm512_storeu_si512(at.cast::<__m512i>(), v) };
    // Running totals within a vector: five shifted additions.
    let shifts: [(u32, __m512i); 5] = [1, 2, 4, 8, 16].map(|by: u16| {
        let lanes: [u16; LANES] = std::array::from_fn(|i| (i as u16).saturating_sub(by));
        (u32::MAX << by, load(lanes.as_ptr()))
    });
    let last_lane = _mm512_set1_epi16(LANES as i16 - 1);
    // Moves vector `v` of row k's column sums down to row y, and extends its running total.
    let slide = |k: usize, v: usize| {
        let x = v * LANES;
        let at = sums.wrapping_add(k * run + x);
        let column_sums = if restart {
            (y - half..=y + half).fold(_mm512_setzero_si512(), |s, yy| _mm512_add_epi16(s, difference(yy, x, k)))
        } else {
            _mm512_sub_epi16(_mm512_add_epi16(load(at), moved(0, x, k)), moved(2, x, k))
        };
        store(at, column_sums);
        let within = shifts
            .iter()
            .fold(column_sums, |t, &(keep, lanes)| _mm512_add_epi16(t, _mm512_maskz_permutexvar_epi16(keep, lanes, t)));
        let carry = carried.wrapping_add(k * LANES);
        let total = _mm512_add_epi16(within, load(carry));
        store(carry, _mm512_permutexvar_epi16(last_lane, total));
        store(prefix.wrapping_add(k * (run + LANES) + x + 1), total);
    };
    // The window sums of the 32 columns from x: running total at x + block minus at x.
    let window = |k: usize, x: usize| {
        let row = prefix.wrapping_add(k * (run + LANES) + x);
        _mm512_sub_epi16(load(row.wrapping_add(block)), load(row))
    };

    let none = _mm512_set1_epi16(-1);
    let one = _mm512_set1_epi16(1);
    // The vectors of column sums the windows of the 32 columns from x reach.
    // They are moved down one group of columns ahead of their windows: a
    // window read straight after the store it overlaps would wait for it.
    let reach = |x: usize| (x + LANES + 2 * half).div_ceil(LANES).min(vectors);
    for k in 0..=ndisp {
        (0..reach(0)).for_each(|v| slide(k, v));
    }
    for x in (0..out.len()).step_by(LANES) {
        let ahead = reach(x)..reach(x + LANES);
        let (mut best, mut best_k, mut others) = (none, _mm512_setzero_si512(), none);
        let (mut below, mut above, mut previous) = (none, none, none);
        for k in 0..ndisp {
            ahead.clone().for_each(|v| slide(k, v));
            let costs = window(k, x);
            let kv = _mm512_set1_epi16(k as i16);
            // As the portable `track`: ties go to the larger disparity; a new best
            // leaves every cost up to k − 2 as "other".
            let better = _mm512_cmple_epu16_mask(costs, best);
            let next_to_best = _mm512_cmpeq_epi16_mask(_mm512_sub_epi16(kv, best_k), one);
            let others_if_better = _mm512_mask_blend_epi16(next_to_best, best, _mm512_min_epu16(others, below));
            let others_if_not = _mm512_mask_blend_epi16(next_to_best, _mm512_min_epu16(others, costs), others);
            others = _mm512_mask_blend_epi16(better, others_if_not, others_if_better);
            above = _mm512_mask_blend_epi16(!better & next_to_best, above, costs);
            below = _mm512_mask_blend_epi16(better, below, previous);
            best_k = _mm512_mask_blend_epi16(better, best_k, kv);
            best = _mm512_min_epu16(best, costs);
            previous = costs;
        }
        ahead.for_each(|v| slide(ndisp, v));
        let lanes = |v: __m512i| {
            let mut a = [0u16; LANES];
            store(a.as_mut_ptr(), v);
            a
        };
        let texture = lanes(window(ndisp, x));
        let (best, best_k, others, below, above) =
            (lanes(best), lanes(best_k), lanes(others), lanes(below), lanes(above));
        let found =
            Found { texture: &texture, best: &best, best_k: &best_k, others: &others, below: &below, above: &above };
        let end = (x + LANES).min(out.len());
        found.disparities(params, &mut out[x..end]);
    }
}
