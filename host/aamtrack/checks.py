"""Argument checks shared by every module; messages name the parameter, expected vs actual."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_points(points, name: str = "points", n_points: int | None = None) -> np.ndarray:
    """Return ``points`` as a finite ``(n, 2) float64`` array of (x, y) pixel coordinates.

    Raises :class:`InputError` naming ``name`` when the shape is wrong, the count differs from
    ``n_points`` or a value is NaN/inf.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{name} must have shape (n, 2), got {arr.shape}")
    if n_points is not None and arr.shape[0] != n_points:
        raise InputError(f"{name} has {arr.shape[0]} points, the model has {n_points}")
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        raise InputError(f"{name} has non-finite coordinates at point(s) {bad.tolist()}")
    return arr


def as_frame(image, name: str = "frame") -> np.ndarray:
    """Return a 2-D grey frame as C-contiguous ``(rows, cols) float32``.

    Accepts grey ``(H, W)``, colour ``(H, W, 3|4)`` (BGR/BGRA as OpenCV reads them, converted
    with OpenCV's weights), 8-bit, 16-bit (scaled to 0..255) or float input. The frame must be at
    least 2 x 2 pixels so that bilinear sampling has a neighbour on each axis.
    """
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        import cv2

        code = cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        if arr.dtype not in (np.uint8, np.uint16, np.float32):
            arr = arr.astype(np.float32)
        arr = cv2.cvtColor(arr, code)
    if arr.ndim != 2:
        raise InputError(f"{name} must be a grey (H, W) or colour (H, W, 3) image, got shape {arr.shape}")
    if arr.shape[0] < 2 or arr.shape[1] < 2:
        raise InputError(f"{name} must be at least 2 x 2 pixels, got {arr.shape[1]} x {arr.shape[0]}")
    if arr.dtype == np.uint16:
        out = arr.astype(np.float32) * np.float32(255.0 / 65535.0)
    elif arr.dtype == np.bool_:
        out = arr.astype(np.float32) * np.float32(255.0)
    else:
        out = arr.astype(np.float32, copy=False)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{name} has non-finite pixel values")
    return np.ascontiguousarray(out)

