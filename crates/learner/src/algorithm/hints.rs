//! What an actor must do differently per algorithm, as the algorithm says it: ε-greedy
//! exploration (Ape-X), the exploration noise of a continuous policy, the replay warm-up and
//! sync PPO's on-policy waiting. The server sends these at `Join` and with the weights; it never
//! asks which algorithm runs.

use herd_core::noise::ActionNoise;

/// Ape-X's per-actor exploration (Horgan et al. 2018, §4.1): ε_i = ε^(1 + α·i/(N−1)) for
/// actor i of N (ε itself for a single actor).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApeX {
    /// ε, the base exploration rate.
    pub epsilon: f64,
    /// α, how fast ε falls off across the actors.
    pub alpha: f64,
    /// N, the actors the run expects.
    pub actors: u32,
}

impl ApeX {
    /// ε of actor `i` (actor ids wrap around N).
    pub fn epsilon_of(&self, i: u64) -> f64 {
        let n = self.actors as u64;
        if n <= 1 {
            return self.epsilon;
        }
        self.epsilon.powf(1.0 + self.alpha * (i % n) as f64 / (n - 1) as f64)
    }
}

/// The algorithm's instructions to its actors at a point of the run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActorHints {
    /// ε-greedy actors: each actor's ε (none: the policy is not ε-greedy).
    pub ape_x: Option<ApeX>,
    /// A lower bound on every actor's ε now (annealed exploration; 0 otherwise).
    pub exploration_floor: f64,
    /// Exploration noise of a continuous policy (white unless the algorithm asks for pink).
    pub action_noise: ActionNoise,
    /// Environment steps collected with uniformly random actions before the first update, over
    /// the whole run (replay warm-up; 0 otherwise).
    pub learning_starts: u64,
    /// On-policy waiting: rollouts each actor brings per weights version before it waits for
    /// the next (0: never waits).
    pub rollouts_per_version: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ape_x_epsilons_fall_from_epsilon_to_epsilon_to_the_one_plus_alpha() {
        let a = ApeX { epsilon: 0.4, alpha: 7.0, actors: 8 };
        assert_eq!(a.epsilon_of(0), 0.4);
        assert!((a.epsilon_of(7) - 0.4f64.powf(8.0)).abs() < 1e-15);
        assert!(a.epsilon_of(3) < a.epsilon_of(2));
        assert_eq!(a.epsilon_of(8), a.epsilon_of(0), "ids wrap around N");
        assert_eq!(ApeX { actors: 1, ..a }.epsilon_of(5), 0.4);
    }
}
