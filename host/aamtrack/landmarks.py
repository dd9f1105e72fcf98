"""Landmark files: iBUG ``.pts`` and AAM-API ``.asf``.

In memory, landmarks are ``(n, 2) float64`` (x, y), 0-based pixel centres (OpenCV's convention).

- ``.pts`` (iBUG): ``version: 1``, ``n_points: N``, then ``{``, N lines ``x y``, ``}``; on disk the
  coordinates are 1-based (the first pixel's centre is (1, 1)), so 1 is subtracted on reading and
  added on writing. Lines starting with ``#`` or ``//`` are comments; CRLF and blank lines are fine.
- ``.asf`` (AAM-API, Stegmann): ``#`` comments, the point count, then per point
  ``<path#> <type> <x rel> <y rel> <point#> <connects from> <connects to>`` with coordinates
  relative to the image size (``x = x_rel * width``), then the host image name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .output import atomic_write_text


def _read_text(path) -> str:
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a directory, not a landmark file") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror})") from None
    if b"\0" in data:
        raise InputError(f"{p}: not a text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        # another tool's 8-bit encoding (a comment in Latin-1, cp1252): the numbers are ASCII
        return data.decode("latin-1")


def _lines(text: str):
    """Non-blank, non-comment lines with their 1-based line numbers, stripped."""
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("//"):
            continue
        yield no, s


def _number(token: str, path, no: int) -> float:
    try:
        v = float(token)
    except ValueError:
        raise InputError(f"{path}: line {no}: {token!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{path}: line {no}: coordinate {token!r} is not finite")
    return v


def parse_pts(text: str, path="<pts>") -> np.ndarray:
    """Parse the text of an iBUG ``.pts`` file; returns 0-based ``(n, 2)`` (x, y)."""
    lines = list(_lines(text))
    n_points = None
    i = 0
    while i < len(lines) and "{" not in lines[i][1]:
        no, s = lines[i]
        key, sep, val = s.partition(":")
        if sep and key.strip().lower() == "n_points":
            try:
                n_points = int(val.strip())
            except ValueError:
                raise InputError(f"{path}: line {no}: n_points {val.strip()!r} is not an integer") from None
        elif sep and key.strip().lower() == "version":
            pass
        else:
            raise InputError(f"{path}: line {no}: expected 'version:', 'n_points:' or '{{', got {s[:40]!r}")
        i += 1
    if i == len(lines):
        raise InputError(f"{path}: no '{{' opening the point list")
    if n_points is None:
        raise InputError(f"{path}: no 'n_points:' header")
    if n_points < 1:
        raise InputError(f"{path}: n_points is {n_points}")
    pts = []
    closed = False
    for k, (no, s) in enumerate(lines[i + 1:], start=i + 1):
        if s.startswith("}"):
            closed = True
            if s != "}" or k + 1 < len(lines):
                no_after = no if s != "}" else lines[k + 1][0]
                raise InputError(f"{path}: line {no_after}: text after the '}}' closing the point list "
                                 "(one shape a file)")
            break
        parts = s.split()
        if len(parts) != 2:
            raise InputError(f"{path}: line {no}: expected 'x y', got {s[:40]!r}")
        pts.append((_number(parts[0], path, no), _number(parts[1], path, no)))
    if not closed:
        raise InputError(f"{path}: truncated: no '}}' closing the point list ({len(pts)} of {n_points} points read)")
    if len(pts) != n_points:
        raise InputError(f"{path}: n_points says {n_points} but {len(pts)} points are listed")
    return np.array(pts, dtype=np.float64) - 1.0


def read_pts(path) -> np.ndarray:
    """Read an iBUG ``.pts`` file; returns 0-based ``(n, 2) float64`` (x, y)."""
    return parse_pts(_read_text(path), path)


def format_pts(points: np.ndarray) -> str:
    pts = np.asarray(points, dtype=np.float64)
    body = "\n".join(f"{x + 1:.6f} {y + 1:.6f}" for x, y in pts)
    return f"version: 1\nn_points: {len(pts)}\n{{\n{body}\n}}\n"


def write_pts(path, points: np.ndarray) -> None:
    """Write 0-based ``(n, 2)`` (x, y) points as an iBUG ``.pts`` file (1-based on disk), atomically."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
        raise InputError(f"{path}: refusing to write {pts.shape} points with non-finite values")
    atomic_write_text(path, format_pts(pts))


