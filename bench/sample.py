"""Sample kernel benchmark: ``aam_sample_runs`` (triangle runs, CPU devices) against
``aam_sample`` (one work-group per shape) on one backend and queue, the whole ``sample`` call
(upload, kernel, copies back, texture order), side by side: the shapes of a single fit (1, 4
and 36 at once) and of training or a particle set (1000). Not run by CI.

    python bench/sample.py [--pixels 5000] [--seconds 1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402

from aamtrack.backends.opencl import OpenCLBackend, choose_variant  # noqa: E402
from aamtrack.backends.tuning import time_interleaved  # noqa: E402
from aamtrack.benchmark import make_frame, make_particles, make_tables  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pixels", type=int, default=5000)
    ap.add_argument("--seconds", type=float, default=1.0, help="time per call and size")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    ref, tables = make_tables(args.pixels, 15, rng)
    be = OpenCLBackend(autotune=False)
    if be.sample_variant.kernel != "runs":
        sys.exit(f"{be.device.name}: the runs sample kernel does not run here (not a CPU device)")
    runs_handle = be.prepare_warp(tables.warp)
    be.sample_variant = choose_variant(be.device, "group")
    group_handle = be.prepare_warp(tables.warp)
    w, h = 640, 480
    frame = be.upload(make_frame(w, h, rng))
    rows, data = [], []
    for n in (1, 4, 36, 1000):
        shapes = make_particles(ref, n, w, h, 1, rng)[0].astype(np.float32)
        t = time_interleaved({"runs": lambda: be.sample(runs_handle, frame, shapes),
                              "group": lambda: be.sample(group_handle, frame, shapes)}, seconds=args.seconds)
        data.append({"shapes": n, "pixels": tables.n_pixels, "runs_ms": 1e3 * t["runs"], "group_ms": 1e3 * t["group"]})
        rows.append([n, tables.n_pixels, f"{1e3 * t['runs']:.3f}", f"{1e3 * t['group']:.3f}", f"{t['group'] / t['runs']:.2f}x"])
    print(f"{be.device.name} ({be.device.platform.version}); whole sample call, medians of interleaved calls")
    print(table(["shapes", "m", "runs ms", "group ms", "runs speed-up"], rows))
    print("written:", write_json("sample", {"device": be.device.name, "rows": data}))


if __name__ == "__main__":
    main()
