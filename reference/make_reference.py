#!/usr/bin/env python3
"""Generates herd's in-repository reference vectors (see README.md in this folder).

Four JSON files, in the schema of the project's shared reference set, so that the tests in
`crates/core/tests/` (vtrace_reference, gae_reference, ppo_loss_reference, env_reference) read
them unchanged:

- ``vtrace_cases.json``: V-trace (IMPALA, Espeholt et al. 2018, eq. 1 and Remark 1) as a NumPy
  float64 backward recursion, with both policy-gradient advantage conventions (rlax's
  λ-mixed bootstrap and the paper's), cross-checked against the explicit O(T²) n-step sum of
  the paper written as plain Python loops.
- ``gae_cases.json``: GAE in the Stable-Baselines3 ``RolloutBuffer`` convention, NumPy
  float64 with SB3's exact operation order, cross-checked against a plain-Python loop
  (bit-identical).
- ``ppo_loss_cases.json``: the loss lines of CleanRL's ``ppo.py`` in NumPy float64,
  cross-checked against a plain-Python version.
- ``env_trajectories.json``: trajectories of gymnasium 1.4.0 itself (on numpy 2.4.6) for
  CartPole-v1, Acrobot-v1, MountainCar-v0, MountainCarContinuous-v0 and Pendulum-v1.

Everything is deterministic: every random number comes from ``numpy.random.default_rng`` with
the seeds in ``SEEDS`` / ``ENV_SEEDS`` below. Run it from anywhere:

    python -m venv .ref-venv
    .ref-venv/bin/pip install -r reference/requirements.txt
    .ref-venv/bin/python reference/make_reference.py          # writes into reference/

``--out DIR`` writes elsewhere; ``--check`` regenerates in memory and fails unless the files on
disk hold exactly the same values (the ``versions`` record aside). The script refuses other numpy / gymnasium versions than the pinned
ones unless ``--allow-other-versions`` is given (the env trajectories of Pendulum and
MountainCarContinuous depend on numpy's float32 rules, so other versions change numbers).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import platform
import sys
import warnings
from pathlib import Path

import numpy as np

import gymnasium as gym

FORMAT_VERSION = 1
PINNED = {"numpy": "2.4.6", "gymnasium": "1.4.0"}

# One master seed per file; every case draws from its own child generator
# (`np.random.default_rng([seed, case_index])`).
SEEDS = {"vtrace": 20_260_101, "gae": 20_260_202, "ppo": 20_260_303, "envs": 20_260_404}
# Reset seeds of the `seeded` env cases (the shared set uses 100, 101, 102, 103, 142).
ENV_SEEDS = [7, 23, 58, 314, 2718]
# Which of them follow a feedback heuristic instead of random actions.
HEURISTIC_SEEDS = {
    "CartPole-v1": {2718},
    "Acrobot-v1": {314, 2718},
    "MountainCar-v0": {314, 2718},
    "MountainCarContinuous-v0": {314, 2718},
    "Pendulum-v1": set(),
}
ENV_MAX_STEPS = 300  # steps of a seeded case, unless it ends first (CartPole 2718 runs to 500)
FROM_STATE_MAX_STEPS = 50

ENV_IDS = ["CartPole-v1", "Acrobot-v1", "MountainCar-v0", "Pendulum-v1", "MountainCarContinuous-v0"]
STATE_LAYOUT = {
    "CartPole-v1": ["x", "x_dot", "theta", "theta_dot"],
    "Acrobot-v1": ["theta1", "theta2", "dtheta1", "dtheta2"],
    "MountainCar-v0": ["position", "velocity"],
    "Pendulum-v1": ["theta", "theta_dot"],
    "MountainCarContinuous-v0": ["position", "velocity"],
}
# dtype of the array assigned to `env.unwrapped.state` in the from-state cases.
STATE_DTYPE = {eid: "float64" for eid in ENV_IDS} | {"MountainCarContinuous-v0": "float32"}

# Agreement demanded of the cross-checks (the n-step sum and the recursion round differently).
CROSS_CHECK_TOL = 1e-12


def versions() -> dict:
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
    }


def header(generator: str) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "generator": generator,
        "versions": versions(),
    }


def rng_for(file: str, index: int) -> np.random.Generator:
    return np.random.default_rng([SEEDS[file], index])


# ---- JSON output ------------------------------------------------------------------------


def plain(x):
    """Converts numpy scalars / arrays to Python values, exactly; rejects NaN and infinity."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        f = float(x)  # float32 -> float64 is exact
        if not math.isfinite(f):
            raise ValueError(f"non-finite number {x!r}")
        return f
    if x is None or isinstance(x, str):
        return x
    raise TypeError(f"cannot write {type(x)}: {x!r}")


def dumps(doc) -> str:
    """JSON as the shared files lay it out: one-space indent, arrays of scalars on one line.

    Floats are written with Python's repr (shortest string that round-trips a float64)."""
    out = io.StringIO()

    def scalar(v) -> str:
        return json.dumps(v, allow_nan=False)

    def write(v, depth: int) -> None:
        pad = " " * depth
        if isinstance(v, dict):
            if not v:
                out.write("{}")
                return
            out.write("{\n")
            for i, (k, item) in enumerate(v.items()):
                out.write(f"{pad} {json.dumps(k)}: ")
                write(item, depth + 1)
                out.write(",\n" if i + 1 < len(v) else "\n")
            out.write(pad + "}")
        elif isinstance(v, list):
            if all(not isinstance(item, (list, dict)) for item in v):
                out.write("[" + ", ".join(scalar(item) for item in v) + "]")
                return
            out.write("[\n")
            for i, item in enumerate(v):
                out.write(pad + " ")
                write(item, depth + 1)
                out.write(",\n" if i + 1 < len(v) else "\n")
            out.write(pad + "]")
        else:
            out.write(scalar(v))

    write(plain(doc), 0)
    out.write("\n")
    text = out.getvalue()
    assert json.loads(text) == plain(doc), "the JSON writer does not round-trip"
    return text


