"""Writing outputs safely: to a temporary file beside the target, renamed only when complete."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import InputError


def check_writable(path, force: bool = True) -> Path:
    """Check that ``path`` can be written (its folder exists; it exists only if ``force``)."""
    p = Path(path)
    if p.exists() and p.is_dir():
        raise InputError(f"{p}: is a directory")
    if p.exists() and not force:
        raise InputError(f"{p}: exists; pass --force to overwrite it")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{p}: folder {parent} does not exist")
    return p


def temporary_path(path) -> Path:
    """A fresh temporary path in the same folder as ``path`` with the same suffix."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".part{p.suffix}", dir=p.parent if str(p.parent) else ".")
    os.close(fd)
    return Path(tmp)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    p = check_writable(path)
    tmp = temporary_path(p)
    try:
        with open(tmp, "w", newline="\n") as fh:
            fh.write(text)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class TrackWriter:
    """Writes ``TRACK.csv`` row by row to a temporary file; renamed into place when complete.

    Header: ``frame,occluded,x0,y0,...,x{n-1},y{n-1}``; coordinates are 0-based pixels; they are
    empty on frames without an estimate. If the run stops early, :meth:`abandon` keeps the rows
    written so far in ``<stem>.incomplete.csv`` beside the target and returns that path.
    """

    def __init__(self, path, n_points: int, force: bool = True):
        self.path = check_writable(path, force=force)
        self.n_points = int(n_points)
        self.tmp = temporary_path(self.path)
        self.fh = open(self.tmp, "w", newline="\n")
        cols = ",".join(f"x{i},y{i}" for i in range(self.n_points))
        self.fh.write(f"frame,occluded,{cols}\n")
        self.rows = 0

    def write(self, index: int, occluded: bool, shape) -> None:
        import numpy as np

        if shape is None:
            coords = "," * (2 * self.n_points - 1)
        else:
            s = np.asarray(shape, dtype=np.float64)
            if s.shape != (self.n_points, 2) or not np.all(np.isfinite(s)):
                coords = "," * (2 * self.n_points - 1)
            else:
                coords = ",".join(f"{v:.3f}" for v in s.ravel())
        self.fh.write(f"{index},{int(bool(occluded))},{coords}\n")
        self.rows += 1

    def commit(self) -> Path:
        self.fh.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abandon(self) -> Path:
        self.fh.close()
        target = self.path.with_name(self.path.stem + ".incomplete" + self.path.suffix)
        os.replace(self.tmp, target)
        return target


def read_track(path):
    """Read a track CSV: returns ``frames (T,) int``, ``occluded (T,) bool``, ``shapes (T, n, 2)`` (NaN where empty)."""
    import numpy as np

    p = Path(path)
    with open(p) as fh:
        header = fh.readline().strip().split(",")
        if header[:2] != ["frame", "occluded"]:
            raise InputError(f"{p}: not a track CSV (header {header[:2]})")
        n = (len(header) - 2) // 2
        frames, occ, shapes = [], [], []
        for line in fh:
            cells = line.rstrip("\n").split(",")
            frames.append(int(cells[0]))
            occ.append(cells[1] == "1")
            vals = [float(v) if v != "" else np.nan for v in cells[2:]]
            shapes.append(np.array(vals).reshape(n, 2))
    return np.array(frames), np.array(occ, dtype=bool), np.array(shapes).reshape(len(frames), n, 2)
