//! `herd`: the command-line front end.

use anyhow::Result;
use clap::{Parser, Subcommand};
use herd_learner::bench::{BenchOptions, run_suite};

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
    /// Run a micro-benchmark suite: envs, advantage, policy (or all).
    Bench {
        /// Which suite.
        #[arg(value_parser = ["envs", "advantage", "policy", "all"])]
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
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Bench { suite, json, repeat_seconds, repeats } => {
            let opts = BenchOptions { repeat_seconds, repeats, json };
            let suites: &[&str] =
                if suite == "all" { &["envs", "advantage", "policy"] } else { &[suite.as_str()] };
            for s in suites {
                run_suite(s, &opts)?;
            }
        }
    }
    Ok(())
}
