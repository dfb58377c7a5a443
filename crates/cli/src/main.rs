//! `herd`: the command-line tool — `train` (a learner and its actors as child processes),
//! `eval`, `status`, `health`, `env` (list and check environments), `bench`, and the two roles
//! in-process (`learner`, `actor`).

mod bench;
mod child;
mod config;
mod env;
mod eval;
mod health;
mod plot;
mod status;
mod sweep;
mod train;

use anyhow::Result;
use bench::{BenchOptions, run_suite};
use clap::{Parser, Subcommand};
use eval::EvalArgs;
use health::{HealthArgs, health_main};
use herd_actor::ActorArgs;
use herd_learner::args::LearnerArgs;
use herd_wire::logging::{LOG_FORMAT_ENV, LogFormat};
use status::StatusArgs;
use train::TrainArgs;

/// mimalloc instead of glibc's malloc: Candle allocates a fresh buffer for every tensor op,
/// and glibc returns freed top-of-heap memory to the OS and faults it back in on the next op
/// (measured here: a batch-256 actor-critic forward took 3.4× longer inside `herd` than in a
/// fresh process, 58% of the tanh kernel's time on first-touch stores).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// herd trains reinforcement-learning agents: actors step vectorised environments with the
/// current policy and stream trajectories over gRPC to a learner (IMPALA, PPO, DQN, SAC), which
/// sends new weights back.
///
/// `herd train` runs a preset (`herd presets`) or a config file with its learner and actors as
/// processes on this machine; `herd learner` and `herd actor` run the two roles on separate
/// machines with the same code path. Every config key: `herd config show PRESET`.
#[derive(Debug, Parser)]
#[command(name = "herd", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log lines as text or as one JSON object each (for log collectors).
    #[arg(long, global = true, env = LOG_FORMAT_ENV, default_value = "text", value_parser = ["text", "json"])]
    log_format: String,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train: a learner and the configured actors as separate processes on loopback.
    Train(TrainArgs),
    /// The presets compiled into this binary: environment, algorithm, budget, time to solve.
    Presets {
        /// One JSON object per preset instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// A config as the learner resolves it (`show`), or the config's JSON Schema (`schema`).
    #[command(subcommand)]
    Config(config::ConfigCommand),
    /// Deterministic evaluation of a run directory or a policy file.
    Eval(EvalArgs),
    /// Learning curves of run directories as PNG or SVG: seeds of one config aggregated (IQM
    /// with a 95 % bootstrap band), several configs as panels.
    Plot(plot::PlotArgs),
    /// Hyperparameter search over config keys (grid and random), seeds per trial, hopeless runs
    /// stopped early (median rule), trials ranked by the IQM of the objective.
    Sweep(sweep::SweepArgs),
    /// Print a running learner's status.
    Status(StatusArgs),
    /// grpc.health.v1 check of a learner: exit 0 when SERVING (container health checks).
    Health(HealthArgs),
    /// Run a benchmark suite: envs, advantage, policy, e2e (or all of those four), intake (a
    /// learner pinned to one core under K simulated actors: accepted rollouts/s, ack latency,
    /// RSS), learning (every preset over seeds: time to threshold, final return; minutes per
    /// preset), or bridge (the Gymnasium bridge against Gymnasium's own loop; `--features
    /// python`).
    Bench {
        /// Which suite.
        #[arg(value_parser = ["envs", "advantage", "policy", "e2e", "intake", "learning", "bridge", "all"])]
        suite: String,
        /// Print one JSON object per measurement instead of a table.
        #[arg(long)]
        json: bool,
        /// Seconds per repeat.
        #[arg(long, default_value_t = 0.3)]
        repeat_seconds: f64,
        /// Repeats per measurement (the median is reported).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// learning: seeds 1..=N per preset.
        #[arg(long, default_value_t = 5)]
        seeds: u64,
        /// learning: comma-separated preset file stems in configs/ (default: every configs/*.toml).
        #[arg(long, value_delimiter = ',')]
        presets: Vec<String>,
        /// learning: keep every run directory in DIR (for `herd plot DIR`).
        #[arg(long, value_name = "DIR")]
        keep_runs: Option<std::path::PathBuf>,
        /// learning: the folder of config files to run instead of configs/ (e.g. bench/baselines,
        /// the feed-forward baselines of the recurrent presets).
        #[arg(long, value_name = "DIR", default_value = "configs")]
        configs_dir: std::path::PathBuf,
        /// intake: comma-separated numbers of simulated actors.
        #[arg(long, value_delimiter = ',', default_value = "1,16,64,256")]
        actors: Vec<usize>,
        /// intake: the trainer behind the server: sink (drops every rollout), real, or both.
        #[arg(long, value_parser = ["sink", "real", "both"], default_value = "both")]
        intake_trainer: String,
        /// intake: the run's configuration (preset or TOML file); its environment is recorded.
        #[arg(long, default_value = "cartpole-impala", value_name = "PRESET|FILE")]
        intake_config: String,
        /// intake: seconds measured per point (after a warm-up: a second, and until the first credits' rollouts are dealt with).
        #[arg(long, default_value_t = 5.0)]
        intake_seconds: f64,
        /// policy: where the 64×64 actor-critic's rows run: cpu, or cuda:N in a build with
        /// `--features cuda` (the convolutional and LSTM rows run on the CPU only and are
        /// skipped on a GPU).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// policy: run only these groups of rows (comma-separated): mlp, lstm, minatar,
        /// nature, impala_resnet (default: all; the ceiling row is always measured).
        #[arg(long, value_delimiter = ',', value_name = "GROUPS")]
        only: Vec<String>,
    },
    /// The environments this build can step, and checks of one (`list`, `check`).
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Run the learner role in this process (as `herd-learner`).
    Learner(LearnerArgs),
    /// Run the actor role in this process (as `herd-actor`).
    Actor(ActorArgs),
}

