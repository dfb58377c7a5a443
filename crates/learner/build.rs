//! Compiles the repository's presets (`configs/*.toml`) into herd-learner, so that `herd train
//! cartpole-ppo` works wherever the binary is (see `config/preset.rs`).

include!("presets_build.rs");