# ---- V-trace ----------------------------------------------------------------------------


def vtrace_numpy(log_rhos, discounts, rewards, values, bootstrap_value, clip_rho, clip_pg_rho, lam):
    """NumPy float64 V-trace, time-major [T][B]: returns (vs, pg_rlax, pg_paper).

    rho_s = exp(log_rho_s); crho_s = min(clip_rho, rho_s); c_s = lam * min(1, rho_s)
    delta_s = crho_s * (r_s + gamma_s V(x_{s+1}) - V(x_s))
    v_s - V(x_s) = delta_s + gamma_s c_s (v_{s+1} - V(x_{s+1})), v_T = V(x_T) = bootstrap
    pg_rlax_s  = pg_rho_s (r_s + gamma_s (lam v_{s+1} + (1 - lam) V(x_{s+1})) - V(x_s)), s < T-1
                 (at s = T-1 the bootstrap is V(x_T))
    pg_paper_s = pg_rho_s (r_s + gamma_s v_{s+1} - V(x_s))
    """
    rhos = np.exp(log_rhos)
    crhos = rhos if clip_rho is None else np.minimum(clip_rho, rhos)
    cs = lam * np.minimum(1.0, rhos)
    pg_rhos = rhos if clip_pg_rho is None else np.minimum(clip_pg_rho, rhos)
    values_tp1 = np.concatenate([values[1:], bootstrap_value[None, :]], axis=0)
    deltas = crhos * (rewards + discounts * values_tp1 - values)

    t = log_rhos.shape[0]
    vs_minus_v = np.zeros_like(values)
    acc = np.zeros_like(bootstrap_value)
    for s in reversed(range(t)):
        acc = deltas[s] + discounts[s] * cs[s] * acc
        vs_minus_v[s] = acc
    vs = vs_minus_v + values

    vs_tp1 = np.concatenate([vs[1:], bootstrap_value[None, :]], axis=0)
    q_rlax = np.concatenate(
        [lam * vs[1:] + (1.0 - lam) * values[1:], bootstrap_value[None, :]], axis=0
    )
    pg_rlax = pg_rhos * (rewards + discounts * q_rlax - values)
    pg_paper = pg_rhos * (rewards + discounts * vs_tp1 - values)
    return vs, pg_rlax, pg_paper


def vtrace_nstep(log_rhos, discounts, rewards, values, bootstrap_value, clip_rho, clip_pg_rho, lam):
    """The paper's explicit sum, in plain Python floats, O(T²) per batch column:

    v_s = V(x_s) + sum_{t=s}^{T-1} (prod_{i=s}^{t-1} gamma_i c_i) delta_t
    """
    t_len, b_len = len(log_rhos), len(log_rhos[0])
    vs = [[0.0] * b_len for _ in range(t_len)]
    pg_rlax = [[0.0] * b_len for _ in range(t_len)]
    pg_paper = [[0.0] * b_len for _ in range(t_len)]
    for b in range(b_len):
        v = [values[s][b] for s in range(t_len)] + [bootstrap_value[b]]
        rho = [math.exp(log_rhos[s][b]) for s in range(t_len)]
        crho = [r if clip_rho is None else min(clip_rho, r) for r in rho]
        c = [lam * min(1.0, r) for r in rho]
        pg_rho = [r if clip_pg_rho is None else min(clip_pg_rho, r) for r in rho]
        g = [discounts[s][b] for s in range(t_len)]
        delta = [crho[s] * (rewards[s][b] + g[s] * v[s + 1] - v[s]) for s in range(t_len)]
        col = []
        for s in range(t_len):
            total, weight = 0.0, 1.0
            for u in range(s, t_len):
                total += weight * delta[u]
                weight *= g[u] * c[u]
            col.append(v[s] + total)
        col.append(bootstrap_value[b])
        for s in range(t_len):
            vs[s][b] = col[s]
            q = bootstrap_value[b] if s == t_len - 1 else lam * col[s + 1] + (1.0 - lam) * v[s + 1]
            pg_rlax[s][b] = pg_rho[s] * (rewards[s][b] + g[s] * q - v[s])
            pg_paper[s][b] = pg_rho[s] * (rewards[s][b] + g[s] * col[s + 1] - v[s])
    return vs, pg_rlax, pg_paper


def max_rel_diff(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(a - b) / (1.0 + np.abs(b)), initial=0.0))