@dataclass
class AsfShape:
    """An AAM-API shape: relative points ``(n, 2)``, path ids, point types, connections, host image."""

    relative: np.ndarray
    paths: np.ndarray
    types: np.ndarray
    connects_from: np.ndarray
    connects_to: np.ndarray
    host_image: str = ""

    def absolute(self, width: int, height: int) -> np.ndarray:
        """(x, y) pixel coordinates for an image of ``width`` x ``height``."""
        return self.relative * np.array([width, height], dtype=np.float64)


def parse_asf(text: str, path="<asf>") -> AsfShape:
    lines = list(_lines(text))
    if not lines:
        raise InputError(f"{path}: empty .asf file")
    no, s = lines[0]
    try:
        n = int(s.split()[0])
    except ValueError:
        raise InputError(f"{path}: line {no}: expected the number of points, got {s[:40]!r}") from None
    if n < 1:
        raise InputError(f"{path}: line {no}: {n} points")
    rows = []
    for no, s in lines[1:1 + n]:
        parts = s.split()
        if len(parts) < 7:
            raise InputError(f"{path}: line {no}: expected 7 fields '<path> <type> <x> <y> <point> <from> <to>', got {len(parts)}")
        vals = [_number(v, path, no) for v in parts[:7]]
        rows.append(vals)
    if len(rows) != n:
        raise InputError(f"{path}: truncated: the header says {n} points, {len(rows)} are listed")
    a = np.array(rows)
    host = lines[1 + n][1] if len(lines) > 1 + n else ""
    return AsfShape(a[:, 2:4].copy(), a[:, 0].astype(int), a[:, 1].astype(int), a[:, 5].astype(int), a[:, 6].astype(int), host)


def read_asf(path) -> AsfShape:
    """Read an AAM-API ``.asf`` file (relative coordinates; see :meth:`AsfShape.absolute`)."""
    return parse_asf(_read_text(path), path)


def format_asf(points: np.ndarray, width: int, height: int, host_image: str = "", closed: bool = True) -> str:
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    out = ["######################################################################", "#", "#    AAM Shape File", "#",
           "######################################################################", "", "#", "# number of model points", "#",
           str(n), "", "#", "# model points", "#",
           "# format: <path#> <type> <x rel.> <y rel.> <point#> <connects from> <connects to>", "#"]
    for i, (x, y) in enumerate(pts):
        frm = (i - 1) % n if (closed or i > 0) else i
        to = (i + 1) % n if (closed or i < n - 1) else i
        out.append(f"0\t0\t{x / width:.8f}\t{y / height:.8f}\t{i}\t{frm}\t{to}")
    out += ["", "#", "# host image", "#", host_image, ""]
    return "\n".join(out)


def write_asf(path, points: np.ndarray, width: int, height: int, host_image: str = "") -> None:
    """Write (x, y) pixel points as an ``.asf`` file relative to a ``width`` x ``height`` image."""
    atomic_write_text(path, format_asf(points, width, height, host_image))


def read_landmarks(path, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read ``.pts`` or ``.asf`` by suffix; ``.asf`` needs ``image_size = (width, height)``."""
    p = Path(path)
    if p.suffix.lower() == ".pts":
        return read_pts(p)
    if p.suffix.lower() == ".asf":
        if image_size is None:
            raise InputError(f"{p}: an .asf file has relative coordinates; the image size is needed")
        return read_asf(p).absolute(*image_size)
    raise InputError(f"{p}: unknown landmark format {p.suffix!r} (expected .pts or .asf)")


def find_landmarks_for(image_path) -> Path:
    """The landmark file beside an image: same stem, suffix ``.pts`` (preferred) or ``.asf``."""
    img = Path(image_path)
    for suffix in (".pts", ".asf"):
        cand = img.with_suffix(suffix)
        if cand.exists():
            return cand
    raise InputError(f"{img}: no landmark file {img.with_suffix('.pts').name} or {img.with_suffix('.asf').name} beside it")


def read_triangles(path) -> np.ndarray:
    """Read a triangulation file: one triangle a line, three 0-based landmark indices separated
    by spaces or commas; blank lines and lines starting with ``#`` or ``//`` are skipped.
    Returns ``(T, 3) int64``; the indices' range is checked against the model by the caller
    (:func:`aamtrack.mesh.check_triangles`)."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: cannot read the triangles ({e})") from None
    rows = []
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith(("#", "//")):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [int(v) for v in parts]
        except ValueError:
            raise InputError(f"{p}, line {no}: expected three whole numbers, got {s!r}") from None
        if len(vals) != 3:
            raise InputError(f"{p}, line {no}: expected three vertex indices, got {len(vals)}")
        rows.append(vals)
    if not rows:
        raise InputError(f"{p}: no triangle in the file")
    return np.array(rows, dtype=np.int64)
