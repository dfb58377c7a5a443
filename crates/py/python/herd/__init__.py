"""herd from Python.

- :func:`make_vec`: herd's native vector environments as a ``gymnasium.vector.VectorEnv``
  (CartPole-v1, Acrobot-v1, MountainCar-v0, MountainCarContinuous-v0, Pendulum-v1, and the
  velocity-masked CartPoleNoVel-v1 and PendulumNoVel-v1), stepped in Rust; :func:`make`: one
  of them as a ``gymnasium.Env``.
- :func:`train`: ``herd train`` (learner and actor processes over loopback gRPC) from Python,
  returning the run's summary; :func:`presets` lists the presets it knows by name.
- :func:`load_policy`: a trained policy as a NumPy callable; :func:`eval`: ``herd eval``.
"""

from ._native import __version__
from .env import HerdEnv, make
from .policy import Policy, eval, load_policy
from .train import TrainingFailed, herd_binary, presets, train
from .vector import HerdVectorEnv, env_ids, make_vec

__all__ = [
    "__version__",
    "HerdEnv",
    "HerdVectorEnv",
    "Policy",
    "TrainingFailed",
    "env_ids",
    "eval",
    "herd_binary",
    "load_policy",
    "make",
    "make_vec",
    "presets",
    "train",
]
