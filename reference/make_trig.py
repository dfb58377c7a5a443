"""Multiprecision sin/cos vectors for herd's certified vectorised kernel
(crates/core/src/env/trig.rs, test `the_kernel_meets_its_error_bound_against_multiprecision_values`).

For each argument x (a double), mpmath evaluates sin x and cos x with 200 bits; the file keeps
x, the correctly rounded double of each (bit patterns in hex) and the exact value's distance
from that double in ulps of it (`exact - rounded`, a float; |residual| <= 0.5).

    python3 reference/make_trig.py > reference/trig_cases.json

Arguments: the kernel's domain |x| <= 0.5 uniformly, CartPole's range |x| <= 0.21, log-uniform
magnitudes in [2^-30, 0.5], the domain's edges, and arguments whose sin or cos lies within
0.01 ulp of a rounding midpoint (the hardest cases for a certificate), found by search.
Seeded, so the file is reproducible (mpmath 1.3.0, Python 3.11).
"""

import json
import random
import struct

import mpmath

mpmath.mp.prec = 200


def bits(x: float) -> str:
    return "%016x" % struct.unpack("<Q", struct.pack("<d", x))[0]


def ulp(x: float) -> mpmath.mpf:
    m, e = mpmath.frexp(mpmath.mpf(abs(x)))  # x = m * 2^e, 0.5 <= m < 1
    return mpmath.mpf(2) ** (int(e) - 53)


def entry(x: float) -> dict:
    out = {"x": bits(x)}
    for name, f in (("sin", mpmath.sin), ("cos", mpmath.cos)):
        exact = f(mpmath.mpf(x))
        rounded = float(exact)  # mpmath rounds to nearest
        out[name] = bits(rounded)
        out[name + "_residual_ulps"] = float((exact - mpmath.mpf(rounded)) / ulp(rounded))
    return out


def main() -> None:
    rng = random.Random(20261224)
    xs = [0.5, -0.5, 2.0**-30, -(2.0**-30), 0.2094395102393195, -0.2094395102393195, 0.126, 0.125]
    xs += [rng.uniform(-0.5, 0.5) for _ in range(3000)]
    xs += [rng.uniform(-0.21, 0.21) for _ in range(3000)]
    xs += [rng.choice((-1, 1)) * 2.0 ** rng.uniform(-30, -1) for _ in range(2000)]
    # Near-midpoint cases: keep arguments whose residual is within 0.01 ulp of +-0.5.
    hard = []
    while len(hard) < 300:
        x = rng.uniform(-0.5, 0.5)
        e = entry(x)
        if abs(abs(e["sin_residual_ulps"]) - 0.5) < 0.01 or abs(abs(e["cos_residual_ulps"]) - 0.5) < 0.01:
            hard.append(x)
    xs += hard
    doc = {
        "about": "sin/cos of doubles with mpmath at 200 bits; see reference/make_trig.py",
        "cases": [entry(x) for x in xs],
    }
    cases = ",\n".join(json.dumps(c, separators=(",", ":")) for c in doc["cases"])
    print('{"about":%s,\n"cases":[\n%s\n]}' % (json.dumps(doc["about"]), cases))


if __name__ == "__main__":
    main()
