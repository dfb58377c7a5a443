#!/usr/bin/env python3
"""Reference vectors for herd_core::pcg64 (NumPy's generator as Gymnasium seeds it), made with
NumPy itself: for each seed, `SeedSequence(seed).generate_state(4, np.uint64)`, the first 16
outputs of `PCG64(SeedSequence(seed)).random_raw()`, and the first 16 `Generator.random()`
and `Generator.uniform(low, high)` draws of `np.random.default_rng(seed)` — which is what
Gymnasium's `np_random(seed)` builds.

    .py-venv/bin/python reference/make_numpy_rng.py          # writes reference/numpy_rng.json
    .py-venv/bin/python reference/make_numpy_rng.py --check  # verifies the file is reproduced
"""

import json
import sys
from pathlib import Path

import numpy as np

OUT = Path(__file__).with_name("numpy_rng.json")
# Small, word-boundary and large seeds (the seed's 32-bit words feed SeedSequence).
SEEDS = [0, 1, 2, 7, 42, 123, 1_000_000, 2**31 - 1, 2**32 - 1, 2**32, 2**32 + 1, 2**40 + 3,
         123_456_789_012_345, 2**63 - 1, 2**63, 2**64 - 1]
UNIFORM = [(-0.05, 0.05), (-0.6, -0.4), (-np.pi, np.pi), (-1.0, 1.0), (-0.1, 0.1)]


def case(seed: int) -> dict:
    state = np.random.SeedSequence(seed).generate_state(4, np.uint64)
    raw = np.random.PCG64(np.random.SeedSequence(seed)).random_raw(16)
    g = np.random.default_rng(seed)
    doubles = g.random(16)
    g = np.random.default_rng(seed)
    uniforms = [[float(g.uniform(lo, hi)) for _ in range(4)] for lo, hi in UNIFORM]
    return {
        "seed": str(seed),
        "seed_sequence_u64": [str(int(x)) for x in state],
        "random_raw": [str(int(x)) for x in raw],
        "random": [float(x) for x in doubles],
        "uniform": [{"low": float(lo), "high": float(hi), "draws": u} for (lo, hi), u in zip(UNIFORM, uniforms)],
    }


def build() -> dict:
    return {
        "generator": "reference/make_numpy_rng.py",
        "versions": {"numpy": np.__version__, "python": sys.version.split()[0]},
        "note": "u64 values as decimal strings; uniform draws are consecutive from one fresh default_rng(seed), 4 per (low, high) pair in order",
        "cases": [case(s) for s in SEEDS],
    }


if __name__ == "__main__":
    doc = build()
    text = json.dumps(doc, indent=1) + "\n"
    if "--check" in sys.argv:
        same = OUT.read_text() == text
        print("reproduced" if same else "DIFFERS")
        sys.exit(0 if same else 1)
    OUT.write_text(text)
    print(f"wrote {OUT} ({len(doc['cases'])} seeds)")
