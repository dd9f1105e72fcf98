"""``aamtrack demo``: the paper's experiment on the built-in synthetic sequence.

Makes the sequence and writes it to disk as real files, trains the AAM on 6 of its frames, runs
the trackers through the same code path as ``aamtrack track`` (video decoded from disk, CSV
written row by row), and writes into the output folder: each tracker's CSV and overlay video, a
figure in the layout of the paper's Figs. 1, 3 and 4, a plot of the per-frame normalised error
with the occluded frames shaded, ``report.md`` and ``summary.json``. Prints the table and paths.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import render, synthetic
from .backends import Backend, get_backend
from .evaluation import score_track
from .landmarks import read_pts
from .modelfile import load_model, save_model
from .output import TrackWriter, atomic_write_text, read_track
from .progress import Progress
from .trackers import TRACKER_OPTIONS, make_tracker
from .training import train
from .video import FrameSource, read_image

DEMO_TRACKERS = ("aam", "ac-aam", "aam-pf")
#: The frames the paper's Figs. 1, 3 and 4 show (1-based, as printed there).
FIGURE_FRAMES = (1, 23, 54, 62, 67, 115)
COLUMNS = [("median_error", "median error"), ("tracked_before", "ok before occlusion"), ("tracked_outside", "ok outside occlusion"),
           ("tracked_after", "ok from 5 after"), ("estimated_fraction", "frames with estimate"),
           ("occlusion_precision", "occlusion precision"), ("occlusion_recall", "occlusion recall"), ("fps", "fps")]


def format_table(rows: dict) -> str:
    head = "| tracker | " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|---" * (len(COLUMNS) + 1) + "|"
    lines = [head, sep]
    for name, r in rows.items():
        cells = []
        for k, _ in COLUMNS:
            v = r[k]
            cells.append("-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.1f}" if k == "fps" else f"{v:.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: Particles of the quick demo (the tests'); the full demo uses each tracker's default.
QUICK_PARTICLES = {"aam-pf": 300, "ac-aam": 200, "ac": 200}


#: The trackers whose paper mode differs from their defaults (``aam`` is the paper's already).
PAPER_TRACKERS = ("ac-aam", "aam-pf")


def demo_runs(trackers=DEMO_TRACKERS, paper: bool = False) -> list[tuple[str, str, bool]]:
    """``(label, tracker, paper)`` of each run: the trackers with their defaults and, with
    ``paper``, those of :data:`PAPER_TRACKERS` among them again as the paper wrote them
    (``"aam-pf --paper"``)."""
    runs = [(name, name, False) for name in trackers]
    if paper:
        runs += [(f"{name} --paper", name, True) for name in trackers if name in PAPER_TRACKERS]
    return runs


def file_stem(label: str) -> str:
    """``"aam-pf --paper"`` -> ``"aam-pf-paper"``: a run's name in its files."""
    return label.replace(" --", "-")


