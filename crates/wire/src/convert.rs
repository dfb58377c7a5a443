//! Every conversion between the wire's messages (`pb`) and herd-core's domain types: spaces,
//! the run's environment description,
//! policy architectures of every kind, exploration noise, weights and the rollout an actor
//! sends. Validation of incoming rollouts lives in [`crate::validate`].

use herd_core::Space;
use herd_core::env::{BridgeOptions, EnvDescription, EnvInfo, Vectorization};
use herd_core::noise::ActionNoise;
use herd_core::policy::{
    Activation, PolicyArchitecture, PolicySpec, QNetSpec, RecurrentKind, RecurrentSpec, SquashedGaussianSpec,
};
use herd_core::rollout::{Rollout, RolloutActions};

use crate::pb;
use crate::{Result, WireError};

impl pb::Weights {
    /// A weights message for `version` with its CRC-32C.
    pub fn new(version: u64, safetensors: Vec<u8>) -> Self {
        let crc32c = crc32c::crc32c(&safetensors);
        Self { version, safetensors, crc32c, exploration_floor: 0.0, run_finished: false }
    }

    /// Whether the checksum matches the bytes.
    pub fn checksum_ok(&self) -> bool {
        crc32c::crc32c(&self.safetensors) == self.crc32c
    }
}

impl pb::JoinRequest {
    /// A `Join` at this build's protocol version from an actor stepping `env`.
    pub fn new(build: String, hostname: String, env: &EnvInfo) -> Self {
        Self {
            protocol_version: crate::PROTOCOL_VERSION,
            build,
            hostname,
            env_id: env.id.clone(),
            observation_space: Some((&env.observation_space).into()),
            action_space: Some((&env.action_space).into()),
        }
    }
}

impl From<&Space> for pb::Space {
    fn from(s: &Space) -> Self {
        let kind = match s {
            Space::Discrete { n } => pb::space::Kind::Discrete(*n as u32),
            Space::Box { low, high, shape } => pb::space::Kind::Box(pb::BoxSpace {
                low: low.clone(),
                high: high.clone(),
                shape: shape.iter().map(|&d| d as u32).collect(),
            }),
        };
        pb::Space { kind: Some(kind) }
    }
}

impl TryFrom<&pb::Space> for Space {
    type Error = WireError;
    fn try_from(s: &pb::Space) -> Result<Self> {
        match &s.kind {
            Some(pb::space::Kind::Discrete(n)) if *n > 0 => Ok(Space::Discrete { n: *n as usize }),
            Some(pb::space::Kind::Discrete(_)) => {
                Err(WireError::field("space.discrete", "must be at least 1"))
            }
            Some(pb::space::Kind::Box(b)) => {
                let shape: Vec<usize> = b.shape.iter().map(|&d| d as usize).collect();
                let n: usize = shape.iter().product();
                if b.low.len() != n || b.high.len() != n {
                    return Err(WireError::field(
                        "space.box",
                        format!("{} low and {} high bounds for shape {shape:?}", b.low.len(), b.high.len()),
                    ));
                }
                Ok(Space::Box { low: b.low.clone(), high: b.high.clone(), shape })
            }
            None => Err(WireError::field("space", "missing")),
        }
    }
}

impl From<&EnvDescription> for pb::EnvDescription {
    fn from(d: &EnvDescription) -> Self {
        pb::EnvDescription {
            id: d.info.id.clone(),
            observation_space: Some((&d.info.observation_space).into()),
            action_space: Some((&d.info.action_space).into()),
            max_episode_steps: d.info.max_episode_steps.unwrap_or(0),
            solve_threshold: d.info.solve_threshold,
            imports: d.bridge.imports.clone(),
            kwargs_json: d.bridge.kwargs_json.clone().unwrap_or_default(),
            vectorization: match d.bridge.vectorization {
                Vectorization::Sync => pb::Vectorization::Sync,
                Vectorization::Async => pb::Vectorization::Async,
            } as i32,
        }
    }
}

