//! The SAD search: for each row, every disparity in turn, one lane per column.
//!
//! Per row and disparity: the window's column sums are moved down one row
//! (add the entering row's absolute differences, subtract the leaving one's),
//! summed across the window by doubling (sums of 2, 4, 8... columns), and
//! compared with the best so far. Alongside the best, each column keeps what
//! OpenCV's later passes need: the smallest cost that is not the best's
//! neighbour (uniqueness) and the costs at the best's two neighbours
//! (subpixel). Costs are 16-bit when the largest possible window sum fits,
//! which is OpenCV's default case (block 21, cap 31), and 32-bit otherwise.

use std::ops::Range;

use multiversion::multiversion;

use super::BlockMatchParams;

/// Both prefiltered images, row-major, `stride` bytes a row: the width and
/// at least [`ROW_PADDING`] more.
pub(super) struct Filtered<'a> {
    pub left: &'a [u8],
    pub right: &'a [u8],
    pub width: usize,
    pub stride: usize,
}

/// Bytes past each prefiltered row's end that a search may read (whole vectors).
pub(super) const ROW_PADDING: usize = 128;

/// A window cost: wrapping arithmetic is exact as long as the true sum fits.
pub(super) trait Cost: Copy + Ord + Default + Send + Sync + 'static {
    /// Above every real cost: "no value yet".
    const NONE: Self;
    fn of(v: u8) -> Self;
    fn plus(self, other: Self) -> Self;
    fn minus(self, other: Self) -> Self;
    fn get(self) -> i32;
}

macro_rules! cost {
    ($t:ty) => {
        impl Cost for $t {
            const NONE: Self = <$t>::MAX;
            #[inline(always)]
            fn of(v: u8) -> Self {
                Self::from(v)
            }
            #[inline(always)]
            fn plus(self, other: Self) -> Self {
                self.wrapping_add(other)
            }
            #[inline(always)]
            fn minus(self, other: Self) -> Self {
                self.wrapping_sub(other)
            }
            #[inline(always)]
            fn get(self) -> i32 {
                self as i32
            }
        }
    };
}
cost!(u16);
cost!(u32);

/// Computes the disparities of `rows` × `columns` into `disparity` (the whole
/// map, already filled with the invalid value), in `threads` row bands;
/// `portable` keeps to the portable search where a faster one runs.
pub(super) fn run(
    params: &BlockMatchParams,
    images: &Filtered,
    columns: Range<usize>,
    rows: Range<usize>,
    (threads, portable): (usize, bool),
    disparity: &mut [i16],
) {
    let block = params.block_size as u64;
    // The largest window sum: every pixel differing by the prefilter's full range.
    let narrow = block * block * 2 * params.pre_filter_cap as u64 <= u64::from(u16::MAX);
    let bands = Bands { block: params.block_size as usize, width: images.width, rows, threads };
    let columns = &columns;
    #[cfg(target_arch = "x86_64")]
    if narrow && !portable && super::avx512::runs(params) {
        return bands.each(disparity, |rows, out| super::avx512::band(params, images, columns, rows, out));
    }
    let _ = portable;
    if narrow {
        bands.each(disparity, |rows, out| sweep_band::<u16>(params, images, columns, rows, out));
    } else {
        bands.each(disparity, |rows, out| sweep_band::<u32>(params, images, columns, rows, out));
    }
}

/// The searched rows, split into bands computed in parallel.
struct Bands {
    block: usize,
    width: usize,
    rows: Range<usize>,
    threads: usize,
}

impl Bands {
    /// Runs `sweep(rows, out)` for every band, `out` being the band's rows of
    /// `disparity`: one band on this thread, the others on their own.
    fn each(&self, disparity: &mut [i16], sweep: impl Fn(Range<usize>, &mut [i16]) + Sync) {
        let (width, rows) = (self.width, self.rows.clone());
        // A band restarts its column sums over a whole window: keep bands several windows tall.
        let count = self.threads.min(rows.len().div_ceil(4 * self.block)).max(1);
        let (_, mut rest) = disparity.split_at_mut(rows.start * width);
        let mut jobs = Vec::with_capacity(count);
        for b in 0..count {
            let band = rows.start + rows.len() * b / count..rows.start + rows.len() * (b + 1) / count;
            let (mine, after) = rest.split_at_mut(band.len() * width);
            rest = after;
            jobs.push((band, mine));
        }
        let mut jobs = jobs.into_iter();
        let first = jobs.next();
        let sweep = &sweep;
        std::thread::scope(|scope| {
            for (band, out) in jobs {
                scope.spawn(move || sweep(band, out));
            }
            if let Some((band, out)) = first {
                sweep(band, out);
            }
        });
    }
}

