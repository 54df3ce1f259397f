//! What the benchmarks share.

use std::time::Instant;

/// Median milliseconds of `runs` calls after one warm-up call (the median
/// resists this VM's noisy neighbours).
pub fn median_ms(runs: u32, mut call: impl FnMut()) -> f64 {
    call();
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let started = Instant::now();
            call();
            started.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}
