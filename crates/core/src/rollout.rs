//! One unroll of T steps of B environments in time-major struct-of-arrays form: what an actor
//! collects and the learner trains on (its wire form, `herd.v1.Rollout`, is herd-wire's).

/// A rollout. Time-major; `b` environments, `t` steps, `o` = obs_dim. The learner builds one
/// only from a wire message that passed every check (shapes, finite values, action range).
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    pub actor_id: u64,
    pub sequence: u64,
    pub policy_version: u64,
    pub t: usize,
    pub b: usize,
    /// `[(t+1) × b × o]`, the last row the bootstrap observations.
    pub obs: Vec<f32>,
    pub actions: Actions,
    /// `[t × b]` log μ(a|x).
    pub behaviour_log_probs: Vec<f32>,
    /// `[t × b × n]` the behaviour policy's logits (discrete policies; empty otherwise).
    pub behaviour_logits: Vec<f32>,
    /// `[t × b]`.
    pub rewards: Vec<f32>,
    /// `[t × b]`.
    pub terminated: Vec<bool>,
    /// `[t × b]`.
    pub truncated: Vec<bool>,
    /// `[k × o]` final observations of the truncated-not-terminated steps, in (t, b) order.
    pub truncated_final_obs: Vec<f32>,
    /// Completed episodes: (return, length).
    pub episodes: Vec<(f64, u32)>,
    /// Deterministic mode: the actor's state after this unroll (JSON; empty otherwise).
    pub actor_state: Vec<u8>,
}

/// The actions of a rollout.
#[derive(Debug, Clone, PartialEq)]
pub enum Actions {
    /// `[t × b]` indices.
    Discrete(Vec<i64>),
    /// `[t × b × a]`.
    Continuous(Vec<f32>),
}

impl Rollout {
    /// Transitions in the rollout (`t × b`).
    pub fn env_steps(&self) -> u64 {
        (self.t * self.b) as u64
    }
}
