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

/// Median milliseconds of each of `calls`, run in turn `runs` times after a
/// warm-up each, and the median over the rounds of the first call's time
/// over each one's: taken in turn, all see the same noise, so the ratios
/// hold where the times drift.
#[allow(dead_code)] // each benchmark compiles this module; not all compare
pub fn interleaved_ms(runs: u32, calls: &mut [&mut dyn FnMut()]) -> (Vec<f64>, Vec<f64>) {
    calls.iter_mut().for_each(|call| call());
    let rounds: Vec<Vec<f64>> = (0..runs)
        .map(|_| {
            let time = |call: &mut &mut dyn FnMut()| {
                let started = Instant::now();
                call();
                started.elapsed().as_secs_f64() * 1e3
            };
            calls.iter_mut().map(time).collect()
        })
        .collect();
    let median = |mut values: Vec<f64>| {
        values.sort_by(f64::total_cmp);
        values[values.len() / 2]
    };
    let times = (0..calls.len()).map(|i| median(rounds.iter().map(|r| r[i]).collect())).collect();
    let ratios = (0..calls.len()).map(|i| median(rounds.iter().map(|r| r[0] / r[i]).collect())).collect();
    (times, ratios)
}
