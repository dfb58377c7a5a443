//! VecEnv: auto-reset bookkeeping, seeding independent of the thread count, validation.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use herd_core::env::vec_env::{Actions, VecEnv};
use herd_core::env::{Action, Env, LANES, make};
use rand::{Rng, SeedableRng};

fn random_actions(rng: &mut impl Rng, n: usize, k: i64) -> Vec<i64> {
    (0..n).map(|_| rng.random_range(0..k)).collect()
}

/// Everything a run exposes: observations, rewards and (env, return, length) of each episode.
type Trace = (Vec<f32>, Vec<f32>, Vec<(usize, f64, u32)>);

/// Runs `steps` random steps and returns every buffer the VecEnv exposes, concatenated.
fn trace(id: &str, n: usize, threads: usize, steps: usize) -> Trace {
    let mut v = VecEnv::make(id, n, 42, threads).unwrap();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
    let (mut obs, mut rew, mut eps) = (Vec::new(), Vec::new(), Vec::new());
    let cont = v.action_space().is_continuous();
    for _ in 0..steps {
        if cont {
            let a: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0..2.0)).collect();
            v.step(Actions::Continuous(&a)).unwrap();
        } else {
            let k = v.action_space().discrete_n().unwrap() as i64;
            v.step(Actions::Discrete(&random_actions(&mut rng, n, k))).unwrap();
        }
        obs.extend_from_slice(v.obs());
        rew.extend_from_slice(v.rewards());
        eps.extend(v.completed_episodes().iter().map(|e| (e.env, e.episode_return, e.length)));
    }
    (obs, rew, eps)
}

#[test]
fn same_seed_same_trajectories_whatever_the_thread_count() {
    for id in ["CartPole-v1", "Pendulum-v1", "Acrobot-v1"] {
        let one = trace(id, 300, 1, 250);
        let two = trace(id, 300, 2, 250);
        assert_eq!(one, two, "{id}: 1 vs 2 threads");
        assert!(!one.2.is_empty() || id != "CartPole-v1");
    }
}

#[test]
fn each_env_matches_a_single_env_with_its_seed() {
    // Environment i of a VecEnv seeded s is the env seeded s + i, auto-reset on episode end.
    let n = 4;
    let mut v = VecEnv::make("CartPole-v1", n, 7, 1).unwrap();
    let mut singles: Vec<_> = (0..n).map(|_| make("CartPole-v1", 0).unwrap()).collect();
    let mut obs: Vec<Vec<f32>> =
        singles.iter_mut().enumerate().map(|(i, e)| e.reset(Some(7 + i as u64))).collect();
    assert_eq!(v.obs(), obs.concat().as_slice());
    let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
    let mut returns = vec![0.0f64; n];
    let mut lengths = vec![0u32; n];
    let mut episodes = 0;
    for _ in 0..600 {
        let a = random_actions(&mut rng, n, 2);
        v.step(Actions::Discrete(&a)).unwrap();
        for i in 0..n {
            let (o, out) = singles[i].step(Action::Discrete(a[i])).unwrap();
            returns[i] += out.reward;
            lengths[i] += 1;
            assert_eq!(v.terminated()[i], out.terminated);
            assert_eq!(v.truncated()[i], out.truncated);
            if out.terminated || out.truncated {
                assert_eq!(v.final_obs(i).unwrap(), o.as_slice(), "final observation kept");
                let rec = v.completed_episodes().iter().find(|e| e.env == i).unwrap();
                assert_eq!((rec.episode_return, rec.length), (returns[i], lengths[i]));
                obs[i] = singles[i].reset(None);
                returns[i] = 0.0;
                lengths[i] = 0;
                episodes += 1;
            } else {
                assert!(v.final_obs(i).is_none());
                obs[i] = o;
            }
        }
        assert_eq!(v.obs(), obs.concat().as_slice());
    }
    assert!(episodes > 10, "random CartPole episodes end within 600 steps");
}

