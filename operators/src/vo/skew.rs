//! A pair's skew read off its images, for pairs whose stamps do not say it
//! (video files, bags without per-camera stamps) or say it wrong (a driver's
//! clock offset). A rectified right image taken late shows each point on the
//! row the image motion has carried it to by then: a track's right row lies
//! on its left row's path to the next frame, the skew's fraction of the frame
//! interval along ([`RowsMeter`]). Rows are the observable because they hold
//! nothing else: a disparity mixes the skew with the depth. Forward motion
//! spreads the rows away from the horizon and a walker's gait or a car's
//! pitch moves them all, so a moving rig's rows pin its skew down, and a
//! still one's skew does not matter. What the rows' paths share beyond their
//! model (a car's vibration) is left to a shift common to the pair's rows, as
//! large as the recent pairs have shown it. Each pair's measurement is folded with
//! the cameras' slowly drifting offset ([`SkewEstimate`]), by how well each
//! is known.

use super::fading::FadingMean;

/// Where a track's row goes over a frame interval, and how much lower the
/// right image shows it than the left one does, px. Its row `s` of the
/// interval on is `s·flow + s²·bend` below its left row (a parabola through
/// three frames' rows: the track's vertical speed changes within a frame, a
/// walker's gait reversing it several times a second).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowShift {
    /// The row's rate, px per frame interval.
    pub flow_px: f64,
    /// Half the change of that rate over the interval, px.
    pub bend_px: f64,
    /// Its right row less its left row, px.
    pub shift_px: f64,
}

impl RowShift {
    /// A row seen at three frames, the pair's own the middle one: `came_px` its change
    /// into that frame, over an interval `ratio` times as long as the next one, and
    /// `goes_px` its change over the next (dropped frames space them unevenly). The right
    /// row lies on the way out, and the rates are per next interval.
    pub fn between(came_px: f64, goes_px: f64, ratio: f64, shift_px: f64) -> Self {
        // The parabola through -came_px at -ratio, 0 at 0 and goes_px at 1.
        let span = ratio * (1.0 + ratio);
        Self {
            flow_px: (goes_px * ratio * ratio + came_px) / span,
            bend_px: (goes_px * ratio - came_px) / span,
            shift_px,
        }
    }

    /// How much lower the row is `fraction` of a frame interval on, px.
    pub fn moved(&self, fraction: f64) -> f64 {
        fraction * (self.flow_px + fraction * self.bend_px)
    }
}

/// One pair's skew as its rows show it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Right capture time less left, as a fraction of the frame interval.
    pub fraction: f64,
    /// Its variance, from the rows' scatter about the fit.
    pub variance: f64,
}

/// Tracks that move less than this, px per frame, do not count towards the
/// least number that measures a skew: their shift is all noise.
const LEAST_FLOW_PX: f64 = 0.5;

/// Fewer tracks than this, moving at least [`LEAST_FLOW_PX`], measure nothing.
const LEAST_TRACKS: usize = 8;

/// The rows' scatter is taken as at least this, px: Lucas-Kanade's precision,
/// so that a handful of rows that happen to agree do not claim a perfect fit.
const LEAST_ROW_NOISE_PX: f64 = 0.05;

/// How much further off a pair's measurement is than its rows' scatter says (standard
/// deviations): the rows' mean is not as good as that of independent rows, their paths' model
/// still missing some of what they share. Against the simulator's true skews, on the three
/// default 20 s runs (not the seeds the results are reported on), the scatter's sigma was 2.2-2.4
/// times too small (median over a run).
const ROWS_ERROR_PER_SCATTER: f64 = 2.2;

/// What the rows' common misfit is taken as before any pair has shown it, px: as good as free.
const START_COMMON_PX: f64 = 1.0;

/// How many pairs' worth that start is: a guess the first pairs overrule.
const START_COMMON_PAIRS: f64 = 0.01;

/// Tukey's biweight constant, in robust standard deviations: 95% efficiency
/// on normal noise, and a row off by more (a mismatch) weighs nothing.
pub(super) const TUKEY: f64 = 4.685;

/// The skews searched, fractions of a frame interval either way: a pair
/// further apart is not a pair.
const SEARCHED: f64 = 1.5;

