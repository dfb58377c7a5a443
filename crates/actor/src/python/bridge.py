"""herd's side of the Gymnasium bridge, embedded in herd-actor (`python/bridge.py`).

Rust calls these functions with the GIL held; everything here runs in the embedded
interpreter. Per step, Rust makes exactly one call (`Bridge.step`), passing a preallocated
action array it writes into, and gets back the arrays it copies from.
"""

import importlib
import json
import os
import sys
import time
import traceback

# Set by `setup`: importing numpy or gymnasium must wait for the venv's site-packages.
np = None
gym = None


def setup(venv):
    """Adds `venv`'s site-packages (when given), imports numpy and gymnasium.

    Returns (python version, executable, prefix, site-packages dir or None,
    gymnasium version or None, the import error or None).
    """
    global np, gym
    import site

    site_dir = None
    if venv is not None:
        minor = f"python{sys.version_info.major}.{sys.version_info.minor}"
        site_dir = os.path.join(venv, "lib", minor, "site-packages")
        if not os.path.isdir(site_dir):
            lib = os.path.join(venv, "lib")
            found = sorted(os.listdir(lib)) if os.path.isdir(lib) else []
            raise RuntimeError(
                f"the venv {venv} has no {site_dir} (it has lib/{found}): herd embeds "
                f"{minor} ({sys.version.split()[0]}); create the venv with that Python, "
                f"e.g. `{minor} -m venv {venv}`"
            )
        site.addsitedir(site_dir)
    try:
        import numpy
        import gymnasium
        import gymnasium.vector
    except ImportError as e:
        return (sys.version, sys.executable, sys.prefix, site_dir, None, repr(e))
    np, gym = numpy, gymnasium
    return (sys.version, sys.executable, sys.prefix, site_dir, gymnasium.__version__, None)


# The `module:function` entries already called in this interpreter (once each: registering
# the same ids twice makes Gymnasium warn).
_CALLED = set()


def import_modules(imports):
    """Imports each entry: a module name, a path to a `.py` file (its directory is put on
    `sys.path`, so that worker processes can import it by name too), or `module:function`,
    which is imported and then called with no arguments (for packages that register their
    environments in a function, like MinAtar's `minatar.gym:register_envs`)."""
    for name in imports:
        if ":" in name and not name.endswith(".py"):
            module_name, function = name.split(":", 1)
            module = importlib.import_module(module_name)
            if name not in _CALLED:
                getattr(module, function)()
                _CALLED.add(name)
        elif name.endswith(".py"):
            path = os.path.abspath(name)
            directory, file = os.path.split(path)
            if directory not in sys.path:
                sys.path.insert(0, directory)
            importlib.import_module(file[: -len(".py")])
        else:
            importlib.import_module(name)


def _kwargs(kwargs_json):
    if kwargs_json is None:
        return {}
    kwargs = json.loads(kwargs_json)
    if not isinstance(kwargs, dict):
        raise TypeError(f"the keyword arguments must be a JSON object, got {kwargs_json!r}")
    return kwargs


def make_one(spec, kwargs):
    """One environment of `spec`: a registered id, or `module.path:callable` where `callable`
    is an attribute of the module and not a registered id (called with the kwargs)."""
    if ":" in spec and spec not in gym.registry:
        module_name, attr = spec.split(":", 1)
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            module = None
        if module is not None and callable(getattr(module, attr, None)) and attr not in gym.registry:
            return getattr(module, attr)(**kwargs)
    return gym.make(spec, **kwargs)


def space_info(space):
    """A space as Rust reads it:
    ("discrete", n, start) | ("box", low, high, shape, dtype) | ("unsupported", repr)."""
    if isinstance(space, gym.spaces.Discrete):
        return ("discrete", int(space.n), int(space.start))
    if isinstance(space, gym.spaces.Box):
        low = np.asarray(space.low, dtype=np.float32).ravel().tolist()
        high = np.asarray(space.high, dtype=np.float32).ravel().tolist()
        return ("box", low, high, list(space.shape), str(space.dtype))
    return ("unsupported", repr(space))


def describe(spec, kwargs_json, imports):
    """(observation space, action space, max_episode_steps, reward_threshold) of one env."""
    import_modules(imports)
    env = make_one(spec, _kwargs(kwargs_json))
    try:
        s = env.spec
        steps = None if s is None else s.max_episode_steps
        threshold = None if s is None else s.reward_threshold
        return (space_info(env.observation_space), space_info(env.action_space), steps, threshold)
    finally:
        env.close()


def registered_ids(imports):
    """Every id Gymnasium has registered once `imports` are imported, sorted."""
    import gymnasium

    import_modules(imports)
    return sorted(gymnasium.registry.keys())


