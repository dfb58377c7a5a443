//! herd's physics environments against Gymnasium 1.4.0 on numpy 2.4.6.
//!
//! The expected values are `env_trajectories.json` from `../shared/reference/` (its README,
//! section 4, gives the conventions kept here):
//! - `seeded` cases ran through `gym.make(id)`. herd's default reset generator is not
//!   Gymnasium's (PCG64), so each case starts from the stored `reset_state` instead, after a
//!   `reset`, and the stored `reset_obs` must then be what the environment observes; and the
//!   same environment made with `Seeding::Gymnasium` must reset to `reset_state` by itself.
//! - `from_state` cases call `reset(seed=0)` and then set `env.unwrapped.state` to `state` with
//!   dtype `state_dtype_set` (float32 for MountainCarContinuous, whose arithmetic depends on it).
//! - `continue_after_terminated` steps `env.unwrapped` (here `GymEnv::inner_mut`) past the end.
//! - Per step: `obs[t]` is a float32 observation written as float64 (so it is cast back to f32
//!   and compared as f32), `states[t]` is `env.unwrapped.state` as float64, and `actions[t]` is
//!   an int or `[a]` with `a` exactly a float32.
//!
//! Every env in the file and every case it holds is replayed: nothing is a fixed list, and an
//! empty or missing file fails. The tolerances are zero because the ports are meant to be
//! bit-identical (the README's table: exact emulation of numpy's float32 rounding reaches that
//! for all five envs); run with `--nocapture` to see the measured deviations.
//!
//! The file ends with the environments' contract: action validation, clipping, seeding and the
//! no-allocation step path.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;

use herd_core::env::{
    Action, CartPoleVec, ClassicEnv, Env, LANES, MountainCarContinuous, Pendulum, Seeding, StepOutcome, make,
    make_seeded,
};
use herd_core::{Actions, HerdError, Space, VecEnv, VectorEnv};
use serde_json::Value;

const REFERENCE_FILE: &str = "env_trajectories.json";

/// Largest |Δ| allowed between an observation component and Gymnasium's (compared as f32).
const OBS_TOL: f64 = 0.0;
/// Largest |Δ| allowed between a state component and `env.unwrapped.state`.
const STATE_TOL: f64 = 0.0;
/// Largest |Δ| allowed between a reward and Gymnasium's.
const REWARD_TOL: f64 = 0.0;
/// How many mismatches are listed in a failure message.
const MAX_REPORTED: usize = 20;

/// The largest deviations seen over some steps, and the mismatches beyond tolerance.
#[derive(Debug, Default)]
struct Deviations {
    steps: usize,
    obs: f64,
    state: f64,
    reward: f64,
    failures: Vec<String>,
}

impl Deviations {
    fn fail(&mut self, msg: String) {
        self.failures.push(msg);
    }

    fn obs(&mut self, ctx: &str, got: &[f32], want: &[f64]) {
        if got.len() != want.len() {
            return self.fail(format!("{ctx}: obs has {} components, expected {}", got.len(), want.len()));
        }
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            // The stored float64 is an exact float32 value.
            let d = (f64::from(g) - f64::from(w as f32)).abs();
            self.obs = self.obs.max(d);
            if d > OBS_TOL || g.is_nan() {
                self.fail(format!("{ctx}: obs[{i}] = {g:e}, Gymnasium {w:e} (|Δ| {d:e})"));
            }
        }
    }

    fn state(&mut self, ctx: &str, got: &[f64], want: &[f64]) {
        if got.len() != want.len() {
            return self.fail(format!("{ctx}: state has {} components, expected {}", got.len(), want.len()));
        }
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let d = (g - w).abs();
            self.state = self.state.max(d);
            if d > STATE_TOL || g.is_nan() {
                self.fail(format!("{ctx}: state[{i}] = {g:e}, Gymnasium {w:e} (|Δ| {d:e})"));
            }
        }
    }

    fn reward(&mut self, ctx: &str, got: f64, want: f64) {
        let d = (got - want).abs();
        self.reward = self.reward.max(d);
        if d > REWARD_TOL || got.is_nan() {
            self.fail(format!("{ctx}: reward = {got:e}, Gymnasium {want:e} (|Δ| {d:e})"));
        }
    }

    fn flag(&mut self, ctx: &str, name: &str, got: bool, want: bool) {
        if got != want {
            self.fail(format!("{ctx}: {name} = {got}, Gymnasium {want}"));
        }
    }

    fn merge(&mut self, other: Deviations) {
        self.steps += other.steps;
        self.obs = self.obs.max(other.obs);
        self.state = self.state.max(other.state);
        self.reward = self.reward.max(other.reward);
        self.failures.extend(other.failures);
    }
}

