#!/usr/bin/env python3
"""Reference vectors for herd's convolutional torsos (crates/core/src/policy/conv.rs): `conv_cases.json`.

Each case builds one torso in PyTorch (float64) with the layer order of the papers' code:

- minatar: Conv2d(C, 16, 3, stride 1) -> ReLU (Young & Tian 2019, MinAtar's examples/dqn.py);
- nature: Conv2d(C, 32, 8, 4) -> ReLU -> Conv2d(32, 64, 4, 2) -> ReLU -> Conv2d(64, 64, 3, 1) -> ReLU
  (Mnih et al. 2015; CleanRL's dqn_atari.py / ppo_atari.py);
- impala_resnet: for 16, 32, 32 channels: Conv2d(3x3, padding 1) -> MaxPool2d(3, stride 2,
  padding 1) -> two ResidualBlocks x + conv1(relu(conv0(relu(x)))); then ReLU (Espeholt et al.
  2018; CleanRL's ppo_procgen.py ConvSequence and ResidualBlock);

then nn.Flatten. The observation arrives as herd's flattened row, laid out HWC or CHW, is
reshaped and (HWC) permuted to NCHW and multiplied by `scale`, as herd does. Gradients are
autograd's, of L = sum(g * out) with a random `g`, with respect to every weight and bias.

Parameter names are herd's (`conv.0.weight`, `conv.1.res0.conv0.bias`, ...). Inputs and weights
are float32 values drawn with numpy (stored as float32), so herd's float32 implementation sees the
same numbers; outputs and gradients are computed in float64 and rounded to float32 once (herd's
tolerance is far above that rounding). Every tensor is stored as {"shape": [...], "f32": base64 of
its little-endian row-major bytes}: the Nature and IMPALA torsos have ~70k and ~100k parameters,
which as decimal JSON would make a file several times larger.

It also writes `conv_layer_cases.json` (`--layers-out`): single layers as herd's kernels run
them, channels-last (`[N, H, W, C]`), one case for every path the kernels take: each convolution
geometry of the three torsos at its real size (84x84 Atari frames, MinAtar's 10x10), with and
without the ReLU read on the input (`relu_input`: conv(relu(x)), the residual blocks) and applied
to the output (`relu_output`), fields that cross the padding or the image's edge, batches whose
rows span several of the kernel's chunks and thread groups, and IMPALA's max-pool (3x3, stride 2,
padding 1) on odd and even sides. Each case holds x, weight, bias, grad_output, output and
autograd's grad_x, grad_weight and grad_bias (the pool: x, grad_output, output, grad_x), computed
in float64 from float32 inputs.

Run from the repository root with a venv holding torch (the version used is recorded):

    python3 -m venv .peers-venv && .peers-venv/bin/pip install torch numpy
    .peers-venv/bin/python reference/make_conv.py [--seed 20261223] [--out reference/conv_cases.json]
        [--layers-out reference/conv_layer_cases.json]
"""

import argparse
import base64
import json
import platform

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# (kind, shape as laid out, layout, scale, batch, input kind)
CASES = [
    ("minatar", [10, 10, 4], "hwc", 1.0, 3, "bits"),
    ("minatar", [7, 6, 2], "hwc", 1.0, 2, "bits"),
    ("minatar", [3, 5, 4], "chw", 0.5, 2, "normal"),
    ("nature", [2, 36, 36], "chw", 1.0 / 255.0, 2, "bytes"),
    ("impala_resnet", [3, 13, 11], "chw", 1.0, 2, "normal"),
    ("impala_resnet", [8, 9], "hwc", 1.0 / 255.0, 1, "bytes"),
]


def chw(shape, layout):
    if len(shape) == 2:
        return 1, shape[0], shape[1]
    if layout == "hwc":
        return shape[2], shape[0], shape[1]
    return tuple(shape)


def conv_geometries(kind, c):
    """(name, in, out, kernel, stride, padding) of every convolution, in herd's naming."""
    if kind == "minatar":
        return [("conv.0", c, 16, 3, 1, 0)]
    if kind == "nature":
        return [("conv.0", c, 32, 8, 4, 0), ("conv.1", 32, 64, 4, 2, 0), ("conv.2", 64, 64, 3, 1, 0)]
    out, cin = [], c
    for i, ch in enumerate([16, 32, 32]):
        out.append((f"conv.{i}.conv", cin, ch, 3, 1, 1))
        for r in ("res0", "res1"):
            for k in ("conv0", "conv1"):
                out.append((f"conv.{i}.{r}.{k}", ch, ch, 3, 1, 1))
        cin = ch
    return out


