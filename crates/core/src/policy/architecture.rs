//! Which network a policy file holds: what the learner announces at `Join` and what an actor
//! checks its weights against. The wire form is `herd.v1.PolicyArchitecture` (herd-wire
//! converts both ways).

use super::actor_critic::PolicySpec;
use super::qnet::QNetSpec;
use super::squashed_gaussian::SquashedGaussianSpec;
use crate::Space;

/// The architecture of the policy the actors run.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyArchitecture {
    /// An actor-critic (IMPALA, PPO).
    ActorCritic(PolicySpec),
    /// An ε-greedy Q-network (DQN).
    QNetwork(QNetSpec),
    /// SAC's tanh-squashed Gaussian actor.
    SquashedGaussian(SquashedGaussianSpec),
}

impl PolicyArchitecture {
    /// Length of one observation.
    pub fn obs_dim(&self) -> usize {
        match self {
            Self::ActorCritic(s) => s.obs_dim,
            Self::QNetwork(s) => s.obs_dim,
            Self::SquashedGaussian(s) => s.obs_dim,
        }
    }

    /// Width H of the policy's recurrent core, if it has one.
    pub fn core_hidden(&self) -> Option<usize> {
        match self {
            Self::ActorCritic(s) => s.recurrent.map(|r| r.hidden),
            Self::QNetwork(_) | Self::SquashedGaussian(_) => None,
        }
    }

    /// The action space the policy acts in.
    pub fn action_space(&self) -> Space {
        match self {
            Self::ActorCritic(s) => s.action_space.clone(),
            Self::QNetwork(s) => Space::Discrete { n: s.n_actions },
            Self::SquashedGaussian(s) => Space::Box {
                low: s.action_low.clone(),
                high: s.action_high.clone(),
                shape: vec![s.action_low.len()],
            },
        }
    }
}
