//! StereoBM's two prefilters, with OpenCV's integer arithmetic and its border
//! rules (which the matcher's windows see near the image edges).

use multiversion::multiversion;

use super::GrayView;

/// OpenCV's clip table: `v` limited to ±cap, shifted to 0..=2·cap.
fn clip(v: i32, cap: i32) -> u8 {
    (v.clamp(-cap, cap) + cap) as u8
}

/// The horizontal Sobel response, clipped to ±`cap` and shifted by `cap`,
/// into rows of `stride` bytes.
/// As OpenCV's: rows are taken in pairs with the neighbours mirrored at the
/// top and bottom; the first and last columns, and the last row of an
/// odd-height image, hold `cap` (a zero response).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl", "x86_64+avx2+fma", "x86_64+sse4.1", "aarch64+neon"))]
pub(super) fn xsobel(src: &GrayView, cap: u8, dst: &mut [u8], stride: usize) {
    let (width, height) = (src.width, src.height);
    let cap_i = i32::from(cap);
    let mut y = 0;
    while y + 1 < height {
        let above = if y > 0 { y - 1 } else { y + 1 };
        let below2 = if y + 2 < height { y + 2 } else { y };
        let rows = [src.row(above), src.row(y), src.row(y + 1), src.row(below2)];
        let (first, second) = dst[y * stride..(y + 1) * stride + width].split_at_mut(stride);
        for out in [&mut *first, &mut *second] {
            out[0] = cap;
            out[width - 1] = cap;
        }
        // Slices of one length (the inner columns): the loop vectorises.
        let inner = width - 2;
        let (first, second) = (&mut first[1..=inner], &mut second[1..=inner]);
        let [a, b, c, d] = rows.map(|r| (&r[2..2 + inner], &r[..inner]));
        for x in 0..inner {
            let diff = |(next, prev): (&[u8], &[u8])| i32::from(next[x]) - i32::from(prev[x]);
            let (d0, d1, d2, d3) = (diff(a), diff(b), diff(c), diff(d));
            first[x] = clip(d0 + 2 * d1 + d2, cap_i);
            second[x] = clip(d1 + 2 * d2 + d3, cap_i);
        }
        y += 2;
    }
    if y < height {
        dst[y * stride..y * stride + width].fill(cap);
    }
}

/// The normalised response: each pixel's smoothed value minus its
/// `size`×`size` neighbourhood's mean, scaled and clipped to ±`cap`. Borders
/// replicate, as OpenCV's. Rows of `stride` bytes.
pub(super) fn normalized(src: &GrayView, size: usize, cap: i32, dst: &mut [u8], stride: usize) {
    let (width, height) = (src.width, src.height);
    let half = size / 2;
    let scale_g0 = (size * size / 8) as i32;
    let scale_s = (1024 + scale_g0) / (scale_g0 * 2);
    let scale_g = scale_g0 * scale_s;
    let row = |y: usize| src.row(y.min(height - 1));
    // Column sums over the window's rows, with `half + 1` replicated columns each side.
    let pad = half + 1;
    let mut columns = vec![0i32; width + 2 * pad];
    let first = row(0);
    for (sum, &p) in columns[pad..pad + width].iter_mut().zip(first) {
        *sum = i32::from(p) * (half as i32 + 2);
    }
    for y in 1..half {
        for (sum, &p) in columns[pad..pad + width].iter_mut().zip(row(y)) {
            *sum += i32::from(p);
        }
    }
    for y in 0..height {
        let (top, bottom) = (row(y.saturating_sub(half + 1)), row(y + half));
        let (prev, curr, next) = (row(y.saturating_sub(1)), row(y), row(y + 1));
        for ((sum, &b), &t) in columns[pad..pad + width].iter_mut().zip(bottom).zip(top) {
            *sum += i32::from(b) - i32::from(t);
        }
        let (left_edge, right_edge) = (columns[pad], columns[pad + width - 1]);
        columns[..pad].fill(left_edge);
        columns[pad + width..].fill(right_edge);

        let px = |r: &[u8], x: usize| i32::from(r[x]);
        let out = &mut dst[y * stride..y * stride + width];
        let response = |smoothed: i32, sum: i32| clip((smoothed * scale_g - sum * scale_s) >> 10, cap);
        let mut sum = columns[pad] * (half as i32 + 1) + columns[pad + 1..=pad + half].iter().sum::<i32>();
        out[0] = response(px(curr, 0) * 5 + px(curr, 1) + px(prev, 0) + px(next, 0), sum);
        for x in 1..width {
            sum += columns[pad + x + half] - columns[pad + x - half - 1];
            let smoothed = if x + 1 < width {
                px(curr, x) * 4 + px(curr, x - 1) + px(curr, x + 1) + px(prev, x) + px(next, x)
            } else {
                px(curr, x) * 5 + px(curr, x - 1) + px(prev, x) + px(next, x)
            };
            out[x] = response(smoothed, sum);
        }
    }
}