def forward(kind, x, p, geo):
    conv = {name: (p[name + ".weight"], p[name + ".bias"], s, pad) for name, _, _, _, s, pad in geo}

    def apply(name, y):
        w, b, s, pad = conv[name]
        return F.conv2d(y, w, b, stride=s, padding=pad)

    if kind in ("minatar", "nature"):
        y = x
        for name, *_ in geo:
            y = F.relu(apply(name, y))
        return y.flatten(1)
    y = x
    for i in range(3):
        y = apply(f"conv.{i}.conv", y)
        y = F.max_pool2d(y, kernel_size=3, stride=2, padding=1)
        for r in ("res0", "res1"):
            y = y + apply(f"conv.{i}.{r}.conv1", F.relu(apply(f"conv.{i}.{r}.conv0", F.relu(y))))
    return F.relu(y).flatten(1)


def enc(a, dtype):
    a = np.ascontiguousarray(a, dtype=np.float32 if dtype == "f32" else np.float64)
    return {"shape": list(a.shape), dtype: base64.b64encode(a.astype("<" + a.dtype.str[1:]).tobytes()).decode()}


def make_case(rng, kind, shape, layout, scale, batch, inputs):
    c, h, w = chw(shape, layout)
    geo = conv_geometries(kind, c)
    params = {}
    for name, cin, cout, k, _, _ in geo:
        # He-like scale so that activations neither vanish nor explode through 15 layers.
        params[name + ".weight"] = (rng.standard_normal((cout, cin, k, k)) * np.sqrt(1.0 / (cin * k * k))).astype(np.float32)
        params[name + ".bias"] = (rng.standard_normal(cout) * 0.1).astype(np.float32)
    dim = int(np.prod(shape))
    if inputs == "bits":
        obs = (rng.random((batch, dim)) < 0.3).astype(np.float32)
    elif inputs == "bytes":
        obs = rng.integers(0, 256, (batch, dim)).astype(np.float32)
    else:
        obs = rng.standard_normal((batch, dim)).astype(np.float32)

    pt = {k: torch.from_numpy(v.astype(np.float64)).requires_grad_(True) for k, v in params.items()}
    x = torch.from_numpy(obs.astype(np.float64))
    if len(shape) == 3 and layout == "hwc":
        x = x.reshape(batch, h, w, c).permute(0, 3, 1, 2)
    else:
        x = x.reshape(batch, c, h, w)
    x = x * scale
    out = forward(kind, x, pt, geo)
    g = rng.standard_normal(tuple(out.shape)).astype(np.float32)
    (out * torch.from_numpy(g.astype(np.float64))).sum().backward()
    return {
        "kind": kind,
        "shape": shape,
        "layout": layout,
        "scale": scale,
        "batch": batch,
        "params": {k: enc(v, "f32") for k, v in sorted(params.items())},
        "obs": enc(obs, "f32"),
        "grad_output": enc(g, "f32"),
        "output": enc(out.detach().numpy(), "f32"),
        "grads": {k: enc(pt[k].grad.numpy(), "f32") for k in sorted(pt)},
    }


# Single convolutions: (n, h, w, cin, cout, kernel, stride, padding, relu_input, relu_output, why)
LAYER_CASES = [
    (2, 10, 10, 4, 16, 3, 1, 0, False, True, "MinAtar's layer on Breakout's 10x10x4"),
    (1, 84, 84, 4, 32, 8, 4, 0, False, True, "Nature CNN layer 1 on 84x84x4"),
    (1, 20, 20, 32, 64, 4, 2, 0, False, True, "Nature CNN layer 2"),
    (2, 9, 9, 64, 64, 3, 1, 0, False, True, "Nature CNN layer 3"),
    (1, 36, 36, 4, 16, 3, 1, 1, False, False, "IMPALA stage 1 conv (its rows span two chunks)"),
    (1, 24, 24, 16, 16, 3, 1, 1, True, False, "IMPALA stage 1 residual conv"),
    (1, 22, 22, 16, 32, 3, 1, 1, False, False, "IMPALA stage 2 conv"),
    (1, 21, 21, 32, 32, 3, 1, 1, True, False, "IMPALA stage 2 residual conv"),
    (5, 11, 11, 32, 32, 3, 1, 1, True, False, "IMPALA stage 3 residual conv (thread groups)"),
    (3, 7, 5, 3, 8, 3, 2, 1, True, True, "stride and padding together, odd sides"),
    (2, 4, 6, 2, 5, 5, 1, 2, False, False, "a field wider than the image's rest"),
    (40, 6, 6, 8, 8, 3, 1, 1, True, True, "many small images: groups of several images"),
]

# Max-pools: (n, h, w, c, kernel, stride, padding)
POOL_CASES = [
    (1, 22, 21, 16, 3, 2, 1),
    (2, 21, 21, 32, 3, 2, 1),
    (1, 8, 9, 3, 3, 2, 1),
    (3, 1, 1, 2, 3, 2, 1),
]


