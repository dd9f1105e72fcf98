"""Edge maps for the active-contour trackers: Canny with thresholds from the frame.

Fixed Canny thresholds suit one contrast; here the defaults follow the frame: after a light
Gaussian blur, the high threshold is ``HIGH_OVER_MEDIAN`` times the median Sobel gradient
magnitude (L2) of the frame, clipped to ``[HIGH_MIN, HIGH_MAX]``, and the low one half of it.

An oriented map (:func:`oriented_edge_map`) codes each Canny edge pixel by the direction of its
gradient (``1 + bin``, eight bins of 45 degrees, bin 0 centred on +x, counter-clockwise in
(x, y)), which the edge search then matches against each measurement point's normal
(:func:`direction_masks`).
"""

from __future__ import annotations

import cv2
import numpy as np

HIGH_OVER_MEDIAN = 4.0
HIGH_MIN, HIGH_MAX = 40.0, 600.0
BLUR_SIGMA = 1.0


def _gradients(frame: np.ndarray):
    """The blurred frame and its Sobel gradients, float32 ``(rows, cols)`` each: one blur and
    one pair of Sobels serve the thresholds, the Canny input and the direction codes."""
    img = cv2.GaussianBlur(np.asarray(frame, dtype=np.float32), (0, 0), BLUR_SIGMA)
    return img, cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)


def _median(a: np.ndarray) -> float:
    """``np.median`` of a float32 array, in a quarter of its time: one partition at the upper
    middle element, the lower one the largest below it (``np.median`` partitions at both)."""
    a = a.ravel()
    k = a.size // 2
    part = np.partition(a, k)
    if a.size % 2:
        return float(part[k])
    return float(np.mean(np.array([part[:k].max(), part[k]], dtype=a.dtype)))


def _thresholds(gx: np.ndarray, gy: np.ndarray) -> tuple[float, float]:
    high = float(np.clip(HIGH_OVER_MEDIAN * _median(cv2.magnitude(gx, gy)), HIGH_MIN, HIGH_MAX))
    return 0.5 * high, high


def canny_thresholds(frame: np.ndarray) -> tuple[float, float]:
    """``(low, high)`` Canny thresholds (Sobel L2 magnitude units) for a grey frame."""
    _, gx, gy = _gradients(frame)
    return _thresholds(gx, gy)


def _canny(frame, low, high):
    """Canny edges of a grey frame and the blurred frame's gradients ``(edges, gx, gy)``."""
    img, gx, gy = _gradients(frame)
    if low is None or high is None:
        lo, hi = _thresholds(gx, gy)
        low = lo if low is None else low
        high = hi if high is None else high
    img8 = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return cv2.Canny(img8, float(low), float(high), L2gradient=True), gx, gy


def edge_map(frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """Canny edges ``(rows, cols) uint8`` (255 on edges) of a grey frame (0..255 grey levels)."""
    return _canny(frame, low, high)[0]


#: Direction bins of an oriented edge map (the edge search's masks have one bit per bin).
N_DIRECTIONS = 8


def direction_bins(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """The bin (0-7) of directions (x, y): bin b covers the angles within 22.5 degrees of b x 45."""
    ang = np.arctan2(np.asarray(vy, dtype=np.float64), np.asarray(vx, dtype=np.float64))
    return (np.floor(ang / (2 * np.pi / N_DIRECTIONS) + 0.5).astype(np.int64)) % N_DIRECTIONS


def oriented_edge_map(frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """The Canny edges of :func:`edge_map`, each coded ``1 + direction_bins(gradient)``
    (``(rows, cols) uint8``, 0 off the edges)."""
    edges, gx, gy = _canny(frame, low, high)
    on = edges != 0  # the directions of the edge pixels only (a few percent of the frame)
    out = np.zeros(edges.shape, np.uint8)
    out[on] = direction_bins(gx[on], gy[on]) + 1
    return out


def direction_masks(normals: np.ndarray, polarity: np.ndarray, spread: int = 1) -> np.ndarray:
    """The bins each measurement point accepts, ``(..., ) uint8`` masks: those within ``spread``
    bins of its normal's direction where ``polarity`` is +1 (the gradient along the normal),
    of the opposite direction where it is -1, and of both where it is 0. ``normals (..., 2)``;
    ``polarity`` broadcasts against ``normals[..., 0]``."""
    n = np.asarray(normals, dtype=np.float64)
    b = direction_bins(n[..., 0], n[..., 1])
    pol = np.broadcast_to(np.asarray(polarity), b.shape)
    mask = np.zeros(b.shape, np.int64)
    for d in range(-spread, spread + 1):
        along = 1 << ((b + d) % N_DIRECTIONS)
        against = 1 << ((b + d + N_DIRECTIONS // 2) % N_DIRECTIONS)
        mask |= np.where(pol >= 0, along, 0) | np.where(pol <= 0, against, 0)
    return mask.astype(np.uint8)


def contour_polarity(images, shapes, contour_indices, closed: bool) -> np.ndarray:
    """The gradient's side at each contour landmark over training images: ``(n_contour,)``, +1
    where the grey levels rise along the contour's normal (:func:`aamtrack.contours.unit_normals`
    of the tangent along increasing contour order), -1 where they fall, 0 where the images
    disagree (the mean signed gradient under half its mean magnitude). ``images``: grey frames;
    ``shapes``: their ``(n, 2)`` (x, y) landmarks."""
    from .contours import unit_normals

    idx = list(contour_indices)
    signed, size = [], []
    for img, pts in zip(images, shapes):
        q = np.asarray(pts, dtype=np.float64)[idx]
        if closed:
            tangent = np.roll(q, -1, axis=0) - np.roll(q, 1, axis=0)
        else:
            tangent = np.gradient(q, axis=0)
        nrm = unit_normals(tangent)
        _, gx, gy = _gradients(img)
        h, w = gx.shape
        ix = np.clip(np.round(q[:, 0]).astype(int), 0, w - 1)
        iy = np.clip(np.round(q[:, 1]).astype(int), 0, h - 1)
        g = gx[iy, ix] * nrm[:, 0] + gy[iy, ix] * nrm[:, 1]
        signed.append(g)
        size.append(np.abs(g))
    mean, mag = np.mean(signed, axis=0), np.mean(size, axis=0)
    return np.where(np.abs(mean) >= 0.5 * mag, np.sign(mean), 0).astype(np.int8)
