"""Binary edge maps for the active-contour trackers: Canny with thresholds from the frame.

Fixed Canny thresholds suit one contrast; here the defaults follow the frame: after a light
Gaussian blur, the high threshold is ``HIGH_OVER_MEDIAN`` times the median Sobel gradient
magnitude (L2) of the frame, clipped to ``[HIGH_MIN, HIGH_MAX]``, and the low one half of it.
"""

from __future__ import annotations

import cv2
import numpy as np

HIGH_OVER_MEDIAN = 4.0
HIGH_MIN, HIGH_MAX = 40.0, 600.0
BLUR_SIGMA = 1.0


def canny_thresholds(frame: np.ndarray) -> tuple[float, float]:
    """``(low, high)`` Canny thresholds (Sobel L2 magnitude units) for a grey frame."""
    img = cv2.GaussianBlur(np.asarray(frame, dtype=np.float32), (0, 0), BLUR_SIGMA)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    med = float(np.median(np.hypot(gx, gy)))
    high = float(np.clip(HIGH_OVER_MEDIAN * med, HIGH_MIN, HIGH_MAX))
    return 0.5 * high, high


def edge_map(frame: np.ndarray, low: float | None = None, high: float | None = None) -> np.ndarray:
    """Canny edges ``(rows, cols) uint8`` (255 on edges) of a grey frame (0..255 grey levels)."""
    f = np.asarray(frame, dtype=np.float32)
    if low is None or high is None:
        lo, hi = canny_thresholds(f)
        low = lo if low is None else low
        high = hi if high is None else high
    img = cv2.GaussianBlur(f, (0, 0), BLUR_SIGMA)
    img8 = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return cv2.Canny(img8, float(low), float(high), L2gradient=True)