# Per case: (T, B, gamma, clip_rho, clip_pg_rho, lambda, log-rho scale, done probability).
# 40 cases, 32 with lambda = 1 and 8 with 0.95; None is "no clipping" (null in the JSON).
VTRACE_SPECS = [
    (1, 1, 0.99, 1.0, 1.0, 1.0, 0.5, 0.0),
    (1, 3, 1.0, 1.0, 1.0, 0.95, 1.0, 0.0),
    (1, 8, 0.9, None, None, 1.0, 2.0, 0.5),
    (2, 1, 0.97, 1.0, 1.0, 1.0, 1.0, 0.0),
    (2, 5, 0.99, 0.5, 0.5, 1.0, 1.0, 0.3),
    (3, 2, 1.0, 2.0, 2.0, 1.0, 0.5, 0.0),
    (4, 7, 0.9, 1.0, None, 1.0, 1.0, 0.1),
    (5, 1, 0.99, None, None, 0.95, 1.0, 0.0),
    (6, 6, 0.97, 1.0, 1.0, 1.0, 2.0, 0.2),
    (8, 8, 1.0, 1.0, 1.0, 1.0, 1.0, 0.1),
    (9, 3, 0.9, 2.0, 0.5, 1.0, 1.0, 0.0),
    (10, 4, 0.99, 1.0, 1.0, 0.95, 2.0, 0.1),
    (11, 2, 0.97, None, 1.0, 1.0, 1.0, 0.05),
    (13, 5, 1.0, 1.0, 1.0, 1.0, 0.5, 0.3),
    (14, 1, 0.9, 1.0, 2.0, 1.0, 1.0, 0.0),
    (16, 8, 0.99, 0.5, 2.0, 0.95, 1.0, 0.1),
    (18, 4, 0.97, 1.0, 1.0, 1.0, 2.0, 0.0),
    (19, 7, 1.0, 1.0, None, 1.0, 1.0, 0.05),
    (22, 3, 0.99, 1.0, 1.0, 1.0, 1.0, 0.2),
    (24, 6, 0.9, None, None, 1.0, 1.0, 0.1),
    (25, 2, 1.0, 1.0, 1.0, 0.95, 0.5, 0.1),
    (27, 8, 0.97, 2.0, 2.0, 1.0, 0.5, 0.05),
    (28, 5, 0.99, 1.0, 1.0, 1.0, 2.0, 0.0),
    (30, 1, 0.9, 0.5, 0.5, 1.0, 2.0, 0.1),
    (31, 4, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0),
    (33, 7, 0.99, 1.0, 0.5, 0.95, 1.0, 0.05),
    (34, 3, 0.97, 1.0, 1.0, 1.0, 0.5, 0.3),
    (35, 8, 0.9, 1.0, 1.0, 1.0, 1.0, 0.05),
    (37, 2, 1.0, None, None, 1.0, 0.5, 0.0),
    (38, 6, 0.99, 1.0, 1.0, 1.0, 1.0, 0.1),
    (39, 5, 0.97, 0.5, 1.0, 1.0, 2.0, 0.05),
    (41, 1, 0.99, None, 2.0, 0.95, 0.5, 0.05),
    (42, 8, 1.0, 1.0, 1.0, 1.0, 0.5, 0.02),
    (43, 4, 0.9, 2.0, 1.0, 1.0, 1.0, 0.2),
    (44, 3, 0.99, 1.0, 1.0, 1.0, 1.0, 0.0),
    (45, 7, 0.97, 1.0, None, 1.0, 2.0, 0.1),
    (46, 6, 1.0, 1.0, 1.0, 1.0, 1.0, 0.05),
    (48, 2, 0.99, 1.0, 1.0, 0.95, 1.0, 0.2),
    (49, 5, 0.9, 1.0, 1.0, 1.0, 0.5, 0.1),
    (50, 8, 0.99, 1.0, 1.0, 1.0, 1.0, 0.1),
]


def make_vtrace() -> dict:
    cases = []
    worst = 0.0
    for i, (t, b, gamma, clip_rho, clip_pg, lam, scale, p_done) in enumerate(VTRACE_SPECS):
        rng = rng_for("vtrace", i)
        log_rhos = rng.normal(0.0, scale, size=(t, b))
        dones = rng.random((t, b)) < p_done
        discounts = gamma * (1.0 - dones.astype(np.float64))
        rewards = rng.normal(0.0, 1.0, size=(t, b))
        values = rng.normal(0.0, 1.0, size=(t, b))
        bootstrap = rng.normal(0.0, 1.0, size=b)
        vs, pg_rlax, pg_paper = vtrace_numpy(
            log_rhos, discounts, rewards, values, bootstrap, clip_rho, clip_pg, lam
        )
        n_vs, n_rlax, n_paper = vtrace_nstep(
            log_rhos.tolist(), discounts.tolist(), rewards.tolist(), values.tolist(),
            bootstrap.tolist(), clip_rho, clip_pg, lam,
        )
        for name, got, want in [("vs", vs, n_vs), ("pg_rlax", pg_rlax, n_rlax), ("pg_paper", pg_paper, n_paper)]:
            d = max_rel_diff(got, want)
            worst = max(worst, d)
            assert d <= CROSS_CHECK_TOL, f"vtrace case {i}: {name} recursion vs n-step sum {d:e}"
        if lam == 1.0:
            assert np.array_equal(pg_rlax, pg_paper), f"vtrace case {i}: conventions differ at lambda 1"
        cases.append({
            "name": f"vtrace_{i:02d}",
            "T": t,
            "B": b,
            "gamma": gamma,
            "clip_rho_threshold": clip_rho,
            "clip_pg_rho_threshold": clip_pg,
            "clip_c_threshold": 1.0,
            "lambda": lam,
            "log_rhos": log_rhos,
            "dones": dones,
            "discounts": discounts,
            "rewards": rewards,
            "values": values,
            "bootstrap_value": bootstrap,
            "vs": vs,
            "pg_advantages": pg_rlax,
            "pg_advantages_paper": pg_paper,
        })
    assert sum(c["lambda"] == 1.0 for c in cases) == 32 and len(cases) == 40
    print(f"vtrace: {len(cases)} cases, recursion vs n-step sum max rel diff {worst:.2e}")
    doc = header(f"reference/make_reference.py vtrace (seed {SEEDS['vtrace']})")
    doc["layout"] = "time-major [T][B]"
    doc["cases"] = cases
    return doc


# ---- GAE (Stable-Baselines3 RolloutBuffer) ----------------------------------------------


def gae_sb3(rewards, values, episode_starts, last_values, dones_last, gamma, lam):
    """SB3's `RolloutBuffer.compute_returns_and_advantage`, operation for operation, float64."""
    t_len = rewards.shape[0]
    advantages = np.zeros_like(rewards)
    last_gae_lam = 0
    for step in reversed(range(t_len)):
        if step == t_len - 1:
            next_non_terminal = 1.0 - dones_last.astype(np.float64)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_gae_lam = delta + gamma * lam * next_non_terminal * last_gae_lam
        advantages[step] = last_gae_lam
    returns = advantages + values
    return advantages, returns