/// The search's step, fraction of a frame interval.
const STEP: f64 = 0.02;

/// Gauss-Newton steps after the search, each at most [`STEP`].
const REFINEMENTS: usize = 6;

/// Reads pairs' skews off their rows ([`RowsMeter::measure`]), learning how far the rows of
/// a pair are off their paths' parabola together. That shared misfit is what a three-frame
/// parabola cannot follow (a car's 4 and 9 Hz pitch is a period every 3-8 frames), and a pitch
/// moves every row alike: read as skew, it was 2.2 ms RMS off the car's truth, with a +0.8 ms
/// bias. So each pair's rows are given a common shift of their own, as large as the recent
/// pairs' misfits have been: where the path is smooth (a walk) the shift is held near none and
/// the rows' common motion measures the skew too; where it is not (the car) the skew is measured
/// by how the shifts differ with the rows' rates, forward motion spreading the rows from the
/// horizon.
#[derive(Debug, Clone, Copy)]
pub struct RowsMeter {
    /// Mean square of the pairs' common misfit, px².
    common: FadingMean,
}

impl Default for RowsMeter {
    fn default() -> Self {
        Self { common: FadingMean::new(START_COMMON_PX * START_COMMON_PX, 1.0 / START_COMMON_PAIRS, MEMORY_PAIRS) }
    }
}

impl RowsMeter {
    /// The skew that best explains the rows' shifts under [`RowShift::moved`] plus a common
    /// shift, robustly (Tukey's biweight). A parabola is met twice by a row, so a local fit
    /// can settle on the wrong meeting: the whole range is searched first, then the best is
    /// refined by Gauss-Newton. `None` when too few tracks move vertically to tell.
    ///
    /// `tracked` are the rows of tracks seen moving into the pair's frame, `fresh` those of
    /// corners found in it, whose path before it is only extrapolated (at the rate after).
    /// A right image taken early lies on that part of the path, so an early skew is measured
    /// again on the tracked rows alone where enough of them move: with the fresh ones a
    /// walker's gait, which turns the rows' motion round within a frame, pulled an open-field
    /// run's early skews 0.8 ms towards 0 on average.
    pub fn measure(&mut self, tracked: &[RowShift], fresh: &[RowShift]) -> Option<Measurement> {
        let (mut measurement, mut misfit_px) = fit(&[tracked, fresh].concat(), self.common.value())?;
        if measurement.fraction < 0.0
            && !fresh.is_empty()
            && let Some(refit) = fit(tracked, self.common.value())
        {
            (measurement, misfit_px) = refit;
        }
        self.common.add(misfit_px * misfit_px, 1.0);
        Some(measurement)
    }
}

