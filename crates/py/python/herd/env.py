"""One herd native environment as a ``gymnasium.Env`` (what Gymnasium's ``check_env`` takes)."""

from __future__ import annotations

from typing import Optional

import gymnasium as gym
import numpy as np

from . import _native
from .vector import random_seed, space_from_spec

__all__ = ["HerdEnv", "make"]


class HerdEnv(gym.Env):
    """A single herd native environment: the same Rust dynamics as :class:`HerdVectorEnv`
    with one environment, stepped without autoreset semantics visible to the caller (call
    ``reset`` when an episode ends, as with any ``gymnasium.Env``). The time limit of the id
    is applied, so ``truncated`` comes as with ``gym.make(env_id)``."""

    metadata = {"render_modes": []}

    def __init__(self, env_id: str, *, seed: Optional[int] = None):
        super().__init__()
        if seed is None:
            seed = random_seed()
        self._seed0 = int(seed)
        self._env = _native.VecEnv(env_id, 1, self._seed0, 1, True)
        self._views = self._env.views()
        self.observation_space = space_from_spec(self._env.observation_space())
        self.action_space = space_from_spec(self._env.action_space())
        self._discrete = isinstance(self.action_space, gym.spaces.Discrete)
        self.env_id = env_id
        self._needs_reset = True

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"herd's native environments take no reset options (got {options!r})")
        self._env.reset(None if seed is None else int(seed))
        self._needs_reset = False
        return self._views[0][0].copy(), {}

    def step(self, action):
        if self._needs_reset:
            raise gym.error.ResetNeeded("the episode ended: call reset()")
        if self._discrete:
            self._env.step(np.asarray([int(action)], dtype=np.int64))
        else:
            a = np.ascontiguousarray(action, dtype=np.float32).reshape((1,) + self.action_space.shape)
            self._env.step_continuous(a)
        obs, rew, term, trunc, _ = self._views
        terminated, truncated = bool(term[0]), bool(trunc[0])
        self._needs_reset = terminated or truncated
        return obs[0].copy(), float(rew[0]), terminated, truncated, {}

    def __repr__(self) -> str:
        return f"HerdEnv({self.env_id!r})"


def make(env_id: str, *, seed: Optional[int] = None) -> HerdEnv:
    """One herd native ``env_id`` as a ``gymnasium.Env`` (its time limit applied)."""
    return HerdEnv(env_id, seed=seed)
