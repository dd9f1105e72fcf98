"""Writing outputs safely: to a temporary file beside the target, renamed only when complete.

Every output (track CSV, model, overlay video, picture, landmark file) goes through
:class:`AtomicFile`: a temporary file in the target's folder, created with the permissions any
new file gets (``0666`` less the umask, as ``open`` gives), renamed onto the target when
complete and removed when not. A full disk is an :class:`~aamtrack.errors.OutputError` that
names the file being written.
"""

from __future__ import annotations

import errno
import os
import secrets
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError, OutputError, OutputExists

#: errno values that mean the disk (or the user's quota) is full
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def check_writable(path, force: bool = True) -> Path:
    """Check that ``path`` can be written (its folder exists; it exists only if ``force``)."""
    p = Path(path)
    if p.exists() and p.is_dir():
        raise InputError(f"{p}: is a directory")
    if p.exists() and not force:
        raise OutputExists(f"{p}: exists, and force is off")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{p}: folder {parent} does not exist")
    probe_folder(parent, p)
    return p


def probe_folder(folder, what=None) -> None:
    """Create and remove a file in ``folder``: a folder that cannot be written (read-only, not
    ours) is an :class:`InputError` naming ``what`` (default: the folder), found before any work."""
    import tempfile

    try:
        fd, name = tempfile.mkstemp(prefix=".aamtrack-probe-", dir=folder)
        os.close(fd)
        os.unlink(name)
    except OSError as e:
        raise InputError(f"{what or folder}: cannot write in {folder} ({e.strerror or e})") from None


@contextmanager
def reporting_disk_full(path):
    """Turn an ``OSError`` that says the disk is full into an :class:`OutputError` naming ``path``."""
    try:
        yield
    except OSError as e:
        if e.errno in DISK_FULL and not isinstance(e, OutputError):
            raise OutputError(f"{path}: the disk is full ({os.strerror(e.errno)}) while writing it; nothing was "
                              "written there, free some space and run again") from None
        raise


class AtomicFile:
    """A temporary file beside ``path`` that becomes ``path`` on :meth:`commit`.

    ``tmp`` is its path (``.<stem>.<random>.part<suffix>``, so that tools that go by the
    suffix, like OpenCV's writers, still see it); it exists, empty, from the start.
    :meth:`discard` removes it, :meth:`keep_as` renames it elsewhere.
    """

    def __init__(self, path, force: bool = True):
        self.path = check_writable(path, force=force)
        folder = self.path.parent if str(self.path.parent) else Path(".")
        with reporting_disk_full(self.path):
            while True:
                tmp = folder / f".{self.path.stem}.{secrets.token_hex(4)}.part{self.path.suffix}"
                try:
                    # 0o666 less the umask, like any file a program creates
                    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                    break
                except FileExistsError:
                    continue
        self.tmp = tmp

    def commit(self) -> Path:
        os.replace(self.tmp, self.path)
        return self.path

    def keep_as(self, target) -> Path:
        os.replace(self.tmp, target)
        return Path(target)

    def discard(self) -> None:
        self.tmp.unlink(missing_ok=True)


@contextmanager
def atomic_output(path, force: bool = True):
    """``with atomic_output(path) as tmp:`` write ``tmp``; on success it replaces ``path``,
    on any failure it is removed (a full disk is reported as :class:`OutputError`)."""
    f = AtomicFile(path, force=force)
    try:
        with reporting_disk_full(f.path):
            yield f.tmp
        f.commit()
    except BaseException:
        f.discard()
        raise


def atomic_write_text(path, text: str, force: bool = True) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    with atomic_output(path, force=force) as tmp, open(tmp, "w", newline="\n") as fh:
        fh.write(text)


class TrackWriter:
    """Writes ``TRACK.csv`` row by row to a temporary file; renamed into place when complete.

    Header: ``frame,occluded,x0,y0,...,x{n-1},y{n-1}``; coordinates are 0-based pixels; they are
    empty on frames without an estimate. If the run stops early, :meth:`abandon` keeps the rows
    written so far in ``<stem>.incomplete.csv`` beside the target and returns that path.
    """

    def __init__(self, path, n_points: int, force: bool = True):
        self.file = AtomicFile(path, force=force)
        self.path = self.file.path
        self.n_points = int(n_points)
        self.fh = open(self.file.tmp, "w", newline="\n")
        cols = ",".join(f"x{i},y{i}" for i in range(self.n_points))
        self._row_format = ",".join(["%.3f"] * (2 * self.n_points))  # x0,y0,x1,... at three decimals
        self.rows = 0
        self._write(f"frame,occluded,{cols}\n")

    def _write(self, text: str) -> None:
        with reporting_disk_full(self.path):
            self.fh.write(text)

    def write(self, index: int, occluded: bool, shape) -> None:
        import numpy as np

        if shape is None:
            coords = "," * (2 * self.n_points - 1)
        else:
            s = np.asarray(shape, dtype=np.float64)
            if s.shape != (self.n_points, 2) or not np.all(np.isfinite(s)):
                coords = "," * (2 * self.n_points - 1)
            else:
                # one %-format of Python floats: a third of the time of a format per NumPy scalar
                coords = self._row_format % tuple(s.ravel().tolist())
        self._write(f"{index},{int(bool(occluded))},{coords}\n")
        self.rows += 1

    def commit(self) -> Path:
        with reporting_disk_full(self.path):
            self.fh.close()
        return self.file.commit()

    def abandon(self, keep: bool = True) -> Path | None:
        """Stop early: keep the rows so far in ``<stem>.incomplete.csv`` and return its path, or
        (``keep=False``, or where they cannot be kept) remove them and return ``None``."""
        try:
            self.fh.close()
        except OSError as e:
            if e.errno not in DISK_FULL:
                raise
            keep = False
        if not keep:
            self.file.discard()
            return None
        return self.file.keep_as(self.path.with_name(self.path.stem + ".incomplete" + self.path.suffix))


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
