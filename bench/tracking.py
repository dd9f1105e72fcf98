"""Tracker benchmark: (1) tracking quality of each tracker on the built-in synthetic sequence and
on a harder one (faster motion, longer occlusion, brightness change); (2) frames per second of
the whole tracker, frame decode to CSV row, at 100, 1000 and 10000 particles on the OpenCL and
NumPy backends side by side, with the share of the time spent in ``score``; (3) with
``--profile``, where a frame's time goes, per tracker (OpenCL, 1000 particles; ac and ac-aam
500). Not run by CI.

Frame rates are of warm passes: the sequence (115 frames) tracked again by new trackers on a
backend whose programs the first pass built, for ``--seconds``. The first pass's own frame rate
and its extra time (the start-up: program builds, first launches) are columns beside them, as
a first run of the command line on a short video pays them (see :func:`cold_and_warm`).

    python bench/tracking.py [--quick] [--seconds 20] [--profile]
    python bench/tracking.py --skip-quality --trackers aam-pf --backends opencl --particles 10000,100000 --score-subset 8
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
    """Accumulates the seconds a backend spends in ``score`` and ``edge_search``: the backend's
    own methods wrapped on the instance (``backend``: the backend itself, which the trackers
    take, a :class:`~aamtrack.device_model.DeviceModel` accepting nothing else)."""

    def __init__(self, backend):
        self.backend = backend
        self.score_s = 0.0
        for name in ("score", "edge_search"):
            setattr(backend, name, self._timed(getattr(backend, name)))

    def _timed(self, call):
        def timed(*a, **kw):
            t = time.perf_counter()
            try:
                return call(*a, **kw)
            finally:
                self.score_s += time.perf_counter() - t
        return timed


def make_tracker(kind, model, backend, n, seed=0, **kw):
    if kind == "aam":
        return AAMTracker(model, backend)
    if kind == "ac":
        return ACTracker(model, backend, ACOptions(n_particles=n, seed=seed, **kw))
    if kind == "ac-aam":
        return ACAAMTracker(model, backend, ACOptions(n_particles=n, seed=seed, **kw))
    return AAMParticleFilter(model, backend, PFOptions(n_particles=n, seed=seed, **kw))


def quality(seq, model, label, seeds=(0, 1, 2), pf_options=None):
    """Tracking quality per tracker and seed; ``pf_options``: more of aam-pf's options."""
    rows, data = [], []
    configs = [("aam", {}), ("ac-aam", {}), ("aam-pf", {}), ("aam-pf", {"refine_iterations": 0}),
               ("aam-pf", {"refine_iterations": 0, "recovery_updates": 0, "occlusion_spread": 0.0})]
    for kind, kw in configs:
        for seed in (seeds if kind != "aam" else (0,)):
            be = get_backend("opencl")
            extra = dict(pf_options or {}) if kind == "aam-pf" else {}
            tr = make_tracker(kind, model, be, 500 if kind == "ac-aam" else 1000, seed, **{**extra, **kw})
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


def run_for(tracker, frames, init, writer, seconds):
    """Track ``frames`` into ``writer`` for about ``seconds`` (at least 3 frames); ``(frames, s)``."""
    t0 = time.perf_counter()
    n = 0
    for res in tracker.track(frames, init):
        writer.write(res.index, res.occluded, res.shape)
        n += 1
        if time.perf_counter() - t0 > seconds and n >= 3:
            break
    return n, time.perf_counter() - t0


def one_pass(tracker, files, n_points, seconds, frames=None, on_writer=None):
    """The sequence of ``files`` tracked once by ``tracker``, decoded from its video (or ``frames``
    wrapped, e.g. timed) and written as CSV rows (``on_writer(writer)`` first, e.g. to time it);
    ``(frames, s)``, cut at ``seconds``."""
    from aamtrack.landmarks import read_pts

    src = FrameSource.open(files["video"])
    with tempfile.TemporaryDirectory() as d:
        writer = TrackWriter(Path(d) / "t.csv", n_points)
        if on_writer is not None:
            on_writer(writer)
        n, dt = run_for(tracker, frames(iter(src)) if frames else iter(src), read_pts(files["init"]), writer, seconds)
        writer.commit()
    return n, dt


