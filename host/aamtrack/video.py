"""Reading frames: a video file OpenCV can decode, or a directory of images sorted by name.

Frames come out as grey ``(rows, cols) float32`` (colour converted once, 16-bit scaled to
0..255). Frame counts that containers report can be wrong, so frames are counted as read.
A reader thread decodes a few frames ahead of the caller (:data:`READ_AHEAD`): OpenCV's
decoding and colour conversion release the GIL, so the next frame is decoded while the tracker
works on this one.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .checks import as_frame
from .errors import InputError

log = logging.getLogger(__name__)

#: Frames a :class:`FrameSource` decodes ahead of its caller in a reader thread (0: every frame
#: decoded in the calling thread when it is asked for). Two keep the reader busy while the
#: caller works and hold little memory (a 4K frame is 33 MB as float32).
READ_AHEAD = 2

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".webp", ".jp2", ".exr", ".hdr"}


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


@contextmanager
def opencv_path(path) -> Iterator[str]:
    """A name OpenCV can take for ``path``: the path itself where it is valid UTF-8, else (a
    Linux file name in another encoding, which OpenCV's bindings crash the process on) a
    symbolic link to it under an ASCII name in a temporary folder, removed on exit. Writing
    through the link creates the file at ``path``."""
    name = os.fspath(path)
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        suffix = Path(name).suffix
        suffix = suffix if suffix.isascii() and suffix.isprintable() else ""
        with tempfile.TemporaryDirectory(prefix="aamtrack-") as folder:
            link = os.path.join(folder, "media" + suffix)
            os.symlink(os.path.abspath(name), link)
            yield link
        return
    yield name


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
    with opencv_path(p) as name:
        # any bit depth and colour, turned as its EXIF orientation says (as viewers, and so the
        # tools landmarks are placed with, show it; IMREAD_UNCHANGED would ignore it)
        img = cv2.imread(name, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if img is None:
        raise InputError(f"{p}: not an image OpenCV can read")
    return as_frame(img, name=str(p))


@dataclass
class FrameSource:
    """Frames of a video file or an image directory; iterate for ``(index, frame)`` pairs.

    ``reported_count`` is the container's frame count (may be wrong or 0); after iteration
    ``n_read`` is the number of frames actually read and ``stopped_early`` says whether reading
    ended before the reported count (a corrupt or truncated file). ``read_ahead`` frames are
    decoded ahead by a reader thread (0: none); the frames, their order and the errors are the
    same either way.
    """

    path: Path
    files: list | None = None
    reported_count: int = 0
    fps: float = 25.0
    n_read: int = 0
    stopped_early: bool = False
    #: frames decoded ahead in a reader thread (see :data:`READ_AHEAD`)
    read_ahead: int = READ_AHEAD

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
        with opencv_path(p) as name:
            cap = cv2.VideoCapture(name)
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
        frames = self._decode() if self.read_ahead <= 0 else read_ahead(self._decode(), self.read_ahead)
        try:
            for i, frame in frames:
                size = self._check_size(frame, size, i)
                self.n_read += 1
                yield i, frame
        finally:
            frames.close()  # a caller that stops early stops the reader now, not when collected
        if self.files is None and self.reported_count and self.n_read < self.reported_count:
            self.stopped_early = True
            log.warning("%s: reading stopped after %d of %d frames (corrupt or truncated file)", self.path, self.n_read, self.reported_count)

    def _decode(self) -> Iterator[tuple[int, np.ndarray]]:
        """``(index, frame)`` in order, as decoded (unchecked sizes; an unreadable image file
        raises :class:`InputError` at its place)."""
        if self.files is not None:
            for i, f in enumerate(self.files):
                yield i, read_image(f)
            return
        with opencv_path(self.path) as name:
            cap = cv2.VideoCapture(name)
            try:
                i = 0
                while True:
                    ok, img = cap.read()
                    if not ok or img is None:
                        break
                    yield i, as_frame(img, name=f"{self.path} frame {i}")
                    i += 1
            finally:
                cap.release()

    def _check_size(self, frame, size, i):
        if size is not None and frame.shape != size:
            raise InputError(f"{self.path}: frame {i} is {frame.shape[1]} x {frame.shape[0]}, earlier frames are {size[1]} x {size[0]}")
        return frame.shape


_END = object()


def read_ahead(items: Iterator, depth: int = READ_AHEAD) -> Iterator:
    """The items of ``items``, produced by a reader thread at most ``depth`` ahead of the caller.

    An exception raised by ``items`` is raised to the caller at its place in the sequence
    (after the items before it). Closing the returned iterator early (a ``break``, an
    exception, Ctrl-C in the caller) stops the thread, closes ``items`` in that thread (a video
    capture is released where it was used) and waits for it, so no reader outlives its
    iterator.
    """
    q: queue.Queue = queue.Queue(maxsize=max(int(depth), 1))
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((_END, None))
        except BaseException as e:  # handed to the caller, raised there
            put((_END, e))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    reader = threading.Thread(target=work, name="aamtrack-frame-reader", daemon=True)
    reader.start()
    try:
        while True:
            item, error = q.get()
            if item is _END:
                if error is not None:
                    raise error
                return
            yield item
    finally:
        stop.set()
        reader.join()