impl TryFrom<&pb::EnvDescription> for EnvDescription {
    type Error = WireError;
    fn try_from(d: &pb::EnvDescription) -> Result<Self> {
        let space = |s: &Option<pb::Space>, field: &str| {
            Space::try_from(s.as_ref().ok_or_else(|| WireError::field(field, "missing"))?)
        };
        if d.id.is_empty() {
            return Err(WireError::field("env.id", "empty"));
        }
        Ok(EnvDescription {
            info: EnvInfo {
                id: d.id.clone(),
                observation_space: space(&d.observation_space, "env.observation_space")?,
                action_space: space(&d.action_space, "env.action_space")?,
                max_episode_steps: (d.max_episode_steps > 0).then_some(d.max_episode_steps),
                solve_threshold: d.solve_threshold,
            },
            bridge: BridgeOptions {
                imports: d.imports.clone(),
                kwargs_json: (!d.kwargs_json.is_empty()).then(|| d.kwargs_json.clone()),
                vectorization: match d.vectorization() {
                    pb::Vectorization::Async => Vectorization::Async,
                    pb::Vectorization::Sync | pb::Vectorization::Unspecified => Vectorization::Sync,
                },
            },
        })
    }
}

impl From<&PolicySpec> for pb::PolicyArchitecture {
    fn from(s: &PolicySpec) -> Self {
        pb::PolicyArchitecture {
            obs_dim: s.obs_dim as u32,
            action_space: Some((&s.action_space).into()),
            hidden: s.hidden.iter().map(|&h| h as u32).collect(),
            activation: match s.activation {
                Activation::Tanh => pb::Activation::Tanh as i32,
                Activation::Relu => pb::Activation::Relu as i32,
            },
            shared_torso: s.shared_torso,
            init_log_std: s.init_log_std,
            kind: pb::PolicyKind::ActorCritic as i32,
            dueling: false,
            recurrent: s.recurrent.map(|r| pb::RecurrentCore {
                kind: match r.kind {
                    RecurrentKind::Lstm => pb::RecurrentKind::Lstm as i32,
                },
                hidden: r.hidden as u32,
            }),
        }
    }
}

impl TryFrom<&pb::PolicyArchitecture> for PolicySpec {
    type Error = WireError;
    fn try_from(a: &pb::PolicyArchitecture) -> Result<Self> {
        let action_space =
            a.action_space.as_ref().ok_or_else(|| WireError::field("policy.action_space", "missing"))?;
        let activation = match pb::Activation::try_from(a.activation) {
            Ok(pb::Activation::Tanh) => Activation::Tanh,
            Ok(pb::Activation::Relu) => Activation::Relu,
            _ => {
                return Err(WireError::field("policy.activation", format!("unknown value {}", a.activation)));
            }
        };
        let recurrent = match &a.recurrent {
            None => None,
            Some(r) => match pb::RecurrentKind::try_from(r.kind) {
                Ok(pb::RecurrentKind::Lstm) if r.hidden > 0 => {
                    Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: r.hidden as usize })
                }
                Ok(pb::RecurrentKind::Lstm) => {
                    return Err(WireError::field("policy.recurrent.hidden", "must be at least 1"));
                }
                _ => {
                    return Err(WireError::field(
                        "policy.recurrent.kind",
                        format!("unknown value {}", r.kind),
                    ));
                }
            },
        };
        Ok(PolicySpec {
            obs_dim: a.obs_dim as usize,
            action_space: action_space.try_into()?,
            hidden: a.hidden.iter().map(|&h| h as usize).collect(),
            activation,
            shared_torso: a.shared_torso,
            init_log_std: a.init_log_std,
            recurrent,
        })
    }
}

fn activation_to_wire(a: Activation) -> i32 {
    match a {
        Activation::Tanh => pb::Activation::Tanh as i32,
        Activation::Relu => pb::Activation::Relu as i32,
    }
}

fn activation_from_wire(a: i32) -> Result<Activation> {
    match pb::Activation::try_from(a) {
        Ok(pb::Activation::Tanh) => Ok(Activation::Tanh),
        Ok(pb::Activation::Relu) => Ok(Activation::Relu),
        _ => Err(WireError::field("policy.activation", format!("unknown value {a}"))),
    }
}

impl From<&PolicyArchitecture> for pb::PolicyArchitecture {
    fn from(a: &PolicyArchitecture) -> Self {
        match a {
            PolicyArchitecture::ActorCritic(s) => s.into(),
            PolicyArchitecture::QNetwork(s) => pb::PolicyArchitecture {
                obs_dim: s.obs_dim as u32,
                action_space: Some((&Space::Discrete { n: s.n_actions }).into()),
                hidden: s.hidden.iter().map(|&h| h as u32).collect(),
                activation: activation_to_wire(s.activation),
                shared_torso: false,
                init_log_std: 0.0,
                kind: pb::PolicyKind::QNetwork as i32,
                dueling: s.dueling,
                recurrent: None,
            },
            PolicyArchitecture::SquashedGaussian(s) => pb::PolicyArchitecture {
                obs_dim: s.obs_dim as u32,
                action_space: Some((&a.action_space()).into()),
                hidden: s.hidden.iter().map(|&h| h as u32).collect(),
                activation: activation_to_wire(s.activation),
                shared_torso: false,
                init_log_std: 0.0,
                kind: pb::PolicyKind::SquashedGaussian as i32,
                dueling: false,
                recurrent: None,
            },
        }
    }
}

