"""Many videos: total frames per second of a serial loop of ``aamtrack track`` against
``aamtrack batch`` with 1 and with 2 local workers, in one run, on the same 8 videos.

The videos are the real-imagery sequences of ``bench/real.py`` (480 x 360, 120 frames, drawn once
and cached; the six scenes, the first two twice, each with its own model), tracked with
``aam-pf`` at 1000 particles (``--particles``), seed 0, with default options otherwise. Every
configuration writes into a fresh folder and is timed from the command's start to its end, as a
user would time it (process start, model loads, OpenCL builds and the local cluster's start
included). The scheduler's own cost per task is measured beside it: a LocalCluster of the same
workers runs 400 empty tasks.

    python bench/batch.py [--particles 1000] [--videos 8] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402
from real import SCENES, sequence  # noqa: E402

AAMTRACK = [sys.executable, "-m", "aamtrack"]


def videos(n: int) -> list[Path]:
    names = list(SCENES)
    return [sequence(names[i % len(names)]) for i in range(n)]


def manifest(folders: list[Path], path: Path, particles: int) -> Path:
    """One row per video, each video copied beside the manifest under a name of its own (outputs
    are named by the video's stem, and a scene may be used twice)."""
    rows = ["video,init,model,tracker,particles,seed"]
    for i, d in enumerate(folders):
        video = path.parent / f"{i}-{d.name}.avi"
        shutil.copyfile(d / "sequence.avi", video)
        rows.append(f"{video},{d / 'init.pts'},{d / 'model.npz'},aam-pf,{particles},0")
    path.write_text("\n".join(rows) + "\n")
    return path


def frames_of(out: Path) -> int:
    return sum(len(p.read_text().splitlines()) - 1 for p in out.glob("*.csv") if p.name != "summary.csv")


def serial(m: Path, out: Path) -> float:
    out.mkdir()
    t0 = time.perf_counter()
    for line in m.read_text().splitlines()[1:]:
        video, init, model, tracker, particles, seed = line.split(",")
        subprocess.run([*AAMTRACK, "track", video, "-m", model, "--init", init, "--tracker", tracker,
                        "--particles", particles, "--seed", seed, "-o", str(out / (Path(video).stem + ".csv")), "-q"],
                       check=True)
    return time.perf_counter() - t0


def batch(m: Path, out: Path, workers: int) -> float:
    t0 = time.perf_counter()
    subprocess.run([*AAMTRACK, "batch", str(m), "-o", str(out), "--workers", str(workers), "-q"], check=True)
    return time.perf_counter() - t0


def scheduler_overhead(workers: int, n: int = 400) -> float:
    """Seconds per task of ``n`` empty tasks on a local cluster like the batch's."""
    from distributed import Client

    from aamtrack.batch import local_cluster

    cluster, _ = local_cluster(workers)
    try:
        with Client(cluster) as client:
            client.gather(client.map(abs, range(20), pure=False))  # warm
            t0 = time.perf_counter()
            client.gather(client.map(abs, range(n), pure=False))
            return (time.perf_counter() - t0) / n
    finally:
        cluster.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--videos", type=int, default=8)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    folders = videos(args.videos)
    work = Path(tempfile.mkdtemp(prefix="aamtrack-batch-bench-"))
    try:
        m = manifest(folders, work / "manifest.csv", args.particles)
        runs = [("serial loop of aamtrack track", lambda o: serial(m, o))]
        runs += [(f"aamtrack batch, {w} worker{'s' if w > 1 else ''}", lambda o, w=w: batch(m, o, w)) for w in args.workers]
        rows, out = [], {"particles": args.particles, "videos": args.videos, "runs": []}
        base = None
        for i, (label, fn) in enumerate(runs):
            o = work / f"out{i}"
            seconds = fn(o)
            frames = frames_of(o)
            fps = frames / seconds
            base = base or fps
            out["runs"].append({"run": label, "seconds": seconds, "frames": frames, "fps": fps})
            rows.append([label, frames, f"{seconds:.1f}", f"{fps:.1f}", f"{fps / base:.2f}x"])
            print(f"{label}: {frames} frames in {seconds:.1f} s", flush=True)
        per_video = out["runs"][0]["seconds"] / args.videos
        overhead = {w: scheduler_overhead(w) for w in args.workers}
        out.update(serial_seconds_per_video=per_video, scheduler_seconds_per_task=overhead)
        print(f"\n{args.videos} videos x 120 frames, aam-pf {args.particles} particles, in one run")
        print(table(["run", "frames", "seconds", "frames/s", "vs serial"], rows))
        print(f"\nserial cost per video (process start and model load included): {per_video:.2f} s; "
              "scheduler overhead per task: " + ", ".join(f"{1e3 * v:.2f} ms ({w} worker{'s' if w > 1 else ''})"
                                                         for w, v in overhead.items()))
        print("written:", write_json("batch", out))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
