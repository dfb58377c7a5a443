//! The training losses and targets of herd's algorithms: PPO's clipped surrogate ([`ppo`]),
//! DQN's double-Q targets and Huber loss ([`dqn`]), SAC's soft targets and temperature loss
//! ([`sac`]).

pub mod dqn;
pub mod ppo;
pub mod sac;

pub use dqn::{DqnTargetInput, DqnTargetParams, Huber, double_dqn_targets};
pub use ppo::{PpoLossInput, PpoLossOutput, PpoLossParams, ppo_loss};
pub use sac::{
    SacTargetInput, SacTargetParams, TemperatureLoss, default_target_entropy, sac_q_targets,
    sac_temperature_loss,
};