/// The portable search of one band: `out` holds its rows of the map.
fn sweep_band<C: Cost>(
    params: &BlockMatchParams,
    images: &Filtered,
    columns: &Range<usize>,
    rows: Range<usize>,
    out: &mut [i16],
) {
    let width = images.width;
    let mut state = Band::<C>::new(params, columns.clone());
    for (i, y) in rows.clone().enumerate() {
        let row = &mut out[i * width + columns.start..i * width + columns.end];
        sweep_row(&mut state, params, images, y, y == rows.start, row);
    }
}

/// One band's buffers. `m` window columns feed `n` output columns.
struct Band<C> {
    /// First image column of the window columns.
    c0: usize,
    n: usize,
    m: usize,
    /// Column sums over the window's rows: one row of `m` per disparity, then the texture's.
    vertical: Vec<C>,
    /// The current disparity's window sums, and two scratch rows for the doubling.
    sums: Vec<C>,
    /// The prefilter's zero response, `m` times: the texture's reference.
    cap_row: Vec<u8>,
    /// Right rows with a clamped tail (negative minimum disparities only).
    right_rows: [Vec<u8>; 2],
    scratch: [Vec<C>; 2],
    texture: Vec<C>,
    best: Vec<C>,
    best_k: Vec<u16>,
    /// Smallest cost that is not the best's neighbour.
    others: Vec<C>,
    /// Smallest cost up to the previous disparity, and up to the one before.
    min1: Vec<C>,
    min2: Vec<C>,
    previous: Vec<C>,
    /// Costs at the best's lower and higher neighbours.
    below: Vec<C>,
    above: Vec<C>,
}

impl<C: Cost> Band<C> {
    fn new(params: &BlockMatchParams, columns: Range<usize>) -> Self {
        let half = params.block_size as usize / 2;
        let (n, m) = (columns.len(), columns.len() + 2 * half);
        let row = |len| vec![C::default(); len];
        Self {
            c0: columns.start - half,
            n,
            m,
            vertical: row(m * (params.num_disparities as usize + 1)),
            sums: row(n),
            cap_row: vec![params.pre_filter_cap as u8; m],
            right_rows: [vec![0; m], vec![0; m]],
            scratch: [row(m), row(m)],
            texture: row(n),
            best: row(n),
            best_k: vec![0; n],
            others: row(n),
            min1: row(n),
            min2: row(n),
            previous: row(n),
            below: row(n),
            above: row(n),
        }
    }
}

/// Row `y`'s disparities into `out` (its searched columns).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl", "x86_64+avx2+fma", "x86_64+sse4.1", "aarch64+neon"))]
fn sweep_row<C: Cost>(
    band: &mut Band<C>,
    params: &BlockMatchParams,
    images: &Filtered,
    y: usize,
    restart: bool,
    out: &mut [i16],
) {
    let half = params.block_size as usize / 2;
    let ndisp = params.num_disparities as usize;
    // k < ndisp: disparity min + k; k = ndisp: the texture (left against the cap).
    for k in 0..=ndisp {
        let disparity = (k < ndisp).then(|| params.min_disparity + k as i32);
        let column_sums = &mut band.vertical[k * band.m..(k + 1) * band.m];
        let [new, old] = &mut band.right_rows;
        if restart {
            column_sums.fill(C::default());
            for yy in y - half..=y + half {
                let (l, r) = window_row(images, band.c0, params.min_disparity, yy, disparity, &band.cap_row, new);
                for ((s, &a), &b) in column_sums.iter_mut().zip(l).zip(r) {
                    *s = s.plus(C::of(a.abs_diff(b)));
                }
            }
        } else {
            let (ln, rn) = window_row(images, band.c0, params.min_disparity, y + half, disparity, &band.cap_row, new);
            let (lo, ro) =
                window_row(images, band.c0, params.min_disparity, y - half - 1, disparity, &band.cap_row, old);
            for ((s, (&a, &b)), (&c, &d)) in column_sums.iter_mut().zip(ln.iter().zip(rn)).zip(lo.iter().zip(ro)) {
                *s = s.plus(C::of(a.abs_diff(b))).minus(C::of(c.abs_diff(d)));
            }
        }
        let sums = if k < ndisp { &mut band.sums } else { &mut band.texture };
        let [a, b] = &mut band.scratch;
        box_sum(column_sums, params.block_size as usize, sums, a, b);
        if k < ndisp {
            track(band, k as u16);
        }
    }
    finish(band, params, out);
}

