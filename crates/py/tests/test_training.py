"""Training with herd from Python: a CleanRL-style NumPy loop on herd.make_vec, and
herd.train / herd.load_policy / herd.eval through the real herd binary (HERD_BIN)."""

import json
import os
import re
import subprocess

import numpy as np
import pytest

import herd


def test_a_numpy_policy_gradient_loop_learns_cartpole_on_make_vec():
    """REINFORCE with reward-to-go, a linear softmax policy and Adam, written in plain NumPy
    against the Gymnasium VectorEnv API (next-step autoreset: the step after an episode's end
    is a reset step whose transition is not trained on). Random play scores about 22."""
    n, horizon, iters, gamma, lr = 16, 128, 150, 0.99, 0.05
    env = herd.make_vec("CartPole-v1", n, seed=0)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    w = np.zeros((4, 2))
    m, v = np.zeros_like(w), np.zeros_like(w)
    prev_done = np.zeros(n, dtype=bool)
    returns, running = [], np.zeros(n)
    for it in range(iters):
        xs, acts, rews, dones, valid = [], [], [], [], []
        for _ in range(horizon):
            logits = obs @ w
            p = np.exp(logits - logits.max(axis=1, keepdims=True))
            p /= p.sum(axis=1, keepdims=True)
            a = (rng.random(n) < p[:, 1]).astype(np.int64)
            nxt, r, te, tr, _ = env.step(a)
            xs.append(obs)
            acts.append(a)
            rews.append(r)
            dones.append(te | tr)
            valid.append(~prev_done)
            running += np.where(prev_done, 0.0, r)
            for i in np.flatnonzero(te | tr):
                returns.append(running[i])
                running[i] = 0.0
            prev_done = te | tr
            obs = nxt
        # Reward-to-go within each episode (cut at ends; the tail is bootstrapped with 0).
        g = np.zeros(n)
        adv = np.zeros((horizon, n))
        for t in reversed(range(horizon)):
            g = rews[t] + gamma * g * (~dones[t])
            g = np.where(valid[t], g, 0.0)
            adv[t] = g
        mask = np.array(valid)
        a_ = adv[mask]
        adv[mask] = (a_ - a_.mean()) / (a_.std() + 1e-8)
        grad = np.zeros_like(w)
        for t in range(horizon):
            x = xs[t]
            logits = x @ w
            p = np.exp(logits - logits.max(axis=1, keepdims=True))
            p /= p.sum(axis=1, keepdims=True)
            onehot = np.eye(2)[acts[t]]
            coef = (adv[t] * mask[t])[:, None]
            grad += x.T @ ((onehot - p) * coef)
        grad /= mask.sum()
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad**2
        w += lr * (m / (1 - 0.9 ** (it + 1))) / (np.sqrt(v / (1 - 0.999 ** (it + 1))) + 1e-8)
    last = float(np.mean(returns[-20:]))
    print(f"mean of the last 20 returns: {last:.1f}")
    assert last >= 350, f"mean of the last 20 returns {last:.1f} after {iters * horizon * n} steps"


def _eval_cli(path, episodes):
    out = subprocess.run(
        [os.environ["HERD_BIN"], "eval", str(path), "--episodes", str(episodes)],
        capture_output=True, text=True, check=True,
    ).stdout
    m = re.search(r": (-?[0-9.]+) ± ([0-9.]+) over (\d+) episodes", out)
    assert m, out
    return float(m.group(1)), float(m.group(2)), int(m.group(3))


def test_train_returns_the_summary_and_its_policy_loads_and_evaluates(tmp_path):
    assert "cartpole-ppo" in herd.presets()
    run = tmp_path / "run"
    s = herd.train(
        "cartpole-ppo",
        seed=3,
        overrides={"total_env_steps": 16_384, "actors.count": 1, "learner.deterministic": True},
        run_dir=run,
    )
    assert s["algo"] == "ppo" and s["env_id"] == "CartPole-v1"
    assert s["env_steps"] >= 16_384 and s["updates"] > 0
    assert s["run_dir"] == str(run)
    assert json.loads((run / "summary.json").read_text())["run_id"] == s["run_id"]

    policy = herd.load_policy(run)
    assert policy.env_id == "CartPole-v1" and policy.obs_dim == 4 and not policy.continuous
    env = herd.make_vec("CartPole-v1", 5, seed=1)
    obs, _ = env.reset(seed=1)
    batch = policy(obs)
    assert batch.dtype == np.int64 and batch.shape == (5,)
    assert [policy(o) for o in obs] == batch.tolist()
    assert all(isinstance(policy(o), int) for o in obs)

    # herd.eval is `herd eval`: the same episodes, the same figures.
    r = herd.eval(run, episodes=7)
    mean, std, count = _eval_cli(run, 7)
    assert r["episodes"] == count == 7 and len(r["returns"]) == 7
    assert round(r["mean"], 2) == mean and round(r["std"], 2) == std

    # The same policy driving the Python vector env greedily, with herd's own reset
    # generator (what herd eval uses), gives the same returns.
    env = herd.make_vec("CartPole-v1", 7, seed=1_000_000, seeding="herd")
    obs, _ = env.reset()
    got = [None] * 7
    for _ in range(501):
        obs, _, te, tr, _ = env.step(policy(obs))
        for e, ret, _, _ in env.completed_episodes():
            if got[e] is None:
                got[e] = ret
        if all(g is not None for g in got):
            break
    assert got == r["returns"]


def test_continuous_policies_act_in_batches(tmp_path):
    run = tmp_path / "sac"
    herd.train("pendulum-sac", seed=1, overrides={"total_env_steps": 1_200, "actors.count": 1,
                                                 "learner.deterministic": True}, run_dir=run)
    policy = herd.load_policy(run)
    assert policy.continuous and policy.obs_dim == 3
    obs = herd.make_vec("Pendulum-v1", 3, seed=0).reset(seed=0)[0]
    a = policy(obs)
    assert a.shape == (3, 1) and a.dtype == np.float32 and np.all(np.abs(a) <= 2.0)
    np.testing.assert_array_equal(policy(obs[0]), a[0])
    assert np.isfinite(herd.eval(run, episodes=2)["mean"])


def test_bad_training_requests_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="neither a preset"):
        herd.train("no-such-preset")
    with pytest.raises(herd.TrainingFailed) as e:
        herd.train("cartpole-ppo", overrides={"ppo.gamma": "high"}, run_dir=tmp_path / "r")
    assert "invalid configuration" in str(e.value) and '"high"' in str(e.value)
    assert "backtrace" not in str(e.value).lower()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        herd.load_policy(tmp_path)
    with pytest.raises(TypeError):
        herd.train("cartpole-ppo", overrides={"ppo.lr": object()})
