//! `herd sweep PRESET|FILE --grid KEY=V1,V2 --random KEY=log:LO..HI --trials N --seeds K`:
//! hyperparameter search over `--set` keys ([`space`]). Every trial runs for seeds `1..=K`, each
//! seed a `herd train` child process, `--jobs` at a time; a run whose return falls below the
//! median of the completed runs at a quarter, half or three quarters of its budget is stopped
//! ([`prune`], Vizier's median rule). Results go to `OUT/results.jsonl` as they come (one line
//! per run, then one per trial) and the trials are printed ranked by the IQM over seeds of the
//! objective: the final return (an evaluation's where the run has `[eval]`), or the seconds to
//! solve.

pub(crate) mod prune;
pub(crate) mod space;

use std::collections::VecDeque;
use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use herd_learner::config::{ConfigSource, TrainConfig, env_overrides};
use herd_learner::run::Summary;
use rand::SeedableRng;
use serde_json::json;

use crate::bench::stats::{BootstrapParams, iqm, stratified_bootstrap_ci};
use crate::child::{Children, InterruptGuard, interrupted};
use crate::plot::curves::{Curve, XAxis};
use space::{Space, parse_grid, parse_random};

/// `herd sweep`'s arguments.
#[derive(Debug, Args)]
pub(crate) struct SweepArgs {
    /// The base config: a preset's name or a TOML file.
    #[arg(value_name = "PRESET|FILE")]
    pub config: String,
    /// A grid key and its values: `--grid ppo.lr=1e-3,3e-4` (repeatable; every combination).
    #[arg(long = "grid", value_name = "KEY=V1,V2,…")]
    pub grid: Vec<String>,
    /// A random key: `KEY=LO..HI`, `KEY=log:LO..HI`, `KEY=int:LO..HI` or `KEY=choice:A,B`
    /// (repeatable; drawn afresh for every trial).
    #[arg(long = "random", value_name = "KEY=DIST")]
    pub random: Vec<String>,
    /// Trials per grid point (default: 1, or 20 with --random).
    #[arg(long)]
    pub trials: Option<usize>,
    /// Seeds per trial: 1..=N.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Runs at a time (each is a learner and its actors).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// What ranks the trials: the final return (higher is better) or the seconds to the solve
    /// threshold (solved seeds first, then lower is better).
    #[arg(long, default_value = "return", value_parser = ["return", "time"])]
    pub objective: String,
    /// Early stopping: Vizier's median rule, or none.
    #[arg(long, default_value = "median", value_parser = ["median", "none"])]
    pub prune: String,
    /// Completed runs the median rule needs before it stops anything.
    #[arg(long, default_value_t = 3)]
    pub prune_after: usize,
    /// Override a key of every trial (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output directory (default: sweeps/<config>-<unix time>): the runs, their logs and
    /// results.jsonl.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Seed of the random keys' draws.
    #[arg(long, default_value_t = 0)]
    pub sweep_seed: u64,
}

/// One `herd train` of the sweep.
#[derive(Debug, Clone)]
struct RunSpec {
    trial: usize,
    seed: u64,
    sets: Vec<String>,
    dir: PathBuf,
    total_env_steps: u64,
}

/// How a run ended.
#[derive(Debug, Clone)]
struct RunEnd {
    spec: RunSpec,
    status: &'static str,
    summary: Option<Summary>,
    objective: Option<f64>,
}

/// One ranked trial.
#[derive(Debug, Clone)]
pub(crate) struct TrialResult {
    /// Its index.
    pub trial: usize,
    /// Its keys.
    pub params: Vec<(String, String)>,
    /// IQM of the objective over its seeds (over the solved ones for `time`).
    pub iqm: Option<f64>,
    /// Seeds solved.
    pub solved: usize,
    /// Seeds stopped by the median rule.
    pub pruned: usize,
}