def run_demo(out="aamtrack-demo", quick: bool = False, seed: int = 0, backend: str = "auto", device=None,
             quiet: bool = False, show_progress=None, trackers=DEMO_TRACKERS, paper: bool = False) -> dict:
    """Run the demo into folder ``out``; returns the per-run summaries, by label (the tracker's
    name; with ``paper``, also ``"<name> --paper"`` for the paper's ac-aam and aam-pf, see
    :func:`demo_runs`). ``backend``: a :class:`~aamtrack.backends.Backend`, or its name (with
    ``device``) for ``get_backend``."""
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
    be = backend if isinstance(backend, Backend) else get_backend(backend, device=device)
    results, shapes_by, occ_by, errors_by, contours_by = {}, {}, {}, {}, {}
    paths = {"model": str(out / "model.npz"), "sequence": files["video"]}
    runs = demo_runs(trackers, paper)
    for label, name, paper_mode in runs:
        opts = {}
        if name in TRACKER_OPTIONS:  # the options' defaults, fewer particles when quick
            opts = dict(seed=seed, **({"n_particles": QUICK_PARTICLES[name]} if quick else {}))
        tracker = make_tracker(name, model, be, paper=paper_mode, **opts)
        source = FrameSource.open(files["video"])
        csv = out / f"track_{file_stem(label)}.csv"
        writer = TrackWriter(csv, model.n_points)
        video = render.OverlayWriter(out / f"overlay_{file_stem(label)}.mp4", fps=source.fps)
        bar = Progress(f"{label:>7}", source.reported_count, enabled=False if quiet else show_progress)
        colour = render.COLOURS.get(label, render.COLOURS.get(name, render.GREEN))
        t0 = time.perf_counter()
        contours = []
        for frame, res in tracker.track_with_frames(source, init):
            writer.write(res.index, res.occluded, res.shape)
            contours.append(res.info.get("contour"))
            video.write(render.annotate(frame, res.index, res.shape, res.occluded, colour, model.contour.closed,
                                        contours[-1], title=label))
            bar.update(res.index + 1)
        dt = time.perf_counter() - t0
        bar.close()
        writer.commit()
        video.commit()
        _, occ, shapes = read_track(csv)
        sc = score_track(shapes, occ, seq.landmarks, seq.occluded())
        s = sc.summary()
        s["fps"] = len(shapes) / dt
        results[label] = s
        shapes_by[label] = [None if not np.all(np.isfinite(x)) else x for x in shapes]
        occ_by[label] = occ
        errors_by[label] = sc.errors
        contours_by[label] = contours if any(c is not None for c in contours) else None
        paths[f"track_{file_stem(label)}"] = str(csv)
        paths[f"overlay_{file_stem(label)}"] = str(video.path)
    idx = [f - 1 for f in FIGURE_FRAMES]
    fig = render.figure_grid([label for label, _, _ in runs], seq.frames, idx, shapes_by, occ_by, model.contour.closed,
                             contours_by)
    paths["figure"] = str(render.write_image(out / "figure.png", fig))
    plot = render.error_plot(errors_by, seq.occluded(), y_max=1.0, log_from=1e-3, ylabel="normalised error (log scale)")
    paths["error_plot"] = str(render.write_image(out / "errors.png", plot))
    table = format_table(results)
    occ_frames = np.flatnonzero(seq.occluded())
    report = [
        "# aamtrack demo", "",
        f"Built-in synthetic head-and-shoulders sequence: {seq.n_frames} frames, 14 outline points, an occluder crossing it; "
        f"truly occluded (fraction > 0.25): frames {occ_frames[0] + 1}-{occ_frames[-1] + 1} (1-based). "
        f"AAM trained on 6 frames ({', '.join(str(t + 1) for t in seq.training_frames)}): {model.n_pixels} texture pixels, "
        f"{model.n_modes} modes. Backend: {be.name}.", "",
        "Normalised error: RMS point error over the square root of the ground-truth bounding-box area; "
        "a frame is tracked ('ok') when it is below 0.05.", "",
        table, "",
    ]
    if paper:
        report += ["Rows marked --paper: the tracker exactly as Hoffmann, Herbst and Hunter (2007) wrote it "
                   "(`--paper`); the others: its defaults, with the additions listed in docs/paper.md.", ""]
    report += ["![figure](figure.png)", "", "![errors](errors.png)", ""]
    atomic_write_text(out / "report.md", "\n".join(report))
    paths["report"] = str(out / "report.md")
    atomic_write_text(out / "summary.json", json.dumps({"trackers": results, "paths": paths}, indent=2, default=float))
    if not quiet:
        print(f"backend: {be.name}; {seq.n_frames} frames, truly occluded frames {occ_frames[0] + 1}-{occ_frames[-1] + 1}")
        print(table)
        for k, v in paths.items():
            print(f"  {k:16s} {v}")
    return results
