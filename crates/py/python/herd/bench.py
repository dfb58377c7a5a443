"""``python -m herd.bench``: vector-env stepping throughput from Python.

CartPole-v1 (or ``--env``) with random actions, at N = 1, 16, 256, 1024 (``--n-envs``):
herd's ``make_vec`` (``copy=True`` and ``copy=False``, ``--threads``) next to Gymnasium's
NumPy vector env (``vectorization_mode="vector_entry_point"``) and ``SyncVectorEnv``, measured
the same way as ``../shared/peers/env_steps.py`` measures EnvPool and rlox (a pool of 64
pre-generated action vectors, cycled; autoreset on; median of ``--repeats`` repeats of about
``--repeat-s`` seconds each). Prints one JSON object per measurement and a table; the per-step
cost at N = 1 is the Python-call overhead of a vector step.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

POOL = 64


def _impl(name: str, env_id: str, n: int, threads: int):
    rng = np.random.default_rng(12345)
    import gymnasium as gym

    if name.startswith("herd"):
        from . import make_vec

        env = make_vec(env_id, n, seed=0, threads=threads, copy=(name == "herd_copy"))
    elif name == "gym_vector":
        env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    elif name == "gym_sync":
        env = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync")
    else:
        raise ValueError(name)
    env.reset(seed=0)
    space = env.action_space
    if hasattr(space, "nvec"):
        acts = [rng.integers(0, space.nvec, size=n).astype(np.int64) for _ in range(POOL)]
    else:
        acts = [rng.uniform(space.low, space.high).astype(np.float32) for _ in range(POOL)]
    return env, acts


def measure(name: str, env_id: str, n: int, threads: int, repeats: int, repeat_s: float) -> dict:
    env, acts = _impl(name, env_id, n, threads)
    step = env.step
    for i in range(200):
        step(acts[i % POOL])
    rates = []
    for _ in range(repeats):
        steps, t0 = 0, time.perf_counter()
        while True:
            for a in acts:
                step(a)
            steps += POOL
            dt = time.perf_counter() - t0
            if dt >= repeat_s:
                break
        rates.append(steps * n / dt)
    env.close()
    med = statistics.median(rates)
    return {
        "impl": name,
        "env": env_id,
        "n_envs": n,
        "threads": threads if name.startswith("herd") else 1,
        "steps_per_s": med,
        "min": min(rates),
        "max": max(rates),
        "us_per_vector_step": 1e6 * n / med,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--n-envs", default="1,16,256,1024")
    ap.add_argument("--impls", default="herd_copy,herd_view,gym_vector,gym_sync")
    ap.add_argument("--threads", type=int, default=1, help="herd's stepping threads")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--repeat-s", type=float, default=1.0)
    ap.add_argument("--out", help="append the JSON lines to this file")
    args = ap.parse_args(argv)
    rows = []
    for n in [int(x) for x in args.n_envs.split(",")]:
        for name in args.impls.split(","):
            if name == "gym_sync" and n > 256:
                continue  # one Python env per slot: minutes per repeat, and known to be ~0.1 M/s
            r = measure(name, args.env, n, args.threads, args.repeats, args.repeat_s)
            rows.append(r)
            print(json.dumps(r), flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(r) + "\n")
    print(f"\n{'impl':<12}{'N':>6}{'steps/s':>14}{'µs/step':>10}")
    for r in rows:
        print(f"{r['impl']:<12}{r['n_envs']:>6}{r['steps_per_s']:>14,.0f}{r['us_per_vector_step']:>10.1f}")


if __name__ == "__main__":
    main()
