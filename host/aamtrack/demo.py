"""``aamtrack demo``: the paper's experiment on the built-in synthetic sequence.

Makes the sequence, writes it to disk as real files, trains the AAM on 6 of its frames, runs the
trackers through the same code path as ``aamtrack track`` and prints a table of errors, tracked
fractions and occlusion precision/recall.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import synthetic
from .backends import get_backend
from .evaluation import score_track
from .landmarks import read_pts
from .modelfile import load_model, save_model
from .output import TrackWriter, read_track
from .progress import Progress
from .trackers import TRACKERS, make_tracker
from .training import train
from .video import FrameSource, read_image

DEMO_TRACKERS = ("aam", "aam-pf")


def format_table(rows: dict) -> str:
    cols = [("median_error", "median err"), ("tracked_before", "ok before"), ("tracked_outside", "ok outside"),
            ("tracked_after", "ok after"), ("estimated_fraction", "estimated"), ("occlusion_precision", "occ prec"),
            ("occlusion_recall", "occ recall"), ("fps", "fps")]
    head = "| tracker | " + " | ".join(c[1] for c in cols) + " |"
    sep = "|---" * (len(cols) + 1) + "|"
    lines = [head, sep]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join("-" if np.isnan(r[k]) else f"{r[k]:.3f}" if k != "fps" else f"{r[k]:.1f}" for k, _ in cols) + " |")
    return "\n".join(lines)


def run_demo(out="aamtrack-demo", quick: bool = False, seed: int = 0, backend: str = "auto", device=None,
             quiet: bool = False, show_progress=None, trackers=DEMO_TRACKERS) -> dict:
    """Run the demo into folder ``out``; returns the per-tracker summaries."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seq = synthetic.make_sequence(seed=seed)
    files = seq.write(out / "sequence")
    images = [read_image(p) for p in files["images"]]
    lms = [read_pts(Path(p).with_suffix(".pts")) for p in files["images"]]
    model = train(images, lms, contour=files["contour"])
    save_model(model, out / "model.npz")
    model = load_model(out / "model.npz")
    init = read_pts(files["init"])
    be = get_backend(backend, device=device)
    results = {}
    for name in trackers:
        opts = {}
        if name == "aam-pf":
            from .trackers import PFOptions

            opts["options"] = PFOptions(n_particles=300 if quick else 1000, seed=seed)
        tracker = make_tracker(name, model, be, **opts)
        source = FrameSource.open(files["video"])
        csv = out / f"track_{name}.csv"
        writer = TrackWriter(csv, model.n_points)
        bar = Progress(f"{name:>7}", source.reported_count, enabled=False if quiet else show_progress)
        t0 = time.perf_counter()
        for res in tracker.track(iter(source), init):
            writer.write(res.index, res.occluded, res.shape)
            bar.update(res.index + 1)
        dt = time.perf_counter() - t0
        bar.close()
        writer.commit()
        _, occ, shapes = read_track(csv)
        s = score_track(shapes, occ, seq.landmarks, seq.occluded()).summary()
        s["fps"] = len(shapes) / dt
        s["csv"] = str(csv)
        results[name] = s
    table = format_table(results)
    (out / "summary.json").write_text(json.dumps(results, indent=2))
    if not quiet:
        print(f"backend: {be.name}; sequence: {seq.n_frames} frames, occluded (fraction > 0.25): "
              f"frames {np.flatnonzero(seq.occluded())[0]}-{np.flatnonzero(seq.occluded())[-1]}")
        print(table)
        print(f"outputs in {out}/")
    return results
