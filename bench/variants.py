"""The score kernel's variant chosen by measurement against each fixed variant, per device.

For every OpenCL device and size, a backend with an empty variant cache (a temporary
``$AAMTRACK_CACHE``) tunes itself at its first ``score`` (:mod:`aamtrack.backends.tuning`); then
that choice and every fixed variant are timed in turn, interleaved over ``--rounds`` rounds on the
same frame and particles (median of each), and the table gives the tuned choice's time over the
best fixed one's. Sizes: particles x texture pixels x modes.

    python bench/variants.py [--rounds 11] [--sizes 1000x4948x15 10000x4948x15 ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "tests"))
from common import table, write_json  # noqa: E402

SIZES = ("1000x4948x15", "10000x4948x15", "1000x19836x30", "100000x1964x10")


def case(n: int, m: int, k: int, rng):
    """Tables of about ``m`` pixels and ``k`` modes, a 640 x 480 frame, ``n`` shapes inside it."""
    from test_kernels import frame_of, random_shapes, random_tables

    ref_pts, tables = random_tables(rng, n_points=30, target_pixels=m, n_modes=k)
    frame = frame_of(rng, 640, 480)
    shapes = random_shapes(rng, ref_pts, n, 640, 480).astype(np.float32)
    c = rng.normal(size=(n, k)).astype(np.float32)
    return tables, frame, shapes, c


def median_time(be, handle, frame, shapes, c, rounds_t):
    t0 = time.perf_counter()
    be.score(handle, frame, shapes, c, 5.0)
    rounds_t.append(time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=11)
    ap.add_argument("--sizes", nargs="+", default=list(SIZES))
    args = ap.parse_args()
    from aamtrack.backends.opencl import OpenCLBackend, applicable_variants, list_devices

    rows, out = [], []
    for pi, di, p, d in list_devices():
        spec = f"{pi}:{di}"
        for size in args.sizes:
            n, m, k = (int(v) for v in size.split("x"))
            rng = np.random.default_rng(n + m + k)
            tables, frame, shapes, c = case(n, m, k, rng)
            with tempfile.TemporaryDirectory() as cache:
                os.environ["AAMTRACK_CACHE"] = cache
                tuned = OpenCLBackend(device=spec)
                t0 = time.perf_counter()
                th = tuned.prepare(tables)
                tf = tuned.upload(frame)
                tuned.score(th, tf, shapes, c, 5.0)  # the first score tunes
                t_tune = time.perf_counter() - t0
            fixed = {}
            for name in applicable_variants(d):
                be = OpenCLBackend(device=spec, variant=name)
                h, f = be.prepare(tables), be.upload(frame)
                be.score(h, f, shapes, c, 5.0)  # build and warm up
                fixed[name] = (be, h, f, [])
            auto_t: list = []
            runs = [(tuned, th, tf, auto_t)] + list(fixed.values())
            for _ in range(args.rounds):
                for i in rng.permutation(len(runs)):  # a new order each round: no variant always after the slow one
                    be, h, f, ts = runs[i]
                    median_time(be, h, f, shapes, c, ts)
            med = {name: float(np.median(ts)) for name, (_, _, _, ts) in fixed.items()}
            best = min(med, key=med.get)
            auto = float(np.median(auto_t))
            r = {"device": spec, "platform": p.version.strip(), "size": size, "tuned": tuned.variant.name,
                 "tuning_s": t_tune, "auto_ms": 1e3 * auto, "fixed_ms": {k_: 1e3 * v for k_, v in med.items()},
                 "best_fixed": best, "ratio": auto / med[best]}
            out.append(r)
            rows.append([spec, p.version.split("PoCL")[-1].split()[0] if "PoCL" in p.version else p.name, size,
                         r["tuned"], f"{t_tune:.1f}", f"{1e3 * auto:.2f}",
                         ", ".join(f"{k_} {1e3 * v:.2f}" for k_, v in sorted(med.items(), key=lambda kv: kv[1])),
                         f"{r['ratio']:.2f}"])
            print(f"{spec} {size}: tuned {r['tuned']} {1e3 * auto:.2f} ms, best fixed {best} {1e3 * med[best]:.2f} ms",
                  flush=True)
    print(table(["device", "PoCL", "N x m x k", "tuned to", "tuning s", "tuned ms", "fixed ms (fastest first)",
                 "tuned / best fixed"], rows))
    print("written:", write_json("variants", {"rounds": args.rounds, "runs": out}))


if __name__ == "__main__":
    main()
