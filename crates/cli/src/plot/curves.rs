//! Learning curves of run directories, and their aggregate over seeds: the interquartile mean
//! with a percentile-bootstrap band at each point of a common x grid (Agarwal et al. 2021, as
//! `herd bench learning` reports final returns).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use herd_learner::config::TrainConfig;

use crate::bench::stats::{BootstrapParams, iqm, stratified_bootstrap_ci};

/// The x axis of a plot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum XAxis {
    /// Environment steps trained on (`metrics.csv`'s `env_steps`).
    Steps,
    /// Seconds since the run started (`wall_seconds`).
    Seconds,
}

impl XAxis {
    /// The axis label.
    pub(crate) fn label(self) -> &'static str {
        match self {
            XAxis::Steps => "environment steps",
            XAxis::Seconds => "wall seconds",
        }
    }
}

/// A curve: x ascending, with its y values.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Curve {
    /// x values, ascending.
    pub x: Vec<f64>,
    /// y values, finite.
    pub y: Vec<f64>,
}

impl Curve {
    /// The last y at or before `x` (the curve as a step function); `None` before its first point.
    pub(crate) fn at(&self, x: f64) -> Option<f64> {
        let i = self.x.partition_point(|&v| v <= x);
        (i > 0).then(|| self.y[i - 1])
    }
}

/// One run directory's curves.
#[derive(Debug, Clone)]
pub(crate) struct Run {
    /// Its resolved config (`config.toml`).
    pub config: TrainConfig,
    /// Mean return of the last 20 training episodes (`metrics.csv`).
    pub train: Curve,
    /// Mean return of the periodic evaluations (`eval.csv`), when the run has them.
    pub eval: Curve,
}

/// Episodes the training curve averages over (the learner's "mean of the last 20").
const WINDOW: usize = 20;

/// Reads `dir/config.toml`, the training curve — the mean of the last 20 returns after every
/// episode from `episodes.csv`, or the once-a-second `mean_return_last20` of `metrics.csv` for a
/// run without it — and, if present, `dir/eval.csv`.
pub(crate) fn read_run(dir: &Path, x: XAxis) -> Result<Run> {
    let config = TrainConfig::load(&dir.join("config.toml"), &[])
        .with_context(|| format!("{}: not a run directory (no readable config.toml)", dir.display()))?;
    let episodes = dir.join("episodes.csv");
    let train = if episodes.exists() {
        rolling_mean(&read_csv(&episodes, x, "episode_return")?, WINDOW)
    } else {
        read_csv(&dir.join("metrics.csv"), x, "mean_return_last20")?
    };
    let eval_path = dir.join("eval.csv");
    let eval = if eval_path.exists() { read_csv(&eval_path, x, "mean_return")? } else { Curve::default() };
    Ok(Run { config, train, eval })
}

/// The column `y` against `env_steps` or `wall_seconds` of a CSV file with a header line; rows
/// whose y is not finite (no episode finished yet) are skipped. A resumed run appends to the
/// file; rows whose x goes back are the crashed session's and replace nothing: x stays
/// ascending by dropping every earlier row at or past a row's x.
pub(crate) fn read_csv(path: &Path, x: XAxis, y: &str) -> Result<Curve> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column {name}", path.display()))
    };
    let xi = col(match x {
        XAxis::Steps => "env_steps",
        XAxis::Seconds => "wall_seconds",
    })?;
    let yi = col(y)?;
    let mut curve = Curve::default();
    for (n, line) in lines.enumerate() {
        let fields: Vec<&str> = line.split(',').collect();
        let (Some(xs), Some(ys)) = (fields.get(xi), fields.get(yi)) else {
            bail!("{}: line {} has {} fields", path.display(), n + 2, fields.len());
        };
        let (xv, yv): (f64, f64) = match (xs.trim().parse(), ys.trim().parse()) {
            (Ok(a), Ok(b)) => (a, b),
            _ => bail!("{}: line {}: not numbers: {xs:?}, {ys:?}", path.display(), n + 2),
        };
        if !(xv.is_finite() && yv.is_finite()) {
            continue;
        }
        if curve.x.last().is_some_and(|&last| xv < last) {
            while curve.x.last().is_some_and(|&last| last >= xv) {
                curve.x.pop();
                curve.y.pop();
            }
        }
        curve.x.push(xv);
        curve.y.push(yv);
    }
    Ok(curve)
}

/// At each point, the mean of the last `window` values up to it (fewer at the start).
pub(crate) fn rolling_mean(curve: &Curve, window: usize) -> Curve {
    let mut out = Curve { x: curve.x.clone(), y: Vec::with_capacity(curve.y.len()) };
    let mut sum = 0.0;
    for (i, &v) in curve.y.iter().enumerate() {
        sum += v;
        if i >= window {
            sum -= curve.y[i - window];
        }
        out.y.push(sum / (i + 1).min(window) as f64);
    }
    out
}

/// The interquartile mean of several runs' curves over a common grid, with its bootstrap band.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Band {
    /// Grid points.
    pub x: Vec<f64>,
    /// IQM over the runs at each point.
    pub iqm: Vec<f64>,
    /// Lower end of the confidence band.
    pub lo: Vec<f64>,
    /// Upper end.
    pub hi: Vec<f64>,
}