/// Runs the sweep; returns the trials, best first.
pub(crate) fn sweep_main(args: SweepArgs) -> Result<Vec<TrialResult>> {
    let mut space = Space::default();
    for g in &args.grid {
        space.grid.push(parse_grid(g)?);
    }
    for r in &args.random {
        space.random.push(parse_random(r)?);
    }
    let per_point = args.trials.unwrap_or(if space.random.is_empty() { 1 } else { 20 });
    let mut rng = rand::rngs::SmallRng::seed_from_u64(args.sweep_seed);
    let trials = space.trials(per_point, &mut rng);
    anyhow::ensure!(args.seeds >= 1 && args.jobs >= 1, "--seeds and --jobs must be at least 1");
    let source = ConfigSource::resolve(&args.config)?;
    let out = args.out.clone().unwrap_or_else(|| {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let stem = std::path::Path::new(&args.config).file_stem().and_then(|s| s.to_str()).unwrap_or("sweep");
        PathBuf::from(format!("sweeps/{stem}-{now}"))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    // Every trial's config is resolved (and so checked) before anything starts.
    let mut queue = VecDeque::new();
    for (t, params) in trials.iter().enumerate() {
        let mut sets = args.set.clone();
        sets.extend(params.iter().map(|(k, v)| format!("{k}={v}")));
        for seed in 1..=args.seeds {
            let mut with_seed = sets.clone();
            with_seed.push(format!("seed={seed}"));
            let cfg = TrainConfig::from_source(&source, &[env_overrides(), with_seed.clone()].concat())
                .with_context(|| format!("trial {t} ({})", show_params(params)))?;
            let dir = out.join(format!("trial-{t:03}-seed{seed}"));
            queue.push_back(RunSpec {
                trial: t,
                seed,
                sets: with_seed,
                dir,
                total_env_steps: cfg.total_env_steps,
            });
        }
    }
    println!(
        "sweep of {}: {} trial(s) × {} seed(s), {} at a time, into {}",
        source.label(),
        trials.len(),
        args.seeds,
        args.jobs,
        out.display()
    );
    let results_path = out.join("results.jsonl");
    let mut results = std::fs::File::create(&results_path)
        .with_context(|| format!("creating {}", results_path.display()))?;
    let exe = std::env::current_exe().context("locating the herd executable")?;
    let _signals = InterruptGuard::install();
    let time = args.objective == "time";
    let mut running: Vec<(RunSpec, Children, usize)> = Vec::new();
    let mut completed: Vec<Curve> = Vec::new();
    let mut ends: Vec<RunEnd> = Vec::new();
    while !queue.is_empty() || !running.is_empty() {
        if interrupted() {
            bail!("interrupted; the finished runs are in {}", results_path.display());
        }
        while running.len() < args.jobs
            && let Some(spec) = queue.pop_front()
        {
            let children = start(&exe, &source, &spec)?;
            running.push((spec, children, 0));
        }
        let mut i = 0;
        while i < running.len() {
            let (spec, children, checks) = &mut running[i];
            let exited = children.get(0).try_wait()?;
            let mut stop = None;
            if let Some(status) = exited {
                stop = Some(if matches!(status.code(), Some(0 | 2)) { "done" } else { "failed" });
            } else if args.prune == "median" {
                let curve = read_curve(&spec.dir);
                let last = curve.x.last().copied().unwrap_or(0.0);
                while *checks < 3 && last >= spec.total_env_steps as f64 * 0.25 * (*checks + 1) as f64 {
                    let at = spec.total_env_steps as f64 * 0.25 * (*checks + 1) as f64;
                    *checks += 1;
                    let refs: Vec<&Curve> = completed.iter().collect();
                    if prune::median_rule(&curve, &refs, at, args.prune_after) {
                        stop = Some("pruned");
                        break;
                    }
                }
            }
            let Some(status) = stop else {
                i += 1;
                continue;
            };
            let (spec, children, _) = running.swap_remove(i);
            // A pruned run gets SIGTERM: it writes its final checkpoint and summary.
            drop(children);
            let summary = std::fs::read(spec.dir.join("summary.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<Summary>(&b).ok());
            let status = if status == "done" && summary.is_none() { "failed" } else { status };
            if status == "done" {
                completed.push(read_curve(&spec.dir));
            }
            let objective = summary.as_ref().and_then(|s| objective(s, time));
            let end = RunEnd { spec, status, summary, objective };
            writeln!(results, "{}", run_line(&end, &trials[end.spec.trial]))?;
            results.flush()?;
            println!(
                "  trial {:3} seed {}: {:7} objective {}",
                end.spec.trial,
                end.spec.seed,
                end.status,
                end.objective.map(|v| format!("{v:.2}")).unwrap_or_else(|| "—".into())
            );
            ends.push(end);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let ranked = rank(&trials, &ends, time);
    let params = BootstrapParams::default();
    for r in &ranked {
        let values: Vec<f64> =
            ends.iter().filter(|e| e.spec.trial == r.trial).filter_map(|e| e.objective).collect();
        let ci = if values.len() > 1 { stratified_bootstrap_ci(&[&values], iqm, &params) } else { None };
        let line = json!({
            "trial": r.trial, "params": params_json(&r.params), "objective": args.objective,
            "iqm": r.iqm, "ci95": ci.map(|(a, b)| [a, b]), "seeds": args.seeds, "solved": r.solved, "pruned": r.pruned,
        });
        writeln!(results, "{line}")?;
    }
    print_table(&ranked, time);
    println!("results: {}", results_path.display());
    Ok(ranked)
}

fn start(exe: &std::path::Path, source: &ConfigSource, spec: &RunSpec) -> Result<Children> {
    let _ = std::fs::remove_dir_all(&spec.dir);
    let log_path = spec.dir.with_extension("log");
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let mut cmd = Command::new(exe);
    cmd.arg("train").arg(source.arg()).arg("--quiet").arg("--run-dir").arg(&spec.dir);
    for s in &spec.sets {
        cmd.arg("--set").arg(s);
    }
    cmd.stdin(Stdio::null()).stdout(log.try_clone()?).stderr(log);
    let mut children = Children::default();
    children.spawn(&mut cmd, true, "herd train")?;
    Ok(children)
}

/// The run's training curve so far (empty while it has none).
fn read_curve(dir: &std::path::Path) -> Curve {
    crate::plot::curves::read_csv(&dir.join("metrics.csv"), XAxis::Steps, "mean_return_last20")
        .unwrap_or_default()
}

fn objective(s: &Summary, time: bool) -> Option<f64> {
    if time { s.solved_at_seconds } else { s.final_eval_return.or(s.final_mean_return) }
}

fn show_params(params: &[(String, String)]) -> String {
    if params.is_empty() {
        return "the base config".into();
    }
    params.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(" ")
}

fn params_json(params: &[(String, String)]) -> serde_json::Value {
    serde_json::Value::Object(params.iter().map(|(k, v)| (k.clone(), json!(v))).collect())
}

fn run_line(e: &RunEnd, params: &[(String, String)]) -> serde_json::Value {
    json!({
        "trial": e.spec.trial, "seed": e.spec.seed, "params": params_json(params), "status": e.status,
        "objective": e.objective, "run_dir": e.spec.dir.display().to_string(),
        "env_steps": e.summary.as_ref().map(|s| s.env_steps), "solved": e.summary.as_ref().map(|s| s.solved),
        "solved_at_seconds": e.summary.as_ref().and_then(|s| s.solved_at_seconds),
        "final_mean_return": e.summary.as_ref().and_then(|s| s.final_mean_return),
    })
}

/// The trials ranked: by IQM return (highest first), or by seeds solved and then IQM seconds
/// to solve (lowest first). Trials without a value come last.
fn rank(trials: &[Vec<(String, String)>], ends: &[RunEnd], time: bool) -> Vec<TrialResult> {
    let mut out: Vec<TrialResult> = trials
        .iter()
        .enumerate()
        .map(|(t, params)| {
            let mine: Vec<&RunEnd> = ends.iter().filter(|e| e.spec.trial == t).collect();
            let values: Vec<f64> = mine.iter().filter_map(|e| e.objective).collect();
            TrialResult {
                trial: t,
                params: params.clone(),
                iqm: iqm(&values),
                solved: mine.iter().filter(|e| e.summary.as_ref().is_some_and(|s| s.solved)).count(),
                pruned: mine.iter().filter(|e| e.status == "pruned").count(),
            }
        })
        .collect();
    out.sort_by(|a, b| {
        let key = |r: &TrialResult| r.iqm.map(|v| if time { v } else { -v }).unwrap_or(f64::INFINITY);
        if time { b.solved.cmp(&a.solved).then(key(a).total_cmp(&key(b))) } else { key(a).total_cmp(&key(b)) }
    });
    out
}

fn print_table(ranked: &[TrialResult], time: bool) {
    println!("\nrank  trial  {:>10}  solved  pruned  params", if time { "IQM s" } else { "IQM return" });
    for (i, r) in ranked.iter().enumerate() {
        println!(
            "{:>4}  {:>5}  {:>10}  {:>6}  {:>6}  {}",
            i + 1,
            r.trial,
            r.iqm.map(|v| format!("{v:.2}")).unwrap_or_else(|| "—".into()),
            r.solved,
            r.pruned,
            show_params(&r.params)
        );
    }
}
