//! The factory: the one place that knows every algorithm. Nothing imports it back.

use super::Algorithm;
use crate::config::{Algo, TrainConfig};
use crate::error::Result;

/// Builds the algorithm a config asks for, freshly initialised from `cfg.seed`.
pub fn build(cfg: &TrainConfig) -> Result<Box<dyn Algorithm>> {
    Ok(match cfg.algo {
        Algo::Impala => Box::new(super::impala::ImpalaLearner::new_on(
            super::on_policy::policy_spec(cfg)?,
            cfg.impala(),
            cfg.seed,
            &crate::config::device::open(&cfg.learner.device)?,
        )?),
        Algo::Ppo => Box::new(super::ppo::PpoLearner::new(cfg)?),
        Algo::Dqn => super::dqn::DqnLearner::boxed(cfg)?,
        Algo::Sac => super::sac::SacLearner::boxed(cfg)?,
    })
}
