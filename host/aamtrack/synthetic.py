"""The built-in synthetic sequence: a head and shoulders in front of clutter, with an occluder.

A 14-point closed outline (shoulders, neck, head) carries a texture (face-like shading, eyes,
mouth, hair, a striped shirt). It moves (translation, small rotation and scale, head tilt and
shoulder shrug) in front of a cluttered static background; an occluder (a textured board)
crosses it around frames 54-67 of 115 and hides it wholly at the peak, as in the experiment of
Hoffmann, Herbst and Hunter (VISAPP 2007, section 5). Everything is deterministic from a seed.

The object is drawn by the piecewise-affine map of its outline's triangulation from a template,
so the landmarks of every frame are exact. ``occluded_fraction[t]`` is the fraction of the
object's pixels that the occluder hides in frame ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .mesh import delaunay, drop_outside

#: Template outline (x, y), pixels, object centred near the origin; order: left shoulder bottom,
#: up the left side, over the head, down the right side. Closed through the bottom edge.
TEMPLATE = np.array([
    [-62, 62], [-60, 24], [-38, 8], [-17, 2], [-16, -14], [-27, -38], [-15, -63],
    [15, -63], [27, -38], [16, -14], [17, 2], [38, 8], [60, 24], [62, 62],
], dtype=np.float64)
HEAD = np.arange(4, 10)
SHOULDERS = np.array([0, 1, 2, 11, 12, 13])
TRAINING_FRAMES = (0, 14, 30, 44, 80, 104)


@dataclass
class SyntheticSequence:
    """Frames ``(T, rows, cols) uint8`` grey or ``(T, rows, cols, 3) uint8`` BGR, landmarks
    ``(T, n, 2)`` (x, y pixels), ``occluded_fraction (T,)``."""

    frames: np.ndarray
    landmarks: np.ndarray
    occluded_fraction: np.ndarray
    training_frames: tuple[int, ...] = TRAINING_FRAMES
    contour: str = "0-13:closed"

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    def occluded(self, threshold: float = 0.25) -> np.ndarray:
        """Boolean ``(T,)``: frames whose occluded fraction exceeds ``threshold``."""
        return self.occluded_fraction > threshold

    def write(self, directory, video_name: str = "sequence.avi", fps: float = 25.0) -> dict:
        """Write the sequence as real files: an MJPG video, 6 training PNGs with ``.pts``, an
        ``init.pts`` (frame 0's landmarks) and ``truth.csv``. Returns the paths written."""
        from .landmarks import write_pts
        from .video import opencv_path

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        video = d / video_name
        h, w = self.frames.shape[1:3]
        with opencv_path(video) as name:
            writer = cv2.VideoWriter(name, cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), True)
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write {video}")
        for f in self.frames:
            writer.write(f if f.ndim == 3 else cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
        writer.release()
        images = []
        for t in self.training_frames:
            img = d / f"train_{t:03d}.png"
            with opencv_path(img) as name:
                cv2.imwrite(name, self.frames[t])
            write_pts(d / f"train_{t:03d}.pts", self.landmarks[t])
            images.append(str(img))
        write_pts(d / "init.pts", self.landmarks[0])
        with open(d / "truth.csv", "w") as fh:
            n = self.landmarks.shape[1]
            fh.write("frame,occluded_fraction," + ",".join(f"x{i},y{i}" for i in range(n)) + "\n")
            for t in range(self.n_frames):
                xy = ",".join(f"{v:.4f}" for v in self.landmarks[t].ravel())
                fh.write(f"{t},{self.occluded_fraction[t]:.4f},{xy}\n")
        return {"video": str(video), "images": images, "init": str(d / "init.pts"), "truth": str(d / "truth.csv"),
                "contour": self.contour}


def _object_texture(u: np.ndarray, v: np.ndarray, rng_phase: float) -> np.ndarray:
    """Grey levels of the object at template coordinates (u, v) (pixels)."""
    g = np.full(u.shape, 80.0)
    # shirt: diagonal stripes and a collar
    shirt = v > 4
    g = np.where(shirt, 70 + 35 * (np.sin((u + 0.6 * v) * 0.35 + rng_phase) > 0) + 0.15 * (v - 4), g)
    collar = (v > 0) & (v < 14) & (np.abs(u) < 18 + 0.8 * v)
    g = np.where(collar & ~(np.abs(u) < 9 - 0.3 * v), 215, g)
    # neck and face: skin with a shading gradient
    skin = v <= 4
    face = 175 - 0.9 * u - 0.25 * np.abs(v + 30) + 12 * np.exp(-((u + 6) ** 2 + (v + 34) ** 2) / 120.0)
    g = np.where(skin, face, g)
    hair = (v < -46 + 0.012 * u * u) & skin
    g = np.where(hair, 45 + 8 * np.sin(u * 0.9), g)
    for ex in (-10.0, 10.0):
        g = np.where(((u - ex) ** 2 / 16 + (v + 36) ** 2 / 6) < 1, 30, g)  # eyes
        g = np.where((np.abs(u - ex) < 7) & (np.abs(v + 42) < 1.3), 60, g)  # brows
    g = np.where((u**2 / 70 + (v + 21) ** 2 / 4) < 1, 95, g)  # mouth
    g = np.where((np.abs(u) < 2.2) & (v > -34) & (v < -26), 140, g)  # nose
    return g


def _background(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A cluttered static background: gradient, rectangles, circles, lines, texture."""
    yy, xx = np.mgrid[0:h, 0:w]
    bg = 110 + 40 * np.sin(xx / 37.0) * np.cos(yy / 29.0) + 0.1 * xx
    bg = bg.astype(np.float32)
    for _ in range(40):
        kind = rng.integers(3)
        col = float(rng.uniform(20, 235))
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        if kind == 0:
            cv2.rectangle(bg, (x0, y0), (x0 + int(rng.integers(8, 60)), y0 + int(rng.integers(8, 60))), col, -1)
        elif kind == 1:
            cv2.circle(bg, (x0, y0), int(rng.integers(4, 25)), col, -1)
        else:
            cv2.line(bg, (x0, y0), (int(rng.integers(0, w)), int(rng.integers(0, h))), col, int(rng.integers(1, 4)))
    bg += rng.normal(0, 6, size=bg.shape).astype(np.float32)
    return cv2.GaussianBlur(bg, (3, 3), 0.8)


def _occluder_texture(h: int, w: int, rng: np.random.Generator, kind: str = "plain") -> np.ndarray:
    """``"plain"``: a softly shaded board (a person in a plain coat walking past), no strong
    edges inside it; ``"checker"``: a 12-pixel checkerboard, edges everywhere."""
    yy, xx = np.mgrid[0:h, 0:w]
    if kind == "checker":
        board = 150 + 50 * (((xx // 12) + (yy // 12)) % 2) - 0.2 * yy
        return (board + rng.normal(0, 4, size=(h, w))).astype(np.float32)
    if kind != "plain":
        raise ValueError(f"occluder must be 'plain' or 'checker', got {kind!r}")
    board = 165 - 0.25 * yy + 12 * np.sin(xx / 23.0 + 0.7) * np.cos(yy / 31.0)
    return (board + rng.normal(0, 2, size=(h, w))).astype(np.float32)


def make_sequence(seed: int = 0, n_frames: int = 115, size: tuple[int, int] = (320, 240), *,
                  occlusion: tuple[int, int] = (54, 67), speed: float = 1.0, brightness_change: float = 0.0,
                  noise: float = 3.0, occluder: str = "plain") -> SyntheticSequence:
    """Make the sequence.

    Parameters
    ----------
    seed : seed of the background, the texture phase and the noise.
    n_frames : number of frames (the paper's sequence has ~115).
    size : (width, height) in pixels.
    occlusion : first and last frame in which the occluder overlaps the object.
    speed : multiplies the object's motion (2.0 makes a harder, faster sequence).
    brightness_change : relative change of the whole frame's brightness over the sequence
        (e.g. 0.3 brightens it by 30% by the last frame).
    noise : standard deviation of the per-frame Gaussian noise (grey levels).
    occluder : ``"plain"`` (a softly shaded board) or ``"checker"`` (a checkerboard).
    """
    rng = np.random.default_rng(seed)
    w, h = size
    bg = _background(h, w, rng)
    phase = float(rng.uniform(0, 2 * np.pi))
    tris = drop_outside(TEMPLATE, delaunay(TEMPLATE), np.arange(len(TEMPLATE)))
    t = np.arange(n_frames, dtype=np.float64)
    tau = t / max(n_frames - 1, 1)
    # After the occlusion the object drifts to the left and stays there (where a tracker that
    # lost it under the occluder, dragged to the right, has no chance to stumble on it again).
    drift = np.clip((tau - 0.55) / 0.25, 0, 1)
    drift = drift * drift * (3 - 2 * drift)
    cx = w * 0.5 + speed * 30 * np.sin(2 * np.pi * tau * 1.1) - 55 * drift
    cy = h * 0.5 + 10 + speed * 12 * np.sin(2 * np.pi * tau * 1.7 + 0.5)
    scale = 0.9 + 0.08 * np.sin(2 * np.pi * tau * 0.9 + 1.0) * min(speed, 1.5)
    angle = np.deg2rad(6.0) * np.sin(2 * np.pi * tau * 1.3) * min(speed, 1.5)
    tilt = np.deg2rad(7.0) * np.sin(2 * np.pi * tau * 2.1 + 0.3)
    shrug = 4.0 * np.sin(2 * np.pi * tau * 2.7)

    occ_w = 150
    first, last = occlusion
    obj_w = 124 * 0.95
    # The occluder's left edge crosses from the object's left to past its right between first and last.
    frames = np.empty((n_frames, h, w), dtype=np.uint8)
    landmarks = np.empty((n_frames, len(TEMPLATE), 2))
    occ_frac = np.zeros(n_frames)
    occluder_img = _occluder_texture(h, occ_w, rng, occluder)
    neck = np.array([0.0, 0.0])
    for i in range(n_frames):
        local = TEMPLATE.copy()
        ct, st = np.cos(tilt[i]), np.sin(tilt[i])
        d = local[HEAD] - neck
        local[HEAD] = neck + np.stack([ct * d[:, 0] - st * d[:, 1], st * d[:, 0] + ct * d[:, 1]], axis=1)
        local[SHOULDERS[[1, 2, 3, 4]], 1] -= shrug[i] * np.array([1.0, 0.6, 0.6, 1.0])
        ca, sa = np.cos(angle[i]) * scale[i], np.sin(angle[i]) * scale[i]
        pts = np.stack([ca * local[:, 0] - sa * local[:, 1] + cx[i], sa * local[:, 0] + ca * local[:, 1] + cy[i]], axis=1)
        landmarks[i] = pts
        img = bg.copy()
        mask = np.zeros((h, w), dtype=bool)
        # Inverse piecewise-affine map: image pixel -> template coordinates, triangle by triangle.
        for tri in tris:
            dst = pts[tri].astype(np.float32)
            lo = np.floor(dst.min(axis=0)).astype(int)
            hi = np.ceil(dst.max(axis=0)).astype(int)
            lo = np.maximum(lo, 0)
            hi = np.minimum(hi, [w - 1, h - 1])
            if np.any(hi < lo):
                continue
            yy, xx = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
            m = np.array([[dst[1, 0] - dst[0, 0], dst[2, 0] - dst[0, 0]], [dst[1, 1] - dst[0, 1], dst[2, 1] - dst[0, 1]]], dtype=np.float64)
            rel = np.stack([xx.ravel() - dst[0, 0], yy.ravel() - dst[0, 1]])
            uv = np.linalg.solve(m, rel)
            inside = (uv[0] >= -1e-9) & (uv[1] >= -1e-9) & (uv.sum(axis=0) <= 1 + 1e-9)
            if not np.any(inside):
                continue
            wts = np.stack([1 - uv[0] - uv[1], uv[0], uv[1]])[:, inside]
            tu = wts.T @ TEMPLATE[tri]
            ys, xs = yy.ravel()[inside], xx.ravel()[inside]
            img[ys, xs] = _object_texture(tu[:, 0], tu[:, 1], phase)
            mask[ys, xs] = True
        # Occluder: moves right; overlaps the object from frame `first` to `last`.
        obj_left = pts[:, 0].min()
        span = (obj_w + occ_w) / max(last - first + 1, 1)
        right_edge = obj_left + (i - first + 0.5) * span
        left_edge = int(round(right_edge - occ_w))
        x0, x1 = max(left_edge, 0), min(left_edge + occ_w, w)
        if x1 > x0:
            img[:, x0:x1] = occluder_img[:, x0 - left_edge:x1 - left_edge]
            covered = mask[:, x0:x1].sum()
            occ_frac[i] = covered / max(mask.sum(), 1)
        img *= 1.0 + brightness_change * tau[i]
        img += rng.normal(0, noise, size=img.shape).astype(np.float32)
        frames[i] = np.clip(img, 0, 255).astype(np.uint8)
    return SyntheticSequence(frames, landmarks, occ_frac)


def make_hard_sequence(seed: int = 1) -> SyntheticSequence:
    """A harder sequence: faster motion, a longer occlusion (frames 50-72) by a checkerboard, a
    35% brightness change and more noise."""
    return make_sequence(seed=seed, speed=1.8, occlusion=(50, 72), brightness_change=0.35, noise=5.0, occluder="checker")
