//! `herd env list` and `herd env check`: the environments this build can step, and a check of
//! one — random steps alone (speed, ranges, no NaN, and the `[env]` block a config needs), or,
//! with `--against gym`, step by step against the same id in Gymnasium through the bridge,
//! printing the first difference. The bridge's exactness test runs this command.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use herd_actor::env_check::random_steps;
use herd_core::env::{EnvInfo, EnvRegistry, VecEnvOptions};

/// `herd env …`.
#[derive(Debug, Subcommand)]
pub(crate) enum EnvCommand {
    /// Every registered environment with its spaces, time limit and threshold.
    List {
        /// One JSON object per environment.
        #[arg(long)]
        json: bool,
        /// Also every id Gymnasium has registered (the bridge's ids; needs `--features python`).
        #[arg(long)]
        gym: bool,
        /// With --gym: Python modules to import first, which register their environments.
        #[arg(long = "import")]
        imports: Vec<String>,
    },
    /// Step an environment with random actions; `--against gym` compares it with Gymnasium.
    Check(CheckArgs),
}

/// `herd env check`'s arguments.
#[derive(Debug, Args)]
pub(crate) struct CheckArgs {
    /// The environment id (a built-in, or `gym:<id>` with the Python bridge).
    pub id: String,
    /// Compare with the same id in Gymnasium through the bridge (`gym`), step by step.
    #[arg(long, value_parser = ["gym"])]
    pub against: Option<String>,
    /// Seeds to check (environment i of a seed's batch gets seed + i).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    /// Vectorised steps per seed.
    #[arg(long, default_value_t = 10_000)]
    pub steps: usize,
    /// Environments per batch.
    #[arg(long, default_value_t = 4)]
    pub num_envs: usize,
    /// `gym:` ids: Python modules to import first (repeatable).
    #[arg(long = "import")]
    pub imports: Vec<String>,
    /// `gym:` ids: keyword arguments of gymnasium.make, as a JSON object.
    #[arg(long)]
    pub kwargs: Option<String>,
    /// `gym:` ids: `sync` (SyncVectorEnv) or `async` (AsyncVectorEnv, a process per env).
    #[arg(long, default_value = "sync", value_parser = ["sync", "async"])]
    pub vectorization: String,
    /// Python virtual environment for `gym:` ids (default: $VIRTUAL_ENV).
    #[arg(long, env = "VIRTUAL_ENV")]
    pub python_venv: Option<PathBuf>,
}

/// Runs `herd env …`; `Ok(false)` when a check found a difference.
pub(crate) fn env_main(cmd: EnvCommand) -> Result<bool> {
    match cmd {
        EnvCommand::List { json, gym, imports } => {
            list(json)?;
            if gym {
                list_gym(json, imports)?;
            }
            Ok(true)
        }
        EnvCommand::Check(a) => check(&a),
    }
}

fn list(json: bool) -> Result<()> {
    let registry = EnvRegistry::builtin();
    let bridge = cfg!(feature = "python");
    if json {
        for e in registry.entries() {
            println!("{}", serde_json::json!({ "id": e.id, "info": e, "bridge": false }));
        }
        println!("{}", serde_json::json!({ "id": "gym:<id>", "bridge": true, "built_in": bridge }));
        return Ok(());
    }
    println!(
        "{:<26} {:<46} {:<22} {:>9} {:>9}",
        "id", "observation space", "action space", "max steps", "solved at"
    );
    for e in registry.entries() {
        println!(
            "{:<26} {:<46} {:<22} {:>9} {:>9}",
            e.id,
            e.observation_space.to_string(),
            e.action_space.to_string(),
            e.max_episode_steps.map_or("-".into(), |m| m.to_string()),
            e.solve_threshold.map_or("-".into(), |t| t.to_string()),
        );
    }
    println!(
        "{:<26} any Gymnasium id through the Python bridge [bridge]: {}",
        "gym:<id>",
        if bridge {
            "built in (`herd env check gym:<id>` shows its spaces)"
        } else {
            "not in this build (build herd with `--features python`)"
        }
    );
    println!("Your own environments: register them in your actor (see examples/custom-env).");
    Ok(())
}

