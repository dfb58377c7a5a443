//! `herd-actor --learner URL`: one actor process.

use anyhow::Result;
use clap::Parser;
use herd_actor::{ActorOptions, run_actor};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// A stateless herd actor: steps environments with the learner's policy and streams rollouts.
#[derive(Debug, Parser)]
#[command(name = "herd-actor", version, about)]
struct Args {
    /// The learner's URL, e.g. http://10.0.0.5:50051 (https:// with --tls-ca).
    #[arg(long, env = "HERD_LEARNER")]
    learner: String,
    /// Environment variable holding the bearer token (if the learner requires one).
    #[arg(long, default_value = "HERD_TOKEN")]
    token_env: String,
    /// PEM CA certificate for a TLS learner.
    #[arg(long)]
    tls_ca: Option<std::path::PathBuf>,
    /// Environment threads (default: what the learner suggests).
    #[arg(long)]
    env_threads: Option<u32>,
}

fn main() -> Result<()> {
    // SAFETY: first statement of main, before any other thread exists.
    unsafe { herd_core::policy::set_matmul_threads(1) };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    run_actor(ActorOptions {
        learner: args.learner,
        token: std::env::var(&args.token_env).ok(),
        tls_ca: args.tls_ca,
        env_threads: args.env_threads,
        max_attempts: None,
    })
}
