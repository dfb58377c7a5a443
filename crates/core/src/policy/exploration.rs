//! How an actor chooses its actions on one vectorised step: [`Exploration`].

/// Whether [`super::Behaviour::act`] explores, and with what.
///
/// Each policy kind explores its own way, and only [`Exploration::Explore`] says how: an
/// actor-critic samples from π; an ε-greedy Q-network takes a uniformly random action with
/// probability `epsilon`; a squashed Gaussian adds σ·ε with ε from `noise` (pink noise) or,
/// when there is none, fresh N(0, 1) draws from the caller's generator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Exploration<'a> {
    /// Evaluation: every policy takes its mode (the argmax of the logits, the greedy Q-value,
    /// the squashed mean). No randomness is drawn.
    Greedy,
    /// Training: the behaviour policy μ, whose log-probabilities the learner corrects for.
    Explore {
        /// ε of an ε-greedy Q-network (clamped to [0, 1]).
        epsilon: f64,
        /// Row-major `[B × A]` N(0, 1) values for a squashed Gaussian's ε (pink noise).
        noise: Option<&'a [f64]>,
    },
}

impl Exploration<'_> {
    /// Sampling from the policy with no ε and no external noise (an actor-critic's behaviour).
    pub const SAMPLE: Exploration<'static> = Exploration::Explore { epsilon: 0.0, noise: None };
}
