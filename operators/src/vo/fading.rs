//! A running mean that forgets: each value weighed by how well it is known,
//! old ones fading, so that a quantity that drifts slowly is followed while
//! one poorly known value cannot move it far.

/// A weighted mean whose old values fade.
#[derive(Debug, Clone, Copy)]
pub struct FadingMean {
    value: f64,
    /// Summed inverse variances of the values so far, faded.
    weight: f64,
    /// How much of the weight each new value keeps of the old.
    keep: f64,
}

impl FadingMean {
    /// Starts at `start`, weighing as a value known to `start_variance`; a value's weight
    /// fades to a third in about `memory` values.
    pub fn new(start: f64, start_variance: f64, memory: f64) -> Self {
        Self { value: start, weight: 1.0 / start_variance, keep: 1.0 - 1.0 / memory.max(1.0) }
    }

    /// The mean.
    pub fn value(&self) -> f64 {
        self.value
    }

    /// How well the mean is known: its variance, were the values independent.
    pub fn variance(&self) -> f64 {
        1.0 / self.weight
    }

    /// Folds in `x`, known to `variance`; a non-finite value or a variance that is not positive is ignored.
    pub fn add(&mut self, x: f64, variance: f64) {
        if !(x.is_finite() && variance.is_finite() && variance > 0.0) {
            return;
        }
        let w = 1.0 / variance;
        self.weight *= self.keep;
        self.value = (self.value * self.weight + x * w) / (self.weight + w);
        self.weight += w;
    }
}
