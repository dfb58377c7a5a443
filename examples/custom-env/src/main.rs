//! `catch-actor --learner URL`: a herd actor with the user's own environment registered —
//! everything a user writes to train their environment with herd.

use clap::Parser;
use herd_actor::{ActorArgs, EnvRegistry, run};
use herd_example_custom_env::Catch;

/// herd's actor with Catch-v0 registered beside the built-in environments.
#[derive(Debug, Parser)]
#[command(name = "catch-actor", version, about)]
struct Cli {
    #[command(flatten)]
    args: ActorArgs,
}

fn main() {
    // SAFETY: first statement of main, before any other thread exists.
    unsafe { herd_core::policy::set_matmul_threads(1) };
    herd_wire::logging::init();
    let mut registry = EnvRegistry::builtin();
    herd_wire::exit::exit_on_error(registry.register(Catch::info(), Catch::new).map(|_| ()));
    herd_wire::exit::exit_on_error(run(Cli::parse().args.options(), registry));
}
