//! Compiles the repository's presets (`configs/*.toml`) into the extension, so that
//! `herd.train("cartpole-ppo")` works wherever the wheel is installed (the learner's script).

include!("../learner/presets_build.rs");
