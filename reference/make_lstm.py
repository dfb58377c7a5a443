#!/usr/bin/env python3
"""Reference vectors for herd's LSTM core (crates/core/src/policy/lstm.rs): `lstm_cases.json`.

Made with PyTorch's own `torch.nn.LSTMCell` (gate order i, f, g, o; separate `bias_ih` and
`bias_hh`), in float64, unrolled over a time-major sequence of B sequences with the state zeroed
before step s of sequence j wherever `starts[s*B + j]` is set (an episode starts there), exactly
as herd's learner unrolls a rollout. Gradients are PyTorch autograd's, of the scalar

    L = sum_s sum_j (g_h[s*B+j] . h[s*B+j] + g_c[s*B+j] . c[s*B+j])

with random `g_h`, `g_c`, with respect to every weight, the inputs and the initial state.
Inputs and weights are float32 values (drawn in float32, stored as their exact float64 value), so
herd's float32 implementation sees exactly the same numbers.

Run from the repository root with a venv holding torch (any recent version; the one used is
recorded under `versions`):

    python3 -m venv .peers-venv && .peers-venv/bin/pip install torch numpy
    .peers-venv/bin/python reference/make_lstm.py [--seed 20261222] [--out reference/lstm_cases.json]
"""

import argparse
import json
import platform

import numpy as np
import torch


def f32(rng, *shape, scale=1.0):
    return (rng.standard_normal(shape) * scale).astype(np.float32).astype(np.float64)


def case(rng, input_dim, hidden, batch, steps, start_p):
    w_ih = f32(rng, 4 * hidden, input_dim, scale=0.5)
    w_hh = f32(rng, 4 * hidden, hidden, scale=0.5)
    b_ih = f32(rng, 4 * hidden, scale=0.3)
    b_hh = f32(rng, 4 * hidden, scale=0.3)
    x = f32(rng, steps * batch, input_dim)
    h0 = np.tanh(f32(rng, batch, hidden)).astype(np.float32).astype(np.float64)
    c0 = f32(rng, batch, hidden, scale=1.5)
    starts = rng.random(steps * batch) < start_p
    g_h = f32(rng, steps * batch, hidden)
    g_c = f32(rng, steps * batch, hidden)

    cell = torch.nn.LSTMCell(input_dim, hidden, dtype=torch.float64)
    with torch.no_grad():
        cell.weight_ih.copy_(torch.from_numpy(w_ih))
        cell.weight_hh.copy_(torch.from_numpy(w_hh))
        cell.bias_ih.copy_(torch.from_numpy(b_ih))
        cell.bias_hh.copy_(torch.from_numpy(b_hh))
    xt = torch.from_numpy(x).requires_grad_(True)
    h0t = torch.from_numpy(h0).requires_grad_(True)
    c0t = torch.from_numpy(c0).requires_grad_(True)
    h, c = h0t, c0t
    hs, cs = [], []
    for s in range(steps):
        keep = torch.from_numpy((~starts[s * batch:(s + 1) * batch]).astype(np.float64)).unsqueeze(1)
        h, c = cell(xt[s * batch:(s + 1) * batch], (h * keep, c * keep))
        hs.append(h)
        cs.append(c)
    h_all, c_all = torch.cat(hs), torch.cat(cs)
    loss = (h_all * torch.from_numpy(g_h)).sum() + (c_all * torch.from_numpy(g_c)).sum()
    loss.backward()

    def rows(a):
        return [[float(v) for v in r] for r in np.atleast_2d(a)]

    def flat(a):
        return [float(v) for v in np.ravel(a)]

    return {
        "input": input_dim,
        "hidden": hidden,
        "batch": batch,
        "steps": steps,
        "weight_ih": rows(w_ih),
        "weight_hh": rows(w_hh),
        "bias_ih": flat(b_ih),
        "bias_hh": flat(b_hh),
        "x": rows(x),
        "h0": rows(h0),
        "c0": rows(c0),
        "starts": [bool(v) for v in starts],
        "g_h": rows(g_h),
        "g_c": rows(g_c),
        "h": rows(h_all.detach().numpy()),
        "c": rows(c_all.detach().numpy()),
        "loss": loss.item(),
        "grad": {
            "weight_ih": rows(cell.weight_ih.grad.numpy()),
            "weight_hh": rows(cell.weight_hh.grad.numpy()),
            "bias_ih": flat(cell.bias_ih.grad.numpy()),
            "bias_hh": flat(cell.bias_hh.grad.numpy()),
            "x": rows(xt.grad.numpy()),
            "h0": rows(h0t.grad.numpy()),
            "c0": rows(c0t.grad.numpy()),
        },
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=20261222)
    ap.add_argument("--out", default="reference/lstm_cases.json")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    shapes = [
        # input, hidden, batch, steps, P(start)
        (1, 1, 1, 1, 0.0),
        (3, 2, 1, 5, 0.0),
        (2, 4, 3, 6, 0.3),
        (4, 8, 2, 8, 0.15),
        (5, 3, 4, 4, 0.5),
        (2, 16, 5, 10, 0.1),
        (8, 5, 2, 12, 1.0),
        (6, 32, 3, 7, 0.2),
    ]
    cases = [case(rng, *s) for s in shapes]
    out = {
        "generator": f"reference/make_lstm.py --seed {args.seed}",
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
        "note": (
            "torch.nn.LSTMCell in float64; rows time-major (s*B + j); the state is zeroed before step s of "
            "sequence j where starts[s*B+j]; grad is d/d(param) of sum(g_h*h) + sum(g_c*c)"
        ),
        "cases": cases,
    }
    with open(args.out, "w") as f:
        json.dump(out, f)
        f.write("\n")
    print(f"wrote {len(cases)} cases to {args.out}")


if __name__ == "__main__":
    main()
