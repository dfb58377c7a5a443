//! `herd-learner --config CONFIG --listen ADDR [--run-dir DIR] [--resume] [--set KEY=VALUE]...`

use clap::Parser;
use herd_learner::args::{LearnerArgs, learner_main};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    // SAFETY: first statement of main, before any other thread exists.
    unsafe { herd_core::policy::set_matmul_threads(1) };
    herd_wire::logging::init();
    herd_wire::exit::exit_on_error(learner_main(LearnerArgs::parse()));
}
