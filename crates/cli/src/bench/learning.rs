//! `herd bench learning`: time to threshold and final return of every preset over seeds.
//!
//! For each preset `configs/<name>.toml` and seeds 1..=N this runs a real
//! `herd train <preset> --set seed=S --run-dir <tmp> --quiet` as a child process, reads the run's
//! `summary.json` ([`Summary`]) and prints one line per run and one summary per preset. An
//! unsolved run (`herd train` exits with status 2) is a result, not an error; a run that fails
//! (another exit status, or no summary) is reported and left out of the statistics.
//!
//! The aggregate statistics follow Agarwal et al. 2021, "Deep Reinforcement Learning at the Edge
//! of the Statistical Precipice" (NeurIPS): the interquartile mean ([`iqm`]) with a percentile
//! stratified-bootstrap confidence interval ([`stratified_bootstrap_ci`]). Both are pure
//! functions in [`super::stats`].
//!
//! The child runs in its own process group (so that `herd train`'s learner and actors go with
//! it): dropping the [`Children`] guard, or SIGINT / SIGTERM to this process, terminates the
//! whole group.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use herd_learner::run::Summary;
use serde_json::json;

#[cfg(test)]
use super::stats::quantile_sorted;
pub(crate) use super::stats::{BootstrapParams, iqm, median, stratified_bootstrap_ci};
use crate::child::{Children, InterruptGuard};

/// What to run.
#[derive(Debug, Clone)]
pub(crate) struct LearningOptions {
    /// Seeds per preset: 1..=seeds (the issue asks for 5).
    pub seeds: u64,
    /// Preset file stems in `configs_dir`; empty: every `*.toml` there.
    pub presets: Vec<String>,
    /// Where the presets live (relative to the working directory).
    pub configs_dir: PathBuf,
    /// Keep every run directory here (`herd plot DIR` draws them) instead of deleting it.
    pub keep_runs: Option<PathBuf>,
}

impl Default for LearningOptions {
    fn default() -> Self {
        Self { seeds: 5, presets: Vec::new(), configs_dir: PathBuf::from("configs"), keep_runs: None }
    }
}

/// One `herd train` run: what its summary says, or why there is none.
#[derive(Debug, Clone)]
pub(crate) struct RunResult {
    pub seed: u64,
    /// The run's summary; `Err` holds why the run failed.
    pub summary: std::result::Result<Summary, String>,
    /// Wall seconds of the whole `herd train` command (start-up and shutdown included).
    pub command_seconds: f64,
}

/// One preset's figures over its seeds.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PresetSummary {
    pub seeds: usize,
    pub solved: usize,
    pub failed: usize,
    /// Over solved seeds only (`None` if none solved).
    pub median_seconds_to_threshold: Option<f64>,
    pub median_env_steps_to_threshold: Option<f64>,
    /// Over all finished seeds, an unsolved seed counting as its whole run (wall seconds /
    /// env steps): a censored time, so the IQM is a lower bound when some seeds did not solve.
    pub iqm_seconds_to_threshold: Option<f64>,
    pub iqm_seconds_to_threshold_ci95: Option<(f64, f64)>,
    pub iqm_env_steps_to_threshold: Option<f64>,
    pub iqm_final_mean_return: Option<f64>,
    pub iqm_final_mean_return_ci95: Option<(f64, f64)>,
}

/// Aggregates one preset's runs (pure: no processes, no files).
pub(crate) fn summarize(runs: &[RunResult], params: &BootstrapParams) -> PresetSummary {
    let ok: Vec<&Summary> = runs.iter().filter_map(|r| r.summary.as_ref().ok()).collect();
    let solved_s: Vec<f64> = ok.iter().filter_map(|s| s.solved_at_seconds).collect();
    let solved_n: Vec<f64> = ok.iter().filter_map(|s| s.solved_at_env_steps.map(|n| n as f64)).collect();
    let censored_s: Vec<f64> = ok.iter().map(|s| s.solved_at_seconds.unwrap_or(s.wall_seconds)).collect();
    let censored_n: Vec<f64> =
        ok.iter().map(|s| s.solved_at_env_steps.unwrap_or(s.env_steps) as f64).collect();
    let finals: Vec<f64> = ok.iter().filter_map(|s| s.final_mean_return).filter(|r| r.is_finite()).collect();
    PresetSummary {
        seeds: runs.len(),
        solved: ok.iter().filter(|s| s.solved).count(),
        failed: runs.len() - ok.len(),
        median_seconds_to_threshold: median(&solved_s),
        median_env_steps_to_threshold: median(&solved_n),
        iqm_seconds_to_threshold: iqm(&censored_s),
        iqm_seconds_to_threshold_ci95: stratified_bootstrap_ci(&[&censored_s], iqm, params),
        iqm_env_steps_to_threshold: iqm(&censored_n),
        iqm_final_mean_return: iqm(&finals),
        iqm_final_mean_return_ci95: stratified_bootstrap_ci(&[&finals], iqm, params),
    }
}