fn field<'a>(v: &'a Value, key: &str, ctx: &str) -> &'a Value {
    v.get(key).unwrap_or_else(|| panic!("{ctx}: the reference case has no `{key}`"))
}

fn array<'a>(v: &'a Value, key: &str, ctx: &str) -> &'a Vec<Value> {
    field(v, key, ctx).as_array().unwrap_or_else(|| panic!("{ctx}: `{key}` is not an array"))
}

/// A stored action: an int for `Discrete`, `[a]` for a one-component `Box`.
enum StoredAction {
    Discrete(i64),
    Continuous([f32; 1]),
}

impl StoredAction {
    fn parse(v: &Value, ctx: &str) -> Self {
        if let Some(a) = v.as_i64() {
            return StoredAction::Discrete(a);
        }
        match common::f64s(v).as_slice() {
            // The stored value is exactly a float32 (the README's convention).
            [a] => StoredAction::Continuous([*a as f32]),
            other => panic!("{ctx}: unexpected action {other:?}"),
        }
    }

    fn as_action(&self) -> Action<'_> {
        match self {
            StoredAction::Discrete(a) => Action::Discrete(*a),
            StoredAction::Continuous(a) => Action::Continuous(a),
        }
    }
}

/// A case's per-step expectations, every field as long as `actions`.
struct Expected<'a> {
    actions: &'a Vec<Value>,
    obs: &'a Vec<Value>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    states: &'a Vec<Value>,
}

impl<'a> Expected<'a> {
    fn parse(case: &'a Value, ctx: &str) -> Self {
        let e = Self {
            actions: array(case, "actions", ctx),
            obs: array(case, "obs", ctx),
            rewards: common::f64s(field(case, "rewards", ctx)),
            terminated: common::bools(field(case, "terminated", ctx)),
            truncated: common::bools(field(case, "truncated", ctx)),
            states: array(case, "states", ctx),
        };
        let n = e.actions.len();
        assert!(n > 0, "{ctx}: a case without actions");
        for (name, len) in [
            ("obs", e.obs.len()),
            ("rewards", e.rewards.len()),
            ("terminated", e.terminated.len()),
            ("truncated", e.truncated.len()),
            ("states", e.states.len()),
        ] {
            assert_eq!(len, n, "{ctx}: `{name}` has {len} entries for {n} actions");
        }
        e
    }

    fn action(&self, t: usize, ctx: &str) -> StoredAction {
        StoredAction::parse(&self.actions[t], ctx)
    }

    /// Compares step `t`'s observation, outcome and state with the reference.
    fn check(
        &self,
        dev: &mut Deviations,
        ctx: &str,
        t: usize,
        obs: &[f32],
        outcome: StepOutcome,
        state: &[f64],
    ) {
        dev.steps += 1;
        dev.obs(ctx, obs, &common::f64s(&self.obs[t]));
        dev.reward(ctx, outcome.reward, self.rewards[t]);
        dev.flag(ctx, "terminated", outcome.terminated, self.terminated[t]);
        dev.flag(ctx, "truncated", outcome.truncated, self.truncated[t]);
        dev.state(ctx, state, &common::f64s(&self.states[t]));
    }
}

/// Steps `env` through the case's actions and compares every step's outcome and state.
fn replay<E: Env>(env: &mut E, case: &Value, ctx: &str) -> Deviations {
    let expected = Expected::parse(case, ctx);
    let mut dev = Deviations::default();
    let mut buf = vec![0.0f32; env.obs_dim()];
    for t in 0..expected.actions.len() {
        let ctx = format!("{ctx} step {t}");
        let action = expected.action(t, &ctx);
        let outcome = match env.step_into(action.as_action(), &mut buf) {
            Ok(outcome) => outcome,
            Err(e) => {
                dev.fail(format!("{ctx}: step failed: {e}"));
                break;
            }
        };
        expected.check(&mut dev, &ctx, t, &buf, outcome, &env.state());
    }
    dev
}

