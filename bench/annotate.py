"""How much annotating the demo's video takes, with and without the page's proposals.

The built-in synthetic sequence (the demo's), 6 frames picked as ``aamtrack annotate`` picks them,
a frame with the object more than 10% hidden dropped and replaced (as a user would); the first
three frames are annotated by hand (14 clicks each, the ground truth standing in for the
person), then each other frame gets the page's proposal (a provisional model of the complete
frames, fitted from the nearest complete frame's shape) and every proposed point more than
``--tolerance`` of the object's size from the truth counts as one drag to correct it. Then each
of the 6 frames is proposed once more from the other 5, for the proposal's time.

    python bench/annotate.py [--tolerance 0.02]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from aamtrack import shapes as sh
from aamtrack import synthetic
from aamtrack.annotate import PROPOSAL_MIN_FRAMES, Annotation


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tolerance", type=float, default=0.02, help="a proposed point further off than this "
                    "fraction of the object's size is corrected (one drag)")
    args = ap.parse_args()
    seq = synthetic.make_sequence(seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        video = seq.write(Path(tmp) / "sequence")["video"]
        ann = Annotation.create(Path(tmp) / "frames", video, 6, n_points=14, contour="0-13:closed")
        for n in [n for n in ann.frames if seq.occluded_fraction[ann.frames[n]["index"]] > 0.1]:
            ann.drop_frame(n)
            print(f"dropped {n} (the object hidden)")
        for i in (44, 100, 20):
            if len(ann.frames) >= 6:
                break
            ann.add_frame(i)
        names = sorted(ann.frames, key=lambda n: ann.frames[n]["index"])
        print("frames:", ", ".join(names))
        clicks = 0
        for n in names[:PROPOSAL_MIN_FRAMES]:
            ann.set_points(n, seq.landmarks[ann.frames[n]["index"]].tolist())
            clicks += ann.n_points
        for n in names[PROPOSAL_MIN_FRAMES:]:
            truth = seq.landmarks[ann.frames[n]["index"]]
            p = ann.propose(n)
            pts = np.array(p["points"])
            off = np.sqrt(((pts - truth) ** 2).sum(axis=1))
            drags = int(np.sum(off > args.tolerance * sh.shape_size(truth)))
            clicks += drags
            print(f"{n}: proposal from {p['start']} ({p['how']}), error {sh.normalised_error(pts, truth):.4f}, "
                  f"{drags} of {ann.n_points} points to correct, {p['seconds']:.1f} s")
            ann.set_points(n, truth.tolist())
        # the proposal's time on each of the 6 frames, from a model of the other 5 (trained
        # anew for each, as the page does when the complete frames change)
        seconds = []
        for n in names:
            keep = ann.frames[n]["points"]
            ann.set_points(n, [None] * ann.n_points)
            seconds.append(ann.propose(n)["seconds"])
            ann.set_points(n, keep)
    print(f"6 frames: {6 * ann.n_points} clicks by hand; {clicks} with the proposals")
    print(f"a proposal from the other 5 frames, on each of the 6: median {np.median(seconds):.1f} s, "
          f"at most {max(seconds):.1f} s (training the provisional model included)")


if __name__ == "__main__":
    main()
