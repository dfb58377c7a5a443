//! `herd`: the command-line tool — `train` (a learner and its actors as child processes),
//! `eval`, `status`, `health`, `env` (list and check environments), `bench`, and the two roles
//! in-process (`learner`, `actor`).

mod bench;
mod child;
mod env;
mod eval;
mod health;
mod status;
mod train;

use anyhow::Result;
use bench::{BenchOptions, run_suite};
use clap::{Parser, Subcommand};
use eval::EvalArgs;
use health::{HealthArgs, health_main};
use herd_actor::ActorArgs;
use herd_learner::args::LearnerArgs;
use status::StatusArgs;
use train::TrainArgs;

/// mimalloc instead of glibc's malloc: Candle allocates a fresh buffer for every tensor op,
/// and glibc returns freed top-of-heap memory to the OS and faults it back in on the next op
/// (measured here: a batch-256 actor-critic forward took 3.4× longer inside `herd` than in a
/// fresh process, 58% of the tanh kernel's time on first-touch stores).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// herd: a distributed reinforcement-learning system (IMPALA-style actors and learner).
#[derive(Debug, Parser)]
#[command(name = "herd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Train: a learner and the configured actors as separate processes on loopback.
    Train(TrainArgs),
    /// Deterministic evaluation of a run directory or a policy file.
    Eval(EvalArgs),
    /// Print a running learner's status.
    Status(StatusArgs),
    /// grpc.health.v1 check of a learner: exit 0 when SERVING (container health checks).
    Health(HealthArgs),
    /// Run a benchmark suite: envs, advantage, policy, e2e (or all of those four), learning
    /// (every preset over seeds: time to threshold, final return; minutes per preset), or
    /// bridge (the Gymnasium bridge against Gymnasium's own loop; `--features python`).
    Bench {
        /// Which suite.
        #[arg(value_parser = ["envs", "advantage", "policy", "e2e", "learning", "bridge", "all"])]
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
    },
    /// The environments this build can step, and checks of one (`list`, `check`).
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Run the learner role in this process (as `herd-learner`).
    Learner(LearnerArgs),
    /// Run the actor role in this process (as `herd-actor`).
    Actor(ActorArgs),
}

fn main() -> Result<()> {
    // SAFETY: first statement of main, before any other thread exists.
    unsafe { herd_core::policy::set_matmul_threads(1) };
    herd_wire::logging::init();
    let cli = Cli::parse();
    match cli.command {
        Command::Train(a) => {
            let s = train::train_main(a)?;
            if !s.solved {
                std::process::exit(2);
            }
        }
        Command::Eval(a) => {
            eval::eval_main(a)?;
        }
        Command::Status(a) => status::status_main(a)?,
        Command::Health(a) => std::process::exit(health_main(&a)),
        Command::Bench { suite, json, repeat_seconds, repeats, seeds, presets } => {
            let learning = bench::learning::LearningOptions { seeds, presets, ..Default::default() };
            let opts = BenchOptions { repeat_seconds, repeats, json, learning };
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