fn observe<E: Env>(env: &E) -> Vec<f32> {
    let mut obs = vec![0.0; env.obs_dim()];
    env.observe_into(&mut obs);
    obs
}

fn seeded_case(id: &str, case: &Value, ctx: &str) -> Deviations {
    let mut env = make(id, 0).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    let seed = field(case, "seed", ctx).as_u64().unwrap_or_else(|| panic!("{ctx}: bad seed"));
    env.reset(Some(seed));
    let reset_state = common::f64s(field(case, "reset_state", ctx));
    // With Gymnasium's seeding (NumPy's PCG64 through SeedSequence) the seeded reset itself
    // is Gymnasium's, bit for bit.
    let mut gym_seeded = make_seeded(id, 0, Seeding::Gymnasium).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    gym_seeded.reset(Some(seed));
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&gym_seeded.state()), bits(&reset_state), "{ctx}: Gymnasium-seeded reset state");
    env.set_state(&reset_state).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    let mut dev = Deviations::default();
    dev.obs(&format!("{ctx} reset"), &observe(&env), &common::f64s(field(case, "reset_obs", ctx)));
    dev.merge(replay(&mut env, case, ctx));
    dev
}

fn from_state_case(id: &str, env_doc: &Value, case: &Value, ctx: &str) -> Deviations {
    let mut env = make(id, 0).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    env.reset(Some(0));
    let state = common::f64s(field(case, "state", ctx));
    let dtype = case
        .get("state_dtype_set")
        .or_else(|| env_doc.get("state_dtype_set"))
        .and_then(Value::as_str)
        .unwrap_or("float64");
    match dtype {
        "float64" => env.set_state(&state).unwrap_or_else(|e| panic!("{ctx}: {e}")),
        "float32" => match env.inner_mut() {
            ClassicEnv::MountainCarContinuous(e) => {
                let state: Vec<f32> = state.iter().map(|&s| s as f32).collect();
                e.set_state_f32(&state).unwrap_or_else(|e| panic!("{ctx}: {e}"));
            }
            other => panic!("{ctx}: no float32 state setter for {}", other.id()),
        },
        other => panic!("{ctx}: unknown state_dtype_set {other:?}"),
    }
    replay(&mut env, case, ctx)
}

fn continue_after_terminated_case(id: &str, case: &Value, ctx: &str) -> Deviations {
    let mut env = make(id, 0).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    env.reset(Some(0));
    let state = common::f64s(field(case, "state", ctx));
    let inner = env.inner_mut();
    inner.set_state(&state).unwrap_or_else(|e| panic!("{ctx}: {e}"));
    replay(inner, case, ctx)
}

#[test]
fn every_reference_trajectory_matches_gymnasium() {
    let doc = common::load(REFERENCE_FILE);
    let envs = doc
        .get("envs")
        .and_then(Value::as_object)
        .unwrap_or_else(|| panic!("{REFERENCE_FILE}: no `envs` object"));
    assert!(!envs.is_empty(), "{REFERENCE_FILE}: `envs` is empty");

    let mut report: BTreeMap<&str, Deviations> = BTreeMap::new();
    for (id, env_doc) in envs {
        let mut total = Deviations::default();
        let mut cases = 0;
        for kind in ["seeded", "from_state", "continue_after_terminated"] {
            let Some(list) = env_doc.get(kind).and_then(Value::as_array) else {
                continue;
            };
            for (i, case) in list.iter().enumerate() {
                let name = case
                    .get("name")
                    .and_then(Value::as_str)
                    .map(str::to_string)
                    .or_else(|| case.get("seed").map(|s| format!("seed {s}")))
                    .unwrap_or_else(|| format!("#{i}"));
                let ctx = format!("{id} {kind} {name}");
                total.merge(match kind {
                    "seeded" => seeded_case(id, case, &ctx),
                    "from_state" => from_state_case(id, env_doc, case, &ctx),
                    _ => continue_after_terminated_case(id, case, &ctx),
                });
                cases += 1;
            }
        }
        assert!(cases > 0, "{id}: the reference file holds no cases");
        report.insert(id, total);
    }

    let mut failures = Vec::new();
    for (id, dev) in &report {
        println!(
            "{id:<26} {:>5} steps  max|Δobs| {:e}  max|Δstate| {:e}  max|Δreward| {:e}",
            dev.steps, dev.obs, dev.state, dev.reward
        );
        failures.extend(dev.failures.iter().cloned());
    }
    let shown: Vec<_> = failures.iter().take(MAX_REPORTED).cloned().collect();
    assert!(
        failures.is_empty(),
        "{} mismatches with Gymnasium, first:\n{}",
        failures.len(),
        shown.join("\n")
    );
}