/// The bridge's ids, marked `[bridge]` (their spaces: `herd env check gym:<id>`).
#[cfg(feature = "python")]
fn list_gym(json: bool, imports: Vec<String>) -> Result<()> {
    let provider = herd_actor::python::GymProvider::new(herd_actor::python::GymOptions {
        imports,
        venv: std::env::var_os("VIRTUAL_ENV").map(Into::into),
        ..Default::default()
    });
    for id in provider.registered_ids()? {
        if json {
            println!("{}", serde_json::json!({ "id": format!("gym:{id}"), "bridge": true }));
        } else {
            println!("gym:{id:<34} [bridge]");
        }
    }
    Ok(())
}

#[cfg(not(feature = "python"))]
fn list_gym(_json: bool, _imports: Vec<String>) -> Result<()> {
    bail!("--gym needs the Python bridge: build herd with `--features python`")
}

fn registry(a: &CheckArgs) -> Result<EnvRegistry> {
    #[cfg_attr(not(feature = "python"), allow(unused_mut))]
    let mut registry = EnvRegistry::builtin();
    #[cfg(feature = "python")]
    registry.add_provider(std::sync::Arc::new(herd_actor::python::GymProvider::new(gym_options(a))))?;
    #[cfg(not(feature = "python"))]
    let _ = a;
    Ok(registry)
}

#[cfg(feature = "python")]
fn gym_options(a: &CheckArgs) -> herd_actor::python::GymOptions {
    herd_actor::python::GymOptions {
        imports: a.imports.clone(),
        kwargs_json: a.kwargs.clone(),
        venv: a.python_venv.clone(),
        vectorization: if a.vectorization == "async" {
            herd_actor::python::Vectorization::Async
        } else {
            herd_actor::python::Vectorization::Sync
        },
    }
}

fn check(a: &CheckArgs) -> Result<bool> {
    let registry = registry(a)?;
    let info = registry.describe(&a.id)?;
    print_info(&info)?;
    let mut all_identical = true;
    for &seed in &a.seeds {
        let opts = VecEnvOptions { num_envs: a.num_envs, seed, threads: 1 };
        match a.against.as_deref() {
            None => {
                let mut v = registry.make_vec(&a.id, &opts)?;
                let stats = random_steps(v.as_mut(), a.steps, seed)?;
                println!("seed {seed}: {stats}");
            }
            Some(_) => {
                all_identical &= against_gym(a, &registry, &opts)?;
            }
        }
    }
    Ok(all_identical)
}

/// The `[env]` block a config needs for this environment.
fn print_info(info: &EnvInfo) -> Result<()> {
    let mut table = toml::Table::new();
    table.insert("env_id".into(), toml::Value::String(info.id.clone()));
    let mut env = toml::Table::try_from(info).context("writing the [env] block")?;
    env.remove("id");
    table.insert("env".into(), toml::Value::Table(env));
    println!("# {} — for a training config:\n{}", info.id, toml::to_string(&table)?);
    Ok(())
}

#[cfg(feature = "python")]
fn against_gym(a: &CheckArgs, registry: &EnvRegistry, opts: &VecEnvOptions) -> Result<bool> {
    if a.id.starts_with("gym:") {
        bail!("--against gym compares a native id with Gymnasium's: give the id without `gym:`");
    }
    let mut native = registry.make_vec(&a.id, opts)?;
    // Native environments draw their reset states from herd's generator, not numpy's: the
    // Gymnasium twin replays the native reset states (at most one reset per step), and from
    // there on everything — dynamics, rewards, flags, time limits, autoreset — is Gymnasium's.
    let mut gym =
        herd_actor::python::gym_twin(&a.id, opts.num_envs, opts.seed, a.steps + 1, &gym_options(a))?;
    let report = herd_actor::env_check::compare(native.as_mut(), &mut gym, a.steps, opts.seed)?;
    println!("seed {}: {report}", opts.seed);
    Ok(report.identical())
}

#[cfg(not(feature = "python"))]
fn against_gym(_a: &CheckArgs, _registry: &EnvRegistry, _opts: &VecEnvOptions) -> Result<bool> {
    bail!("--against gym needs the Python bridge: build herd with `--features python`")
}