impl TryFrom<&pb::PolicyArchitecture> for PolicyArchitecture {
    type Error = WireError;
    fn try_from(a: &pb::PolicyArchitecture) -> Result<Self> {
        match pb::PolicyKind::try_from(a.kind) {
            Ok(pb::PolicyKind::ActorCritic) => Ok(Self::ActorCritic(a.try_into()?)),
            Ok(pb::PolicyKind::QNetwork) => {
                let space: Space = a
                    .action_space
                    .as_ref()
                    .ok_or_else(|| WireError::field("policy.action_space", "missing"))?
                    .try_into()?;
                let Space::Discrete { n } = space else {
                    return Err(WireError::field(
                        "policy.action_space",
                        "a Q-network needs a Discrete space",
                    ));
                };
                Ok(Self::QNetwork(QNetSpec {
                    obs_dim: a.obs_dim as usize,
                    n_actions: n,
                    hidden: a.hidden.iter().map(|&h| h as usize).collect(),
                    activation: activation_from_wire(a.activation)?,
                    dueling: a.dueling,
                }))
            }
            Ok(pb::PolicyKind::SquashedGaussian) => {
                let space: Space = a
                    .action_space
                    .as_ref()
                    .ok_or_else(|| WireError::field("policy.action_space", "missing"))?
                    .try_into()?;
                let Space::Box { low, high, .. } = space else {
                    return Err(WireError::field(
                        "policy.action_space",
                        "a squashed Gaussian needs a Box space",
                    ));
                };
                Ok(Self::SquashedGaussian(SquashedGaussianSpec {
                    obs_dim: a.obs_dim as usize,
                    action_low: low,
                    action_high: high,
                    hidden: a.hidden.iter().map(|&h| h as usize).collect(),
                    activation: activation_from_wire(a.activation)?,
                }))
            }
            _ => Err(WireError::field("policy.kind", format!("unknown value {}", a.kind))),
        }
    }
}

impl From<ActionNoise> for pb::ActionNoise {
    fn from(n: ActionNoise) -> Self {
        match n {
            ActionNoise::White => pb::ActionNoise::White,
            ActionNoise::Pink => pb::ActionNoise::Pink,
        }
    }
}

impl From<pb::ActionNoise> for ActionNoise {
    fn from(n: pb::ActionNoise) -> Self {
        match n {
            pb::ActionNoise::White => ActionNoise::White,
            pb::ActionNoise::Pink => ActionNoise::Pink,
        }
    }
}