/// Steps [`LANES`] copies of `env` together through [`Env::step_lanes`] (CartPole's vectorised
/// kernel) along the case's actions and compares every lane with the reference, as `replay`
/// does for `step_into`. `None` where this CPU has no kernel.
fn replay_lanes<E: Env + Clone>(env: &E, case: &Value, ctx: &str) -> Option<Deviations> {
    let expected = Expected::parse(case, ctx);
    let mut lanes: [E; LANES] = std::array::from_fn(|_| env.clone());
    let d = env.obs_dim();
    let mut rows = vec![0.0f32; LANES * d];
    let mut dev = Deviations::default();
    for t in 0..expected.actions.len() {
        let ctx = format!("{ctx} step {t} (lanes)");
        let action = expected.action(t, &ctx);
        let outcomes = E::step_lanes(lanes.each_mut(), [action.as_action(); LANES], &mut rows)?;
        for (k, ((lane, outcome), row)) in lanes.iter().zip(outcomes).zip(rows.chunks_exact(d)).enumerate() {
            let ctx = format!("{ctx} lane {k}");
            // The row the kernel wrote and what the environment observes afterwards.
            dev.obs(&ctx, &observe(lane), &common::f64s(&expected.obs[t]));
            expected.check(&mut dev, &ctx, t, row, outcome, &lane.state());
        }
    }
    Some(dev)
}

#[test]
fn cartpole_reference_trajectories_match_through_the_vectorised_kernel() {
    // The kernel's sin/cos are certified to be the libm's, so every CartPole case of the file
    // replays exactly, LANES lanes at a time, as it does through `step_into` above.
    let doc = common::load(REFERENCE_FILE);
    let env_doc = doc.get("envs").and_then(|e| e.get("CartPole-v1")).expect("CartPole-v1 cases");
    let id = "CartPole-v1";
    let mut total = Deviations::default();
    let mut cases = 0;
    for kind in ["seeded", "from_state", "continue_after_terminated"] {
        for (i, case) in env_doc.get(kind).and_then(Value::as_array).into_iter().flatten().enumerate() {
            let ctx = format!("{id} {kind} #{i}");
            let mut env = make(id, 0).unwrap();
            let dev = match kind {
                "seeded" => {
                    env.reset(Some(field(case, "seed", &ctx).as_u64().unwrap()));
                    env.set_state(&common::f64s(field(case, "reset_state", &ctx))).unwrap();
                    replay_lanes(&env, case, &ctx)
                }
                "from_state" => {
                    env.reset(Some(0));
                    env.set_state(&common::f64s(field(case, "state", &ctx))).unwrap();
                    replay_lanes(&env, case, &ctx)
                }
                _ => {
                    env.reset(Some(0));
                    env.inner_mut().set_state(&common::f64s(field(case, "state", &ctx))).unwrap();
                    replay_lanes(env.inner(), case, &ctx)
                }
            };
            let Some(dev) = dev else {
                println!("no vectorised CartPole kernel on this CPU: nothing to compare");
                return;
            };
            total.merge(dev);
            cases += 1;
        }
    }
    assert!(cases > 0, "no CartPole-v1 cases");
    println!("{cases} cases, {} lane-steps, max|Δstate| {:e}", total.steps, total.state);
    let shown: Vec<_> = total.failures.iter().take(MAX_REPORTED).cloned().collect();
    assert!(total.failures.is_empty(), "{} mismatches:\n{}", total.failures.len(), shown.join("\n"));
}

