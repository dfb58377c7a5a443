"""Stable-Baselines3 with rl-baselines3-zoo hyperparameters: wall seconds to a return threshold.

For each (algo, env, seed) this trains SB3 with the hyperparameters that the installed rl_zoo3
package ships (rl_zoo3/hyperparams/{ppo,dqn,sac}.yml, the same files as
DLR-RM/rl-baselines3-zoo's hyperparams/), and stops as soon as the mean return of the last 20
completed *training* episodes first reaches the environment's threshold -- herd's "solved" rule
(crates/learner/src/run.rs). Returns are the raw environment returns recorded by SB3's Monitor
wrapper (inside VecNormalize when the zoo normalises), so reward normalisation does not change
them. A run is capped at the zoo's n_timesteps and at --max-seconds of wall time; it is then
reported unsolved.

One JSON object per run is appended to --out (default peer-results/sb3_threshold.jsonl).

`ppo_lstm:ENV` runs sb3-contrib's RecurrentPPO with the zoo's hyperparams/ppo_lstm.yml on the
zoo's velocity-masked envs (CartPoleNoVel-v1, PendulumNoVel-v1; registered by importing
rl_zoo3.import_envs).

Usage, from the repository root, with the venv of ../shared/peers plus SB3:
    .peers-venv/bin/pip install stable-baselines3 sb3-contrib rl_zoo3
    nice -n 19 .peers-venv/bin/python bench/sb3_time_to_threshold.py \
        --runs ppo:CartPole-v1 dqn:CartPole-v1 --seeds 1 2 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import deque
from importlib import metadata
from pathlib import Path

# herd's thresholds (crates/core/src/env/*: Gymnasium's reward_threshold where it has one).
THRESHOLDS = {
    "CartPole-v1": 475.0,
    "Acrobot-v1": -100.0,
    "MountainCar-v0": -110.0,
    "Pendulum-v1": -200.0,
    "MountainCarContinuous-v0": 90.0,
    # rl-zoo's velocity-masked variants (rl_zoo3.import_envs, MaskVelocityWrapper): same
    # dynamics and thresholds as their twins.
    "CartPoleNoVel-v1": 475.0,
    "PendulumNoVel-v1": -200.0,
}
WINDOW = 20  # episodes in herd's "mean of the last 20 training episodes"

DEFAULT_RUNS = [
    "ppo:CartPole-v1",
    "dqn:CartPole-v1",
    "ppo:Acrobot-v1",
    "dqn:Acrobot-v1",
    "dqn:MountainCar-v0",
    "ppo:Pendulum-v1",
    "sac:Pendulum-v1",
    "sac:MountainCarContinuous-v0",
]


def zoo_hyperparams(algo: str, env_id: str) -> dict:
    """The zoo's entry for env_id in the rl_zoo3 package's hyperparams/<algo>.yml."""
    import rl_zoo3
    import yaml

    path = Path(rl_zoo3.__file__).resolve().parent / "hyperparams" / f"{algo}.yml"
    with open(path) as f:
        table = yaml.load(f, Loader=yaml.UnsafeLoader)  # the zoo's files use !!float tags
    if env_id not in table:
        raise SystemExit(f"{path} has no entry for {env_id}")
    return dict(table[env_id]), str(path)


def linear_schedule(initial: float):
    # The zoo's "lin_X": X * progress_remaining (rl_zoo3.utils.linear_schedule).
    return lambda progress_remaining: progress_remaining * initial


def build(algo: str, env_id: str, seed: int):
    """The SB3 model and (possibly normalised) vector env the zoo would build, and the budget."""
    import torch.nn as nn  # noqa: F401  (policy_kwargs strings name nn.ReLU etc.)
    from stable_baselines3 import DQN, PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import rl_zoo3.import_envs  # noqa: F401  (registers the NoVel ids)
    from sb3_contrib import RecurrentPPO

    hp, source = zoo_hyperparams(algo, env_id)
    budget = int(float(hp.pop("n_timesteps")))
    policy = hp.pop("policy")
    n_envs = int(hp.pop("n_envs", 1))
    normalize = hp.pop("normalize", False)
    for key in ("learning_rate", "clip_range"):
        v = hp.get(key)
        if isinstance(v, str) and v.startswith("lin_"):
            hp[key] = linear_schedule(float(v[4:]))
    if isinstance(hp.get("policy_kwargs"), str):
        hp["policy_kwargs"] = eval(hp["policy_kwargs"], {"nn": nn, "dict": dict})  # the zoo does this too
    for key in ("callback", "env_wrapper", "frame_stack"):
        if key in hp:
            raise SystemExit(f"{algo}:{env_id}: zoo key {key!r} is not handled by this script")
    env = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    if normalize:
        kwargs = eval(normalize) if isinstance(normalize, str) else {}
        # The zoo normalises observations and rewards (gamma from the algorithm's).
        kwargs.setdefault("gamma", hp.get("gamma", 0.99))
        env = VecNormalize(env, **kwargs)
    cls = {"ppo": PPO, "dqn": DQN, "sac": SAC, "ppo_lstm": RecurrentPPO}[algo]
    model = cls(policy, env, seed=seed, verbose=0, device="cpu", **hp)
    return model, budget, n_envs, source


def make_callback(threshold: float, t_learn: list, deadline: float, record: dict):
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAtThreshold(BaseCallback):
        """Checks the last WINDOW Monitor episodes after every step that ends one."""

        def __init__(self):
            super().__init__()
            self.returns = deque(maxlen=WINDOW)

        def _on_training_start(self) -> None:
            t_learn.append(time.perf_counter())
            t_learn.append(time.process_time())

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                ep = info.get("episode")
                if ep is None:
                    continue
                self.returns.append(float(ep["r"]))
                record["episodes"] += 1
                if len(self.returns) == WINDOW:
                    mean = sum(self.returns) / WINDOW
                    record["final_mean_return"] = mean
                    if mean >= threshold and not record["solved"]:
                        record["solved"] = True
                        record["solved_at_seconds"] = time.perf_counter() - t_learn[0]
                        # CPU seconds of this process: what contention on a shared machine
                        # does not inflate (torch runs on one thread, so CPU ~ wall when idle).
                        record["solved_at_cpu_seconds"] = time.process_time() - t_learn[1]
                        record["solved_at_env_steps"] = int(self.num_timesteps)
                        return False
            return time.perf_counter() < deadline

    return StopAtThreshold()


def run_one(algo: str, env_id: str, seed: int, max_seconds: float) -> dict:
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    model, budget, n_envs, source = build(algo, env_id, seed)
    setup = time.perf_counter() - t0
    record = {
        "peer": "stable-baselines3",
        "algo": algo,
        "env_id": env_id,
        "seed": seed,
        "threshold": THRESHOLDS[env_id],
        "budget_env_steps": budget,
        "n_envs": n_envs,
        "hyperparams": source,
        "solved": False,
        "solved_at_seconds": None,
        "solved_at_env_steps": None,
        "solved_at_cpu_seconds": None,
        "final_mean_return": None,
        "episodes": 0,
        "setup_seconds": setup,
    }
    t_learn: list = []
    deadline = time.perf_counter() + max_seconds
    model.learn(total_timesteps=budget, callback=make_callback(THRESHOLDS[env_id], t_learn, deadline, record))
    wall = time.perf_counter() - t_learn[0]
    record["cpu_seconds"] = time.process_time() - t_learn[1]
    record["env_steps"] = int(model.num_timesteps)
    record["wall_seconds"] = wall
    record["sps"] = model.num_timesteps / wall if wall > 0 else None
    record["stopped_by"] = "threshold" if record["solved"] else (
        "wall_clock" if time.perf_counter() >= deadline else "budget")
    return record


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", default=DEFAULT_RUNS, help="algo:EnvId pairs")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--max-seconds", type=float, default=900.0, help="wall-clock cap per run")
    ap.add_argument("--out", default=os.path.join(os.environ.get("PEERS_RESULTS", "peer-results"), "sb3_threshold.jsonl"))
    args = ap.parse_args()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "python": platform.python_version(),
        **{p: metadata.version(p) for p in ("stable-baselines3", "sb3-contrib", "rl_zoo3", "torch", "gymnasium")},
        "nproc": os.cpu_count(),
        "torch_threads": 1,
    }
    for run in args.runs:
        algo, env_id = run.split(":")
        for seed in args.seeds:
            rec = run_one(algo, env_id, seed, args.max_seconds)
            rec.update(meta)
            rec["loadavg_at_end"] = os.getloadavg()  # > nproc: contended, wall seconds inflated
            line = json.dumps(rec)
            print(line, flush=True)
            with open(args.out, "a") as f:
                f.write(line + "\n")
    sys.exit(0)


if __name__ == "__main__":
    main()