def gae_loop(rewards, values, dones, last_value, gamma, lam):
    """The README's recursion as a plain-Python loop over each env column."""
    t_len, n_len = len(rewards), len(rewards[0])
    adv = [[0.0] * n_len for _ in range(t_len)]
    ret = [[0.0] * n_len for _ in range(t_len)]
    for n in range(n_len):
        a = 0.0
        for t in reversed(range(t_len)):
            not_done = 0.0 if dones[t][n] else 1.0
            next_v = last_value[n] if t == t_len - 1 else values[t + 1][n]
            delta = rewards[t][n] + gamma * next_v * not_done - values[t][n]
            a = delta + gamma * lam * not_done * a
            adv[t][n] = a
            ret[t][n] = a + values[t][n]
    return adv, ret


# Per case: (T, N, gamma, lambda, done probability, truncated share of dones).
# 24 cases; 8 have truncations.
GAE_SPECS = [
    (1, 1, 0.99, 0.95, 0.0, 0.0),
    (1, 6, 0.9, 0.5, 0.5, 0.5),
    (2, 2, 1.0, 1.0, 0.3, 0.0),
    (3, 1, 0.999, 0.0, 0.0, 0.0),
    (4, 8, 0.99, 0.9, 0.25, 0.0),
    (6, 3, 0.9, 0.95, 0.2, 0.5),
    (8, 5, 1.0, 0.5, 0.1, 0.0),
    (10, 2, 0.999, 1.0, 0.0, 0.0),
    (12, 7, 0.99, 0.0, 0.15, 0.0),
    (15, 4, 0.9, 0.9, 0.1, 0.4),
    (16, 1, 1.0, 0.95, 0.05, 1.0),
    (20, 8, 0.999, 0.95, 0.05, 0.0),
    (24, 3, 0.99, 0.5, 0.0, 0.0),
    (29, 6, 0.9, 1.0, 0.1, 0.0),
    (32, 5, 0.99, 0.95, 0.08, 0.3),
    (37, 2, 1.0, 0.9, 0.0, 0.0),
    (40, 4, 0.999, 0.0, 0.05, 0.0),
    (48, 8, 0.9, 0.95, 0.04, 0.5),
    (57, 1, 0.99, 1.0, 0.02, 0.0),
    (64, 7, 1.0, 0.5, 0.03, 0.0),
    (71, 3, 0.999, 0.9, 0.02, 0.0),
    (90, 2, 0.99, 0.95, 0.02, 0.5),
    (111, 5, 0.9, 0.95, 0.01, 0.0),
    (128, 8, 0.99, 0.95, 0.01, 0.4),
]


def make_gae() -> dict:
    cases = []
    with_trunc = 0
    for i, (t, n, gamma, lam, p_done, p_trunc) in enumerate(GAE_SPECS):
        rng = rng_for("gae", i)
        rewards = rng.normal(0.0, 1.0, size=(t, n))
        values = rng.normal(0.0, 1.0, size=(t, n))
        last_value = rng.normal(0.0, 1.0, size=n)
        dones = rng.random((t, n)) < p_done
        truncated = dones & (rng.random((t, n)) < p_trunc)
        terminal_values = np.where(truncated, rng.normal(0.0, 1.0, size=(t, n)), 0.0)
        initial_episode_start = rng.random(n) < 0.5
        with_trunc += bool(truncated.any())
        # SB3's collect_rollouts: rewards[idx] += gamma * V(terminal_observation) on timeouts.
        rewards_tb = rewards.copy()
        rewards_tb[truncated] += gamma * terminal_values[truncated]
        episode_starts = np.concatenate([initial_episode_start[None, :], dones[:-1]], axis=0)
        adv, ret = gae_sb3(
            rewards_tb, values, episode_starts.astype(np.float64), last_value, dones[-1], gamma, lam
        )
        adv_loop, ret_loop = gae_loop(
            rewards_tb.tolist(), values.tolist(), dones.tolist(), last_value.tolist(), gamma, lam
        )
        assert adv.tolist() == adv_loop and ret.tolist() == ret_loop, f"gae case {i}: loop differs"
        cases.append({
            "name": f"gae_{i:02d}",
            "T": t,
            "N": n,
            "gamma": gamma,
            "lambda": lam,
            "rewards": rewards,
            "values": values,
            "dones": dones,
            "truncated": truncated,
            "terminal_values": terminal_values,
            "last_value": last_value,
            "initial_episode_start": initial_episode_start,
            "rewards_with_timeout_bootstrap": rewards_tb,
            "episode_starts": episode_starts,
            "advantages": adv,
            "returns": ret,
        })
    assert with_trunc == 8, f"{with_trunc} GAE cases have truncations, want 8"
    print(f"gae: {len(cases)} cases ({with_trunc} with truncations), SB3-order numpy == plain loop")
    doc = header(f"reference/make_reference.py gae (seed {SEEDS['gae']})")
    doc["layout"] = "time-major [T][N]"
    doc["cases"] = cases
    return doc


# ---- PPO loss (CleanRL ppo.py) ----------------------------------------------------------


def ppo_numpy(new_lp, old_lp, adv, ret, val, old_val, ent, eps, vf_coef, ent_coef, clip_vloss, norm_adv):
    """cleanrl/ppo.py (cleanrl 1.2.0) loss lines, numpy float64."""
    logratio = new_lp - old_lp
    ratio = np.exp(logratio)
    old_approx_kl = np.mean(-logratio)
    approx_kl = np.mean((ratio - 1) - logratio)
    clipfrac = np.mean((np.abs(ratio - 1.0) > eps).astype(np.float64))
    mb_adv = adv
    if norm_adv:
        mb_adv = (adv - np.mean(adv)) / (np.std(adv, ddof=1) + 1e-8)  # torch .std() is unbiased
    pg_loss1 = -mb_adv * ratio
    pg_loss2 = -mb_adv * np.clip(ratio, 1 - eps, 1 + eps)
    pg_loss = np.mean(np.maximum(pg_loss1, pg_loss2))
    if clip_vloss:
        v_loss_unclipped = (val - ret) ** 2
        v_clipped = old_val + np.clip(val - old_val, -eps, eps)
        v_loss_clipped = (v_clipped - ret) ** 2
        v_loss = 0.5 * np.mean(np.maximum(v_loss_unclipped, v_loss_clipped))
    else:
        v_loss = 0.5 * np.mean((val - ret) ** 2)
    entropy_loss = np.mean(ent)
    loss = pg_loss - ent_coef * entropy_loss + v_loss * vf_coef
    return {
        "ratio": ratio,
        "advantages_used": mb_adv,
        "policy_loss": pg_loss,
        "value_loss": v_loss,
        "entropy_loss": entropy_loss,
        "approx_kl": approx_kl,
        "old_approx_kl": old_approx_kl,
        "clipfrac": clipfrac,
        "loss": loss,
    }


