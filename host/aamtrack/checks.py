"""Argument checks shared by every module; messages name the parameter, expected vs actual."""

from __future__ import annotations

import numpy as np

from .errors import InputError


def as_points(points, name: str = "points", n_points: int | None = None) -> np.ndarray:
    """Return ``points`` as a finite ``(n, 2) float64`` array of (x, y) pixel coordinates.

    Raises :class:`InputError` naming ``name`` when the shape is wrong, the count differs from
    ``n_points`` or a value is NaN/inf.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:  # strings, ragged lists, objects
        raise InputError(f"{name} must be numbers, (n, 2) x, y pixel coordinates ({e})") from None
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
    elif arr.dtype == np.float32:
        out = arr
    else:
        # a cast into a new array: NumPy 2's astype took 2-3x as long for 8-bit frames here
        out = np.empty(arr.shape, np.float32)
        np.copyto(out, arr, casting="unsafe")
    # integer pixels are finite by type; the check costs 0.2-0.3 ms a frame at 1280 x 720
    if not np.issubdtype(arr.dtype, np.integer) and not np.all(np.isfinite(out)):
        raise InputError(f"{name} has non-finite pixel values")
    return np.ascontiguousarray(out)



def as_shape(points, name: str = "shape", n_points: int | None = None) -> np.ndarray:
    """:func:`as_points` for a shape that must have an extent: points that all lie at one place
    (to a thousandth of a pixel) place no model, so they are an :class:`InputError` too."""
    arr = as_points(points, name, n_points)
    spread = float(np.sqrt(np.mean(np.sum((arr - arr.mean(axis=0)) ** 2, axis=1))))
    if not spread > 1e-3:
        raise InputError(f"{name}: all {len(arr)} points lie at one place ({arr[0, 0]:g}, {arr[0, 1]:g}); "
                         "a shape needs points that spread over the object")
    return arr


def available_memory() -> int | None:
    """Bytes of memory available to this process now (Linux ``MemAvailable``, else physical
    memory), or ``None`` where neither can be read."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    import os

    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(needed_bytes: float, what: str) -> None:
    """Raise :class:`InputError` when ``what`` needs more memory than is available, before
    anything is allocated; the message gives both amounts."""
    avail = available_memory()
    if avail is not None and needed_bytes > avail:
        raise InputError(f"{what} needs about {_gib(needed_bytes)} of memory, but {_gib(avail)} is available")


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"
