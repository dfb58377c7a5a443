//! `herd eval`: deterministic evaluation of a run directory's newest checkpoint or of a policy
//! file.

use std::path::PathBuf;

use anyhow::{Result, anyhow, bail};
use clap::Args;
use herd_core::evaluate::evaluate;
use herd_core::policy::Behaviour;
use herd_learner::config::TrainConfig;
use herd_learner::trainer::checkpoint;

/// `herd eval`'s arguments.
#[derive(Debug, Args)]
pub(crate) struct EvalArgs {
    /// A run directory (its newest checkpoint), a checkpoint directory (`RUN/checkpoints/best`)
    /// or a `policy.safetensors` file.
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
    /// Print one JSON object (env, episodes, mean, std, every return, the policy file).
    #[arg(long)]
    pub json: bool,
    /// Also write the first episode as an animated GIF (built-in environments).
    #[arg(long, value_name = "FILE.gif")]
    pub video: Option<PathBuf>,
}

/// Deterministic evaluation: mean ± std of the returns of `episodes` episodes.
pub(crate) fn eval_main(args: EvalArgs) -> Result<(f64, f64)> {
    if !args.path.exists() {
        bail!("{}: no such run directory or policy file", args.path.display());
    }
    let (policy_file, config_file) = if args.path.is_dir() && checkpoint::policy_path(&args.path).is_file() {
        // A checkpoint directory itself (`RUN/checkpoints/best`, `RUN/checkpoints/ckpt-…`).
        (checkpoint::policy_path(&args.path), Some(args.path.join("config.toml")))
    } else if args.path.is_dir() {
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
    let video = match &args.video {
        Some(path) => {
            let (ret, frames) = herd_render::record_episode(&policy, &env_id, args.seed)?;
            herd_render::write_gif(path, &frames, &env_id)?;
            Some((path, ret, frames.len()))
        }
        None => None,
    };
    if args.json {
        let v = serde_json::json!({
            "env_id": env_id, "episodes": returns.len(), "mean_return": mean, "std_return": std,
            "returns": returns, "seed": args.seed, "policy": policy_file.display().to_string(),
            "video": video.map(|(p, ret, n)| serde_json::json!({"path": p.display().to_string(), "return": ret, "frames": n})),
        });
        println!("{v}");
    } else {
        println!(
            "{env_id}: {mean:.2} ± {std:.2} over {} episodes ({})",
            returns.len(),
            policy_file.display()
        );
        if let Some((p, ret, n)) = video {
            println!("video: {} ({n} frames, return {ret:.2})", p.display());
        }
    }
    Ok((mean, std))
}
