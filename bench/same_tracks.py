"""Do two versions of the package track the same? A fixed set of command-line tracks on three of
``bench/real.py``'s real-imagery sequences, written to a folder, and compared file by file with
another version's folder.

The tracks: film-crowd, street-fast and face-distractor with ``aam-pf`` at the defaults, at
``--particles 10000`` (film-crowd), ``--particles 300`` (street-fast), ``--refine 3``
(face-distractor) and ``--error robust`` (film-crowd); ``ac-aam`` at the defaults on all three
and at ``--particles 2000`` (film-crowd); ``aam`` on two; and each tracker with ``--paper`` on
film-crowd. A change that
only reorganises the code must leave every CSV the same byte for byte; where one differs the
comparison prints the largest point difference (pixels) and whether the occlusion flags agree.

    python bench/same_tracks.py --out DIR                 # write the tracks of this checkout
    python bench/same_tracks.py --out DIR --against OLD   # ... and compare them with OLD's

Run an older version's by putting its ``host/`` first on ``PYTHONPATH`` (a ``git worktree``
of it): ``PYTHONPATH=/tmp/old/host python bench/same_tracks.py --out /tmp/tracks-old``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from real import sequence  # noqa: E402

from aamtrack.cli import main as aamtrack  # noqa: E402
from aamtrack.output import read_track  # noqa: E402

#: (name, sequence, tracker, extra flags)
TRACKS = (
    ("film-crowd-aam-pf", "film-crowd", "aam-pf", ()),
    ("street-fast-aam-pf", "street-fast", "aam-pf", ()),
    ("face-distractor-aam-pf", "face-distractor", "aam-pf", ()),
    ("film-crowd-aam-pf-10000", "film-crowd", "aam-pf", ("--particles", "10000")),
    ("street-fast-aam-pf-300", "street-fast", "aam-pf", ("--particles", "300")),
    ("face-distractor-aam-pf-refine3", "face-distractor", "aam-pf", ("--refine", "3")),
    ("film-crowd-aam-pf-robust", "film-crowd", "aam-pf", ("--error", "robust")),
    ("film-crowd-ac-aam", "film-crowd", "ac-aam", ()),
    ("street-fast-ac-aam", "street-fast", "ac-aam", ()),
    ("face-distractor-ac-aam", "face-distractor", "ac-aam", ()),
    ("film-crowd-ac-aam-2000", "film-crowd", "ac-aam", ("--particles", "2000")),
    ("film-crowd-aam", "film-crowd", "aam", ()),
    ("street-fast-aam", "street-fast", "aam", ()),
    ("film-crowd-aam-pf-paper", "film-crowd", "aam-pf", ("--paper",)),
    ("film-crowd-ac-aam-paper", "film-crowd", "ac-aam", ("--paper",)),
    ("film-crowd-aam-paper", "film-crowd", "aam", ("--paper",)),
)


def write_tracks(out: Path, only=None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name, seq, tracker, extra in TRACKS:
        if only and name not in only:
            continue
        d = sequence(seq)
        argv = ["track", str(d / "sequence.avi"), "-m", str(d / "model.npz"), "--init", str(d / "init.pts"),
                "--tracker", tracker, "-o", str(out / f"{name}.csv"), "--force", "-q", *extra]
        if tracker != "aam":
            argv += ["--seed", "0"]
        t0 = time.perf_counter()
        rc = aamtrack(argv)
        print(f"{name}: exit {rc}, {time.perf_counter() - t0:.1f} s", flush=True)
        if rc != 0:
            raise SystemExit(f"{name} failed")


def compare(new: Path, old: Path) -> int:
    """Print one line per track; the number that differ."""
    differ = 0
    for name, *_ in TRACKS:
        a, b = new / f"{name}.csv", old / f"{name}.csv"
        if not (a.is_file() and b.is_file()):
            print(f"{name}: missing in {'new' if not a.is_file() else 'old'}")
            differ += 1
            continue
        if a.read_bytes() == b.read_bytes():
            print(f"{name}: the same byte for byte")
            continue
        differ += 1
        _, occ_a, pts_a = read_track(a)
        _, occ_b, pts_b = read_track(b)
        if pts_a.shape != pts_b.shape:
            print(f"{name}: DIFFERENT ({len(pts_a)} against {len(pts_b)} frames)")
            continue
        both = np.isfinite(pts_a) & np.isfinite(pts_b)
        worst = float(np.max(np.abs(pts_a[both] - pts_b[both]))) if both.any() else 0.0
        same_missing = bool(np.array_equal(np.isfinite(pts_a), np.isfinite(pts_b)))
        print(f"{name}: DIFFERENT, largest point difference {worst:.4g} px, occlusion flags "
              f"{'the same' if np.array_equal(occ_a, occ_b) else 'differ'}, estimates "
              f"{'on the same frames' if same_missing else 'on other frames'}")
    print(f"{len(TRACKS) - differ} of {len(TRACKS)} the same")
    return differ


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="folder for this version's CSVs")
    ap.add_argument("--against", type=Path, help="another version's folder to compare with")
    ap.add_argument("--only", nargs="+", help="track names to run (default: all)")
    ap.add_argument("--compare-only", action="store_true", help="compare the folders without tracking")
    args = ap.parse_args()
    if not args.compare_only:
        write_tracks(args.out, args.only)
    if args.against is not None:
        raise SystemExit(1 if compare(args.out, args.against) else 0)


if __name__ == "__main__":
    main()
