"""Tracker benchmark: (1) tracking quality of each tracker on the built-in synthetic sequence and
on a harder one (faster motion, longer occlusion, brightness change); (2) frames per second of
the whole tracker, frame decode to CSV row, at 100, 1000 and 10000 particles on the OpenCL and
NumPy backends side by side, with the share of the time spent in ``score``. Not run by CI.

    python bench/tracking.py [--quick] [--seconds 20]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402

from aamtrack import synthetic  # noqa: E402
from aamtrack.backends import get_backend  # noqa: E402
from aamtrack.evaluation import score_track  # noqa: E402
from aamtrack.output import TrackWriter  # noqa: E402
from aamtrack.trackers import AAMParticleFilter, AAMTracker, ACAAMTracker, ACOptions, ACTracker, PFOptions  # noqa: E402
from aamtrack.training import train  # noqa: E402
from aamtrack.video import FrameSource  # noqa: E402


class Timed:
    """Wraps a backend and accumulates the seconds spent in ``score``."""

    def __init__(self, backend):
        self.b = backend
        self.name = backend.name
        self.score_s = 0.0

    def __getattr__(self, k):
        return getattr(self.b, k)

    def prepare(self, tables):
        return self.b.prepare(tables)

    def upload(self, frame):
        return self.b.upload(frame)

    def sample(self, *a):
        return self.b.sample(*a)

    def upload_edges(self, e):
        return self.b.upload_edges(e)

    def edge_search(self, *a):
        t = time.perf_counter()
        r = self.b.edge_search(*a)
        self.score_s += time.perf_counter() - t
        return r

    def score(self, *a):
        t = time.perf_counter()
        r = self.b.score(*a)
        self.score_s += time.perf_counter() - t
        return r


def make_tracker(kind, model, backend, n, seed=0, **kw):
    if kind == "aam":
        return AAMTracker(model, backend)
    if kind == "ac":
        return ACTracker(model, backend, ACOptions(n_particles=n, seed=seed, **kw))
    if kind == "ac-aam":
        return ACAAMTracker(model, backend, ACOptions(n_particles=n, seed=seed, **kw))
    return AAMParticleFilter(model, backend, PFOptions(n_particles=n, seed=seed, **kw))


def quality(seq, model, label, seeds=(0, 1, 2)):
    rows, data = [], []
    configs = [("aam", {}), ("ac-aam", {}), ("aam-pf", {}), ("aam-pf", {"refine_iterations": 0}),
               ("aam-pf", {"refine_iterations": 0, "recovery_updates": 0, "occlusion_spread": 0.0})]
    for kind, kw in configs:
        for seed in (seeds if kind != "aam" else (0,)):
            be = get_backend("opencl")
            tr = make_tracker(kind, model, be, 500 if kind == "ac-aam" else 1000, seed, **kw)
            t = time.perf_counter()
            res = list(tr.track(seq.frames.astype(np.float32), seq.landmarks[0]))
            dt = time.perf_counter() - t
            shapes = np.array([r.shape if r.shape is not None else np.full((model.n_points, 2), np.nan) for r in res])
            s = score_track(shapes, [r.occluded for r in res], seq.landmarks, seq.occluded(0.25)).summary()
            name = kind + ("" if not kw else " " + ",".join(f"{k}={v}" for k, v in kw.items()))
            data.append({"sequence": label, "tracker": name, "seed": seed, "fps": len(res) / dt, **s})
            rows.append([label, name, seed, f"{s['median_error']:.4f}", f"{s['tracked_before']:.3f}", f"{s['tracked_outside']:.3f}",
                         f"{s['tracked_after']:.3f}", f"{s['occlusion_precision']:.3f}", f"{s['occlusion_recall']:.3f}", f"{len(res) / dt:.1f}"])
    return rows, data


def speed(files, model, particles, seconds, backends=("opencl", "numpy"), kinds=("aam-pf", "ac", "ac-aam")):
    rows, data = [], []
    for kind in kinds:
      for n in particles:
        for bname in backends:
            be = Timed(get_backend(bname))
            tr = make_tracker(kind, model, be, n)
            src = FrameSource.open(files["video"])
            with tempfile.TemporaryDirectory() as d:
                writer = TrackWriter(Path(d) / "t.csv", model.n_points)
                from aamtrack.landmarks import read_pts
                init = read_pts(files["init"])
                t0 = time.perf_counter()
                frames = 0
                for res in tr.track(iter(src), init):
                    writer.write(res.index, res.occluded, res.shape)
                    frames += 1
                    if time.perf_counter() - t0 > seconds and frames >= 3:
                        break
                dt = time.perf_counter() - t0
                writer.commit()
            fps = frames / dt
            data.append({"tracker": kind, "particles": n, "backend": bname, "frames": frames, "fps": fps, "kernel_share": be.score_s / dt})
            rows.append([kind, n, bname, frames, f"{fps:.2f}", f"{100 * be.score_s / dt:.0f}%"])
        f = {d["backend"]: d["fps"] for d in data if d["particles"] == n and d["tracker"] == kind}
        if "opencl" in f and "numpy" in f:
            rows.append([kind, n, "opencl / numpy", "", f"{f['opencl'] / f['numpy']:.1f}x", ""])
    return rows, data


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed, 100 and 1000 particles")
    ap.add_argument("--seconds", type=float, default=20.0, help="time budget per speed measurement")
    ap.add_argument("--skip-quality", action="store_true")
    args = ap.parse_args()
    out = {}
    seq = synthetic.make_sequence()
    idx = seq.training_frames
    model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
    if not args.skip_quality:
        hard = synthetic.make_hard_sequence()
        hmodel = train([hard.frames[i] for i in idx], [hard.landmarks[i] for i in idx], contour=hard.contour)
        seeds = (0,) if args.quick else (0, 1, 2)
        r1, d1 = quality(seq, model, "built-in", seeds)
        r2, d2 = quality(hard, hmodel, "hard", seeds)
        print(table(["sequence", "tracker", "seed", "median err", "ok before", "ok outside", "ok after", "occ precision", "occ recall", "fps"], r1 + r2))
        out["quality"] = d1 + d2
    with tempfile.TemporaryDirectory() as d:
        files = seq.write(d)
        rows, data = speed(files, model, (100, 1000) if args.quick else (100, 1000, 10000), args.seconds)
    print()
    print(f"whole tracker, frame decode to CSV row; texture {model.n_pixels} pixels, {model.n_modes} modes; "
          f"kernel time: score (aam-pf) or edge_search (ac, ac-aam)")
    print(table(["tracker", "particles", "backend", "frames", "fps", "time in kernel"], rows))
    out["speed"] = data
    print("written:", write_json("tracking", out))


if __name__ == "__main__":
    main()