/// The skew of [`RowsMeter::measure`] with the common shift known to `common_variance` (px²)
/// about none, and the rows' common misfit at that skew, px.
fn fit(rows: &[RowShift], common_variance: f64) -> Option<(Measurement, f64)> {
    if rows.iter().filter(|r| r.flow_px.abs() >= LEAST_FLOW_PX).count() < LEAST_TRACKS {
        return None;
    }
    let shifted = |fraction: f64| rows.iter().map(move |r| r.shift_px - r.moved(fraction));
    let misfit = |fraction: f64| median(shifted(fraction).collect()).unwrap_or(0.0);
    let steps = (SEARCHED / STEP).round() as i32;
    // Each skew searched, with the common shift that fits the rows best there.
    let searched: Vec<(f64, f64)> =
        (-steps..=steps).map(|i| f64::from(i) * STEP).map(|fraction| (fraction, misfit(fraction))).collect();
    // The rows' noise: their scatter about the skew and common shift that fit them best.
    let scatter = |fraction: f64, common: f64| {
        median(shifted(fraction).map(|r| (r - common).abs()).collect()).unwrap_or(f64::INFINITY)
    };
    let least = searched.iter().map(|&(f, common)| scatter(f, common)).fold(f64::INFINITY, f64::min);
    let scale = (1.4826 * least).max(LEAST_ROW_NOISE_PX);
    let limit = TUKEY * scale;
    let weight = |residual: f64| (1.0 - (residual / limit).powi(2)).max(0.0).powi(2);
    // The common shift's prior, in rows' weights: a misfit is not known better than the mean
    // of the rows' noise, so it is never held tighter than that.
    let n = rows.len() as f64;
    let held = (scale * scale / common_variance).min(n);
    let kept = n / (n + held);
    let cost = |fraction: f64, common: f64| -> f64 {
        shifted(fraction).map(|r| 1.0 - (1.0 - ((r - common) / limit).powi(2).min(1.0)).powi(3)).sum()
    };
    let costs: Vec<(f64, f64, f64)> =
        searched.iter().map(|&(f, misfit)| (cost(f, kept * misfit), f, kept * misfit)).collect();
    let (_, mut fraction, mut common) = *costs.iter().min_by(|a, b| a.0.total_cmp(&b.0))?;
    let mut information = 0.0;
    for _ in 0..REFINEMENTS {
        // Normal equations in (skew, common shift), the shift's prior added to its own.
        let (mut ss, mut s1, mut c1, mut sr, mut cr) = (0.0, 0.0, held, 0.0, -held * common);
        for (r, shifted) in rows.iter().zip(shifted(fraction)) {
            let residual = shifted - common;
            let w = weight(residual);
            let slope = r.flow_px + 2.0 * fraction * r.bend_px;
            ss += w * slope * slope;
            s1 += w * slope;
            c1 += w;
            sr += w * slope * residual;
            cr += w * residual;
        }
        let det = ss * c1 - s1 * s1;
        if det.is_nan() || det <= 0.0 {
            return None;
        }
        fraction += ((sr * c1 - s1 * cr) / det).clamp(-STEP, STEP);
        common += (ss * cr - s1 * sr) / det;
        // What the rows tell of the skew, the common shift left to them.
        information = det / c1;
    }
    let (mut total, mut weighted) = (0.0, 0.0);
    for shifted in shifted(fraction) {
        let w = weight(shifted - common);
        total += w;
        weighted += w * shifted;
    }
    let misfit_px = if total > 0.0 { weighted / total } else { 0.0 };
    let variance = (ROWS_ERROR_PER_SCATTER * scale).powi(2) / information;
    Some((Measurement { fraction, variance }, misfit_px)).filter(|(m, _)| m.fraction.is_finite())
}

/// The median (`None` for no values).
pub(super) fn median(mut values: Vec<f64>) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let middle = values.len() / 2;
    Some(*values.select_nth_unstable_by(middle, f64::total_cmp).1)
}

/// Pairs over which the cameras' offset is averaged: free-running cameras
/// drift against each other over seconds.
const MEMORY_PAIRS: f64 = 100.0;

/// What is assumed before any pair is measured, ns (1 sigma): up to a frame
/// either way at 30 fps.
const START_SIGMA_NS: f64 = 20e6;

/// Below this, ns (1 sigma), the pair-to-pair spread is not trusted to be
/// smaller: cheap webcams' capture times wander by a millisecond.
const LEAST_SPREAD_NS: f64 = 1e6;

/// A measurement this many standard deviations off the offset is a bad
/// frame (mismatched rows), not the cameras' skew.
const PLAUSIBLE_SIGMAS: f64 = 4.0;

/// Measured pairs before the stamps' disagreement with the images is told.
const PAIRS_BEFORE_VERDICT: u32 = 100;

/// A disagreement above this, ns, is told: a 5 ms error triples the ATE of a
/// walk, while the images' estimate of single pairs is off by 1-1.5 ms RMS
/// and its mean by up to about 2 ms over a stretch of slow motion.
const TOLD_DISAGREEMENT_NS: f64 = 2.5e6;

/// The running estimate of a stereo stream's skew: the cameras' offset (a
/// fading mean of the pairs' measurements), each pair's skew about it (its
/// measurement and the offset weighed by their variances: the pair-to-pair
/// spread is measured too, so pairs that are each paired anew, a frame's
/// skew independent of the last, follow their own measurement, while cameras
/// with a steady offset are smoothed), and how the pairs' stamps disagree
/// with the images.
#[derive(Debug, Clone, Copy)]
pub struct SkewEstimate {
    /// The cameras' offset, ns.
    offset: FadingMean,
    /// Mean squared deviation of the pairs' skews from the offset, ns².
    spread: FadingMean,
    /// Stamps' skew less the images', ns.
    disagreement: FadingMean,
    /// Pairs that had both.
    compared: u32,
    /// Whether the disagreement has been told.
    told: bool,
}