/// The presets to run: `(stem, path)`, sorted by stem.
pub(crate) fn list_presets(dir: &Path, wanted: &[String]) -> Result<Vec<(String, PathBuf)>> {
    if !wanted.is_empty() {
        return wanted
            .iter()
            .map(|stem| {
                let path = dir.join(format!("{stem}.toml"));
                anyhow::ensure!(path.is_file(), "preset {stem:?}: no {}", path.display());
                Ok((stem.clone(), path))
            })
            .collect();
    }
    let entries = std::fs::read_dir(dir).with_context(|| {
        format!("reading {} (run `herd bench learning` from the repository root)", dir.display())
    })?;
    let mut out = Vec::new();
    for e in entries {
        let path = e?.path();
        if path.extension().is_some_and(|x| x == "toml")
            && let Some(stem) = path.file_stem().and_then(|s| s.to_str())
        {
            out.push((stem.to_string(), path.clone()));
        }
    }
    anyhow::ensure!(!out.is_empty(), "no presets (*.toml) in {}", dir.display());
    out.sort();
    Ok(out)
}

/// Runs one preset for one seed; a failed run is an `Err` inside the result, an interrupt an
/// `Err` of the call.
fn run_one(exe: &Path, preset: &Path, seed: u64, scratch: &Path, keep: Option<&Path>) -> Result<RunResult> {
    let name = format!("{}-seed{seed}", preset.file_stem().and_then(|s| s.to_str()).unwrap_or("preset"));
    let run_dir = keep.unwrap_or(scratch).join(&name);
    let log_path = scratch.join(format!("{name}.log"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let mut cmd = Command::new(exe);
    cmd.arg("train")
        .arg(preset)
        .arg("--quiet")
        .arg("--set")
        .arg(format!("seed={seed}"))
        .arg("--run-dir")
        .arg(&run_dir)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    let t = Instant::now();
    let mut child = Children::default();
    child.spawn(&mut cmd, true, "herd train")?;
    let status = child.wait_interruptible(0)?;
    let command_seconds = t.elapsed().as_secs_f64();
    // Status 2 is `herd train`'s "budget ran out unsolved": still a result.
    let summary = match status.code() {
        Some(0 | 2) => std::fs::read(run_dir.join("summary.json"))
            .map_err(|e| format!("no summary.json ({e}); see {}", log_path.display()))
            .and_then(|b| {
                serde_json::from_slice::<Summary>(&b).map_err(|e| format!("bad summary.json: {e}"))
            }),
        _ => Err(format!("herd train exited with {status}; see {}", log_path.display())),
    };
    if summary.is_ok() && keep.is_none() {
        let _ = std::fs::remove_dir_all(&run_dir);
        let _ = std::fs::remove_file(&log_path);
    }
    Ok(RunResult { seed, summary, command_seconds })
}

fn run_line(preset: &str, r: &RunResult) -> serde_json::Value {
    match &r.summary {
        Ok(s) => json!({
            "suite": "learning", "kind": "run", "preset": preset, "env_id": s.env_id, "algo": s.algo,
            "seed": r.seed, "solved": s.solved, "solved_at_env_steps": s.solved_at_env_steps,
            "solved_at_seconds": s.solved_at_seconds, "final_mean_return": s.final_mean_return,
            "env_steps": s.env_steps, "wall_seconds": s.wall_seconds, "sps": s.sps,
            "command_seconds": r.command_seconds,
        }),
        Err(e) => json!({"suite": "learning", "kind": "run", "preset": preset, "seed": r.seed, "error": e}),
    }
}

fn summary_line(
    preset: &str,
    runs: &[RunResult],
    p: &PresetSummary,
    b: &BootstrapParams,
) -> serde_json::Value {
    let first = runs.iter().find_map(|r| r.summary.as_ref().ok());
    let pair = |ci: Option<(f64, f64)>| ci.map(|(lo, hi)| [lo, hi]);
    json!({
        "suite": "learning", "kind": "preset", "preset": preset,
        "env_id": first.map(|s| s.env_id.clone()), "algo": first.map(|s| s.algo.clone()),
        "seeds": p.seeds, "solved": p.solved, "failed": p.failed,
        "median_seconds_to_threshold": p.median_seconds_to_threshold,
        "median_env_steps_to_threshold": p.median_env_steps_to_threshold,
        "iqm_seconds_to_threshold": p.iqm_seconds_to_threshold,
        "iqm_seconds_to_threshold_ci95": pair(p.iqm_seconds_to_threshold_ci95),
        "iqm_env_steps_to_threshold": p.iqm_env_steps_to_threshold,
        "iqm_final_mean_return": p.iqm_final_mean_return,
        "iqm_final_mean_return_ci95": pair(p.iqm_final_mean_return_ci95),
        "medians_over": "solved seeds",
        "unsolved_counted_as": "the run's wall seconds / env steps (IQM of time to threshold)",
        "bootstrap": {"method": "percentile, stratified over seeds", "resamples": b.resamples, "seed": b.seed},
    })
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.digits$}"))
}

fn fmt_ci(v: Option<f64>, ci: Option<(f64, f64)>, digits: usize) -> String {
    match ci {
        Some((lo, hi)) => format!("{} [{lo:.digits$}, {hi:.digits$}]", fmt_opt(v, digits)),
        None => fmt_opt(v, digits),
    }
}

/// Runs every preset over its seeds and prints JSON lines (`json`) or a progress line per run
/// and a table at the end. Returns the per-preset figures; fails after printing everything if
/// any run failed, and at once if interrupted.
pub(crate) fn bench_learning(opts: &LearningOptions, json: bool) -> Result<Vec<(String, PresetSummary)>> {
    anyhow::ensure!(opts.seeds >= 1, "--seeds must be at least 1");
    let presets = list_presets(&opts.configs_dir, &opts.presets)?;
    let exe = std::env::current_exe().context("locating the herd executable")?;
    let scratch = std::env::temp_dir().join(format!("herd-bench-learning-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).with_context(|| format!("creating {}", scratch.display()))?;
    if let Some(k) = &opts.keep_runs {
        std::fs::create_dir_all(k).with_context(|| format!("creating {}", k.display()))?;
    }
    let _signals = InterruptGuard::install();
    let params = BootstrapParams::default();
    let mut out = Vec::new();
    let mut failed = 0;
    for (stem, path) in &presets {
        let mut runs = Vec::new();
        for seed in 1..=opts.seeds {
            let r = run_one(&exe, path, seed, &scratch, opts.keep_runs.as_deref())
                .with_context(|| format!("{stem}, seed {seed} (logs in {})", scratch.display()))?;
            if json {
                println!("{}", run_line(stem, &r));
            } else {
                match &r.summary {
                    Ok(s) => println!(
                        "{stem:<24} seed {seed:>2}: solved {:<5} at {:>8} s / {:>9} steps; final return {:>8}; {:.0} SPS",
                        s.solved,
                        fmt_opt(s.solved_at_seconds, 2),
                        s.solved_at_env_steps.map_or_else(|| "-".into(), |n| n.to_string()),
                        fmt_opt(s.final_mean_return, 1),
                        s.sps
                    ),
                    Err(e) => println!("{stem:<24} seed {seed:>2}: FAILED: {e}"),
                }
            }
            runs.push(r);
        }
        let p = summarize(&runs, &params);
        failed += p.failed;
        if json {
            println!("{}", summary_line(stem, &runs, &p, &params));
        }
        out.push((stem.clone(), p));
    }
    if !json {
        println!();
        println!(
            "{:<24} {:>7} {:>10} {:>11} {:>24} {:>11} {:>26}",
            "preset",
            "solved",
            "median s",
            "median steps",
            "IQM s [95% CI]",
            "IQM steps",
            "IQM final return [95% CI]"
        );
        for (stem, p) in &out {
            println!(
                "{stem:<24} {:>7} {:>10} {:>11} {:>24} {:>11} {:>26}",
                format!("{}/{}", p.solved, p.seeds),
                fmt_opt(p.median_seconds_to_threshold, 2),
                fmt_opt(p.median_env_steps_to_threshold, 0),
                fmt_ci(p.iqm_seconds_to_threshold, p.iqm_seconds_to_threshold_ci95, 2),
                fmt_opt(p.iqm_env_steps_to_threshold, 0),
                fmt_ci(p.iqm_final_mean_return, p.iqm_final_mean_return_ci95, 1),
            );
        }
        println!("(medians over solved seeds; IQMs count an unsolved seed as its whole run; CIs: percentile");
        println!(" bootstrap over seeds, {} resamples, Agarwal et al. 2021)", params.resamples);
    }
    let _ = std::fs::remove_dir(&scratch); // only if empty: failed runs keep their logs
    if failed > 0 {
        bail!("{failed} run(s) failed; their logs are in {}", scratch.display());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact up to the rounding of a handful of additions.
    const TOL: f64 = 1e-12;

    fn summary(solved_at: Option<(f64, u64)>, wall: f64, steps: u64, final_return: Option<f64>) -> Summary {
        Summary {
            run_id: "r".into(),
            env_id: "CartPole-v1".into(),
            algo: "ppo".into(),
            env_steps: steps,
            updates: 1,
            wall_seconds: wall,
            sps: steps as f64 / wall,
            solved: solved_at.is_some(),
            solved_at_env_steps: solved_at.map(|(_, n)| n),
            solved_at_seconds: solved_at.map(|(s, _)| s),
            final_mean_return: final_return,
            episodes: 10,
            rollouts_accepted: 1,
            rollouts_trained: 1,
            rejected: Default::default(),
            final_eval_return: None,
            best_eval_return: None,
        }
    }

    #[test]
    fn iqm_matches_hand_computed_values() {
        // n = 8: drop 2 from each end, mean of 3, 4, 5, 6.
        let one_to_eight: Vec<f64> = (1..=8).map(f64::from).collect();
        assert!((iqm(&one_to_eight).unwrap() - 4.5).abs() < TOL);
        // Order does not matter, and outliers are cut: n = 8 → mean of 2, 3, 4, 5.
        assert!((iqm(&[1000.0, 3.0, 1.0, 5.0, 2.0, -1000.0, 4.0, 6.0]).unwrap() - 3.5).abs() < TOL);
        // n = 5: floor(5/4) = 1 from each end (scipy's trim_mean(x, 0.25)): mean of 2, 3, 10.
        assert!((iqm(&[1.0, 2.0, 3.0, 10.0, 100.0]).unwrap() - 5.0).abs() < TOL);
        // n < 4 trims nothing: the plain mean.
        assert!((iqm(&[1.0, 2.0, 6.0]).unwrap() - 3.0).abs() < TOL);
        assert_eq!(iqm(&[7.5]), Some(7.5));
        assert_eq!(iqm(&[]), None);
    }

    #[test]
    fn median_odd_even_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }

    #[test]
    fn quantile_interpolates_like_numpy() {
        // numpy.percentile([1, 2, 3, 4], [2.5, 50, 97.5]) = [1.075, 2.5, 3.925].
        let v = [1.0, 2.0, 3.0, 4.0];
        assert!((quantile_sorted(&v, 0.025) - 1.075).abs() < TOL);
        assert!((quantile_sorted(&v, 0.5) - 2.5).abs() < TOL);
        assert!((quantile_sorted(&v, 0.975) - 3.925).abs() < TOL);
    }

    #[test]
    fn bootstrap_ci_contains_the_iqm_and_lies_within_the_data() {
        let x = [12.0, 15.0, 9.0, 20.0, 14.0, 11.0, 30.0, 13.0];
        let p = BootstrapParams::default();
        let (lo, hi) = stratified_bootstrap_ci(&[&x], iqm, &p).unwrap();
        let point = iqm(&x).unwrap();
        assert!(lo <= point && point <= hi, "[{lo}, {hi}] misses {point}");
        assert!(lo < hi);
        // Every resample's IQM is a mean of data points, so the interval stays inside the data.
        assert!(lo >= 9.0 && hi <= 30.0);
        // Fixed seed: the same interval twice; another seed: (almost surely) another one.
        assert_eq!(stratified_bootstrap_ci(&[&x], iqm, &p), Some((lo, hi)));
        assert_ne!(stratified_bootstrap_ci(&[&x], iqm, &BootstrapParams { seed: 1, ..p }), Some((lo, hi)));
    }

    #[test]
    fn bootstrap_degenerate_cases() {
        let p = BootstrapParams::default();
        // One seed: every resample is that seed.
        assert_eq!(stratified_bootstrap_ci(&[&[3.25]], iqm, &p), Some((3.25, 3.25)));
        // All seeds equal: a zero-width interval.
        assert_eq!(stratified_bootstrap_ci(&[&[2.0; 5]], iqm, &p), Some((2.0, 2.0)));
        assert_eq!(stratified_bootstrap_ci(&[&[]], iqm, &p), None);
        assert_eq!(stratified_bootstrap_ci(&[], iqm, &p), None);
    }

    #[test]
    fn stratified_bootstrap_resamples_within_each_stratum() {
        // Two tasks on very different scales: every resample takes exactly two runs from each,
        // so the mean of a resample is always (two of {0, 1} + two of {100, 101}) / 4.
        let a = [0.0, 1.0];
        let b = [100.0, 101.0];
        let mean = |v: &[f64]| Some(v.iter().sum::<f64>() / v.len() as f64);
        let (lo, hi) = stratified_bootstrap_ci(&[&a, &b], mean, &BootstrapParams::default()).unwrap();
        assert!(lo >= 50.0 && hi <= 51.0, "[{lo}, {hi}]");
    }

    #[test]
    fn summarize_counts_unsolved_as_the_whole_run_and_skips_failures() {
        let runs = vec![
            RunResult {
                seed: 1,
                summary: Ok(summary(Some((1.0, 100)), 3.0, 800, Some(480.0))),
                command_seconds: 4.0,
            },
            RunResult {
                seed: 2,
                summary: Ok(summary(Some((3.0, 300)), 4.0, 800, Some(490.0))),
                command_seconds: 5.0,
            },
            RunResult { seed: 3, summary: Ok(summary(None, 10.0, 800, Some(200.0))), command_seconds: 11.0 },
            RunResult { seed: 4, summary: Err("boom".into()), command_seconds: 0.1 },
        ];
        let p = summarize(&runs, &BootstrapParams::default());
        assert_eq!((p.seeds, p.solved, p.failed), (4, 2, 1));
        // Medians over the two solved seeds.
        assert_eq!(p.median_seconds_to_threshold, Some(2.0));
        assert_eq!(p.median_env_steps_to_threshold, Some(200.0));
        // IQM over three finished seeds (nothing trimmed), the unsolved one at its whole run.
        assert!((p.iqm_seconds_to_threshold.unwrap() - (1.0 + 3.0 + 10.0) / 3.0).abs() < TOL);
        assert!((p.iqm_env_steps_to_threshold.unwrap() - (100.0 + 300.0 + 800.0) / 3.0).abs() < TOL);
        assert!((p.iqm_final_mean_return.unwrap() - (480.0 + 490.0 + 200.0) / 3.0).abs() < TOL);
        let (lo, hi) = p.iqm_final_mean_return_ci95.unwrap();
        assert!(lo <= p.iqm_final_mean_return.unwrap() && p.iqm_final_mean_return.unwrap() <= hi);
    }

    #[test]
    fn summarize_with_nothing_solved() {
        let runs =
            vec![RunResult { seed: 1, summary: Ok(summary(None, 5.0, 1000, None)), command_seconds: 6.0 }];
        let p = summarize(&runs, &BootstrapParams::default());
        assert_eq!((p.solved, p.median_seconds_to_threshold, p.iqm_final_mean_return), (0, None, None));
        assert_eq!(p.iqm_seconds_to_threshold, Some(5.0));
        assert_eq!(p.iqm_seconds_to_threshold_ci95, Some((5.0, 5.0)));
    }

    #[test]
    fn list_presets_all_sorted_or_the_named_ones() {
        let dir = std::env::temp_dir().join(format!("herd-bench-learning-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for f in ["b.toml", "a.toml", "notes.md"] {
            std::fs::write(dir.join(f), "").unwrap();
        }
        let all = list_presets(&dir, &[]).unwrap();
        assert_eq!(all.iter().map(|(s, _)| s.as_str()).collect::<Vec<_>>(), ["a", "b"]);
        let named = list_presets(&dir, &["b".into()]).unwrap();
        assert_eq!(named, vec![("b".to_string(), dir.join("b.toml"))]);
        assert!(list_presets(&dir, &["missing".into()]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
