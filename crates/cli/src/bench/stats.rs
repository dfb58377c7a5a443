//! Aggregate statistics over seeds (Agarwal et al. 2021, "Deep Reinforcement Learning at the
//! Edge of the Statistical Precipice", NeurIPS): the interquartile mean and a percentile
//! stratified-bootstrap confidence interval, as pure functions.

use rand::{Rng, SeedableRng};

/// The percentile bootstrap's settings.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BootstrapParams {
    /// Number of resamples (rliable's default is 2000; Agarwal et al. 2021, section 4).
    pub resamples: usize,
    /// Two-sided coverage of the interval.
    pub confidence: f64,
    /// Seed of the resampling RNG, fixed so that a report is reproducible.
    pub seed: u64,
}

impl Default for BootstrapParams {
    fn default() -> Self {
        Self { resamples: 2000, confidence: 0.95, seed: 0x4845_5244 }
    }
}

/// Interquartile mean: the mean of the values left after discarding the lowest and highest
/// `floor(n / 4)` (Agarwal et al. 2021; rliable's `iqm` is `scipy.stats.trim_mean(x, 0.25)`,
/// which trims `int(0.25 * n)` from each end). `None` for no values.
pub(crate) fn iqm(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let kept = &v[cut..v.len() - cut];
    Some(kept.iter().sum::<f64>() / kept.len() as f64)
}

/// Median (the mean of the two middle values for even n). `None` for no values.
pub(crate) fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}

/// The q-quantile (q in [0, 1]) of sorted values, linearly interpolated between order
/// statistics (NumPy's default `percentile` method, which rliable's intervals use).
pub(crate) fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (pos - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Percentile confidence interval of `statistic` over a stratified bootstrap: each resample
/// draws, with replacement, as many runs from each stratum (task) as it holds, and applies
/// `statistic` to all the drawn runs together (Agarwal et al. 2021, section 4; a single
/// stratum is the ordinary bootstrap over seeds). `None` when there are no runs.
pub(crate) fn stratified_bootstrap_ci(
    strata: &[&[f64]],
    statistic: impl Fn(&[f64]) -> Option<f64>,
    params: &BootstrapParams,
) -> Option<(f64, f64)> {
    if strata.iter().all(|s| s.is_empty()) || params.resamples == 0 {
        return None;
    }
    let mut rng = rand::rngs::SmallRng::seed_from_u64(params.seed);
    let mut draw = Vec::with_capacity(strata.iter().map(|s| s.len()).sum());
    let mut stats = Vec::with_capacity(params.resamples);
    for _ in 0..params.resamples {
        draw.clear();
        for s in strata.iter().filter(|s| !s.is_empty()) {
            draw.extend((0..s.len()).map(|_| s[rng.random_range(0..s.len())]));
        }
        stats.extend(statistic(&draw));
    }
    if stats.is_empty() {
        return None;
    }
    stats.sort_by(f64::total_cmp);
    let alpha = (1.0 - params.confidence) / 2.0;
    Some((quantile_sorted(&stats, alpha), quantile_sorted(&stats, 1.0 - alpha)))
}