/// One pair's skew, ns: the images' estimate and the stamps' disagreement with them so far.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PairSkew {
    /// The images' estimate of this pair's skew, ns.
    pub estimated_ns: f64,
    /// The stamps' skew less the images', averaged over the pairs so far, ns (once both were seen).
    pub disagreement_ns: Option<f64>,
}

impl Default for SkewEstimate {
    fn default() -> Self {
        let start = START_SIGMA_NS * START_SIGMA_NS;
        Self {
            offset: FadingMean::new(0.0, start, MEMORY_PAIRS),
            spread: FadingMean::new(start, 1.0, MEMORY_PAIRS),
            disagreement: FadingMean::new(0.0, start, MEMORY_PAIRS),
            compared: 0,
            told: false,
        }
    }
}

impl SkewEstimate {
    /// The skew expected of the next pair before its rows are seen, and its variance (ns, ns²).
    pub fn prior(&self) -> (f64, f64) {
        (self.offset.value(), self.spread_ns2() + self.offset.variance())
    }

    fn spread_ns2(&self) -> f64 {
        self.spread.value().max(LEAST_SPREAD_NS * LEAST_SPREAD_NS)
    }

    /// A measurement (ns, ns²) close enough to the offset to be the cameras' skew, not a bad frame.
    fn plausible(&self, measured: Option<(f64, f64)>) -> Option<(f64, f64)> {
        let (offset, prior_variance) = self.prior();
        measured
            .filter(|(ns, variance)| (ns - offset).powi(2) <= PLAUSIBLE_SIGMAS.powi(2) * (prior_variance + variance))
    }

    /// What a pair's measurement (ns, ns²) makes of its skew, ns: the measurement and the prior
    /// weighed by their variances (the prior's mean without a measurement, or with one too far
    /// off to be the cameras' skew).
    pub fn estimate(&self, measured: Option<(f64, f64)>) -> f64 {
        let (offset, prior_variance) = self.prior();
        self.plausible(measured)
            .map_or(offset, |(ns, variance)| (offset * variance + ns * prior_variance) / (prior_variance + variance))
    }