#[test]
fn cartpole_reference_trajectories_match_through_the_struct_of_arrays_vec_env() {
    // Every CartPole case of the file at once, three copies each (so that every case runs in
    // a four-lane register and in the scalar tail), in `CartPoleVec`, the registry's
    // CartPole-v1: each environment starts in its case's state (restored from a snapshot) and
    // takes its case's actions, up to the step that ends the case's first episode (the vector
    // env resets there; `continue_after_terminated` goes on past it in Gymnasium).
    let doc = common::load(REFERENCE_FILE);
    let env_doc = doc.get("envs").and_then(|e| e.get("CartPole-v1")).expect("CartPole-v1 cases");
    let mut cases = Vec::new();
    for kind in ["seeded", "from_state", "continue_after_terminated"] {
        for (i, case) in env_doc.get(kind).and_then(Value::as_array).into_iter().flatten().enumerate() {
            let ctx = format!("CartPole-v1 {kind} #{i}");
            let start =
                common::f64s(field(case, if kind == "seeded" { "reset_state" } else { "state" }, &ctx));
            cases.push((ctx, start, case));
        }
    }
    assert!(!cases.is_empty(), "no CartPole-v1 cases");
    let n = 3 * cases.len();
    let mut snap = VecEnv::make("CartPole-v1", n, 0, 1).unwrap().snapshot();
    for i in 0..n {
        let start = &cases[i % cases.len()].1;
        snap.envs[i].set_state(start).unwrap();
        for (o, s) in snap.obs[4 * i..4 * i + 4].iter_mut().zip(start) {
            *o = *s as f32;
        }
    }
    let mut venv = CartPoleVec::new(n, 0, 2).unwrap();
    venv.restore(snap).unwrap();
    let expected: Vec<Expected> = cases.iter().map(|(ctx, _, case)| Expected::parse(case, ctx)).collect();
    let mut dev = Deviations::default();
    let mut running = vec![true; n];
    for t in 0.. {
        if !running.iter().any(|&r| r) {
            break;
        }
        let actions: Vec<i64> = (0..n)
            .map(|i| {
                if !running[i] {
                    return 0;
                }
                match expected[i % cases.len()].action(t, &cases[i % cases.len()].0) {
                    StoredAction::Discrete(a) => a,
                    StoredAction::Continuous(_) => panic!("CartPole acts discretely"),
                }
            })
            .collect();
        venv.step(Actions::Discrete(&actions)).unwrap();
        let states = venv.snapshot().envs;
        for i in 0..n {
            if !running[i] {
                continue;
            }
            let (ctx, _, _) = &cases[i % cases.len()];
            let want = &expected[i % cases.len()];
            let ctx = format!("{ctx} step {t} (CartPoleVec env {i})");
            let (term, trunc) = (venv.terminated()[i], venv.truncated()[i]);
            let outcome =
                StepOutcome { reward: f64::from(venv.rewards()[i]), terminated: term, truncated: trunc };
            if term || trunc {
                // The episode's last observation (its state is gone: the env has reset).
                dev.steps += 1;
                dev.obs(&ctx, venv.final_obs(i).unwrap(), &common::f64s(&want.obs[t]));
                dev.reward(&ctx, outcome.reward, want.rewards[t]);
                dev.flag(&ctx, "terminated", term, want.terminated[t]);
                dev.flag(&ctx, "truncated", trunc, want.truncated[t]);
                running[i] = false;
            } else {
                want.check(&mut dev, &ctx, t, &venv.obs()[4 * i..4 * i + 4], outcome, &states[i].state());
                running[i] = t + 1 < want.actions.len();
            }
        }
    }
    println!("{} environments, {} env-steps", n, dev.steps);
    let shown: Vec<_> = dev.failures.iter().take(MAX_REPORTED).cloned().collect();
    assert!(dev.failures.is_empty(), "{} mismatches:\n{}", dev.failures.len(), shown.join("\n"));
}