/// IQM and 95 % stratified-bootstrap band of `curves` at `points` evenly spaced x values from
/// the latest first point to the earliest last point (where every run has a value). A single
/// curve gives its own values and no width.
pub(crate) fn aggregate(curves: &[&Curve], points: usize, params: &BootstrapParams) -> Band {
    let live: Vec<&&Curve> = curves.iter().filter(|c| !c.x.is_empty()).collect();
    let (Some(start), Some(end)) = (
        live.iter().map(|c| c.x[0]).reduce(f64::max),
        live.iter().map(|c| *c.x.last().unwrap_or(&0.0)).reduce(f64::min),
    ) else {
        return Band::default();
    };
    if end < start || points == 0 {
        return Band::default();
    }
    let mut band = Band::default();
    for i in 0..points {
        let x = if points == 1 { end } else { start + (end - start) * i as f64 / (points - 1) as f64 };
        let ys: Vec<f64> = live.iter().filter_map(|c| c.at(x)).collect();
        let Some(m) = iqm(&ys) else { continue };
        let (lo, hi) = if ys.len() > 1 {
            stratified_bootstrap_ci(&[&ys], iqm, params).unwrap_or((m, m))
        } else {
            (m, m)
        };
        band.x.push(x);
        band.iqm.push(m);
        band.lo.push(lo);
        band.hi.push(hi);
    }
    band
}

/// Run directories named on the command line: a directory with a `config.toml` is a run; any
/// other directory stands for the runs directly inside it.
pub(crate) fn expand_run_dirs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.join("config.toml").is_file() {
            out.push(p.clone());
        } else if p.is_dir() {
            let mut inner: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|d| d.join("config.toml").is_file())
                .collect();
            if inner.is_empty() {
                bail!("{}: neither a run directory (no config.toml) nor a folder of runs", p.display());
            }
            inner.sort();
            out.extend(inner);
        } else {
            bail!("{}: no such run directory", p.display());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(points: &[(f64, f64)]) -> Curve {
        Curve { x: points.iter().map(|p| p.0).collect(), y: points.iter().map(|p| p.1).collect() }
    }

    #[test]
    fn the_rolling_mean_is_over_the_last_window_values() {
        let c = curve(&[(1.0, 2.0), (2.0, 4.0), (3.0, 6.0), (4.0, 8.0)]);
        assert_eq!(rolling_mean(&c, 2).y, [2.0, 3.0, 5.0, 7.0]);
        assert_eq!(rolling_mean(&c, 20).y, [2.0, 3.0, 4.0, 5.0]);
    }

    #[test]
    fn a_curve_is_a_step_function() {
        let c = curve(&[(1.0, 10.0), (3.0, 30.0)]);
        assert_eq!(
            (c.at(0.5), c.at(1.0), c.at(2.9), c.at(3.0), c.at(99.0)),
            (None, Some(10.0), Some(10.0), Some(30.0), Some(30.0))
        );
    }

    #[test]
    fn aggregate_is_the_iqm_over_runs_on_the_common_range() {
        // Four runs; at every x the IQM of the four values drops the lowest and highest: at 10,
        // {100, 200, 300, 50} gives (100 + 200) / 2.
        let runs = [
            curve(&[(0.0, 0.0), (10.0, 100.0)]),
            curve(&[(0.0, 1.0), (10.0, 200.0)]),
            curve(&[(0.0, 2.0), (10.0, 300.0)]),
            curve(&[(2.0, 50.0), (12.0, 400.0)]),
        ];
        let refs: Vec<&Curve> = runs.iter().collect();
        let b = aggregate(&refs, 3, &BootstrapParams::default());
        assert_eq!(b.x, [2.0, 6.0, 10.0]);
        assert_eq!(b.iqm, [1.5, 1.5, 150.0]);
        for i in 0..3 {
            assert!(b.lo[i] <= b.iqm[i] && b.iqm[i] <= b.hi[i], "{b:?}");
        }
        assert!(b.hi[2] > b.lo[2]);
        let one = aggregate(&refs[..1], 2, &BootstrapParams::default());
        assert_eq!(
            (one.iqm.clone(), one.lo.clone(), one.hi.clone()),
            (vec![0.0, 100.0], vec![0.0, 100.0], vec![0.0, 100.0])
        );
    }

    #[test]
    fn a_resumed_runs_csv_keeps_x_ascending() {
        let dir = std::env::temp_dir().join(format!("herd-plot-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("metrics.csv");
        std::fs::write(
            &p,
            "wall_seconds,env_steps,mean_return_last20\n1,100,NaN\n2,200,5\n3,300,6\n2.5,250,7\n4,400,8\n",
        )
        .unwrap();
        let c = read_csv(&p, XAxis::Steps, "mean_return_last20").unwrap();
        assert_eq!(c, curve(&[(200.0, 5.0), (250.0, 7.0), (400.0, 8.0)]));
        // Several episodes end in one rollout: equal steps are kept.
        std::fs::write(&p, "wall_seconds,env_steps,episode_return\n1,100,1\n1,100,2\n2,200,3\n").unwrap();
        let c = read_csv(&p, XAxis::Steps, "episode_return").unwrap();
        assert_eq!(c, curve(&[(100.0, 1.0), (100.0, 2.0), (200.0, 3.0)]));
        std::fs::write(&p, "wall_seconds,env_steps\n1,100\n").unwrap();
        let e = read_csv(&p, XAxis::Steps, "mean_return_last20").unwrap_err().to_string();
        assert!(e.contains("no column mean_return_last20"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