    /// Folds in one pair: its measurement (ns, ns²) if its images gave one, and the skew its
    /// stamps give if they do; returns the pair's [`SkewEstimate::estimate`].
    pub fn update(&mut self, measured: Option<(f64, f64)>, stamped_ns: Option<f64>) -> PairSkew {
        let (offset, estimated_ns, plausible) = (self.prior().0, self.estimate(measured), self.plausible(measured));
        if let Some((ns, variance)) = plausible {
            self.offset.add(ns, self.spread_ns2() + variance);
            self.spread.add(((ns - offset).powi(2) - variance).max(0.0), 1.0);
        }
        if let (Some((ns, variance)), Some(stamped)) = (plausible, stamped_ns) {
            self.disagreement.add(stamped - ns, variance + LEAST_SPREAD_NS * LEAST_SPREAD_NS);
            self.compared += 1;
        }
        let disagreement_ns = (self.compared > 0).then(|| self.disagreement.value());
        if let Some(disagreement) = disagreement_ns.filter(|d| d.abs() > TOLD_DISAGREEMENT_NS)
            && self.compared >= PAIRS_BEFORE_VERDICT
            && !self.told
        {
            self.told = true;
            tracing::warn!(
                disagreement_ms = disagreement / 1e6,
                "vo.stereo: the pairs' stamped skew disagrees with the images' by more than 2.5 ms \
                 (a clock offset between the cameras' stamps?); with `skew = \"estimated\"` the images' is used"
            );
        }
        PairSkew { estimated_ns, disagreement_ns }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows of `n` tracks of a pair whose right image is `fraction` of a frame late,
    /// every tenth one a mismatch a few pixels off.
    fn rows(fraction: f64, n: usize) -> Vec<RowShift> {
        (0..n)
            .map(|i| {
                let flow_px = ((i * 37 % 41) as f64 - 20.0) / 8.0;
                let noise = ((i * 53 % 17) as f64 - 8.0) / 80.0;
                let mismatch = if i % 10 == 3 { 4.0 } else { 0.0 };
                let bend_px = flow_px / 3.0;
                let row = RowShift { flow_px, bend_px, shift_px: 0.0 };
                RowShift { shift_px: row.moved(fraction) + noise + mismatch, ..row }
            })
            .collect()
    }

    #[test]
    fn an_early_skew_is_measured_on_the_rows_tracked_into_the_frame() {
        // Fresh corners' rows, their path before the frame taken as their rate after it: wrong
        // where the rows' motion bends (a walker's gait), which an early right image shows.
        let as_fresh = |rows: Vec<RowShift>| -> Vec<RowShift> {
            rows.into_iter().map(|r| RowShift { flow_px: r.flow_px + r.bend_px, bend_px: 0.0, ..r }).collect()
        };
        let early = -0.4;
        let (tracked, fresh) = (rows(early, 150), as_fresh(rows(early, 150)));
        let told_apart = RowsMeter::default().measure(&tracked, &fresh).expect("a measurement");
        let mixed = RowsMeter::default().measure(&[tracked, fresh].concat(), &[]).expect("a measurement");
        println!(
            "early skew {early}: {} on the tracked rows, {} with the fresh ones",
            told_apart.fraction, mixed.fraction
        );
        assert!((told_apart.fraction - early).abs() < 0.01 && (mixed.fraction - early).abs() > 0.03);
        // A late right image lies where the fresh rows' path is seen: they count.
        let late = 0.4;
        let (tracked, fresh) = (rows(late, 150), as_fresh(rows(late, 150)));
        let both = RowsMeter::default().measure(&tracked, &fresh).expect("a measurement");
        assert_eq!(both, RowsMeter::default().measure(&[tracked, fresh].concat(), &[]).unwrap());
    }

    #[test]
    fn rows_measure_the_skew_despite_mismatches() {
        for fraction in [-0.3, 0.0, 0.45, 0.9] {
            let m = RowsMeter::default().measure(&rows(fraction, 300), &[]).expect("a measurement");
            assert!((m.fraction - fraction).abs() < 0.01, "{} for {fraction}", m.fraction);
            assert!(
                m.variance > 0.0 && m.variance.sqrt() < ROWS_ERROR_PER_SCATTER * 0.01,
                "sigma {}",
                m.variance.sqrt()
            );
        }
    }

    /// 200 rows of a pair `fraction` of a frame late moving `flow_px(i)` a frame, with a little
    /// noise, all `misfit_px` off their parabola.
    fn shared(fraction: f64, flow_px: impl Fn(usize) -> f64, misfit_px: f64) -> Vec<RowShift> {
        (0..200)
            .map(|i| {
                let row = RowShift { flow_px: flow_px(i), bend_px: 0.1, shift_px: 0.0 };
                let noise = ((i * 53 % 17) as f64 - 8.0) / 160.0;
                RowShift { shift_px: row.moved(fraction) + misfit_px + noise, ..row }
            })
            .collect()
    }

    #[test]
    fn a_misfit_the_rows_share_is_not_read_as_skew() {
        // A car's vibration: every pair's rows 0.3 px off together, either way; forward motion
        // spreads their rates over 1-3 px a frame. Read as skew, the misfit alone would be
        // 0.3 / 2 = 0.15 of a frame.
        let spread = |i: usize| 1.0 + (i * 37 % 41) as f64 / 20.0;
        let mut meter = RowsMeter::default();
        for pair in 0..100 {
            let misfit = if pair % 2 == 0 { 0.3 } else { -0.3 };
            let m = meter.measure(&shared(0.4, spread, misfit), &[]).expect("a measurement");
            assert!((m.fraction - 0.4).abs() < 0.02, "pair {pair}: {}", m.fraction);
        }
    }

    #[test]
    fn rows_on_a_smooth_path_measure_the_skew_by_their_common_motion_too() {
        // A walker's pitch moves every row alike: 2 px a frame, spread by 0.1 px at most. The
        // rows' common motion is what tells the skew, once the pairs have shown that their
        // paths are parabolas.
        let alike = |i: usize| 2.0 + (i % 3) as f64 / 20.0;
        let mut meter = RowsMeter::default();
        let mut last = None;
        for _ in 0..100 {
            last = meter.measure(&shared(0.4, alike, 0.0), &[]);
        }
        let m = last.expect("a measurement");
        assert!((m.fraction - 0.4).abs() < 0.01 && m.variance.sqrt() < 0.05, "{m:?}");
    }

    #[test]
    fn a_row_between_unevenly_spaced_frames_follows_its_path() {
        // A row at y(t) = 30 t - 400 t² px (t in s), seen at -66.7 ms (a frame dropped
        // before this one), 0 and +33.3 ms.
        let y = |t: f64| 30.0 * t - 400.0 * t * t;
        let (before, after) = (2.0 / 30.0, 1.0 / 30.0);
        let row = RowShift::between(y(0.0) - y(-before), y(after), before / after, 0.0);
        for fraction in [-0.5, 0.25, 0.8] {
            assert!((row.moved(fraction) - y(fraction * after)).abs() < 1e-12, "at {fraction}");
        }
        // Evenly spaced, it is the mean rate and half the change.
        let even = RowShift::between(1.0, 3.0, 1.0, 0.5);
        assert_eq!(even, RowShift { flow_px: 2.0, bend_px: 1.0, shift_px: 0.5 });
    }

    #[test]
    fn rows_that_do_not_move_measure_nothing() {
        let still: Vec<RowShift> =
            (0..100).map(|i| RowShift { flow_px: 0.1, bend_px: 0.0, shift_px: i as f64 / 100.0 }).collect();
        let mut meter = RowsMeter::default();
        assert_eq!(meter.measure(&still, &[]), None);
        assert_eq!(meter.measure(&rows(0.5, 5), &[]), None, "too few tracks");
        let nan = vec![RowShift { flow_px: f64::NAN, bend_px: 0.0, shift_px: 1.0 }; 20];
        assert_eq!(meter.measure(&nan, &[]), None);
    }

    #[test]
    fn a_steady_offset_is_smoothed_and_independent_skews_are_followed() {
        let mut steady = SkewEstimate::default();
        let mut last = None;
        for i in 0..200 {
            // 12 ms with 2 ms of measurement noise.
            let noise = if i % 2 == 0 { 2e6 } else { -2e6 };
            last = Some(steady.update(Some((12e6 + noise, 4e12)), Some(12e6)));
        }
        let last = last.unwrap();
        assert!((last.estimated_ns - 12e6).abs() < 1.0e6, "steady cameras: {} ms", last.estimated_ns / 1e6);
        assert!(last.disagreement_ns.unwrap().abs() < 0.5e6);

        let mut independent = SkewEstimate::default();
        let mut worst: f64 = 0.0;
        for i in 0..200 {
            let truth = (i * 7 % 33) as f64 * 1e6;
            let estimate = independent.update(Some((truth, 0.25e12)), None);
            if i > 20 {
                worst = worst.max((estimate.estimated_ns - truth).abs());
            }
        }
        assert!(worst < 1.5e6, "a pair's own precise measurement wins: off by up to {} ms", worst / 1e6);
    }

    #[test]
    fn stamps_off_by_a_constant_are_told_and_wild_measurements_ignored() {
        let mut estimate = SkewEstimate::default();
        let mut last = None;
        for i in 0..100 {
            let truth = (i * 7 % 33) as f64 * 1e6;
            last = Some(estimate.update(Some((truth, 0.25e12)), Some(truth + 5e6)));
        }
        let disagreement = last.unwrap().disagreement_ns.unwrap();
        assert!((disagreement - 5e6).abs() < 0.3e6, "{} ms", disagreement / 1e6);
        let before = estimate.prior();
        estimate.update(Some((5e9, 1e12)), None);
        estimate.update(Some((f64::NAN, 1e12)), None);
        assert_eq!(estimate.prior(), before, "a skew of seconds is a bad frame");
    }
}
