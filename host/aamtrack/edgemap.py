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


class EdgeMapper:
    """The edge maps of a stream of frames, in work buffers kept from one frame to the next.

    The blurred frame, its two Sobel gradients, their magnitude (the median's work array), the
    8-bit Canny input and Canny's output live in buffers made at the first frame
    of a size and reused while the size stays: on 1440 x 1080 frames the fresh arrays of each
    frame (6 MB of float32 apiece, every page faulted in anew) cost more than the filters.
    Results are those of :func:`edge_map` and :func:`oriented_edge_map` (which make a mapper
    per call); the maps returned are new arrays. One mapper per tracker: it is not for use by
    two threads at once."""

    def __init__(self):
        self._shape = None

    def _buffers(self, shape):
        if shape != self._shape:
            self._img, self._gx, self._gy, self._mag = (np.empty(shape, np.float32) for _ in range(4))
            self._img8, self._edges = np.empty(shape, np.uint8), np.empty(shape, np.uint8)
            self._shape = shape

    def gradients(self, frame: np.ndarray):
        """The blurred frame and its Sobel gradients, float32 ``(rows, cols)`` each (this
        mapper's buffers, valid until its next call): one blur and one pair of Sobels serve
        the thresholds, the Canny input and the direction codes."""
        src = np.asarray(frame, dtype=np.float32)
        self._buffers(src.shape)
        img = cv2.GaussianBlur(src, (0, 0), BLUR_SIGMA, dst=self._img)
        return (img, cv2.Sobel(img, cv2.CV_32F, 1, 0, dst=self._gx, ksize=3),
                cv2.Sobel(img, cv2.CV_32F, 0, 1, dst=self._gy, ksize=3))

    def thresholds(self, gx: np.ndarray, gy: np.ndarray) -> tuple[float, float]:
        """``(low, high)`` from gradients of this mapper's size (the median is taken in its
        magnitude buffer, which it may reorder)."""
        mag = cv2.magnitude(gx, gy, magnitude=self._mag)
        high = float(np.clip(HIGH_OVER_MEDIAN * _median(mag, in_place=True), HIGH_MIN, HIGH_MAX))
        return 0.5 * high, high

    def canny(self, frame, low=None, high=None):
        """Canny edges of a grey frame and the blurred frame's gradients ``(edges, gx, gy)``
        (this mapper's buffers)."""
        img, gx, gy = self.gradients(frame)
        if low is None or high is None:
            lo, hi = self.thresholds(gx, gy)
            low = lo if low is None else low
            high = hi if high is None else high
        # the blurred grey levels rounded to 8 bits (clipped first), through the Canny input's
        # buffer: np.clip(img + 0.5, 0, 255).astype(np.uint8) with no new array
        half = np.add(img, np.float32(0.5), out=self._mag)
        np.clip(half, 0, 255, out=half)
        np.copyto(self._img8, half, casting="unsafe")
        return cv2.Canny(self._img8, float(low), float(high), edges=self._edges, L2gradient=True), gx, gy

    def edge_map(self, frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
        """Canny edges ``(rows, cols) uint8`` (255 on edges) of a grey frame (0..255 grey levels)."""
        return self.canny(frame, low, high)[0].copy()

    def oriented_edge_map(self, frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
        """The Canny edges of :meth:`edge_map`, each coded ``1 + direction_bins(gradient)``
        (``(rows, cols) uint8``, 0 off the edges)."""
        edges, gx, gy = self.canny(frame, low, high)
        # the directions of the edge pixels only (a few percent of the frame); nonzero of a bool
        # mask (0.8 ms at 1440 x 1080) where that of the uint8 map took 5
        on = np.flatnonzero(edges != 0)
        out = np.zeros(edges.shape, np.uint8)
        out.ravel()[on] = direction_bins(gx.ravel()[on], gy.ravel()[on]) + 1
        return out


def _gradients(frame: np.ndarray):
    """:meth:`EdgeMapper.gradients` in new arrays."""
    return EdgeMapper().gradients(frame)


#: From this many values on (512 x 512), :func:`_median` brackets the middle by a sample and
#: sorts only the values in the bracket.
MEDIAN_SAMPLED_FROM = 1 << 18


def _median(a: np.ndarray, in_place: bool = False) -> float:
    """``np.median`` of a finite float32 array.

    Up to :data:`MEDIAN_SAMPLED_FROM` values: one partition at the upper middle element, the
    lower one the largest below it (``np.median`` partitions at both; ``in_place``: partition
    ``a`` itself, a contiguous work array). Beyond, a partition is not safe: on the gradient
    magnitudes of large frames NumPy's introselect hits its worst case on some frames, 30x the
    time of the others (docs/measurements.md). So a
    strided sample's middle quantiles bracket the middle, a count places the bracket, and only
    the values inside are sorted (a sort has no such worst case); where the bracket misses the
    middle, all the values are."""
    a = a.ravel()
    n = a.size
    k = n // 2
    if n < MEDIAN_SAMPLED_FROM:
        if in_place:
            a.partition(k)
            part = a
        else:
            part = np.partition(a, k)
        if n % 2:
            return float(part[k])
        return float(np.mean(np.array([part[:k].max(), part[k]], dtype=a.dtype)))
    sample = np.sort(a[::max(1, n // 16384)])
    # 8 standard errors of the sample's middle rank either side: a miss is rare, and only slower
    half = int(np.ceil(4 * np.sqrt(len(sample))))
    lo, hi = sample[max(0, len(sample) // 2 - half)], sample[min(len(sample) - 1, len(sample) // 2 + half)]
    below = int(np.count_nonzero(a < lo))
    first, last = (k - 1 - below if n % 2 == 0 else k - below), k - below  # the middle's ranks in the bracket
    if lo == hi and 0 <= first and last < int(np.count_nonzero(a == lo)):
        return float(lo)  # one value fills the bracket (a frame mostly flat) and spans the middle
    inside = a[np.flatnonzero((a >= lo) & (a <= hi))] if lo < hi else a[:0]
    if not (0 <= first and last < inside.size):  # the bracket misses the middle: every value
        inside, first, last = a.copy(), first + below, last + below
    inside.sort()
    if n % 2:
        return float(inside[last])
    return float(np.mean(np.array([inside[first], inside[last]], dtype=a.dtype)))


def canny_thresholds(frame: np.ndarray) -> tuple[float, float]:
    """``(low, high)`` Canny thresholds (Sobel L2 magnitude units) for a grey frame."""
    mapper = EdgeMapper()
    _, gx, gy = mapper.gradients(frame)
    return mapper.thresholds(gx, gy)


def edge_map(frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """Canny edges ``(rows, cols) uint8`` (255 on edges) of a grey frame (0..255 grey levels)."""
    return EdgeMapper().edge_map(frame, low, high)


#: Direction bins of an oriented edge map (the edge search's masks have one bit per bin).
N_DIRECTIONS = 8


def direction_bins(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """The bin (0-7) of directions (x, y): bin b covers the angles within 22.5 degrees of b x 45."""
    ang = np.arctan2(np.asarray(vy, dtype=np.float64), np.asarray(vx, dtype=np.float64))
    return (np.floor(ang / (2 * np.pi / N_DIRECTIONS) + 0.5).astype(np.int64)) % N_DIRECTIONS


def oriented_edge_map(frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """The Canny edges of :func:`edge_map`, each coded ``1 + direction_bins(gradient)``
    (``(rows, cols) uint8``, 0 off the edges)."""
    return EdgeMapper().oriented_edge_map(frame, low, high)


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
