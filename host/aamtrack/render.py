"""Pictures: shapes drawn on frames, overlay videos, figure grids and error plots (OpenCV only).

Colours are BGR. Shapes are ``(n, 2)`` (x, y) pixels; a closed contour is drawn closed.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError, OutputError
from .output import AtomicFile, atomic_output
from .video import opencv_path

GREEN = (60, 200, 60)
WHITE = (255, 255, 255)
RED = (40, 40, 230)
YELLOW = (0, 210, 230)
COLOURS = {"aam": (40, 40, 230), "aam-pf": (60, 200, 60), "ac-aam": (230, 160, 40), "ac": (0, 210, 230), "truth": (200, 200, 200),
           "aam-pf --paper": (30, 110, 30), "ac-aam --paper": (170, 60, 170)}


def to_bgr(frame: np.ndarray) -> np.ndarray:
    """A grey float/uint8 frame (or BGR) as ``uint8`` BGR."""
    f = np.asarray(frame)
    if f.dtype != np.uint8:
        f = np.clip(f, 0, 255).astype(np.uint8)
    return cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if f.ndim == 2 else f.copy()


def draw_shape(img: np.ndarray, shape, colour=GREEN, closed: bool = True, points: bool = True, thickness: int = 1) -> np.ndarray:
    """Draw a shape on a BGR image in place (nothing for ``None`` or non-finite shapes)."""
    if shape is None:
        return img
    s = np.asarray(shape, dtype=np.float64)
    if not np.all(np.isfinite(s)) or np.abs(s).max() > 1e6:
        return img
    pts = np.round(s * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], closed, colour, thickness, cv2.LINE_AA, shift=4)
    if points:
        for p in pts[:, 0]:
            cv2.circle(img, (int(p[0]), int(p[1])), 2 * 16, colour, -1, cv2.LINE_AA, shift=4)
    return img


def label(img: np.ndarray, text: str, org=(5, 15), colour=WHITE, scale: float = 0.45) -> np.ndarray:
    """``text`` at ``org`` (its baseline's left end, pixels) on a dark translucent box: legible
    on any background, where an outline drawn around each letter runs the letters together."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x0, y0 = max(org[0] - 3, 0), max(org[1] - th - 3, 0)
    x1, y1 = min(org[0] + tw + 3, img.shape[1]), min(org[1] + base + 1, img.shape[0])
    if x1 > x0 and y1 > y0:
        box = img[y0:y1, x0:x1]
        box[:] = (0.35 * box).astype(img.dtype)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    return img


def annotate(frame, index: int, shape, occluded: bool, colour=GREEN, closed=True, contour=None, title: str = "") -> np.ndarray:
    """One overlay frame: the estimate, the AC contour if given, and an OCCLUDED marker."""
    img = to_bgr(frame)
    if contour is not None:
        draw_shape(img, contour, YELLOW, closed, points=False)
    draw_shape(img, shape, colour, closed)
    label(img, f"{title} frame {index + 1}".strip())
    if occluded:
        h, w = img.shape[:2]
        cv2.rectangle(img, (w - 92, 4), (w - 4, 22), RED, -1)
        label(img, "OCCLUDED", (w - 88, 18))
    if shape is None:
        label(img, "no estimate", (5, 32), RED)
    return img


class OverlayWriter:
    """Writes an overlay video (``.mp4``, ``.avi``) through a temporary file renamed when
    complete (:class:`~aamtrack.output.AtomicFile`)."""

    def __init__(self, path, fps: float = 25.0, force: bool = True):
        self.file = AtomicFile(path, force=force)
        self.path = self.file.path
        self.fps = fps
        self.writer = None
        self.frames = 0

    def write(self, img: np.ndarray) -> None:
        if self.writer is None:
            h, w = img.shape[:2]
            fourcc = "mp4v" if self.path.suffix.lower() == ".mp4" else "MJPG"
            with opencv_path(self.file.tmp) as name:  # the writer opens its file here
                self.writer = cv2.VideoWriter(name, cv2.VideoWriter_fourcc(*fourcc), self.fps, (w, h), True)
            if not self.writer.isOpened():
                raise InputError(f"{self.path}: OpenCV cannot write this video format (use .mp4 or .avi)")
        self.writer.write(img)
        self.frames += 1

    def commit(self) -> Path:
        if self.writer is not None:
            self.writer.release()
        if self.frames and os.path.getsize(self.file.tmp) == 0:  # OpenCV's writer fails silently
            self.file.discard()
            raise OutputError(f"{self.path}: the video could not be written (is the disk full?); nothing was written there")
        return self.file.commit()

    def abandon(self) -> None:
        if self.writer is not None:
            self.writer.release()
        self.file.discard()


def write_image(path, img: np.ndarray, force: bool = True) -> Path:
    """Write a picture through a temporary file and a rename."""
    p = Path(path)  # checked, like every output, by atomic_output
    if not (p.suffix.isascii() and cv2.haveImageWriter("picture" + p.suffix)):
        raise InputError(f"{p}: OpenCV cannot write this image format (use .png or .jpg)")
    with atomic_output(p, force=force) as tmp, opencv_path(tmp) as name:
        if not cv2.imwrite(name, img):
            raise OutputError(f"{p}: the picture could not be written (is the disk full?); nothing was written there")
    return p


def figure_grid(rows: dict, frames, indices, shapes: dict, occluded: dict, closed=True, contours: dict | None = None) -> np.ndarray:
    """A grid in the layout of the paper's Figs. 1, 3, 4: one row per tracker, one column per
    frame index (0-based ``indices``, labelled 1-based as in the paper)."""
    tiles = []
    for name in rows:
        row = []
        for t in indices:
            c = contours.get(name)[t] if contours and contours.get(name) is not None else None
            img = annotate(frames[t], t, shapes[name][t], occluded[name][t], COLOURS.get(name, GREEN), closed, c, name)
            row.append(img)
        tiles.append(np.hstack(row))
    return np.vstack(tiles)


def log_ticks(v_min: float, v_max: float) -> np.ndarray:
    """The powers of ten from ``v_min`` to ``v_max`` (both positive), for a logarithmic axis."""
    lo, hi = int(np.ceil(np.log10(v_min) - 1e-9)), int(np.floor(np.log10(v_max) + 1e-9))
    return 10.0 ** np.arange(lo, hi + 1)


def axis_ticks(v_max: float, at_most: int = 6, whole: bool = False) -> np.ndarray:
    """Round tick values from 0 to at most ``v_max``: multiples of 1, 2 or 5 times a power of
    ten (or 2.5 times), as few steps as keep to ``at_most`` ticks (0, 20, 40, ... rather than 0,
    49.57, 99.15); ``whole``: whole-number steps only (frames)."""
    v_max = float(v_max)
    if not (np.isfinite(v_max) and v_max > 0):
        return np.array([0.0])
    raw = v_max / max(at_most - 1, 1)
    base = 10.0 ** np.floor(np.log10(raw))
    step = next((m * base for m in (1, 2, 2.5, 5, 10) if m * base >= raw and not (whole and (m * base) % 1)),
                max(1.0, 10 * base))
    return np.round(np.arange(0.0, v_max + step * 1e-9, step), 10)


def _tick_text(v: float) -> str:
    return f"{v:.0f}" if v == int(v) else f"{v:g}"


def error_plot(errors: dict, occluded_truth: np.ndarray, size=(900, 360), threshold: float = 0.05, y_max: float | None = None,
               ylabel: str = "normalised error", log_from: float | None = None) -> np.ndarray:
    """Per-frame normalised error of each tracker, truly occluded frames shaded; BGR image.
    ``log_from``: a logarithmic axis from there to ``y_max`` (errors below it drawn at it), so
    that trackers a few thousandths apart do not hide one another under one that is lost."""
    w, h = size
    left, right, top, bottom = 60, 130, 20, 40
    img = np.full((h, w, 3), 255, np.uint8)
    T = len(occluded_truth)
    finite = [np.nanmax(e) for e in errors.values() if np.any(np.isfinite(e))]
    ymax = y_max or max(0.1, min(1.0, 1.1 * max(finite) if finite else 0.1))
    pw, ph = w - left - right, h - top - bottom

    def X(t):
        return int(left + pw * t / max(T - 1, 1))

    def Y(v):
        if log_from is not None:
            f = np.log(np.clip(v, log_from, ymax) / log_from) / np.log(ymax / log_from)
            return int(top + ph * (1 - f))
        return int(top + ph * (1 - min(v, ymax) / ymax))

    for t in np.flatnonzero(occluded_truth):
        cv2.rectangle(img, (X(t - 0.5), top), (X(t + 0.5), top + ph), (225, 225, 225), -1)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    ticks = axis_ticks(ymax) if log_from is None else log_ticks(log_from, ymax)
    for v in ticks:
        cv2.line(img, (left - 4, Y(v)), (left, Y(v)), (0, 0, 0), 1)
        cv2.putText(img, _tick_text(v), (5, Y(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for t in axis_ticks(max(T - 1, 1), 11, whole=True).astype(int):  # frames counted from 0, as in the CSV
        cv2.line(img, (X(t), top + ph), (X(t), top + ph + 3), (0, 0, 0), 1)
        cv2.putText(img, str(t), (X(t) - 8, top + ph + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "frame", (left + pw // 2 - 20, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, Y(threshold)), (left + pw, Y(threshold)), (150, 150, 150), 1, cv2.LINE_AA)
    n = len(errors)
    for i, (name, e) in enumerate(errors.items()):
        col = COLOURS.get(name, [(200, 80, 40), (40, 120, 230), (0, 0, 0)][i % 3])
        # each curve thinner than the one before, over it: where two coincide, both show
        width = 2 + int(round(4 * (n - 1 - i) / max(n - 1, 1)))
        prev = None
        for t, v in enumerate(e):
            if not np.isfinite(v):
                prev = None
                continue
            pt = (X(t), Y(v))
            if prev is not None:
                cv2.line(img, prev, pt, col, width, cv2.LINE_AA)
            prev = pt
        cv2.line(img, (left + pw + 10, top + 15 + 20 * i), (left + pw + 30, top + 15 + 20 * i), col, width)
        cv2.putText(img, name, (left + pw + 35, top + 19 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left + pw + 10, top + 15 + 20 * len(errors) - 6), (left + pw + 30, top + 15 + 20 * len(errors) + 6), (225, 225, 225), -1)
    cv2.putText(img, "occluded", (left + pw + 35, top + 19 + 20 * len(errors)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (left, top - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def track_plot(shapes: np.ndarray, occluded: np.ndarray, size=(900, 300)) -> np.ndarray:
    """For a track without ground truth: the centroid's x and y per frame, occlusion shaded."""
    c = np.array([s.mean(axis=0) if s is not None and np.all(np.isfinite(s)) else [np.nan, np.nan] for s in shapes])
    rng = np.nanmax(c) if np.any(np.isfinite(c)) else 1.0
    return error_plot({"x": c[:, 0], "y": c[:, 1]}, np.asarray(occluded, bool), size, threshold=-1, y_max=max(rng * 1.05, 1.0),
                      ylabel="centroid (pixels); shaded: occlusion declared")
