"""Trained policies over NumPy: ``herd.load_policy`` and ``herd.eval``."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Tuple, Union

import numpy as np

from . import _native

__all__ = ["Policy", "load_policy", "eval", "resolve_policy"]

POLICY_FILE = "policy.safetensors"


def resolve_policy(path: Union[str, os.PathLike]) -> Tuple[Path, Optional[Path]]:
    """``(policy file, config.toml or None)`` for a run directory (its newest checkpoint), a
    checkpoint directory or a policy file — what ``herd eval`` accepts."""
    p = Path(path)
    if p.is_dir():
        ckpts = sorted((p / "checkpoints").glob("ckpt-*")) if (p / "checkpoints").is_dir() else []
        if ckpts:
            p = ckpts[-1]
        if (p / POLICY_FILE).is_file():
            cfg = p / "config.toml"
            return p / POLICY_FILE, cfg if cfg.is_file() else None
        raise FileNotFoundError(f"{path}: no checkpoint found (a run directory has checkpoints/ckpt-*)")
    if p.is_file():
        cfg = p.parent / "config.toml"
        return p, cfg if cfg.is_file() else None
    raise FileNotFoundError(f"{path}: no such run directory or policy file")


class Policy:
    """A trained herd policy (any algorithm: impala, ppo, dqn, sac) as a callable
    ``obs -> action`` over NumPy, running the same Rust forward pass as herd's actor.

    ``policy(obs)`` takes one observation ``[obs_dim]`` or a batch ``[B, obs_dim]`` and returns
    an int (or int64 ``[B]``) for a discrete action space, a float32 ``[act_dim]`` (or
    ``[B, act_dim]``) for a box, as herd's actor sends them (the environments clip).
    ``deterministic=True`` (default) takes the policy's mode, as ``herd eval`` does.
    """

    def __init__(self, path: Union[str, os.PathLike], *, seed: int = 0):
        file, cfg = resolve_policy(path)
        self.path = file
        self.env_id = _native.config_env_id(str(cfg)) if cfg is not None else None
        self._p = _native.Policy(str(file), int(seed))
        self.obs_dim = self._p.obs_dim
        self.continuous = self._p.continuous

    def __call__(self, obs, deterministic: bool = True):
        x = np.ascontiguousarray(obs, dtype=np.float32)
        single = x.ndim == 1
        if single:
            x = x.reshape(1, -1)
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"observations of shape {np.shape(obs)}: this policy takes [{self.obs_dim}] or [B, {self.obs_dim}]")
        a = self._p.act(x, bool(deterministic))
        if single:
            return a[0] if self.continuous else int(a[0])
        return a

    def __repr__(self) -> str:
        return f"Policy({str(self.path)!r}, env_id={self.env_id!r})"


def load_policy(path: Union[str, os.PathLike], *, seed: int = 0) -> Policy:
    """The policy of a run directory (its newest checkpoint), a checkpoint or a policy file."""
    return Policy(path, seed=seed)


def eval(
    path: Union[str, os.PathLike],
    episodes: int = 20,
    *,
    seed: int = 1_000_000,
    env: Optional[str] = None,
) -> dict:
    """Deterministic evaluation, exactly as ``herd eval``: ``episodes`` episodes of the newest
    policy of ``path`` on herd's native environment (the run's, or ``env``), environment ``i``
    seeded ``seed + i``. Returns ``{"env_id", "episodes", "mean", "std", "returns", "policy"}``."""
    policy = Policy(path)
    env_id = env or policy.env_id
    if env_id is None:
        raise ValueError(f"{path}: cannot tell the environment (no config.toml beside it): pass env=")
    returns = _native.evaluate(policy._p, env_id, int(episodes), int(seed))
    r = np.asarray(returns, dtype=np.float64)
    return {
        "env_id": env_id,
        "episodes": len(returns),
        "mean": float(r.mean()),
        "std": float(r.std()),
        "returns": [float(x) for x in returns],
        "policy": str(policy.path),
    }