#[test]
fn vectorised_cartpole_steps_exactly_as_single_environments() {
    // CartPole's VecEnv steps groups of LANES environments in one vectorised kernel and the
    // remainder one by one; every environment's float64 state and observation must be those
    // of the same environment stepped alone through `step_into` (glibc's sin/cos), through
    // thousands of steps, resets and truncations. 133 environments: whole groups of LANES
    // and a remainder, and on two threads two chunks of 67 (VecEnv splits N ≥ 128), each
    // with its own groups and remainder.
    for id in ["CartPole-v1", "CartPoleNoVel-v1"] {
        for threads in [1, 2] {
            let n = 133;
            assert!(n % LANES != 0 && n.div_ceil(2) % LANES != 0);
            let mut v = VecEnv::make(id, n, 5, threads).unwrap();
            let mut singles: Vec<_> = (0..n).map(|_| make(id, 0).unwrap()).collect();
            for (i, e) in singles.iter_mut().enumerate() {
                e.reset(Some(5 + i as u64));
            }
            let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
            let mut episodes = 0;
            for step in 0..3000 {
                // Mostly a balancing policy so that episodes also reach the time limit.
                let a: Vec<i64> = (0..n)
                    .map(|i| {
                        let theta_dot = singles[i].state()[3];
                        if rng.random_bool(0.3) { rng.random_range(0..2) } else { i64::from(theta_dot > 0.0) }
                    })
                    .collect();
                v.step(Actions::Discrete(&a)).unwrap();
                for (i, e) in singles.iter_mut().enumerate() {
                    let (mut o, out) = e.step(Action::Discrete(a[i])).unwrap();
                    if out.terminated || out.truncated {
                        assert_eq!(v.final_obs(i).unwrap(), o.as_slice(), "{id} env {i} final obs");
                        o = e.reset(None);
                        episodes += 1;
                    }
                    let bits = |s: Vec<f64>| s.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(v.env(i).state()), bits(e.state()), "{id} env {i} step {step}");
                    assert_eq!(&v.obs()[i * o.len()..(i + 1) * o.len()], o.as_slice(), "{id} env {i} obs");
                }
            }
            assert!(episodes > 100, "{id}: {episodes} episodes");
        }
    }
}

#[test]
fn cartpole_has_a_vectorised_kernel_where_the_cpu_has_fma() {
    // Guards the fast path itself: the test above passes through `step_into` too.
    let mut envs: Vec<_> = (0..LANES as u64).map(|s| make("CartPole-v1", s).unwrap()).collect();
    let mut obs = vec![0.0f32; LANES * 4];
    fn refs(envs: &mut [herd_core::env::GymEnv]) -> [&mut herd_core::env::GymEnv; LANES] {
        envs.iter_mut().collect::<Vec<_>>().try_into().unwrap()
    }
    let got = Env::step_lanes(refs(&mut envs), [Action::Discrete(0); LANES], &mut obs);
    #[cfg(target_arch = "x86_64")]
    {
        let fma = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
        assert_eq!(got.is_some(), fma);
    }
    #[cfg(target_arch = "aarch64")]
    assert!(got.is_some());
    // An action step_into would refuse is declined, and nothing moves.
    let before: Vec<_> = envs.iter().map(|e| e.state()).collect();
    assert!(Env::step_lanes(refs(&mut envs), [Action::Discrete(2); LANES], &mut obs).is_none());
    assert_eq!(envs.iter().map(|e| e.state()).collect::<Vec<_>>(), before);
}

#[test]
fn truncation_is_recorded_and_bootstrappable() {
    // Pendulum never terminates: every env truncates at step 200 and the final obs is kept.
    let mut v = VecEnv::make("Pendulum-v1", 3, 0, 1).unwrap();
    let a = vec![0.0f32; 3];
    for t in 1..=200 {
        v.step(Actions::Continuous(&a)).unwrap();
        assert_eq!(v.truncated().iter().all(|&x| x), t == 200);
    }
    assert_eq!(v.completed_episodes().len(), 3);
    assert!(v.completed_episodes().iter().all(|e| e.truncated && e.length == 200));
    assert!(v.final_obs(0).is_some());
}

