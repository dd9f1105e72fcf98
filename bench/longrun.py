"""Long-run benchmark: the particle filter over the built-in sequence looped (default 10,000
frames), CSV written row by row, with the process's resident memory sampled as it goes: it must
stay flat. Not run by CI.

    python bench/longrun.py [--frames 10000] [--particles 1000] [--backend opencl]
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
from aamtrack.output import TrackWriter  # noqa: E402
from aamtrack.trackers import AAMParticleFilter, PFOptions  # noqa: E402
from aamtrack.training import train  # noqa: E402


def rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--backend", default="opencl")
    args = ap.parse_args()
    seq = synthetic.make_sequence()
    idx = seq.training_frames
    model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
    frames = seq.frames.astype(np.float32)
    # Loop forwards then backwards so that the motion stays continuous at the seams.
    order = np.concatenate([np.arange(len(frames)), np.arange(len(frames) - 2, 0, -1)])

    def looped():
        for t in range(args.frames):
            yield frames[order[t % len(order)]]

    tracker = AAMParticleFilter(model, get_backend(args.backend), PFOptions(n_particles=args.particles, seed=0))
    samples, errs = [], []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        writer = TrackWriter(Path(d) / "long.csv", model.n_points)
        for res in tracker.track(looped(), seq.landmarks[0]):
            writer.write(res.index, res.occluded, res.shape)
            truth = seq.landmarks[order[res.index % len(order)]]
            errs.append(float(np.sqrt(np.mean(np.sum((res.shape - truth) ** 2, axis=1)))))
            if res.index % 500 == 0 or res.index == args.frames - 1:
                samples.append((res.index, rss_mib(), time.perf_counter() - t0))
        writer.commit()
    rows = [[i, f"{m:.1f}", f"{t:.0f}"] for i, m, t in samples]
    print(table(["frame", "RSS MiB", "elapsed s"], rows))
    first = [m for i, m, _ in samples if i >= 500]
    growth = (first[-1] - first[0]) if len(first) > 1 else 0.0
    errs = np.array(errs) / float(np.mean([np.sqrt(np.ptp(s[:, 0]) * np.ptp(s[:, 1])) for s in seq.landmarks]))
    print(f"{args.frames} frames, {args.particles} particles, {args.frames / (time.perf_counter() - t0):.1f} fps; "
          f"RSS from frame 500 to the end: {first[0]:.1f} -> {first[-1]:.1f} MiB ({growth:+.1f} MiB); "
          f"normalised error below 0.05 on {np.mean(errs < 0.05):.3f} of the frames")
    print("written:", write_json("longrun", {"samples": samples, "growth_mib": growth, "frames": args.frames,
                                              "particles": args.particles, "tracked_fraction": float(np.mean(errs < 0.05))}))


if __name__ == "__main__":
    main()
