"""The README's pictures, drawn again from the current code: the demo's figure and error plot
(``docs/demo-figure.jpg``, at half size, and ``docs/demo-errors.png``, from ``aamtrack demo``)
and the annotation page's screenshots (``docs/annotate-*.png``, from the browser tests, which
need Debian's ``chromium`` and ``chromium-driver``). ``tests/test_demo.py`` fails where the
demo's figure layout no longer matches the picture in ``docs/``.

    python bench/pictures.py [--skip-browser]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

from aamtrack.demo import run_demo

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
#: the README's figure is the demo's at this fraction of its size
FIGURE_SCALE = 0.5


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skip-browser", action="store_true", help="leave the annotation page's screenshots as they are")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run_demo(Path(tmp) / "demo", quiet=True)
        fig = cv2.imread(str(Path(tmp) / "demo" / "figure.png"))
        size = (int(fig.shape[1] * FIGURE_SCALE), int(fig.shape[0] * FIGURE_SCALE))
        cv2.imwrite(str(DOCS / "demo-figure.jpg"), cv2.resize(fig, size, interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 88])
        plot = cv2.imread(str(Path(tmp) / "demo" / "errors.png"))
        cv2.imwrite(str(DOCS / "demo-errors.png"), plot)
    print("written:", DOCS / "demo-figure.jpg", DOCS / "demo-errors.png")
    if not args.skip_browser:
        env = {**os.environ, "AAMTRACK_SCREENSHOTS": str(DOCS)}
        tests = ["tests/test_annotate.py::test_place_drag_reload_in_the_browser",
                 "tests/test_annotate.py::test_a_proposal_on_a_fourth_frame"]
        rc = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests], cwd=ROOT, env=env)
        if rc:
            raise SystemExit(f"the browser tests failed (exit {rc}); the screenshots may be stale")
        print("written:", DOCS / "annotate-partial.png", DOCS / "annotate-proposal.png")


if __name__ == "__main__":
    main()
