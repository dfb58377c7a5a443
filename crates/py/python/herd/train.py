"""Training from Python: ``herd.train`` runs ``herd train`` — the same learner and actor
processes, talking gRPC over loopback, as on the command line — and returns its summary.

Why child processes and not an in-process learner: the learner and actors are separate
processes by design (the same code path as separate machines; a crashed actor loses only its
rollout), they keep Python's interpreter and GIL out of training entirely, and Ctrl-C or a
crash of the caller cannot leave half a run in this process. The binary comes with the wheel
(``herd/_bin/herd``, put there by ``scripts/build-wheel.sh``); ``HERD_BIN`` or a ``herd`` on
``PATH`` are used where the wheel has none.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Union

from . import _native

__all__ = ["train", "presets", "herd_binary", "TrainingFailed"]


class TrainingFailed(RuntimeError):
    """``herd train`` exited with an error; ``stderr`` holds what it printed."""

    def __init__(self, message: str, stderr: str = ""):
        super().__init__(message)
        self.stderr = stderr


def presets() -> dict:
    """The presets compiled into the package (``configs/*.toml``): ``{name: toml text}``."""
    return dict(_native.presets())


def herd_binary() -> str:
    """The ``herd`` executable ``train`` runs: ``HERD_BIN``, else the wheel's own, else ``PATH``'s."""
    env = os.environ.get("HERD_BIN")
    if env:
        if not os.access(env, os.X_OK):
            raise FileNotFoundError(f"HERD_BIN={env!r} is not an executable file")
        return env
    bundled = Path(__file__).parent / "_bin" / "herd"
    if bundled.is_file() and os.access(bundled, os.X_OK):
        return str(bundled)
    found = shutil.which("herd")
    if found:
        return found
    raise FileNotFoundError(
        "no herd binary: this wheel was built without one (scripts/build-wheel.sh bundles it); "
        "set HERD_BIN to a herd executable or put one on PATH"
    )


def _toml_value(v: Any) -> str:
    """A Python value as the TOML literal ``herd train --set`` parses."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"override value {v!r} is not finite")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"override value {v!r}: use a bool, int, float, str or list")


def train(
    preset: Union[str, os.PathLike] = "cartpole-impala",
    *,
    seed: Optional[int] = None,
    overrides: Optional[Mapping[str, Any]] = None,
    run_dir: Optional[Union[str, os.PathLike]] = None,
    quiet: bool = True,
    timeout: Optional[float] = None,
) -> dict:
    """Trains a preset (a name from :func:`presets`, or a path to a TOML config) and returns
    the run's ``summary.json`` as a dict, with ``run_dir`` added.

    ``overrides`` sets config keys by dotted path (``{"ppo.lr": 3e-4, "actors.count": 1}``), as
    ``herd train --set``; ``seed`` is the ``seed`` key. Without ``run_dir`` the run goes to a new
    temporary directory (kept: its checkpoints are what :func:`herd.load_policy` reads).
    Progress goes to this process's stderr (after the run) unless ``quiet``. A run that trains
    to its budget without solving returns its summary (``solved`` False; ``herd train`` exits
    with status 2 then); one that fails raises :class:`TrainingFailed` with herd's message.
    """
    name = os.fspath(preset)
    table = presets()
    if name in table:
        tmp = Path(tempfile.mkdtemp(prefix=f"herd-{name}-"))
        config = tmp / f"{name}.toml"
        config.write_text(table[name])
        default_dir = tmp / "run"
    elif Path(name).is_file():
        config = Path(name)
        default_dir = Path(tempfile.mkdtemp(prefix="herd-run-")) / "run"
    else:
        raise ValueError(f"{name!r} is neither a preset ({', '.join(sorted(table))}) nor a config file")
    run = Path(run_dir) if run_dir is not None else default_dir
    sets = dict(overrides or {})
    if seed is not None:
        sets["seed"] = int(seed)
    cmd = [herd_binary(), "train", str(config), "--run-dir", str(run)]
    for key, value in sets.items():
        cmd += ["--set", f"{key}={_toml_value(value)}"]
    if quiet:
        cmd.append("--quiet")
    # herd's errors are one line; a backtrace after them (RUST_BACKTRACE=1 is common) is noise.
    env = dict(os.environ, RUST_LIB_BACKTRACE="0")
    summary_file = run / "summary.json"
    started = time.time()
    proc = subprocess.run(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        timeout=timeout,
        env=env,
    )
    if not quiet and proc.stderr:
        sys.stderr.write(proc.stderr)
    # Exit status 2 after writing this run's summary: trained to the budget, not solved.
    fresh = summary_file.is_file() and summary_file.stat().st_mtime >= started - 1
    if proc.returncode != 0 and not (proc.returncode == 2 and fresh):
        err = proc.stderr or ""
        lines = [ln for ln in err.strip().splitlines() if ln.startswith("Error:")]
        why = lines[-1] if lines else (err.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        raise TrainingFailed(f"herd train {name} failed: {why}", err)
    if not fresh:
        raise TrainingFailed(f"herd train {name} wrote no {summary_file}", proc.stderr or "")
    summary = json.loads(summary_file.read_text())
    summary["run_dir"] = str(run)
    return summary