def ppo_plain(new_lp, old_lp, adv, ret, val, old_val, ent, eps, vf_coef, ent_coef, clip_vloss, norm_adv):
    """The same formulas with Python floats and math.fsum, as an independent cross-check."""
    n = len(new_lp)
    mean = lambda xs: math.fsum(xs) / n  # noqa: E731
    logratio = [a - b for a, b in zip(new_lp, old_lp)]
    ratio = [math.exp(x) for x in logratio]
    if norm_adv:
        m = mean(adv)
        sd = math.sqrt(math.fsum((a - m) ** 2 for a in adv) / (n - 1))
        adv = [(a - m) / (sd + 1e-8) for a in adv]
    clip = lambda x, lo, hi: min(max(x, lo), hi)  # noqa: E731
    pg = mean([max(-a * r, -a * clip(r, 1 - eps, 1 + eps)) for a, r in zip(adv, ratio)])
    if clip_vloss:
        vl = [max((v - R) ** 2, (vo + clip(v - vo, -eps, eps) - R) ** 2) for v, vo, R in zip(val, old_val, ret)]
    else:
        vl = [(v - R) ** 2 for v, R in zip(val, ret)]
    v_loss = 0.5 * mean(vl)
    ent_loss = mean(ent)
    return {
        "ratio": ratio,
        "advantages_used": adv,
        "policy_loss": pg,
        "value_loss": v_loss,
        "entropy_loss": ent_loss,
        "approx_kl": mean([(r - 1) - lr for r, lr in zip(ratio, logratio)]),
        "old_approx_kl": mean([-lr for lr in logratio]),
        "clipfrac": sum(abs(r - 1.0) > eps for r in ratio) / n,
        "loss": pg - ent_coef * ent_loss + v_loss * vf_coef,
    }


# Per case: (N, clip_eps, vf_coef, ent_coef, clip_vloss, normalize, log-ratio scale).
# A log-ratio scale of 0 means new_logprob == old_logprob (ratio exactly 1); 4 such cases.
# No N = 1 case normalizes (the unbiased std of one element is NaN).
PPO_SPECS = [
    (1, 0.2, 0.5, 0.01, False, False, 0.0),
    (1, 0.1, 1.0, 0.0, True, False, 0.3),
    (2, 0.3, 0.5, 0.001, True, True, 0.2),
    (3, 0.2, 0.25, 0.0, False, True, 0.1),
    (6, 0.1, 0.5, 0.01, True, False, 0.15),
    (9, 0.2, 1.0, 0.001, False, False, 0.0),
    (15, 0.3, 0.5, 0.0, True, True, 0.4),
    (20, 0.2, 0.5, 0.01, False, True, 0.05),
    (31, 0.1, 0.25, 0.001, True, True, 0.1),
    (40, 0.2, 0.5, 0.0, True, False, 0.0),
    (50, 0.3, 1.0, 0.01, False, False, 0.3),
    (64, 0.2, 0.5, 0.001, True, True, 0.2),
    (77, 0.1, 0.5, 0.0, False, True, 0.08),
    (100, 0.2, 0.25, 0.01, True, True, 0.0),
    (128, 0.2, 0.5, 0.001, True, True, 0.25),
    (256, 0.3, 0.5, 0.0, True, False, 0.5),
]


def make_ppo() -> dict:
    cases = []
    worst = 0.0
    for i, (n, eps, vf, ec, clip_v, norm, scale) in enumerate(PPO_SPECS):
        rng = rng_for("ppo", i)
        old_lp = rng.normal(-1.5, 0.8, size=n)
        new_lp = old_lp + rng.normal(0.0, scale, size=n) if scale > 0 else old_lp.copy()
        adv = rng.normal(0.3, 1.5, size=n)
        old_val = rng.normal(0.0, 1.0, size=n)
        val = old_val + rng.normal(0.0, 2.0 * eps, size=n)
        ret = old_val + rng.normal(0.0, 1.0, size=n)
        ent = rng.uniform(0.1, 1.5, size=n)
        args = (new_lp, old_lp, adv, ret, val, old_val, ent, eps, vf, ec, clip_v, norm)
        out = ppo_numpy(*args)
        ref = ppo_plain(*[a.tolist() if isinstance(a, np.ndarray) else a for a in args])
        for k, v in out.items():
            d = max_rel_diff(v, ref[k])
            worst = max(worst, d)
            assert d <= CROSS_CHECK_TOL, f"ppo case {i}: {k} numpy vs plain {d:e}"
        assert out["clipfrac"] == ref["clipfrac"]
        cases.append({
            "name": f"ppo_{i:02d}",
            "N": n,
            "clip_eps": eps,
            "vf_coef": vf,
            "ent_coef": ec,
            "clip_vloss": clip_v,
            "normalize_advantages": norm,
            "new_logprob": new_lp,
            "old_logprob": old_lp,
            "advantages": adv,
            "returns": ret,
            "values": val,
            "old_values": old_val,
            "entropy": ent,
            **out,
        })
    assert sum(np.array_equal(c["new_logprob"], c["old_logprob"]) for c in cases) == 4
    print(f"ppo: {len(cases)} cases, numpy vs plain-Python max rel diff {worst:.2e}")
    doc = header(f"reference/make_reference.py ppo (seed {SEEDS['ppo']})")
    doc["cases"] = cases
    return doc


