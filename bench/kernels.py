"""Kernel benchmark: the fused score per frame against a float32 NumPy reimplementation of it
(vectorised, chunked; not the project's float64 NumPy backend) and a per-particle ``cv2.remap``
loop, side by side in one run, with the machine's bilinear gather ceiling (the better of an OpenCL
kernel and, where a C compiler is found, a C loop with gather intrinsics). The baselines are
timed on at most 1000 particles and scaled linearly beyond (the "baselines" column says so).
Prints tables and writes bench/results/kernels.json. Not run by CI.

    python bench/kernels.py            # every OpenCL device found, the four sizes of the issue
    python bench/kernels.py --quick    # one small size
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402

from aamtrack.microbench.kernels import NUMPY_BASELINE, run  # noqa: E402


def summarise(result):
    rows = result["rows"]
    out = []
    sizes = sorted({(r["N"], r["m"], r["k"]) for r in rows}, key=lambda s: (s[1], s[0]))
    for N, m, k in sizes:
        rs = [r for r in rows if (r["N"], r["m"], r["k"]) == (N, m, k)]
        base = {r["method"]: r for r in rs}
        np_ms = base[NUMPY_BASELINE]["ms"]
        cv_ms = base["cv2.remap loop"]["ms"]
        for r in rs:
            if not r["method"].startswith("opencl"):
                continue
            spec = r["method"].split()[1]
            ceil = result["devices"][spec]["ceiling_samples_per_s"]
            out.append([N, m, k, r["method"], f"{r['ms']:.2f}", f"{r['samples_per_s'] / 1e6:.0f}", f"{np_ms:.1f}",
                        f"{cv_ms:.1f}", f"{np_ms / r['ms']:.1f}x", f"{cv_ms / r['ms']:.1f}x", f"{r['samples_per_s'] / ceil:.0%}",
                        r["note"].replace("kernel events ", ""), base[NUMPY_BASELINE]["note"] or "timed at this N"])
    return table(["N", "m", "k", "method", "ms/frame", "M px/s", "numpy f32 reimpl. ms", "remap ms", "vs numpy f32", "vs remap",
                  "of ceiling", "events", "baselines"], out)


def linearity(result):
    """Time per particle at every N relative to N = 1000, for the texture size of (1000, ~5000, 15)."""
    rows = [r for r in result["rows"] if r["method"].startswith("opencl") and r["k"] == 15]
    out = []
    for method in sorted({r["method"] for r in rows}):
        rs = sorted((r for r in rows if r["method"] == method), key=lambda r: r["N"])
        base = next((r for r in rs if r["N"] == 1000), None)
        if base is None or len(rs) < 2:
            continue
        per = base["ms"] / base["N"]
        out.append([method] + [f"N={r['N']}: {r['ms'] / r['N'] / per:.2f}" for r in rs])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", action="append", help="device(s) in PYOPENCL_CTX syntax (default: all)")
    ap.add_argument("--linearity", action="store_true", help="also time N = 1000 ... 100000 at m = 5000, k = 15")
    args = ap.parse_args()
    sizes = ((1000, 5000, 15),) if args.quick else ((1000, 5000, 15), (10000, 5000, 15), (1000, 20000, 30), (100000, 2000, 10))
    if args.linearity:
        sizes = sizes + ((3000, 5000, 15), (30000, 5000, 15), (100000, 5000, 15))
    res = run(sizes=sizes, devices=args.device)
    print()
    for spec, d in res["devices"].items():
        print(f"{spec}: 'of ceiling' against {d['ceiling_source']}, {d['ceiling_samples_per_s'] / 1e9:.2f} G samples/s "
              f"(OpenCL ceiling kernel {d['ceiling_opencl_samples_per_s'] / 1e9:.2f})")
    print(summarise(res))
    lin = linearity(res)
    if lin and args.linearity:
        print()
        print("time per particle relative to N = 1000 (1.00 = linear):")
        for row in lin:
            print("  " + "  ".join(row))
    print("written:", write_json("kernels", res))


if __name__ == "__main__":
    main()
