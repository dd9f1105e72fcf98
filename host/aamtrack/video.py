"""Reading frames: a video file OpenCV can decode, or a directory of images sorted by name.

Frames come out as grey ``(rows, cols) float32`` (colour converted once, 16-bit scaled to
0..255). Frame counts that containers report can be wrong, so frames are counted as read.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .checks import as_frame
from .errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".webp", ".jp2", ".exr", ".hdr"}


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def image_files(folder) -> list[Path]:
    """The image files of a folder (by suffix, see :data:`IMAGE_SUFFIXES`), in natural order
    (``frame2`` before ``frame10``)."""
    return sorted((f for f in Path(folder).iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)


def read_image(path) -> np.ndarray:
    """Read one image file as a grey ``float32`` frame; :class:`InputError` if it cannot be read."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        raise InputError(f"{p}: is a directory, not an image")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{p}: not an image OpenCV can read")
    return as_frame(img, name=str(p))


@dataclass
class FrameSource:
    """Frames of a video file or an image directory; iterate for ``(index, frame)`` pairs.

    ``reported_count`` is the container's frame count (may be wrong or 0); after iteration
    ``n_read`` is the number of frames actually read and ``stopped_early`` says whether reading
    ended before the reported count (a corrupt or truncated file).
    """

    path: Path
    files: list | None = None
    reported_count: int = 0
    fps: float = 25.0
    n_read: int = 0
    stopped_early: bool = False

    @classmethod
    def open(cls, path) -> "FrameSource":
        p = Path(path)
        if not p.exists():
            raise InputError(f"{p}: no such file or directory")
        if p.is_dir():
            files = image_files(p)
            if not files:
                raise InputError(f"{p}: the directory holds no image files")
            return cls(p, files, len(files))
        cap = cv2.VideoCapture(str(p))
        ok = cap.isOpened()
        if ok:
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0) or 25.0
            ok, _ = cap.read()
        cap.release()
        if not ok:
            raise InputError(f"{p}: not a video OpenCV can read (or it has no frames)")
        return cls(p, None, max(count, 0), fps if 0 < fps < 1000 else 25.0)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        self.n_read = 0
        self.stopped_early = False
        size = None
        if self.files is not None:
            for i, f in enumerate(self.files):
                frame = read_image(f)
                size = self._check_size(frame, size, i)
                self.n_read += 1
                yield i, frame
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, img = cap.read()
                if not ok or img is None:
                    break
                frame = as_frame(img, name=f"{self.path} frame {i}")
                size = self._check_size(frame, size, i)
                self.n_read += 1
                yield i, frame
                i += 1
        finally:
            cap.release()
        if self.reported_count and self.n_read < self.reported_count:
            self.stopped_early = True
            log.warning("%s: reading stopped after %d of %d frames (corrupt or truncated file)", self.path, self.n_read, self.reported_count)

    def _check_size(self, frame, size, i):
        if size is not None and frame.shape != size:
            raise InputError(f"{self.path}: frame {i} is {frame.shape[1]} x {frame.shape[0]}, earlier frames are {size[1]} x {size[0]}")
        return frame.shape