def cold_and_warm(make, files, n_points, n_frames, seconds, on_warm=None):
    """The frame rate of a tracker once its programs are built, and what its first run costs more.

    ``make()`` gives a new tracker on one backend kept for every pass. The first pass over the
    sequence is cold: each OpenCL program is built at its first launch (30-80 ms each from
    PoCL's cache on a 2-vCPU AMD EPYC, 3 for aam-pf: the sample program and the score program
    on each of the backend's two devices), and each kernel is readied at its own first launch
    (the robust and re-detection ones only when the sequence first needs them). Then new trackers track the whole sequence again
    on the same backend (every pass the same frames, seeds and decisions) until ``seconds`` of
    them (at least one; a pass is cut at ``seconds``). ``on_warm()`` is called before the warm
    passes (to reset counters). Returns ``{"fps", "frames", "seconds", "cold_fps",
    "startup_ms"}``: the warm passes' frames per second, their frames and seconds, the cold
    pass's frames per second and its extra time over the same frames at the warm rate (ms).
    Where the cold pass itself ran out of ``seconds`` (a slow backend), no pass is warm and
    ``fps`` is the cold pass's (``startup_ms`` None)."""
    cold_n, cold_s = one_pass(make(), files, n_points, seconds)
    out = {"cold_fps": cold_n / cold_s, "cold_frames": cold_n}
    if cold_n < n_frames:
        return {**out, "fps": cold_n / cold_s, "frames": cold_n, "seconds": cold_s, "startup_ms": None}
    if on_warm is not None:
        on_warm()
    warm_n, warm_s = 0, 0.0
    while warm_s < seconds or warm_n == 0:
        n, dt = one_pass(make(), files, n_points, seconds)
        warm_n, warm_s = warm_n + n, warm_s + dt
    fps = warm_n / warm_s
    return {**out, "fps": fps, "frames": warm_n, "seconds": warm_s, "startup_ms": 1e3 * (cold_s - cold_n / fps)}


def speed(files, model, particles, seconds, backends=("opencl", "numpy"), kinds=("aam-pf", "ac", "ac-aam"), pf_options=None,
          *, n_frames):
    """Whole-tracker frame rates (:func:`cold_and_warm`) per tracker, particle count and backend,
    with the share of the warm time in the kernel (``score``; ``edge_search`` for ac, ac-aam)."""
    rows, data = [], []
    for kind in kinds:
      for n in particles:
        for bname in backends:
            be = Timed(get_backend(bname))
            extra = (pf_options or {}) if kind == "aam-pf" else {}

            def reset(be=be):
                be.score_s = 0.0
            r = cold_and_warm(lambda: make_tracker(kind, model, be.backend, n, **extra), files, model.n_points, n_frames,
                              seconds, reset)
            label = kind + "".join(f" {k}={v}" for k, v in (pf_options or {}).items() if kind == "aam-pf")
            share = be.score_s / r["seconds"]  # the warm passes' (the cold pass's where it is the only one)
            startup = "" if r["startup_ms"] is None else f"{r['startup_ms']:.0f}"
            data.append({"tracker": label, "particles": n, "backend": bname, **r, "kernel_share": share})
            rows.append([label, n, bname, r["frames"], f"{r['fps']:.2f}", f"{r['cold_fps']:.2f}", startup, f"{100 * share:.0f}%"])
        f = {d["backend"]: d["fps"] for d in data if d["particles"] == n and d["tracker"] == kind}
        if "opencl" in f and "numpy" in f:
            rows.append([kind, n, "opencl / numpy", "", f"{f['opencl'] / f['numpy']:.1f}x", "", "", ""])
    return rows, data