/// Parses one bound of a Gymnasium `Box` repr: `[ -1. 2.5 inf]` or a scalar `-2.0`.
fn parse_bound(text: &str, dim: usize) -> Vec<f32> {
    let text = text.trim();
    let parse = |s: &str| s.parse::<f32>().unwrap_or_else(|e| panic!("bound {s:?}: {e}"));
    match text.strip_prefix('[').and_then(|t| t.strip_suffix(']')) {
        Some(list) => list.split_whitespace().map(parse).collect(),
        None => vec![parse(text); dim],
    }
}

/// A Gymnasium space repr, `Discrete(n)` or `Box(low, high, (d,), float32)`, as a [`Space`].
/// numpy prints float32 bounds with the shortest digits that round-trip, so parsing them as
/// f32 recovers the exact bounds.
fn parse_space(repr: &str) -> Space {
    if let Some(n) = repr.strip_prefix("Discrete(").and_then(|r| r.strip_suffix(')')) {
        return Space::Discrete { n: n.parse().unwrap_or_else(|e| panic!("{repr}: {e}")) };
    }
    let inner = repr
        .strip_prefix("Box(")
        .and_then(|r| r.strip_suffix(", float32)"))
        .unwrap_or_else(|| panic!("unexpected space {repr}"));
    let (bounds, shape) = inner.rsplit_once(", (").unwrap_or_else(|| panic!("no shape in {repr}"));
    let dim: usize = shape
        .trim_end_matches(')')
        .trim_end_matches(',')
        .parse()
        .unwrap_or_else(|e| panic!("{repr}: shape: {e}"));
    let (low, high) = if bounds.starts_with('[') {
        bounds.split_once("], ").map(|(l, h)| (format!("{l}]"), h.to_string()))
    } else {
        bounds.split_once(", ").map(|(l, h)| (l.to_string(), h.to_string()))
    }
    .unwrap_or_else(|| panic!("no bounds in {repr}"));
    Space::boxed(parse_bound(&low, dim), parse_bound(&high, dim))
}

#[test]
fn spaces_and_time_limits_match_gymnasium() {
    let doc = common::load(REFERENCE_FILE);
    let envs = doc.get("envs").and_then(Value::as_object).expect("an `envs` object");
    assert!(!envs.is_empty());
    for (id, env_doc) in envs {
        let env = make(id, 0).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(env.id(), id);
        let steps = field(env_doc, "max_episode_steps", id).as_u64().map(|s| s as u32);
        assert_eq!(env.max_episode_steps(), steps, "{id}: time limit");
        let obs = field(env_doc, "observation_space", id).as_str().expect("a space repr");
        assert_eq!(env.observation_space(), parse_space(obs), "{id}: observation space {obs}");
        assert_eq!(env.observation_space().flat_dim(), env.obs_dim(), "{id}: obs_dim");
        let act = field(env_doc, "action_space", id).as_str().expect("a space repr");
        assert_eq!(env.action_space(), parse_space(act), "{id}: action space {act}");
        let layout = array(env_doc, "state_layout", id);
        assert_eq!(env.state().len(), layout.len(), "{id}: state layout {layout:?}");
    }
}

// ---- The environments' contract ----------------------------------------------------------

const ALL_IDS: [&str; 5] =
    ["CartPole-v1", "Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1"];

#[test]
fn unknown_env_id_is_an_error_naming_it() {
    match make("CartPole-v7", 0) {
        Err(e @ HerdError::UnknownEnv { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("CartPole-v7"), "{msg}");
            assert!(msg.contains("CartPole-v1"), "the message should list the known ids: {msg}");
        }
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("an unknown id was accepted"),
    }
}

#[test]
fn discrete_action_out_of_range_is_an_error_and_changes_nothing() {
    for (id, n) in [("CartPole-v1", 2), ("Acrobot-v1", 3), ("MountainCar-v0", 3)] {
        let mut env = make(id, 1).expect("registered");
        env.reset(Some(1));
        let before = env.state();
        let mut obs = vec![0.0; env.obs_dim()];
        for bad in [-1, n, i64::MAX] {
            match env.step_into(Action::Discrete(bad), &mut obs) {
                Err(HerdError::ActionOutOfRange { action, n: got_n, .. }) => {
                    assert_eq!((action, got_n), (bad, n as usize), "{id}");
                }
                other => panic!("{id}: action {bad} gave {other:?}"),
            }
        }
        assert!(matches!(
            env.step_into(Action::Continuous(&[0.0]), &mut obs),
            Err(HerdError::ActionKind { .. })
        ));
        assert_eq!(env.state(), before, "{id}: a rejected action moved the state");
        assert_eq!(env.elapsed_steps(), 0, "{id}: a rejected action counted as a step");
    }
}