# ---- Environments (gymnasium itself) ----------------------------------------------------


def f32(x: float) -> float:
    return float(np.float32(x))


def env_action(env_id: str, a):
    """What is passed to env.step: a Python int, or a float32 array of one element."""
    if isinstance(a, list):
        return np.array(a, dtype=np.float32)
    return int(a)


def heuristic(env_id: str, seed: int, state) -> object:
    """Feedback rules that end episodes (terminations, or CartPole's 500-step truncation)."""
    if env_id == "CartPole-v1":
        x, x_dot, theta, theta_dot = state
        return int(theta + 0.5 * theta_dot + 0.01 * x + 0.05 * x_dot > 0.0)
    if env_id == "Acrobot-v1":
        # Energy pumping: seed 314 applies the torque along the second joint's velocity;
        # seed 2718 along d1 + 0.3 d2, resting (torque 0) while that is small.
        _, _, d1, d2 = state
        if seed == 2718:
            s = d1 + 0.3 * d2
            return 1 if abs(s) < 0.05 else (2 if s > 0 else 0)
        return 2 if d2 >= 0 else 0
    if env_id == "MountainCar-v0":
        p, v = state
        if seed == 2718:
            return 2 if v > 0 or (v == 0 and p < -0.5) else 0
        return 2 if v >= 0 else 0
    if env_id == "MountainCarContinuous-v0":
        p, v = state
        # Seed 314: full force inside the box; seed 2718: 1.2x outside it (clipped, the
        # reward still uses the unclipped action).
        mag = 1.0 if seed == 314 else 1.2
        return [f32(mag if v >= 0 else -mag)]
    raise ValueError(env_id)


def random_action(env_id: str, env, rng: np.random.Generator):
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        return int(rng.integers(space.n))
    lo, hi = float(space.low[0]), float(space.high[0])
    return [f32(rng.uniform(1.25 * lo, 1.25 * hi))]


def state_f64(env) -> list:
    return [float(s) for s in np.asarray(env.unwrapped.state, dtype=np.float64).ravel()]


def step_record(env, stepper, action, rec: dict) -> tuple[bool, bool]:
    obs, reward, terminated, truncated, _ = stepper.step(env_action(rec["id"], action))
    rec["actions"].append(action)
    rec["obs"].append([float(o) for o in np.asarray(obs, dtype=np.float32)])
    rec["rewards"].append(float(reward))
    rec["terminated"].append(bool(terminated))
    rec["truncated"].append(bool(truncated))
    rec["states"].append(state_f64(env))
    return bool(terminated), bool(truncated)


def new_record(env_id: str) -> dict:
    return {"id": env_id, "actions": [], "obs": [], "rewards": [], "terminated": [], "truncated": [], "states": []}


def finish(rec: dict) -> dict:
    return {k: rec[k] for k in ["actions", "obs", "rewards", "terminated", "truncated", "states"]}


def seeded_case(env_id: str, seed: int, index: int) -> dict:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    reset_obs = [float(o) for o in obs]
    reset_state = state_f64(env)
    source = "heuristic" if seed in HEURISTIC_SEEDS[env_id] else "random"
    rng = np.random.default_rng([SEEDS["envs"], index, seed])
    limit = 500 if (env_id == "CartPole-v1" and source == "heuristic") else ENV_MAX_STEPS
    rec = new_record(env_id)
    for _ in range(limit):
        if source == "heuristic":
            a = heuristic(env_id, seed, env.unwrapped.state)
        else:
            a = random_action(env_id, env, rng)
        term, trunc = step_record(env, env, a, rec)
        if term or trunc:
            break
    env.close()
    return {"seed": seed, "action_source": source, "reset_obs": reset_obs, "reset_state": reset_state, **finish(rec)}


def from_state_case(env_id: str, name: str, state: list, actions: list) -> dict:
    env = gym.make(env_id)
    env.reset(seed=0)
    dtype = np.float32 if STATE_DTYPE[env_id] == "float32" else np.float64
    state_arr = np.array(state, dtype=dtype)
    env.unwrapped.state = state_arr
    rec = new_record(env_id)
    for a in actions[:FROM_STATE_MAX_STEPS]:
        if isinstance(a, list):
            a = [f32(a[0])]  # continuous actions are exactly float32 values
        term, trunc = step_record(env, env, a, rec)
        if term or trunc:
            break
    env.close()
    return {"name": name, "state": [float(s) for s in state_arr], **finish(rec)}


def continue_after_terminated_case() -> dict:
    """CartPole's unwrapped env stepped past termination: out of bounds, back in, out again.

    Gymnasium rewards the terminating step (1), gives 0 while out of bounds with a one-time
    warning, 1 again while back inside, and 0 (without a new warning) on the second fall,
    because `steps_beyond_terminated` is only cleared by `reset`."""
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    unwrapped = env.unwrapped
    state = [-0.03, 0.05, -0.2, -0.45]
    actions = [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0]
    unwrapped.state = np.array(state, dtype=np.float64)
    rec = new_record("CartPole-v1")
    warned = []
    for t, a in enumerate(actions):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            step_record(env, unwrapped, a, rec)
        if any("already returned terminated = True" in str(w.message) for w in caught):
            warned.append(t)
    env.close()
    term = rec["terminated"]
    first = term.index(True)
    back = term.index(False, first)
    again = term.index(True, back)
    assert rec["rewards"][first] == 1.0 and rec["rewards"][first + 1] == 0.0
    assert rec["rewards"][back] == 1.0 and rec["rewards"][again] == 0.0
    assert warned == [first + 1], warned
    return {"name": "out_back_in_and_out_again_unwrapped", "state": state, **finish(rec), "warning_at_steps": warned}


