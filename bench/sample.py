"""Sample benchmark: the whole ``sample`` call (upload, kernel, copies back, texture order) of
``aam_sample_runs`` (triangle runs, CPU devices) on the device's queue and on the host-thread
queue (PoCL's single-threaded device beside its threaded one, where the backend has it), and
of ``aam_sample`` (one work-group per shape), side by side on one backend: the shapes of a
single fit (1, 4 and 36 at once) up to those of training or a particle set (1000). Between
calls the host does 0.3 ms of NumPy work, as a search does: a queue is timed as a search meets
it, not warm from the call before. Where the two queues cross is
``aamtrack.backends.opencl.SMALL_LAUNCH_SAMPLES``. Not run by CI.

    python bench/sample.py [--pixels 5000] [--seconds 1]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402

from aamtrack.backends.opencl import SMALL_LAUNCH_SAMPLES, OpenCLBackend, choose_variant  # noqa: E402
from aamtrack.backends.tuning import time_interleaved  # noqa: E402
from aamtrack.microbench.kernels import make_frame, make_particles, make_tables  # noqa: E402

SIZES = (1, 4, 16, 36, 100, 400, 1000)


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
    busy = np.random.default_rng(1).random((4, 5000))

    def host_work():
        t_end = time.perf_counter() + 3e-4
        while time.perf_counter() < t_end:
            busy.sum()

    def timed(handle, queue):
        def call():
            be.queue_for = lambda samples: queue
            host_work()
            t0 = time.perf_counter()
            be.sample(handle, frame, shapes)
            return time.perf_counter() - t0
        return call

    calls = {"runs, device queue": (runs_handle, be.queue), "group, device queue": (group_handle, be.queue)}
    if be.small_queue is not be.queue:
        calls["runs, host-thread queue"] = (runs_handle, be.small_queue)
    rows, data = [], []
    for n in SIZES:
        shapes = make_particles(ref, n, w, h, 1, rng)[0].astype(np.float32)
        spent = {k: [] for k in calls}
        fns = {k: (lambda k=k, f=timed(*v): spent[k].append(f())) for k, v in calls.items()}
        time_interleaved(fns, seconds=args.seconds)
        t = {k: float(np.median(v)) for k, v in spent.items()}
        data.append({"shapes": n, "pixels": tables.n_pixels, **{k: 1e3 * v for k, v in t.items()}})
        rows.append([n, n * tables.n_pixels, *(f"{1e3 * t[k]:.3f}" for k in calls)])
    print(f"{be.device.name} ({be.device.platform.version}); whole sample call after 0.3 ms of host work, "
          f"medians of interleaved calls; the backend's threshold: {SMALL_LAUNCH_SAMPLES} samples")
    print(table(["shapes", "samples", *(f"{k} ms" for k in calls)], rows))
    print("written:", write_json("sample", {"device": be.device.name, "rows": data}))


if __name__ == "__main__":
    main()