#[test]
fn continuous_action_of_wrong_length_is_an_error() {
    for id in ["Pendulum-v1", "MountainCarContinuous-v0"] {
        let mut env = make(id, 1).expect("registered");
        env.reset(Some(1));
        let mut obs = vec![0.0; env.obs_dim()];
        for bad in [&[][..], &[0.5, 0.5][..]] {
            match env.step_into(Action::Continuous(bad), &mut obs) {
                Err(HerdError::ActionLength { expected: 1, got, .. }) => assert_eq!(got, bad.len()),
                other => panic!("{id}: action {bad:?} gave {other:?}"),
            }
        }
        assert!(matches!(env.step_into(Action::Discrete(0), &mut obs), Err(HerdError::ActionKind { .. })));
    }
}

#[test]
fn non_finite_action_is_an_error() {
    for id in ["Pendulum-v1", "MountainCarContinuous-v0"] {
        let mut env = make(id, 1).expect("registered");
        env.reset(Some(1));
        let before = env.state();
        let mut obs = vec![0.0; env.obs_dim()];
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert!(
                matches!(
                    env.step_into(Action::Continuous(&[bad]), &mut obs),
                    Err(HerdError::NonFiniteAction { index: 0, .. })
                ),
                "{id}: action {bad} was accepted"
            );
        }
        assert_eq!(env.state(), before, "{id}: a rejected action moved the state");
    }
}

#[test]
fn pendulum_clips_the_torque_for_dynamics_and_cost() {
    // Gymnasium clips u before both the cost and the dynamics: 5.0 is 2.0, −7.5 is −2.0.
    for (outside, edge) in [(5.0f32, 2.0f32), (-7.5, -2.0)] {
        let mut a = Pendulum::new(3);
        let mut b = a.clone();
        let (mut oa, mut ob) = ([0.0; 3], [0.0; 3]);
        for _ in 0..20 {
            let ra = a.step_into(Action::Continuous(&[outside]), &mut oa).expect("finite");
            let rb = b.step_into(Action::Continuous(&[edge]), &mut ob).expect("finite");
            assert_eq!(ra, rb);
            assert_eq!(oa, ob);
            assert_eq!(a.state(), b.state());
        }
    }
}

#[test]
fn mountain_car_continuous_clips_the_force_but_not_the_reward() {
    // Gymnasium's `min(max(a, -1.0), 1.0)` returns the Python float 1.0 for any a above 1, so
    // all clipped actions move the car identically, while the reward's -0.1*a^2 uses a as
    // given. (Clipped 1.5 and an exact float32 1.0 differ in the last bits of the velocity:
    // the Python float computes in float64, the np.float32 in float32.)
    let mut a = MountainCarContinuous::new(3);
    let mut b = a.clone();
    let mut exact_one = a.clone();
    let (mut oa, mut ob, mut o1) = ([0.0; 2], [0.0; 2], [0.0; 2]);
    for _ in 0..20 {
        let ra = a.step_into(Action::Continuous(&[1.5]), &mut oa).expect("finite");
        let rb = b.step_into(Action::Continuous(&[7.0]), &mut ob).expect("finite");
        exact_one.step_into(Action::Continuous(&[1.0]), &mut o1).expect("finite");
        assert_eq!(oa, ob);
        assert_eq!(a.state(), b.state());
        assert_eq!(ra.reward, -(1.5f64 * 1.5) * 0.1);
        assert_eq!(rb.reward, -(7.0f64 * 7.0) * 0.1);
        for (clipped, one) in oa.iter().zip(&o1) {
            assert!((clipped - one).abs() < 1e-6, "clipping to 1 moved the car elsewhere");
        }
    }
}