def from_state_specs(env_id: str, rng: np.random.Generator) -> list:
    """Five named start states per env, with their actions (50 at most)."""
    n = FROM_STATE_MAX_STEPS

    def rand_discrete(k):
        return [int(a) for a in rng.integers(k, size=n)]

    def rand_box(lo, hi):
        return [[f32(a)] for a in rng.uniform(lo, hi, size=n)]

    if env_id == "CartPole-v1":
        return [
            ("small_offset_alternating", [0.01, -0.02, 0.03, -0.04], [t % 2 for t in range(n)]),
            ("negative_angle_limit", [-0.1, -0.4, -0.2, -1.1], [1] * n),
            ("negative_x_limit", [-2.36, -1.8, 0.01, 0.0], [0] * n),
            ("random_state", [float(v) for v in rng.uniform(-0.15, 0.15, size=4)], rand_discrete(2)),
            ("fast_spin", [0.5, 0.8, 0.15, -2.5], rand_discrete(2)),
        ]
    if env_id == "Acrobot-v1":
        return [
            ("hanging_rest_pumping", [0.0, 0.0, 0.0, 0.0], [2 if (t // 4) % 2 == 0 else 0 for t in range(n)]),
            ("above_goal_height", [2.2, 0.3, 1.5, 0.5], [0] * n),
            ("velocity_bounds_negative", [-0.4, 0.7, -12.4, -28.1], [0] * n),
            ("angle_wrap", [-3.12, 3.05, -2.5, 3.5], rand_discrete(3)),
            ("random_state", [float(v) for v in rng.uniform(-1.0, 1.0, size=4)], rand_discrete(3)),
        ]
    if env_id == "MountainCar-v0":
        return [
            ("left_of_bottom_alternating", [-0.55, 0.0], [0 if (t // 3) % 2 == 0 else 2 for t in range(n)]),
            ("near_goal", [0.48, 0.03], [2] * n),
            ("left_wall", [-1.18, -0.05], [0] * n),
            ("max_speed_negative", [0.2, -0.0695], [0] * n),
            ("random_state", [float(rng.uniform(-1.2, 0.5)), float(rng.uniform(-0.07, 0.07))], rand_discrete(3)),
        ]
    if env_id == "Pendulum-v1":
        return [
            ("slightly_off_upright", [0.05, -0.1], rand_box(-2.5, 2.5)),
            ("near_bottom", [-3.1, 0.5], rand_box(-2.5, 2.5)),
            ("several_turns", [12.5, -1.0], [[-2.0]] * n),
            ("speed_limit", [-9.0, -7.95], [[-2.0]] * n),
            ("torque_out_of_range", [-0.7, 2.0], [[4.0], [-3.5], [2.25], [-2.0000002], [1000.0]] * (n // 5)),
        ]
    if env_id == "MountainCarContinuous-v0":
        return [
            ("bottom_small_actions", [-0.52, 0.0], rand_box(-0.3, 0.3)),
            ("near_goal", [0.42, 0.04], [[0.9]] * n),
            ("left_wall_out_of_range_action", [-1.17, -0.05], [[-2.0]] * n),
            ("max_speed", [-0.7, 0.0695], [[1.3]] * n),
            ("random_state", [float(rng.uniform(-1.2, 0.5)), float(rng.uniform(-0.07, 0.07))], rand_box(-1.25, 1.25)),
        ]
    raise ValueError(env_id)


def make_envs() -> dict:
    envs = {}
    for e_index, env_id in enumerate(ENV_IDS):
        env = gym.make(env_id)
        entry = {
            "entry_point": env.spec.entry_point,
            "max_episode_steps": env.spec.max_episode_steps,
            "wrappers": str(env),
            "observation_space": str(env.observation_space),
            "action_space": str(env.action_space),
            "state_layout": STATE_LAYOUT[env_id],
            "state_dtype_set": STATE_DTYPE[env_id],
        }
        env.close()
        entry["seeded"] = [seeded_case(env_id, s, e_index) for s in ENV_SEEDS]
        rng = np.random.default_rng([SEEDS["envs"], 1000 + e_index])
        entry["from_state"] = [
            from_state_case(env_id, name, state, actions)
            for name, state, actions in from_state_specs(env_id, rng)
        ]
        entry["continue_after_terminated"] = [continue_after_terminated_case()] if env_id == "CartPole-v1" else []
        envs[env_id] = entry

        summary = []
        for c in entry["seeded"] + entry["from_state"]:
            tag = c.get("name", f"seed {c.get('seed')}")
            end = "term" if any(c["terminated"]) else ("trunc" if any(c["truncated"]) else "-")
            summary.append(f"{tag}:{len(c['actions'])}{'/' + end if end != '-' else ''}")
        print(f"envs: {env_id}: " + ", ".join(summary))

    # The properties the cases are there to show.
    cp = envs["CartPole-v1"]["seeded"][-1]
    assert cp["action_source"] == "heuristic" and len(cp["actions"]) == 500 and cp["truncated"][-1]
    for env_id in ["Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0"]:
        for c in envs[env_id]["seeded"]:
            if c["action_source"] == "heuristic":
                assert c["terminated"][-1], f"{env_id} seed {c['seed']}: the heuristic did not terminate"
    for c in envs["Pendulum-v1"]["seeded"]:
        assert len(c["actions"]) == 200 and c["truncated"][-1]
    doc = header(f"reference/make_reference.py envs (seed {SEEDS['envs']})")
    doc["max_steps"] = ENV_MAX_STEPS
    doc["envs"] = envs
    return doc


# ---- Cross-check against another reference set ------------------------------------------


def compare_with(directory: Path) -> bool:
    """Recomputes the outputs of another set of files in this schema (e.g. the project's
    shared set, made with rlax / SB3 / CleanRL / gymnasium) from their inputs, with this
    script's implementations, and prints the largest deviations. True when all agree."""
    ok = True

    def load(name):
        return json.loads((directory / name).read_text())

    def arr(x):
        return np.array(x, dtype=np.float64)

    worst = {"vs": 0.0, "pg_advantages": 0.0, "pg_advantages_paper": 0.0}
    for c in load("vtrace_cases.json")["cases"]:
        out = vtrace_numpy(arr(c["log_rhos"]), arr(c["discounts"]), arr(c["rewards"]), arr(c["values"]),
                           arr(c["bootstrap_value"]), c["clip_rho_threshold"], c["clip_pg_rho_threshold"],
                           c["lambda"])
        for k, v in zip(worst, out):
            worst[k] = max(worst[k], float(np.max(np.abs(v - arr(c[k])))))
    print(f"compare {directory}/vtrace_cases.json: max |diff| " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    ok &= max(worst.values()) <= 1e-10

    worst_gae = 0.0
    for c in load("gae_cases.json")["cases"]:
        dones = np.array(c["dones"], dtype=bool)
        adv, ret = gae_sb3(arr(c["rewards_with_timeout_bootstrap"]), arr(c["values"]),
                           np.array(c["episode_starts"], dtype=np.float64), arr(c["last_value"]), dones[-1],
                           c["gamma"], c["lambda"])
        rtb = arr(c["rewards"])
        tr = np.array(c["truncated"], dtype=bool)
        rtb[tr] += c["gamma"] * arr(c["terminal_values"])[tr]
        worst_gae = max(worst_gae, float(np.max(np.abs(adv - arr(c["advantages"])))),
                        float(np.max(np.abs(ret - arr(c["returns"])))),
                        float(np.max(np.abs(rtb - arr(c["rewards_with_timeout_bootstrap"])))))
    print(f"compare {directory}/gae_cases.json: max |diff| {worst_gae:.1e}")
    ok &= worst_gae <= 1e-10

    worst_ppo = 0.0
    for c in load("ppo_loss_cases.json")["cases"]:
        out = ppo_numpy(*[arr(c[k]) for k in ["new_logprob", "old_logprob", "advantages", "returns", "values",
                                              "old_values", "entropy"]],
                        c["clip_eps"], c["vf_coef"], c["ent_coef"], c["clip_vloss"], c["normalize_advantages"])
        for k, v in out.items():
            worst_ppo = max(worst_ppo, float(np.max(np.abs(np.asarray(v) - arr(c[k])))))
    print(f"compare {directory}/ppo_loss_cases.json: max |diff| {worst_ppo:.1e}")
    ok &= worst_ppo <= 1e-10

    # Replays every env case's actions through gymnasium here; demands bit-identity.
    doc = load("env_trajectories.json")
    for env_id, e in doc["envs"].items():
        mismatches, steps = 0, 0
        for c in e["seeded"]:
            env = gym.make(env_id)
            obs, _ = env.reset(seed=c["seed"])
            mismatches += [float(o) for o in obs] != c["reset_obs"] or state_f64(env) != c["reset_state"]
            rec = new_record(env_id)
            for a in c["actions"]:
                step_record(env, env, a, rec)
            mismatches += sum(rec[k] != c[k] for k in ["obs", "rewards", "terminated", "truncated", "states"])
            steps += len(c["actions"])
        for c in e["from_state"]:
            r = from_state_case(env_id, c["name"], c["state"], c["actions"])
            mismatches += sum(r[k] != c[k] for k in ["state", "obs", "rewards", "terminated", "truncated", "states"])
            steps += len(c["actions"])
        for c in e.get("continue_after_terminated", []):
            env = gym.make(env_id)
            env.reset(seed=0)
            env.unwrapped.state = np.array(c["state"], dtype=np.float64)
            rec = new_record(env_id)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for a in c["actions"]:
                    step_record(env, env.unwrapped, a, rec)
            mismatches += sum(rec[k] != c[k] for k in ["obs", "rewards", "terminated", "truncated", "states"])
            steps += len(c["actions"])
        print(f"compare {directory}/env_trajectories.json: {env_id}: {steps} steps replayed, "
              f"{mismatches} fields not bit-identical")
        ok &= mismatches == 0
    return ok


# ---- main -------------------------------------------------------------------------------

FILES = {
    "vtrace_cases.json": make_vtrace,
    "gae_cases.json": make_gae,
    "ppo_loss_cases.json": make_ppo,
    "env_trajectories.json": make_envs,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent,
                        help="directory to write into (default: this script's folder)")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; fail unless the files in --out hold the same values")
    parser.add_argument("--allow-other-versions", action="store_true",
                        help=f"run with versions other than the pinned {PINNED}")
    parser.add_argument("--compare-with", type=Path, metavar="DIR",
                        help="only recompute the outputs of the files in DIR (e.g. ../shared/reference) "
                             "from their inputs and report the deviations")
    args = parser.parse_args()

    found = {"numpy": np.__version__, "gymnasium": gym.__version__}
    if found != PINNED and not args.allow_other_versions:
        print(f"pinned versions {PINNED}, found {found}: install reference/requirements.txt "
              "(or pass --allow-other-versions)", file=sys.stderr)
        return 2

    if args.compare_with is not None:
        return 0 if compare_with(args.compare_with) else 1

    stale = []
    for name, make in FILES.items():
        text = dumps(make())
        path = args.out / name
        if args.check:
            # Compare everything but `versions` (python / platform may differ harmlessly).
            def strip(d):
                return {k: v for k, v in d.items() if k != "versions"}
            if not path.exists() or strip(json.loads(path.read_text())) != strip(json.loads(text)):
                stale.append(name)
        else:
            path.write_text(text)
            print(f"wrote {path} ({len(text.encode())} bytes)")
    if stale:
        print("differs from a fresh run: " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