fn main() {
    // SAFETY: first statement of main, before any other thread exists.
    unsafe { herd_core::policy::set_matmul_threads(1) };
    let cli = Cli::parse();
    let format: LogFormat = cli.log_format.parse().unwrap_or_default();
    // SAFETY: still before any other thread exists. `herd train`'s children inherit it.
    unsafe { std::env::set_var(LOG_FORMAT_ENV, format.name()) };
    herd_wire::logging::init_with(format);
    // A user's mistake is one clear line (with its causes), whatever RUST_BACKTRACE says; a
    // bug panics and gets Rust's report.
    if let Err(e) = run(cli.command) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Train(a) => {
            let s = train::train_main(a)?;
            if !s.solved {
                std::process::exit(2);
            }
        }
        Command::Presets { json } => config::presets_main(json)?,
        Command::Config(c) => config::config_main(c)?,
        Command::Eval(a) => {
            eval::eval_main(a)?;
        }
        Command::Plot(a) => {
            plot::plot_main(a)?;
        }
        Command::Status(a) => status::status_main(a)?,
        Command::Sweep(a) => {
            sweep::sweep_main(a)?;
        }
        Command::Health(a) => std::process::exit(health_main(&a)),
        Command::Bench {
            suite,
            json,
            repeat_seconds,
            repeats,
            seeds,
            presets,
            keep_runs,
            configs_dir,
            actors,
            intake_trainer,
            intake_config,
            intake_seconds,
            device,
            only,
        } => {
            let learning = bench::learning::LearningOptions { seeds, presets, keep_runs, configs_dir };
            let trainers = match intake_trainer.as_str() {
                "both" => vec!["sink".to_string(), "real".to_string()],
                one => vec![one.to_string()],
            };
            let intake = bench::intake::IntakeOptions {
                actors,
                trainers,
                config: intake_config,
                seconds: intake_seconds,
            };
            let opts = BenchOptions { repeat_seconds, repeats, json, learning, intake, device, only };
            let suites: &[&str] =
                if suite == "all" { &["envs", "advantage", "policy", "e2e"] } else { &[suite.as_str()] };
            for s in suites {
                run_suite(s, &opts)?;
            }
        }
        Command::Env(c) => {
            if !env::env_main(c)? {
                std::process::exit(1);
            }
        }
        Command::Learner(a) => herd_learner::args::learner_main(a)?,
        Command::Actor(a) => herd_actor::run_actor(a.options())?,
    }
    Ok(())
}