#[test]
fn reset_is_reproducible_and_draws_gymnasiums_initial_distribution() {
    for id in ALL_IDS {
        let mut env = make(id, 0).expect("registered");
        let first = env.reset(Some(42));
        let first_state = env.state();
        let next = env.reset(None);
        assert_ne!(first, next, "{id}: reset(None) repeated the episode");
        assert_eq!(env.reset(Some(42)), first, "{id}: reset(Some(42)) is not reproducible");
        assert_eq!(env.state(), first_state);
        let mut fresh = make(id, 42).expect("registered");
        assert_eq!(fresh.state(), first_state, "{id}: new(seed) should start as reset(Some(seed))");
        assert_eq!(fresh.reset(Some(42)), first);

        for seed in 0..200 {
            env.reset(Some(seed));
            let s = env.state();
            let within = |x: f64, b: f64| (-b..b).contains(&x);
            let ok = match id {
                "CartPole-v1" => s.iter().all(|&x| within(x, 0.05)),
                // Gymnasium rounds Acrobot's reset state to float32.
                "Acrobot-v1" => s.iter().all(|&x| within(x, 0.1) && f64::from(x as f32) == x),
                "MountainCar-v0" | "MountainCarContinuous-v0" => (-0.6..-0.4).contains(&s[0]) && s[1] == 0.0,
                "Pendulum-v1" => within(s[0], std::f64::consts::PI) && within(s[1], 1.0),
                _ => unreachable!(),
            };
            assert!(ok, "{id}: seed {seed} drew {s:?}");
        }
    }
}

#[test]
fn acrobot_steps_end_from_extreme_hand_set_angles() {
    // Gymnasium's while-loop wrap would spin for ages on these (forever on infinity).
    let mut env = make("Acrobot-v1", 0).expect("registered");
    let mut obs = [0.0; 6];
    let turn = -std::f64::consts::PI..=std::f64::consts::PI;
    for theta in [1e300, -1e12, f64::INFINITY] {
        env.set_state(&[theta, 0.5, 0.0, 0.0]).expect("four components");
        env.step_into(Action::Discrete(1), &mut obs).expect("a valid action");
        let s = env.state();
        if theta.is_finite() {
            assert!(turn.contains(&s[0]) && turn.contains(&s[1]), "{s:?} was not wrapped");
        }
    }
}

// A counting allocator, per thread so that tests running in parallel do not disturb each
// other: the step path must write into the caller's buffer and never allocate.
thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

struct CountingAllocator;

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn stepping_and_observing_never_allocate() {
    for id in ALL_IDS {
        let mut env = make(id, 5).expect("registered");
        let mut obs = vec![0.0f32; env.obs_dim()];
        let continuous = [0.7f32];
        let action = match env.action_space() {
            Space::Discrete { .. } => Action::Discrete(1),
            Space::Box { .. } => Action::Continuous(&continuous),
        };
        env.reset_into(Some(5), &mut obs);
        let before = ALLOCATIONS.with(Cell::get);
        for _ in 0..1000 {
            let outcome = env.step_into(action, &mut obs).expect("a valid action");
            env.observe_into(&mut obs);
            if outcome.terminated || outcome.truncated {
                env.reset_into(None, &mut obs);
            }
        }
        let allocations = ALLOCATIONS.with(Cell::get) - before;
        assert_eq!(allocations, 0, "{id}: the step path allocated {allocations} times");
    }
    // The registry's CartPole-v1 vector env, one and two threads (the calling thread's part;
    // the episode lists are reserved up front), episodes ending on most steps.
    for threads in [1, 2] {
        let mut venv = CartPoleVec::new(300, 5, threads).unwrap();
        let actions: Vec<Vec<i64>> =
            (0..2).map(|k| (0..300).map(|i| ((i + k) % 2) as i64).collect()).collect();
        let before = ALLOCATIONS.with(Cell::get);
        let mut episodes = 0;
        for t in 0..1000 {
            venv.step(Actions::Discrete(&actions[t % 2])).unwrap();
            episodes += venv.completed_episodes().len();
        }
        let allocations = ALLOCATIONS.with(Cell::get) - before;
        assert_eq!(
            allocations, 0,
            "CartPoleVec, {threads} threads: the step path allocated {allocations} times"
        );
        assert!(episodes > 300, "only {episodes} episodes ended");
    }
}
