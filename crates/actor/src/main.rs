//! `herd-actor --learner URL`: one actor process.

use clap::Parser;
use herd_actor::{ActorArgs, run_actor};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// A stateless herd actor: steps environments with the learner's policy and streams rollouts.
#[derive(Debug, Parser)]
#[command(name = "herd-actor", version, about)]
struct Cli {
    #[command(flatten)]
    args: ActorArgs,
}

fn main() {
    // SAFETY: first statement of main, before any other thread exists.
    unsafe { herd_core::policy::set_matmul_threads(1) };
    herd_wire::logging::init();
    herd_wire::exit::exit_on_error(run_actor(Cli::parse().args.options()));
}