def make_layer_case(rng, n, h, w, cin, cout, k, stride, pad, relu_in, relu_out, why):
    x = rng.standard_normal((n, h, w, cin)).astype(np.float32)
    wt = (rng.standard_normal((cout, cin, k, k)) * np.sqrt(2.0 / (cin * k * k))).astype(np.float32)
    b = (rng.standard_normal(cout) * 0.1).astype(np.float32)
    xt = torch.from_numpy(x.astype(np.float64)).requires_grad_(True)
    wtt = torch.from_numpy(wt.astype(np.float64)).requires_grad_(True)
    bt = torch.from_numpy(b.astype(np.float64)).requires_grad_(True)
    inp = xt.permute(0, 3, 1, 2)
    if relu_in:
        inp = F.relu(inp)
    y = F.conv2d(inp, wtt, bt, stride=stride, padding=pad)
    if relu_out:
        y = F.relu(y)
    y = y.permute(0, 2, 3, 1)
    g = rng.standard_normal(tuple(y.shape)).astype(np.float32)
    (y * torch.from_numpy(g.astype(np.float64))).sum().backward()
    return {
        "op": "conv2d",
        "why": why,
        "stride": stride,
        "padding": pad,
        "relu_input": relu_in,
        "relu_output": relu_out,
        "x": enc(x, "f32"),
        "weight": enc(wt, "f32"),
        "bias": enc(b, "f32"),
        "grad_output": enc(g, "f32"),
        "output": enc(y.detach().numpy(), "f32"),
        "grad_x": enc(xt.grad.numpy(), "f32"),
        "grad_weight": enc(wtt.grad.numpy(), "f32"),
        "grad_bias": enc(bt.grad.numpy(), "f32"),
    }


def make_pool_case(rng, n, h, w, c, k, stride, pad):
    # Distinct values: PyTorch's gradient goes to the first maximum of a window, herd's too, but
    # ties would make the case test the tie rule rather than the pool.
    x = rng.permutation(n * h * w * c).reshape(n, h, w, c).astype(np.float32) / (n * h * w * c) - 0.5
    xt = torch.from_numpy(x.astype(np.float64)).requires_grad_(True)
    y = F.max_pool2d(xt.permute(0, 3, 1, 2), kernel_size=k, stride=stride, padding=pad).permute(0, 2, 3, 1)
    g = rng.standard_normal(tuple(y.shape)).astype(np.float32)
    (y * torch.from_numpy(g.astype(np.float64))).sum().backward()
    return {
        "op": "max_pool2d",
        "kernel": k,
        "stride": stride,
        "padding": pad,
        "x": enc(x, "f32"),
        "grad_output": enc(g, "f32"),
        "output": enc(y.detach().numpy(), "f32"),
        "grad_x": enc(xt.grad.numpy(), "f32"),
    }


def versions():
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "platform": platform.platform(),
    }


def write_layers(seed, path):
    cases = []
    for i, spec in enumerate(LAYER_CASES):
        cases.append(make_layer_case(np.random.default_rng([seed, 100 + i]), *spec))
    for i, spec in enumerate(POOL_CASES):
        cases.append(make_pool_case(np.random.default_rng([seed, 200 + i]), *spec))
    doc = {
        "description": "single layers of herd's convolutional torsos, channels-last ([N, H, W, C]), in PyTorch "
        "float64: conv2d (weight [out, in, k, k], optional ReLU on input and output) and max_pool2d; outputs "
        "and autograd gradients of sum(grad_output * output); see reference/make_conv.py",
        "generator": {"script": "reference/make_conv.py", "seed": seed},
        "versions": versions(),
        "cases": cases,
    }
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    print(f"wrote {len(cases)} cases to {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=20261223)
    ap.add_argument("--out", default="reference/conv_cases.json")
    ap.add_argument("--layers-out", default="reference/conv_layer_cases.json")
    args = ap.parse_args()
    write_layers(args.seed, args.layers_out)
    cases = []
    for i, spec in enumerate(CASES):
        rng = np.random.default_rng([args.seed, i])
        cases.append(make_case(rng, *spec))
        # Sanity: the ReLUs are neither all on nor all off.
        out = np.frombuffer(base64.b64decode(cases[-1]["output"]["f32"]), dtype="<f4")
        frac = float(np.mean(out > 0))
        assert 0.05 < frac < 0.95, (spec, frac)
    doc = {
        "description": "herd's convolutional torsos (minatar, nature, impala_resnet) in PyTorch float64: "
        "outputs and autograd gradients of sum(grad_output * output); see reference/make_conv.py",
        "generator": {"script": "reference/make_conv.py", "seed": args.seed},
        "versions": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "torch": torch.__version__,
            "platform": platform.platform(),
        },
        "cases": cases,
    }
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    print(f"wrote {len(cases)} cases to {args.out}")


if __name__ == "__main__":
    main()
