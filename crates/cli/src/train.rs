//! `herd train`: a learner and `actors.count` actors as separate processes on 127.0.0.1 (the
//! same code path as separate machines), with live progress and the run's summary at the end.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use herd_learner::args::LISTENING;
use herd_learner::config::{ConfigSource, DEFAULT_PRESET, TrainConfig, env_overrides};
use herd_learner::run::Summary;
use herd_wire::{ConnectOptions, pb};

use crate::child::{Children, InterruptGuard, interrupted};

/// `herd train`'s arguments.
#[derive(Debug, Args)]
pub(crate) struct TrainArgs {
    /// The training config: a preset's name (`herd presets`) or a TOML file.
    #[arg(default_value = DEFAULT_PRESET, value_name = "PRESET|FILE")]
    pub config: String,
    /// Override a config key (repeatable), e.g. `--set seed=3 --set total_env_steps=200000`;
    /// after the entries of $HERD_SET (comma-separated KEY=VALUE).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run directory (default: runs/<env>-<algo>-<unix time>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in --run-dir from its newest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// No live progress display (plain log lines instead).
    #[arg(long)]
    pub quiet: bool,
    /// Start the actors from this binary (a user's own actor with their environments
    /// registered, which takes `--learner URL`) instead of `herd actor`.
    #[arg(long, value_name = "PATH")]
    pub actor_bin: Option<PathBuf>,
    /// Python virtual environment for `gym:` environments, passed to the actors (default:
    /// $VIRTUAL_ENV, which they inherit).
    #[arg(long, value_name = "DIR")]
    pub python_venv: Option<PathBuf>,
}

/// `herd train`: a learner and N actors as separate processes on loopback.
pub(crate) fn train_main(args: TrainArgs) -> Result<Summary> {
    let source = ConfigSource::resolve(&args.config)?;
    let cfg = TrainConfig::from_source(&source, &[env_overrides(), args.set.clone()].concat())?;
    let run_dir = args.run_dir.clone().unwrap_or_else(|| {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let env = cfg.env_id.to_lowercase().replace([':', '/'], "-");
        PathBuf::from(format!("runs/{env}-{}-{now}", cfg.algo.name()))
    });
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let exe = std::env::current_exe().context("locating the herd executable")?;

    let mut learner_cmd = Command::new(&exe);
    learner_cmd
        .arg("learner")
        .arg("--config")
        .arg(source.arg())
        .arg("--listen")
        .arg("127.0.0.1:0")
        .arg("--run-dir")
        .arg(&run_dir);
    for s in &args.set {
        learner_cmd.arg("--set").arg(s);
    }
    if args.resume {
        learner_cmd.arg("--resume");
    }
    let learner_log = std::fs::File::create(logs.join("learner.log"))?;
    // SIGTERM/SIGINT to `herd train` stop the run the same way for every child: the flag ends
    // the loop below, and dropping `children` sends SIGTERM to the learner (which writes its
    // final checkpoint) and the actors, then waits for them.
    let _signals = InterruptGuard::install();
    let mut children = Children::default();
    let learner =
        children.spawn(learner_cmd.stdout(Stdio::piped()).stderr(learner_log), false, "the learner")?;
    let stdout = learner.stdout.take().ok_or_else(|| anyhow!("no learner stdout"))?;
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line)?;
    let addr = line
        .trim()
        .strip_prefix(LISTENING)
        .ok_or_else(|| anyhow!("the learner did not start (see {})", logs.join("learner.log").display()))?
        .to_string();
    let url = format!("http://{addr}");
    for i in 0..cfg.actors.count {
        let log = std::fs::File::create(logs.join(format!("actor-{i}.log")))?;
        let mut cmd = match &args.actor_bin {
            Some(bin) => Command::new(bin),
            None => {
                let mut c = Command::new(&exe);
                c.arg("actor");
                c
            }
        };
        cmd.arg("--learner").arg(&url).stdout(Stdio::null()).stderr(log);
        if let Some(venv) = &args.python_venv {
            cmd.arg("--python-venv").arg(venv);
        }
        children.spawn(&mut cmd, false, "an actor")?;
    }

    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let bar = (!args.quiet).then(|| {
        let bar = indicatif::ProgressBar::new(cfg.total_env_steps);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar
    });
    let mut client = None;
    loop {
        if interrupted() {
            tracing::info!("signal received: stopping the learner and the actors");
            break;
        }
        if let Some(status) = children.get(0).try_wait()? {
            if !status.success() {
                bail!("the learner exited with {status} (see {})", logs.join("learner.log").display());
            }
            break;
        }
        // Every actor stopped with an error (a broken or refused environment): nothing will
        // train, so stop and say why rather than wait for rollouts that cannot come.
        let actors = cfg.actors.count as usize;
        let mut failed = 0;
        for i in 1..=actors {
            if children.get(i).try_wait()?.is_some_and(|s| !s.success()) {
                failed += 1;
            }
        }
        if actors > 0 && failed == actors {
            let log = logs.join("actor-0.log");
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let last = text.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("").trim();
            bail!("every actor stopped with an error; the first's last words ({}):\n{last}", log.display());
        }
        if client.is_none() {
            client = rt
                .block_on(herd_wire::connect(&ConnectOptions { url: url.clone(), ..Default::default() }))
                .ok();
        }
        if let Some(c) = client.as_mut()
            && let Ok(s) = rt.block_on(c.status(pb::StatusRequest {}))
        {
            let s = s.into_inner();
            let msg = format!(
                "{:>8.0} SPS  return {:>7.1}  lag {:.1}  actors {}",
                s.sps, s.mean_return_last20, s.policy_lag_mean, s.connected_actors
            );
            match &bar {
                Some(b) => {
                    b.set_position(s.env_steps.min(cfg.total_env_steps));
                    b.set_message(msg);
                }
                None => tracing::info!(env_steps = s.env_steps, "{msg}"),
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    if let Some(b) = &bar {
        b.finish();
    }
    drop(children);
    let summary: Summary = serde_json::from_slice(
        &std::fs::read(run_dir.join("summary.json"))
            .with_context(|| format!("reading {}/summary.json", run_dir.display()))?,
    )?;
    println!(
        "{}: {} env steps in {:.2} s ({:.0} SPS); solved: {}{}; final mean return {:.1}; run dir {}",
        summary.env_id,
        summary.env_steps,
        summary.wall_seconds,
        summary.sps,
        summary.solved,
        summary
            .solved_at_seconds
            .map(|s| format!(" at {s:.2} s / {} steps", summary.solved_at_env_steps.unwrap_or(0)))
            .unwrap_or_default(),
        summary.final_mean_return.unwrap_or(f64::NAN),
        run_dir.display()
    );
    Ok(summary)
}