def format_exception(e):
    return "".join(traceback.format_exception(e))


def _replaying(env, states):
    """`env`, its resets replaying `states` (float64 `env.unwrapped.state` values) in order."""

    class ReplayResets(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self._states = iter(states)


        def reset(self, *, seed=None, options=None):
            _, info = self.env.reset(seed=seed, options=options)
            u = self.env.unwrapped
            state = next(self._states, None)
            if state is None:
                raise RuntimeError(f"every one of the {len(states)} reset states was replayed")
            u.state = np.array(state, dtype=np.float64)
            obs = u._get_obs() if hasattr(u, "_get_obs") else np.array(u.state, dtype=np.float32)
            return obs, info

    return ReplayResets(env)


class Bridge:
    """A same-step-autoreset vector env of `n` copies of `spec` (`reset` seeds it).

    `reset_states`: None, or for each environment the `env.unwrapped.state` of each of its
    resets in turn (to replay another implementation's resets)."""

    def __init__(self, spec, kwargs_json, imports, n, asynchronous, reset_states=None):
        import_modules(imports)
        kwargs = _kwargs(kwargs_json)
        if reset_states is None:
            fns = [lambda: make_one(spec, kwargs) for _ in range(n)]
        else:
            fns = [
                lambda s=s: _replaying(make_one(spec, kwargs), s) for s in reset_states
            ]
        mode = gym.vector.AutoresetMode.SAME_STEP
        # copy=False: Rust copies the observations out before the next step, so Gymnasium's
        # own per-step copy would be a second one.
        if asynchronous:
            # fork: the workers inherit the interpreter, its sys.path and imported modules;
            # spawn would start `sys.executable`, which in an embedded interpreter is not a
            # Python.
            self.envs = gym.vector.AsyncVectorEnv(
                fns, copy=False, context="fork", autoreset_mode=mode
            )
        else:
            self.envs = gym.vector.SyncVectorEnv(fns, copy=False, autoreset_mode=mode)
        obs_space = self.envs.single_observation_space
        self.spaces = (space_info(obs_space), space_info(self.envs.single_action_space))
        self.discrete_obs = isinstance(obs_space, gym.spaces.Discrete)
        # Per step, the fewer Python calls the better (a CartPole step is ~25 us of Python):
        # SyncVectorEnv already hands out float32 observations for a float32 Box and always
        # float64 rewards and bool flags, so those pass through untouched; Rust checks dtype,
        # shape and contiguity of whatever it gets.
        self.obs_pass = (
            isinstance(obs_space, gym.spaces.Box) and obs_space.dtype == np.float32
        )
        self.flags_pass = not asynchronous
        self.n = n

    def reset(self, seed):
        """Resets environment i with seed `seed + i` (wrapping as u64); the observations."""
        obs, _ = self.envs.reset(seed=[(seed + i) % 2**64 for i in range(self.n)])
        return self._obs(obs)

    def _obs(self, obs):
        if self.discrete_obs:
            return np.ascontiguousarray(obs, dtype=np.int64)
        return np.ascontiguousarray(obs, dtype=np.float32)

    def step(self, actions):
        """(obs, rewards f64, terminated, truncated, final_obs): final_obs None, or indexed by
        environment, each row where that environment ended its last observation."""
        obs, rewards, terminated, truncated, infos = self.envs.step(actions)
        if not self.obs_pass:
            obs = self._obs(obs)
        if not self.flags_pass:
            rewards = np.ascontiguousarray(rewards, dtype=np.float64)
            terminated = np.ascontiguousarray(terminated, dtype=np.bool_)
            truncated = np.ascontiguousarray(truncated, dtype=np.bool_)
        # Rust reads final_obs[i] wherever environment i ended.
        final = infos.get("final_obs")
        if final is not None and not self.obs_pass:
            final = [None if r is None else self._obs(r).reshape(-1) for r in final]
        return (obs, rewards, terminated, truncated, final)

    def close(self):
        self.envs.close()


def gymnasium_step_seconds(spec, kwargs_json, imports, n, seed, steps, actions):
    """Gymnasium's own SyncVectorEnv (default copy=True, same-step autoreset) stepped `steps`
    times with the [steps, n] int64 `actions`, timed with perf_counter around the step loop."""
    import_modules(imports)
    kwargs = _kwargs(kwargs_json)
    envs = gym.vector.SyncVectorEnv(
        [lambda: make_one(spec, kwargs) for _ in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    try:
        envs.reset(seed=[seed + i for i in range(n)])
        rows = [actions[t] for t in range(steps)]
        start = time.perf_counter()
        for a in rows:
            envs.step(a)
        return time.perf_counter() - start
    finally:
        envs.close()