#[test]
fn bad_actions_are_errors_and_leave_the_batch_untouched() {
    let mut v = VecEnv::make("CartPole-v1", 3, 0, 1).unwrap();
    let before = v.obs().to_vec();
    let e = v.step(Actions::Discrete(&[0, 2, 1])).unwrap_err().to_string();
    assert!(e.contains("action 2") && e.contains("Discrete(2)"), "{e}");
    let e = v.step(Actions::Discrete(&[0, 1])).unwrap_err().to_string();
    assert!(e.contains("expected an action of length 3, got 2"), "{e}");
    assert!(v.step(Actions::Continuous(&[0.0; 3])).is_err());
    assert_eq!(v.obs(), before.as_slice());
    let mut p = VecEnv::make("Pendulum-v1", 2, 0, 1).unwrap();
    let e = p.step(Actions::Continuous(&[0.0, f32::NAN])).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
    assert!(VecEnv::make("CartPole-v1", 0, 0, 1).is_err());
    assert!(VecEnv::make("CartPole-v1", 2, 0, 0).is_err());
    let e = VecEnv::make("CartPole-v0", 2, 0, 1).unwrap_err().to_string();
    assert!(e.contains("CartPole-v0") && e.contains("CartPole-v1"), "{e}");
}

/// Next-step autoreset (Gymnasium 1.x's default) plays the same episodes as same-step: the
/// step that ends an episode shows its last observation (same-step's `final_obs`); the next
/// step is the reset (reward 0, neither flag, its action ignored) and shows what same-step
/// showed at the end. A snapshot taken with the reset pending keeps it.
#[test]
fn next_step_autoreset_plays_the_same_episodes_one_step_later() {
    use herd_core::env::vec_env::AutoReset;
    for id in ["CartPole-v1", "MountainCar-v0"] {
        let mut same = VecEnv::make(id, 1, 9, 1).unwrap();
        let mut next = VecEnv::make(id, 1, 9, 1).unwrap();
        next.set_autoreset(AutoReset::NextStep);
        assert_eq!(next.autoreset(), AutoReset::NextStep);
        let k = next.action_space().discrete_n().unwrap() as i64;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(3);
        let (mut ends, mut reset_obs) = (0, Vec::new());
        for _ in 0..3000 {
            let a = random_actions(&mut rng, 1, k);
            if next.terminated()[0] || next.truncated()[0] {
                // The pending reset survives a snapshot and a restore.
                let snap = next.snapshot();
                assert_eq!(snap.pending_reset, vec![true]);
                let mut copy = VecEnv::make(id, 1, 0, 1).unwrap();
                copy.set_autoreset(AutoReset::NextStep);
                copy.restore(snap).unwrap();
                copy.step(Actions::Discrete(&[0])).unwrap();
                next.step(Actions::Discrete(&[1 - a[0].min(1)])).unwrap();
                for v in [&copy, &next] {
                    assert_eq!(v.obs(), &reset_obs[..], "{id}: the reset step shows the new episode's start");
                    assert_eq!((v.rewards()[0], v.terminated()[0], v.truncated()[0]), (0.0, false, false));
                }
            }
            same.step(Actions::Discrete(&a)).unwrap();
            next.step(Actions::Discrete(&a)).unwrap();
            assert_eq!(next.rewards(), same.rewards());
            assert_eq!((next.terminated(), next.truncated()), (same.terminated(), same.truncated()));
            assert_eq!(
                next.completed_episodes().iter().map(|e| (e.episode_return, e.length)).collect::<Vec<_>>(),
                same.completed_episodes().iter().map(|e| (e.episode_return, e.length)).collect::<Vec<_>>()
            );
            if same.terminated()[0] || same.truncated()[0] {
                ends += 1;
                assert_eq!(next.obs(), same.final_obs(0).unwrap(), "{id}: the last observation");
                reset_obs = same.obs().to_vec();
            } else {
                assert_eq!(next.obs(), same.obs());
            }
        }
        assert!(ends >= 10, "{id}: only {ends} episodes ended");
        // Back to same-step: a pending reset is done at once.
        next.set_autoreset(AutoReset::SameStep);
        assert_eq!(next.obs(), same.obs());
    }
}