class Profile:
    """Exclusive wall time per label: methods of live objects are wrapped (no library change);
    time spent in a wrapped call nested inside another counts for the inner label only."""

    def __init__(self):
        self.seconds: dict = {}
        self._stack: list = []

    def wrap(self, obj, method: str, label: str) -> None:
        inner = getattr(obj, method)

        def timed(*a, **k):
            t = time.perf_counter()
            self._stack.append(0.0)
            try:
                return inner(*a, **k)
            finally:
                dt = time.perf_counter() - t
                child = self._stack.pop()
                self.seconds[label] = self.seconds.get(label, 0.0) + dt - child
                if self._stack:
                    self._stack[-1] += dt

        setattr(obj, method, timed)

    def timed_iter(self, it, label: str):
        """``it``, with the time of each ``next`` counted under ``label``."""
        while True:
            t = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                return
            finally:
                self.seconds[label] = self.seconds.get(label, 0.0) + time.perf_counter() - t
            yield item


def profile(files, model, seconds, n_frames, n_particles=None):
    """One table per tracker: ms per frame and share for decode, prediction (the AAM update of
    eq. 14), noise, score, weights and resampling, the estimate, the refinement, output and
    the rest; OpenCL, 1000 particles (ac and ac-aam: 500). Of warm passes (as
    :func:`cold_and_warm`: a first pass builds the programs, unprofiled; its extra time is the
    start-up row)."""
    from aamtrack import particles

    rows, data = [], []
    for kind, n in (("aam-pf", n_particles or 1000), ("ac", n_particles or 500), ("ac-aam", n_particles or 500)):
        prof = Profile()
        be = get_backend("opencl")
        cold_n, cold_s = one_pass(make_tracker(kind, model, be, n), files, model.n_points, seconds)
        for obj, method, label in ((be, "score", "score"), (be, "edge_search", "edge search"), (be, "upload", "upload"),
                                   (be, "upload_edges", "upload")):
            prof.wrap(obj, method, label)
        prof.wrap(particles, "resample", "weights and resampling")  # the trackers call it through the module
        frames = total = 0
        while total < seconds or frames == 0:
            tr = make_tracker(kind, model, be, n)
            pf_tr = tr if kind == "aam-pf" else None
            ac_tr = tr if kind == "ac" else getattr(tr, "ac", None)
            if pf_tr is not None:
                prof.wrap(pf_tr, "_predict", "prediction (eq. 14)")
                prof.wrap(pf_tr, "_noise", "noise")
                prof.wrap(pf_tr, "_recover", "recovery updates")
                prof.wrap(pf_tr, "_weights", "weights and resampling")
                prof.wrap(pf_tr, "_estimate", "estimate")
                prof.wrap(pf_tr, "_estimate_fits", "estimate")
                prof.wrap(pf_tr.fitter, "fit", "refinement / AAM search")
            if ac_tr is not None:
                prof.wrap(ac_tr, "_result", "estimate")
                for method in ("edge_map", "oriented_edge_map"):
                    prof.wrap(ac_tr.edge_mapper, method, "edge map")
            if hasattr(tr, "detector"):  # the re-detection and local searches while occluded (made on first use)
                prof.wrap(tr.detector, "detect", "re-detection, local search")
            if kind == "ac-aam":
                prof.wrap(tr.fitter, "fit_from_shape", "refinement / AAM search")

            def timed_frames(it):
                return prof.timed_iter(it, "decode")
            fr, dt = one_pass(tr, files, model.n_points, seconds, frames=timed_frames,
                              on_writer=lambda w: prof.wrap(w, "write", "output"))
            frames, total = frames + fr, total + dt
            if fr < n_frames:
                break
        rest = total - sum(prof.seconds.values())
        items = sorted(prof.seconds.items(), key=lambda kv: -kv[1]) + [("everything else", rest)]
        for label, sec in items:
            rows.append([kind, label, f"{1e3 * sec / frames:.2f}", f"{100 * sec / total:.0f}%"])
        rows.append([kind, "whole frame", f"{1e3 * total / frames:.2f}", f"{frames / total:.1f} fps"])
        startup = 1e3 * (cold_s - cold_n * total / frames)
        rows.append([kind, "start-up (the first pass's extra time)", f"{startup:.0f} ms", ""])
        data.append({"tracker": kind, "particles": n, "frames": frames, "ms_per_frame": {k: 1e3 * v / frames for k, v in items},
                     "fps": frames / total, "startup_ms": startup})
    return rows, data


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed, 100 and 1000 particles")
    ap.add_argument("--seconds", type=float, default=20.0, help="time budget per speed measurement")
    ap.add_argument("--skip-quality", action="store_true")
    ap.add_argument("--profile", action="store_true", help="only the per-frame profile of each tracker")
    ap.add_argument("--particles", help="comma-separated particle counts of the speed table (default: 100,1000,10000; "
                    "--quick: 100,1000)")
    ap.add_argument("--trackers", default="aam-pf,ac,ac-aam", help="comma-separated trackers of the speed table")
    ap.add_argument("--backends", default="opencl,numpy", help="comma-separated backends of the speed table")
    ap.add_argument("--score-subset", type=int, default=1, help="aam-pf's hierarchical scoring: 1 in N pixels first")
    ap.add_argument("--rescore", type=float, default=None, help="aam-pf's fraction scored again on every pixel")
    args = ap.parse_args()
    pf_options = {"score_subset": args.score_subset} if args.score_subset > 1 else {}
    if args.rescore is not None:
        pf_options["rescore"] = args.rescore
    if args.profile:
        seq = synthetic.make_sequence()
        idx = seq.training_frames
        model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
        with tempfile.TemporaryDirectory() as d:
            rows, data = profile(seq.write(d), model, args.seconds, len(seq.frames),
                                 int(args.particles) if args.particles else None)
        print(f"where a frame's time goes (OpenCL; texture {model.n_pixels} pixels, {model.n_modes} modes; "
              f"exclusive times, nested calls counted once; warm passes, the first pass's extra time as start-up)")
        print(table(["tracker", "part", "ms per frame", "share"], rows))
        print("written:", write_json("tracking_profile", {"profile": data}))
        return
    out = {}
    seq = synthetic.make_sequence()
    idx = seq.training_frames
    model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
    if not args.skip_quality:
        hard = synthetic.make_hard_sequence()
        hmodel = train([hard.frames[i] for i in idx], [hard.landmarks[i] for i in idx], contour=hard.contour)
        seeds = (0,) if args.quick else (0, 1, 2)
        r1, d1 = quality(seq, model, "built-in", seeds, pf_options)
        r2, d2 = quality(hard, hmodel, "hard", seeds, pf_options)
        print(table(["sequence", "tracker", "seed", "median err", "ok before", "ok outside", "ok after", "occ precision", "occ recall", "fps"], r1 + r2))
        out["quality"] = d1 + d2
    with tempfile.TemporaryDirectory() as d:
        files = seq.write(d)
        counts = tuple(int(x) for x in args.particles.split(",")) if args.particles else (100, 1000) if args.quick else (100, 1000, 10000)
        rows, data = speed(files, model, counts, args.seconds, tuple(args.backends.split(",")), tuple(args.trackers.split(",")),
                           pf_options, n_frames=len(seq.frames))
    print()
    print(f"whole tracker, frame decode to CSV row; texture {model.n_pixels} pixels, {model.n_modes} modes; fps of "
          f"warm passes of the {len(seq.frames)}-frame sequence (the first pass's fps and extra time beside); kernel time: "
          f"score (aam-pf) or edge_search (ac, ac-aam), of the warm passes")
    print(table(["tracker", "particles", "backend", "frames", "fps", "first pass, fps", "start-up, ms", "time in kernel"], rows))
    out["speed"] = data
    print("written:", write_json("tracking", out))


if __name__ == "__main__":
    main()