/// Row `y` of the window columns in the left image, and what each is
/// compared with: the right image at `disparity`, or the prefilter's zero
/// (`cap_row`) for the texture. Slices of one length, so the loops over them
/// carry no bounds checks.
///
/// OpenCV clamps the right image's window column at `width − 1 + min
/// disparity`, which only a negative minimum reaches: such rows are copied into
/// `buffer` with the clamped pixel repeated.
#[inline(always)]
fn window_row<'a>(
    images: &Filtered<'a>,
    c0: usize,
    min_disparity: i32,
    y: usize,
    disparity: Option<i32>,
    cap_row: &'a [u8],
    buffer: &'a mut [u8],
) -> (&'a [u8], &'a [u8]) {
    let (stride, m) = (images.stride, cap_row.len());
    let left = &images.left[y * stride + c0..][..m];
    let Some(d) = disparity else { return (left, cap_row) };
    let from = (c0 as isize - d as isize) as usize;
    let last = images.width as isize - 1 + min_disparity as isize;
    let head = ((last - c0 as isize + 1).max(1) as usize).min(m);
    let row = &images.right[y * stride..(y + 1) * stride];
    if head == m {
        return (left, &row[from..from + m]);
    }
    buffer[..head].copy_from_slice(&row[from..from + head]);
    buffer[head..].fill(row[from + head - 1]);
    (left, buffer)
}

/// `out[i]` = the sum of `src[i..i + window]`, by doubling: `a` and `b` hold
/// sums of 2, 4, 8... columns in turn; the window's binary digits pick them.
#[inline(always)]
fn box_sum<C: Cost>(src: &[C], window: usize, out: &mut [C], a: &mut [C], b: &mut [C]) {
    let n = out.len();
    out.copy_from_slice(&src[..n]);
    let mut covered = 1;
    let mut span = 2;
    let mut available = src.len() - 1;
    for (o, (&x, &y)) in a[..available].iter_mut().zip(src.iter().zip(&src[1..])) {
        *o = x.plus(y);
    }
    let (mut current, mut next) = (a, b);
    while span <= window {
        if window & span != 0 {
            for (o, &x) in out.iter_mut().zip(&current[covered..covered + n]) {
                *o = o.plus(x);
            }
            covered += span;
        }
        if span * 2 > window {
            break;
        }
        let shorter = available - span;
        for (o, (&x, &y)) in next[..shorter].iter_mut().zip(current[..shorter].iter().zip(&current[span..available])) {
            *o = x.plus(y);
        }
        std::mem::swap(&mut current, &mut next);
        available = shorter;
        span *= 2;
    }
}

/// Folds disparity index `k`'s window sums (in `band.sums`) into each column's best.
#[inline(always)]
fn track<C: Cost>(band: &mut Band<C>, k: u16) {
    let n = band.n;
    if k == 0 {
        band.best.copy_from_slice(&band.sums);
        band.best_k.fill(0);
        band.others.fill(C::NONE);
        band.min1.copy_from_slice(&band.sums);
        band.min2.fill(C::NONE);
        band.previous.copy_from_slice(&band.sums);
        return;
    }
    let lanes = band.sums[..n]
        .iter()
        .zip(band.best[..n].iter_mut().zip(&mut band.best_k[..n]))
        .zip(band.others[..n].iter_mut().zip(band.min1[..n].iter_mut().zip(&mut band.min2[..n])))
        .zip(band.previous[..n].iter_mut().zip(band.below[..n].iter_mut().zip(&mut band.above[..n])));
    for (((&s, (best, best_k)), (others, (min1, min2))), (previous, (below, above))) in lanes {
        // Ties go to the larger disparity, as OpenCV's (whose index runs the other way).
        let better = s <= *best;
        let next_to_best = k.wrapping_sub(*best_k) == 1;
        *others = if better {
            *min2
        } else if next_to_best {
            *others
        } else {
            (*others).min(s)
        };
        *below = if better { *previous } else { *below };
        *above = if !better && next_to_best { s } else { *above };
        *best_k = if better { k } else { *best_k };
        *best = if better { s } else { *best };
        *min2 = *min1;
        *min1 = (*min1).min(s);
        *previous = s;
    }
}

