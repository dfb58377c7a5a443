//! Early stopping of hopeless runs: the median stopping rule of Google Vizier (Golovin et al.
//! 2017, "Google Vizier: A Service for Black-Box Optimization", §3.2.2): a run is stopped at
//! step `s` when its best return so far is strictly worse than the median, over the completed
//! runs, of their running averages up to `s`.

use crate::plot::curves::Curve;

/// The mean of `curve`'s values at x ≤ `step` (`None` when it has none there).
pub(crate) fn running_average(curve: &Curve, step: f64) -> Option<f64> {
    let n = curve.x.partition_point(|&x| x <= step);
    (n > 0).then(|| curve.y[..n].iter().sum::<f64>() / n as f64)
}

/// Whether the median rule stops `candidate` at `step`, given the completed runs' curves;
/// never with fewer than `min_completed` completed runs that reached `step`.
pub(crate) fn median_rule(candidate: &Curve, completed: &[&Curve], step: f64, min_completed: usize) -> bool {
    let averages: Vec<f64> = completed
        .iter()
        .filter(|c| c.x.last().is_some_and(|&x| x >= step))
        .filter_map(|c| running_average(c, step))
        .collect();
    if averages.len() < min_completed.max(1) {
        return false;
    }
    let n = candidate.x.partition_point(|&x| x <= step);
    let Some(best) = candidate.y[..n].iter().copied().reduce(f64::max) else { return false };
    crate::bench::stats::median(&averages).is_some_and(|median| best < median)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(points: &[(f64, f64)]) -> Curve {
        Curve { x: points.iter().map(|p| p.0).collect(), y: points.iter().map(|p| p.1).collect() }
    }

    #[test]
    fn a_run_below_the_median_of_running_averages_is_stopped() {
        // Completed runs' running averages at step 20: (10+20)/2 = 15, (30+50)/2 = 40, 60.
        let done = [
            curve(&[(10.0, 10.0), (20.0, 20.0), (30.0, 90.0)]),
            curve(&[(10.0, 30.0), (20.0, 50.0), (30.0, 99.0)]),
            curve(&[(10.0, 60.0), (20.0, 60.0), (30.0, 60.0)]),
        ];
        let refs: Vec<&Curve> = done.iter().collect();
        assert_eq!(running_average(&done[1], 20.0), Some(40.0));
        // Best so far 39 < median 40: stopped; 40 is not strictly worse: kept.
        assert!(median_rule(&curve(&[(10.0, 39.0), (20.0, 5.0)]), &refs, 20.0, 3));
        assert!(!median_rule(&curve(&[(10.0, 40.0), (20.0, 5.0)]), &refs, 20.0, 3));
        // Too few completed runs, or none that reached the step, or nothing reported yet.
        assert!(!median_rule(&curve(&[(10.0, 0.0)]), &refs[..2], 20.0, 3));
        assert!(!median_rule(&curve(&[(10.0, 0.0)]), &refs, 31.0, 1));
        assert!(!median_rule(&curve(&[(25.0, 0.0)]), &refs, 20.0, 3));
    }
}
