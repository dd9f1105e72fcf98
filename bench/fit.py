"""AAM search benchmark: convergence rate and median final error against the initial
displacement, and the fit time per frame, on the built-in synthetic sequence.

    python bench/fit.py [--trials 10] [--backend numpy|opencl]

A start displaced by d% moves the true shape by up to d% of the object's size in x and y, scales
it by up to d% and rotates it by up to d degrees (uniformly at random). Converged: normalised
error (RMS point error / sqrt(ground-truth bounding-box area)) below 0.05.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402

from aamtrack import synthetic  # noqa: E402
from aamtrack.backends import get_backend  # noqa: E402
from aamtrack.fitting import Fitter  # noqa: E402
from aamtrack.shapes import normalised_error, shape_size  # noqa: E402
from aamtrack.training import train  # noqa: E402


def jitter(points, rng, d):
    size = shape_size(points)
    c = points.mean(axis=0)
    a = np.deg2rad(rng.uniform(-100 * d, 100 * d))
    s = 1 + rng.uniform(-d, d)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (points - c) @ rot.T * s + c + rng.uniform(-d, d, 2) * size


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10, help="starts per frame and displacement")
    ap.add_argument("--backend", default="numpy")
    args = ap.parse_args()
    seq = synthetic.make_sequence()
    idx = seq.training_frames
    t0 = time.perf_counter()
    model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
    t_train = time.perf_counter() - t0
    fitter = Fitter(model, get_backend(args.backend))
    frames = {"training": list(idx), "unseen": [2, 9, 23, 37, 48, 71, 85, 97, 110]}
    rng = np.random.default_rng(0)
    rows, data = [], []
    for d in (0.05, 0.10, 0.15, 0.20):
        for label, fr in frames.items():
            errs, times, its = [], [], []
            for f in fr:
                fh = fitter.backend.upload(seq.frames[f])
                for _ in range(args.trials):
                    init = jitter(seq.landmarks[f], rng, d)
                    t = time.perf_counter()
                    res = fitter.fit_from_shape(fh, init)
                    times.append(time.perf_counter() - t)
                    errs.append(normalised_error(res.shape, seq.landmarks[f]))
                    its.append(res.iterations)
            errs = np.array(errs)
            r = {"displacement": d, "frames": label, "trials": len(errs), "converged": float(np.mean(errs < 0.05)),
                 "median_error": float(np.median(errs)), "median_fit_ms": 1e3 * float(np.median(times)),
                 "mean_iterations": float(np.mean(its))}
            data.append(r)
            rows.append([f"{100 * d:.0f}%", label, len(errs), f"{r['converged']:.3f}", f"{r['median_error']:.4f}",
                         f"{r['median_fit_ms']:.1f}", f"{r['mean_iterations']:.1f}"])
    print(f"model: {model.n_points} points, {model.n_pixels} texture pixels, {model.n_modes} modes; training {t_train:.1f} s; "
          f"backend {fitter.backend.name}")
    print(table(["start displacement", "frames", "trials", "converged (<0.05)", "median error", "fit ms", "iterations"], rows))
    print("written:", write_json("fit", {"backend": fitter.backend.name, "rows": data, "train_s": t_train}))


if __name__ == "__main__":
    main()
