//! OpenCV's `filterSpeckles`: connected regions of similar disparity that are
//! too small to be surfaces are invalidated.

/// Sets every 4-connected region of at most `max_size` pixels to `invalid`;
/// neighbours belong to one region when their disparities differ by at most
/// `max_diff`, and `invalid` pixels belong to none.
pub(super) fn filter(disparity: &mut [i16], width: usize, invalid: i16, max_size: usize, max_diff: i32) {
    let mut region = vec![0u32; disparity.len()];
    let mut small = vec![false];
    let mut stack = Vec::new();
    for start in 0..disparity.len() {
        if disparity[start] == invalid || region[start] != 0 {
            continue;
        }
        let label = small.len() as u32;
        region[start] = label;
        stack.push(start);
        let mut size = 0;
        while let Some(p) = stack.pop() {
            size += 1;
            let (x, value) = (p % width, i32::from(disparity[p]));
            let neighbours = [
                (x + 1 < width).then(|| p + 1),
                (x > 0).then(|| p - 1),
                (p + width < disparity.len()).then(|| p + width),
                p.checked_sub(width),
            ];
            for q in neighbours.into_iter().flatten() {
                if region[q] == 0 && disparity[q] != invalid && (i32::from(disparity[q]) - value).abs() <= max_diff {
                    region[q] = label;
                    stack.push(q);
                }
            }
        }
        small.push(size <= max_size);
    }
    for (d, &r) in disparity.iter_mut().zip(&region) {
        if small[r as usize] {
            *d = invalid;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::filter;

    #[test]
    fn small_regions_go_and_large_ones_stay() {
        const X: i16 = -16;
        #[rustfmt::skip]
        let mut map = vec![
            10, 10, 10,  X, 50,
            10, 11, 10,  X,  X,
            10, 10, 30, 30,  X,
        ];
        filter(&mut map, 5, X, 2, 1);
        #[rustfmt::skip]
        assert_eq!(map, vec![
            10, 10, 10, X, X,
            10, 11, 10, X, X,
            10, 10,  X, X, X,
        ]);
    }
}
