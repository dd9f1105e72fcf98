"""The paper's trackers on the built-in sequence, with and without each addition the defaults
make to them.

``--paper`` gives each tracker as Hoffmann, Herbst and Hunter (2007) wrote it
(``aamtrack.trackers.PAPER_OPTIONS``, docs/paper.md). Three of the defaults' additions decide
what happens where the paper is silent, and each has an option:

- ``ac-aam``: ``uniform_when_occluded`` (the contour particles weigh the same while the contour
  is occluded; the paper: eq. 12's weights on every frame);
- ``aam-pf``: ``uniform_when_bad`` (uniform weights when every particle fits badly; the paper:
  eq. 17's) and ``resume_early`` (eq. 14 resumed under the occlusion flag once the estimate fits;
  the paper: eq. 15's random walk until no more than half the particles fit badly).

For each sequence seed (the built-in sequence's noise, and the tracker's seed), this runs the
paper's tracker as written and with each addition switched on, and the defaults, and prints
tracked before / after the occlusion (error < 0.05, as ``aamtrack demo`` counts it), the
frames with an estimate, occlusion precision and recall, and the median error.

    python bench/paper.py [--seeds 0 1 2] [--particles N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import table, write_json  # noqa: E402

from aamtrack import synthetic  # noqa: E402
from aamtrack.backends import get_backend  # noqa: E402
from aamtrack.evaluation import score_track  # noqa: E402
from aamtrack.trackers import make_tracker  # noqa: E402
from aamtrack.training import train  # noqa: E402

#: (label, tracker, paper mode, options)
VARIANTS = (
    ("ac-aam --paper", "ac-aam", True, {}),
    ("ac-aam --paper + uniform_when_occluded", "ac-aam", True, {"uniform_when_occluded": True}),
    ("ac-aam (defaults)", "ac-aam", False, {}),
    ("ac-aam (defaults) - uniform_when_occluded", "ac-aam", False, {"uniform_when_occluded": False}),
    ("aam-pf --paper", "aam-pf", True, {}),
    ("aam-pf --paper + uniform_when_bad", "aam-pf", True, {"uniform_when_bad": True}),
    ("aam-pf --paper + resume_early", "aam-pf", True, {"resume_early": True}),
    ("aam-pf (defaults)", "aam-pf", False, {}),
    ("aam-pf (defaults) - uniform_when_bad", "aam-pf", False, {"uniform_when_bad": False}),
    ("aam-pf (defaults) - resume_early", "aam-pf", False, {"resume_early": False}),
    ("aam", "aam", True, {}),
)


def run(label, name, paper, options, seq, model, seed, particles, backend) -> dict:
    opts = dict(options)
    if name != "aam":
        opts.update(seed=seed, **({"n_particles": particles} if particles else {}))
    tracker = make_tracker(name, model, backend, paper=paper, **opts)
    res = list(tracker.track(seq.frames, seq.landmarks[0]))
    shapes = np.stack([r.shape if r.shape is not None else np.full_like(seq.landmarks[0], np.nan) for r in res])
    s = score_track(shapes, np.array([r.occluded for r in res]), seq.landmarks, seq.occluded()).summary()
    return {"label": label, "seed": seed, **s}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--particles", type=int, default=None, help="particles of both filters (default: theirs)")
    args = ap.parse_args()
    backend = get_backend("auto")
    results = []
    for seed in args.seeds:
        seq = synthetic.make_sequence(seed=seed)
        idx = seq.training_frames
        model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
        for label, name, paper, options in VARIANTS:
            results.append(run(label, name, paper, options, seq, model, seed, args.particles, backend))
            r = results[-1]
            print(f"seed {seed} {label}: after {r['tracked_after']:.2f} recall {r['occlusion_recall']:.2f}", flush=True)
    rows = []
    for label, *_ in VARIANTS:
        rs = [r for r in results if r["label"] == label]
        f = lambda k: " ".join("-" if not np.isfinite(r[k]) else f"{r[k]:.2f}" for r in rs)  # noqa: E731
        lost = sum(r["tracked_after"] < 0.5 for r in rs)
        rows.append([label, f("tracked_before"), f("tracked_after"), f"{lost}/{len(rs)}", f("estimated_fraction"),
                     f("occlusion_precision"), f("occlusion_recall"), f("median_error")])
    print(table(["run (seeds " + " ".join(map(str, args.seeds)) + ")", "ok before", "ok after", "lost after",
                 "estimated", "occl. precision", "occl. recall", "median error"], rows))
    print("written:", write_json("paper", {"results": results}))


if __name__ == "__main__":
    main()