/// Texture and uniqueness tests, then OpenCV's subpixel interpolation.
#[inline(always)]
fn finish<C: Cost>(band: &Band<C>, params: &BlockMatchParams, out: &mut [i16]) {
    let found = Found {
        texture: &band.texture,
        best: &band.best,
        best_k: &band.best_k,
        others: &band.others,
        below: &band.below,
        above: &band.above,
    };
    found.disparities(params, out);
}

/// What a search found for each column: its texture, best cost and index,
/// smallest other cost and the costs at the best's neighbours.
struct Found<'a, C> {
    texture: &'a [C],
    best: &'a [C],
    best_k: &'a [u16],
    others: &'a [C],
    below: &'a [C],
    above: &'a [C],
}

impl<C: Cost> Found<'_, C> {
    /// A disparity for each of `out`'s columns.
    #[inline(always)]
    fn disparities(&self, params: &BlockMatchParams, out: &mut [i16]) {
        let verdict = Verdict::new(params);
        let lanes = out
            .iter_mut()
            .zip(self.texture.iter().zip(self.best.iter().zip(self.best_k)))
            .zip(self.others.iter().zip(self.below.iter().zip(self.above)));
        for ((o, (&texture, (&best, &k))), (&others, (&below, &above))) in lanes {
            let cost = best.get();
            let ambiguous = verdict.unique && others != C::NONE && others.get() <= verdict.threshold(cost);
            let found = Match { cost, k, below: below.get(), above: above.get() };
            *o = verdict.disparity(texture.get(), ambiguous, found);
        }
    }
}

/// A column's best match: its cost and disparity index, and the costs at
/// the indices below and above it.
pub(super) struct Match {
    pub cost: i32,
    pub k: u16,
    pub below: i32,
    pub above: i32,
}

/// OpenCV's verdict on a column's best match: the texture and uniqueness
/// tests, then its subpixel interpolation, in OpenCV's int arithmetic
/// (wrapping where its would).
pub(super) struct Verdict {
    /// Whether the uniqueness test runs (a ratio above 0).
    pub unique: bool,
    ratio: i32,
    texture_min: i32,
    min_d: i32,
    last: u16,
    invalid: i16,
}

impl Verdict {
    pub(super) fn new(params: &BlockMatchParams) -> Self {
        Self {
            unique: params.uniqueness_ratio > 0,
            ratio: params.uniqueness_ratio,
            texture_min: params.texture_threshold,
            min_d: params.min_disparity,
            last: (params.num_disparities - 1) as u16,
            invalid: params.invalid(),
        }
    }

    /// The cost at or below which another match makes the best ambiguous.
    #[inline(always)]
    pub(super) fn threshold(&self, best: i32) -> i32 {
        best.wrapping_add(best.wrapping_mul(self.ratio) / 100)
    }

    /// The disparity (× 16), or the invalid value where the block has too
    /// little texture or another match is as good.
    #[inline(always)]
    pub(super) fn disparity(&self, texture: i32, ambiguous: bool, found: Match) -> i16 {
        let Match { cost, k, below, above } = found;
        // Beyond either end of the range, OpenCV mirrors the other neighbour.
        let p = if k == 0 { above } else { below };
        let q = if k == self.last { below } else { above };
        let slope = p - q;
        let denominator = p + q - 2 * cost + slope.abs();
        // Every step is computed and the result selected, so that loops of this vectorise.
        let divisor = if denominator != 0 { denominator } else { 1 };
        let quotient = (f64::from(slope.wrapping_mul(256)) / f64::from(divisor)) as i32;
        let fraction = if denominator != 0 { quotient } else { 0 };
        let value = ((self.min_d + i32::from(k)) * 256 + fraction + 15) >> 4;
        let valid = (texture >= self.texture_min) & !ambiguous;
        if valid { value as i16 } else { self.invalid }
    }
}