/// Encodes a rollout for the wire (what the actor sends; tests use it to forge bad ones).
pub fn rollout_to_wire(r: &Rollout, run_id: &str, obs_dim: usize) -> pb::Rollout {
    let (t, b) = (r.t, r.b);
    let actions = match &r.actions {
        RolloutActions::Discrete(a) => pb::Tensor::from_i64(&[t, b], a),
        RolloutActions::Continuous(a) => pb::Tensor::from_f32(&[t, b, a.len() / (t * b).max(1)], a),
    };
    let k = r.truncated_final_obs.len() / obs_dim.max(1);
    pb::Rollout {
        run_id: run_id.to_string(),
        actor_id: r.actor_id,
        sequence: r.sequence,
        policy_version: r.policy_version,
        unroll_length: t as u32,
        num_envs: b as u32,
        observations: Some(pb::Tensor::from_f32(&[t + 1, b, obs_dim], &r.obs)),
        actions: Some(actions),
        behaviour_log_probs: Some(pb::Tensor::from_f32(&[t, b], &r.behaviour_log_probs)),
        behaviour_logits: (!r.behaviour_logits.is_empty()).then(|| {
            let n = r.behaviour_logits.len() / (t * b).max(1);
            pb::Tensor::from_f32(&[t, b, n], &r.behaviour_logits)
        }),
        rewards: Some(pb::Tensor::from_f32(&[t, b], &r.rewards)),
        terminated: Some(pb::Tensor::from_bool(&[t, b], &r.terminated)),
        truncated: Some(pb::Tensor::from_bool(&[t, b], &r.truncated)),
        truncated_final_observations: Some(pb::Tensor::from_f32(&[k, obs_dim], &r.truncated_final_obs)),
        episodes: r
            .episodes
            .iter()
            .map(|&(ret, len)| pb::Episode { episode_return: ret, length: len })
            .collect(),
        actor_state: r.actor_state.clone(),
        // The session is the sender's, not the rollout's: the actor sets it.
        session: String::new(),
        initial_core_state: (!r.initial_core_state.is_empty()).then(|| {
            let h = r.initial_core_state.len() / (2 * b).max(1);
            pb::Tensor::from_f32(&[2, b, h], &r.initial_core_state)
        }),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tensors_round_trip_and_reject_mismatches() {
        let t = pb::Tensor::from_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let mut out = Vec::new();
        t.f32_into("obs", &[2, 3], &mut out).unwrap();
        assert_eq!(out, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let e = t.f32_into("obs", &[3, 2], &mut out).unwrap_err().to_string();
        assert!(e.contains("obs") && e.contains("[2, 3]"), "{e}");
        let mut short = t.clone();
        short.data.pop();
        assert!(short.f32_into("obs", &[2, 3], &mut out).is_err());
        let i = pb::Tensor::from_i64(&[2], &[-3, 7]);
        let mut iv = Vec::new();
        i.i64_into("a", &[2], &mut iv).unwrap();
        assert_eq!(iv, vec![-3, 7]);
        assert!(i.f32_into("a", &[2], &mut out).unwrap_err().to_string().contains("DTYPE_I64"));
        let mut b = pb::Tensor::from_bool(&[3], &[true, false, true]);
        let mut bv = Vec::new();
        b.bool_into("d", &[3], &mut bv).unwrap();
        assert_eq!(bv, vec![true, false, true]);
        b.data[1] = 7;
        assert!(b.bool_into("d", &[3], &mut bv).is_err());
    }

    #[test]
    fn spec_round_trips() {
        for space in [Space::Discrete { n: 3 }, Space::uniform_box(-2.0, 2.0, 1)] {
            let spec = PolicySpec::new(5, space);
            let back = PolicySpec::try_from(&pb::PolicyArchitecture::from(&spec)).unwrap();
            assert_eq!(back, spec);
        }
        let w = pb::Weights::new(3, vec![1, 2, 3]);
        assert!(w.checksum_ok());
        let mut bad = w.clone();
        bad.safetensors[0] = 9;
        assert!(!bad.checksum_ok());
    }

    #[test]
    fn every_architecture_round_trips() {
        let archs = [
            PolicyArchitecture::ActorCritic(PolicySpec::new(4, Space::Discrete { n: 2 })),
            PolicyArchitecture::ActorCritic(PolicySpec::new(3, Space::uniform_box(-2.0, 2.0, 1))),
            PolicyArchitecture::QNetwork(QNetSpec {
                obs_dim: 6,
                n_actions: 3,
                hidden: vec![64, 64],
                activation: Activation::Relu,
                dueling: true,
            }),
            PolicyArchitecture::SquashedGaussian(SquashedGaussianSpec {
                obs_dim: 3,
                action_low: vec![-2.0],
                action_high: vec![2.0],
                hidden: vec![256, 256],
                activation: Activation::Relu,
            }),
        ];
        let lstm = PolicyArchitecture::ActorCritic(PolicySpec {
            hidden: vec![],
            recurrent: Some(RecurrentSpec { kind: RecurrentKind::Lstm, hidden: 128 }),
            ..PolicySpec::new(2, Space::Discrete { n: 2 })
        });
        let mut zero = pb::PolicyArchitecture::from(&lstm);
        zero.recurrent.as_mut().unwrap().hidden = 0;
        assert!(PolicyArchitecture::try_from(&zero).unwrap_err().to_string().contains("recurrent.hidden"));
        zero.recurrent.as_mut().unwrap().kind = 0;
        assert!(PolicyArchitecture::try_from(&zero).unwrap_err().to_string().contains("recurrent.kind"));
        for a in archs.into_iter().chain([lstm]) {
            let wire = pb::PolicyArchitecture::from(&a);
            assert_eq!(PolicyArchitecture::try_from(&wire).unwrap(), a);
        }
        let mut bad = pb::PolicyArchitecture::from(&PolicyArchitecture::ActorCritic(PolicySpec::new(
            4,
            Space::Discrete { n: 2 },
        )));
        bad.kind = 99;
        assert!(PolicyArchitecture::try_from(&bad).unwrap_err().to_string().contains("policy.kind"));
    }

    #[test]
    fn a_rollout_encodes_every_field_with_its_shape() {
        let r = Rollout {
            actor_id: 3,
            sequence: 9,
            policy_version: 4,
            t: 2,
            b: 1,
            obs: vec![0.0; 3 * 4],
            actions: RolloutActions::Discrete(vec![0, 1]),
            behaviour_log_probs: vec![-0.5, -0.7],
            behaviour_logits: vec![0.0; 4],
            rewards: vec![1.0, 1.0],
            terminated: vec![false, false],
            truncated: vec![false, true],
            truncated_final_obs: vec![0.5; 4],
            episodes: vec![(2.0, 2)],
            actor_state: Vec::new(),
            initial_core_state: Vec::new(),
        };
        let w = rollout_to_wire(&r, "run", 4);
        assert_eq!(w.observations.as_ref().unwrap().shape, vec![3, 1, 4]);
        assert_eq!(w.behaviour_logits.as_ref().unwrap().shape, vec![2, 1, 2]);
        assert_eq!(w.truncated_final_observations.as_ref().unwrap().shape, vec![1, 4]);
        let shape = crate::RolloutShape {
            run_id: "run".into(),
            t: 2,
            b: 1,
            obs_dim: 4,
            action_space: Space::Discrete { n: 2 },
            observation_bounds: None,
            core_hidden: 0,
        };
        assert_eq!(shape.validate(w.clone()).unwrap(), r, "validate inverts rollout_to_wire");
        // A recurrent run's rollouts carry the core state [2, B, H], and only those.
        let recurrent = crate::RolloutShape { core_hidden: 3, ..shape.clone() };
        let e = recurrent.validate(w.clone()).unwrap_err();
        assert!(e.message.contains("initial_core_state: missing"), "{}", e.message);
        let with_core = Rollout { initial_core_state: vec![0.5, -0.25, 0.0, 3.0, -7.0, 0.0], ..r.clone() };
        let wc = rollout_to_wire(&with_core, "run", 4);
        assert_eq!(wc.initial_core_state.as_ref().unwrap().shape, vec![2, 1, 3]);
        assert_eq!(recurrent.validate(wc.clone()).unwrap(), with_core);
        let e = shape.validate(wc.clone()).unwrap_err();
        assert!(e.message.contains("feed-forward"), "{}", e.message);
        let e = crate::RolloutShape { core_hidden: 2, ..shape.clone() }.validate(wc.clone()).unwrap_err();
        assert_eq!(e.reason, "malformed", "{}", e.message);
        // h = σ(o)·tanh(c) lies in (−1, 1); c need only be finite.
        let bad_h = Rollout { initial_core_state: vec![1.5, 0.0, 0.0, 0.0, 0.0, 0.0], ..r.clone() };
        let e = recurrent.validate(rollout_to_wire(&bad_h, "run", 4)).unwrap_err();
        assert!(e.message.contains("initial_core_state.h"), "{}", e.message);
        assert_eq!(e.reason, "core_state_out_of_bounds");
        let nan_c = Rollout { initial_core_state: vec![0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0], ..r.clone() };
        let e = recurrent.validate(rollout_to_wire(&nan_c, "run", 4)).unwrap_err();
        assert_eq!(e.reason, "non_finite");
        // Observations (the final ones too) must lie in the observation space's bounds.
        let bounded = |hi: f32| crate::RolloutShape {
            observation_bounds: crate::RolloutShape::observation_bounds(&Space::Box {
                low: vec![-1.0, f32::NEG_INFINITY, -1.0, -1.0],
                high: vec![1.0, f32::INFINITY, hi, 1.0],
                shape: vec![4],
            }),
            ..shape.clone()
        };
        assert!(bounded(1.0).validate(w.clone()).is_ok());
        let e = bounded(0.4).validate(w).unwrap_err();
        assert_eq!((e.code, e.reason), (tonic::Code::InvalidArgument, "observation_out_of_bounds"));
        assert!(e.message.contains("truncated_final_observations: element 2 is 0.5"), "{}", e.message);
        assert_eq!(
            crate::RolloutShape::observation_bounds(&Space::uniform_box(f32::NEG_INFINITY, f32::INFINITY, 4)),
            None
        );
    }
}
