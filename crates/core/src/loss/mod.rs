//! The training losses and targets of herd's algorithms, the ones the learners run: PPO's
//! clipped surrogate ([`ppo`]), IMPALA's policy-gradient, baseline and entropy loss
//! ([`impala`]), DQN's double-Q targets and Huber loss ([`dqn`]), SAC's soft targets and
//! temperature loss ([`sac`]). The tensor losses sit next to the scalar forms that test them.

pub mod dqn;
pub mod impala;
pub mod ppo;
pub mod sac;

pub use dqn::{DqnTargetInput, DqnTargetParams, Huber, double_dqn_targets};
pub use impala::{
    ImpalaLossInput, ImpalaLossOutput, ImpalaLossParams, impala_loss, standardize_pg_advantages,
};
pub use ppo::{PpoLossInput, PpoLossOutput, PpoLossParams, ppo_loss};
pub use sac::{
    AlphaLossInput, AlphaLossParams, SacTargetInput, SacTargetParams, TemperatureLoss,
    default_target_entropy, sac_alpha_loss, sac_q_targets, sac_temperature_loss,
};
