//! The command-line front ends: `herd train | eval | status | bench`, and the role entry
//! points shared by `herd learner` / `herd-learner` and `herd actor` / `herd-actor`.

use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use herd_core::Env;
use herd_core::policy::{ActBatch, Behaviour};
use herd_core::vec_env::{Actions, VecEnv};
use herd_core::wire::pb;
use rand::SeedableRng;

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::run::{LearnerOptions, Summary, run_learner};

/// The line the learner prints on stdout once it accepts calls.
pub const LISTENING: &str = "herd-learner listening on ";

/// Logs to stderr, filtered by `RUST_LOG` (default `info`).
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// `herd-learner`'s arguments.
#[derive(Debug, clap::Parser)]
#[command(name = "herd-learner", version, about = "The herd learner: trains from actors' rollouts over gRPC")]
pub struct LearnerArgs {
    /// The TOML training config.
    #[arg(long)]
    pub config: PathBuf,
    /// Address to serve gRPC on (port 0: any free port; the chosen one is printed).
    #[arg(long, default_value = "0.0.0.0:50051")]
    pub listen: SocketAddr,
    /// Directory for checkpoints, metrics and the resolved config.
    #[arg(long, default_value = "runs/learner")]
    pub run_dir: PathBuf,
    /// Continue from the newest checkpoint in the run directory.
    #[arg(long)]
    pub resume: bool,
    /// Override a config key: `--set impala.lr=3e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Runs a learner in this process until its budget is reached or a signal arrives.
pub fn learner_main(args: LearnerArgs) -> Result<()> {
    let config = TrainConfig::load(&args.config, &args.set)?;
    let summary = run_learner(
        LearnerOptions { config, listen: args.listen, run_dir: args.run_dir, resume: args.resume },
        |addr| {
            println!("{LISTENING}{addr}");
            let _ = std::io::stdout().flush();
        },
    )?;
    tracing::info!(
        env_steps = summary.env_steps,
        solved = summary.solved,
        wall_seconds = summary.wall_seconds,
        "learner finished"
    );
    Ok(())
}

/// `herd train`'s arguments.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// The TOML training config.
    #[arg(default_value = "configs/cartpole-impala.toml")]
    pub config: PathBuf,
    /// Override a config key (repeatable), e.g. `--set seed=3 --set total_env_steps=200000`.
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
}

struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            terminate(c);
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        for c in &mut self.0 {
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Sends SIGTERM (the roles checkpoint or finish cleanly on it).
pub fn terminate(c: &Child) {
    #[cfg(unix)]
    // SAFETY: kill(2) on a child's pid; at worst the process already exited.
    unsafe {
        libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// `herd train`: a learner and N actors as separate processes on loopback.
pub fn train_main(args: TrainArgs) -> Result<Summary> {
    let cfg = TrainConfig::load(&args.config, &args.set)?;
    let run_dir = args.run_dir.clone().unwrap_or_else(|| {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        PathBuf::from(format!("runs/{}-{}-{now}", cfg.env_id.to_lowercase(), cfg.algo.name()))
    });
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let exe = std::env::current_exe().context("locating the herd executable")?;

    let mut learner_cmd = Command::new(&exe);
    learner_cmd
        .arg("learner")
        .arg("--config")
        .arg(&args.config)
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
    let mut learner =
        learner_cmd.stdout(Stdio::piped()).stderr(learner_log).spawn().context("starting the learner")?;
    let stdout = learner.stdout.take().ok_or_else(|| anyhow!("no learner stdout"))?;
    let mut children = Children(vec![learner]);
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
        let child = Command::new(&exe)
            .arg("actor")
            .arg("--learner")
            .arg(&url)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .context("starting an actor")?;
        children.0.push(child);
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
        if let Some(status) = children.0[0].try_wait()? {
            if !status.success() {
                bail!("the learner exited with {status} (see {})", logs.join("learner.log").display());
            }
            break;
        }
        if client.is_none() {
            client = rt.block_on(pb::learner_client::LearnerClient::connect(url.clone())).ok();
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

/// `herd eval`'s arguments.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A run directory (its newest checkpoint) or a `policy.safetensors` file.
    pub path: PathBuf,
    /// Episodes to run.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Environment id (default: the run's, from its config.toml).
    #[arg(long)]
    pub env: Option<String>,
    /// Seed of the evaluation environments.
    #[arg(long, default_value_t = 1_000_000)]
    pub seed: u64,
}

/// Deterministic evaluation: mean ± std of the returns of `episodes` episodes.
pub fn eval_main(args: EvalArgs) -> Result<(f64, f64)> {
    let (policy_file, config_file) = if args.path.is_dir() {
        let dir = checkpoint::list(&args.path)?
            .pop()
            .ok_or_else(|| anyhow!("{}: no checkpoint found", args.path.display()))?;
        (checkpoint::policy_path(&dir), Some(dir.join("config.toml")))
    } else {
        let cfg = args.path.parent().map(|p| p.join("config.toml"));
        (args.path.clone(), cfg)
    };
    let env_id = match (&args.env, config_file.filter(|p| p.exists())) {
        (Some(e), _) => e.clone(),
        (None, Some(cfg)) => TrainConfig::load(&cfg, &[])?.env_id,
        (None, None) => bail!("cannot tell the environment: pass --env"),
    };
    let bytes = herd_core::policy::params::read_file(&policy_file)?;
    let policy = Behaviour::from_bytes(&bytes, &policy_file.display().to_string())?;
    let returns = evaluate(&policy, &env_id, args.episodes, args.seed)?;
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    println!("{env_id}: {mean:.2} ± {std:.2} over {} episodes ({})", returns.len(), policy_file.display());
    Ok((mean, std))
}

/// Returns of `episodes` deterministic episodes (one environment per episode, stepped together).
pub fn evaluate(policy: &Behaviour, env_id: &str, episodes: usize, seed: u64) -> Result<Vec<f64>> {
    let mut venv = VecEnv::make(env_id, episodes.max(1), seed, 1)?;
    if venv.obs_dim() != policy.obs_dim() {
        bail!("the policy expects {} observation values, {env_id} has {}", policy.obs_dim(), venv.obs_dim());
    }
    let continuous = venv.action_space().is_continuous();
    let mut done = vec![None; episodes.max(1)];
    let mut act = ActBatch::default();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let limit = herd_core::make(env_id, 0)?.max_episode_steps().unwrap_or(10_000) as usize + 1;
    for _ in 0..limit {
        policy.act(venv.obs(), 0.0, &mut rng, true, None, &mut act)?;
        if continuous {
            venv.step(Actions::Continuous(&act.continuous))?;
        } else {
            venv.step(Actions::Discrete(&act.discrete))?;
        }
        for e in venv.completed_episodes() {
            done[e.env].get_or_insert(e.episode_return);
        }
        if done.iter().all(Option::is_some) {
            break;
        }
    }
    Ok(done.into_iter().flatten().collect())
}

/// `herd status`'s arguments.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// The learner's URL, e.g. http://127.0.0.1:50051.
    pub url: String,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Environment variable holding the bearer token.
    #[arg(long, default_value = "HERD_TOKEN")]
    pub token_env: String,
}

/// Prints a running learner's `Status`.
pub fn status_main(args: StatusArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let s = rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(args.url.clone())?.connect().await?;
        let token = std::env::var(&args.token_env).ok();
        let mut client = pb::learner_client::LearnerClient::with_interceptor(
            channel,
            move |mut req: tonic::Request<()>| {
                if let Some(t) = &token
                    && let Ok(v) = format!("Bearer {t}").parse()
                {
                    req.metadata_mut().insert("authorization", v);
                }
                Ok(req)
            },
        );
        Ok::<_, anyhow::Error>(client.status(pb::StatusRequest {}).await?.into_inner())
    })?;
    if args.json {
        let rejected: serde_json::Map<String, serde_json::Value> =
            s.rejected.iter().map(|r| (r.reason.clone(), r.count.into())).collect();
        let v = serde_json::json!({
            "run_id": s.run_id, "env_id": s.env_id, "algo": s.algo, "env_steps": s.env_steps, "sps": s.sps,
            "updates": s.updates, "policy_version": s.policy_version, "connected_actors": s.connected_actors,
            "policy_lag_mean": s.policy_lag_mean, "policy_lag_max": s.policy_lag_max,
            "rollouts_accepted": s.rollouts_accepted, "rollouts_trained": s.rollouts_trained, "rejected": rejected,
            "mean_return_last20": if s.mean_return_last20.is_finite() { serde_json::json!(s.mean_return_last20) } else { serde_json::Value::Null },
            "episodes": s.episodes, "queue_depth": s.queue_depth, "wall_seconds": s.wall_seconds, "finished": s.finished,
        });
        println!("{v}");
    } else {
        println!(
            "run {} ({} on {}){}",
            s.run_id,
            s.algo,
            s.env_id,
            if s.finished { ", finished" } else { "" }
        );
        println!(
            "  env steps {}   updates {}   policy version {}   {:.0} SPS",
            s.env_steps, s.updates, s.policy_version, s.sps
        );
        println!("  mean return (last 20) {:.2} over {} episodes", s.mean_return_last20, s.episodes);
        println!(
            "  actors {}   policy lag mean {:.2} max {}   queue {}",
            s.connected_actors, s.policy_lag_mean, s.policy_lag_max, s.queue_depth
        );
        println!(
            "  rollouts accepted {}   trained on {}   rejected {:?}",
            s.rollouts_accepted,
            s.rollouts_trained,
            s.rejected.iter().map(|r| (&r.reason, r.count)).collect::<Vec<_>>()
        );
    }
    Ok(())
}
