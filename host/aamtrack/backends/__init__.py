"""Compute backends: ``numpy`` (the float64 reference) and ``opencl`` (the kernels).

See :mod:`aamtrack.backends.base` for the contract: prepared tables and uploaded frames are
handles that the caller keeps and passes back.
"""

from __future__ import annotations

from .base import (Backend, EdgeResult, ModelTables, PreparedModel, PreparedWarp, ResidualResult, SampleResult,
                   ScoreResult, SearchResult, SearchTables, UploadedImage, WarpTables)
from .numpy_backend import NumpyBackend

BACKENDS = ("auto", "opencl", "numpy")


def get_backend(name: str = "opencl", device: str | None = None, profile: bool = False,
                variant: str | None = None, autotune: bool | None = None) -> Backend:
    """Make a backend by name: ``"numpy"``, ``"opencl"`` (``device`` in ``PYOPENCL_CTX`` syntax,
    ``variant`` as :func:`aamtrack.backends.opencl.choose_variant`, ``autotune`` as
    :mod:`aamtrack.backends.tuning`) or ``"auto"`` (OpenCL where a device is found, else NumPy
    with a warning)."""
    from ..errors import InputError

    if name == "numpy":
        return NumpyBackend()
    if name == "auto":
        import logging

        from ..errors import BackendUnavailable

        try:
            from .opencl import OpenCLBackend

            return OpenCLBackend(device=device, profile=profile, variant=variant, autotune=autotune)
        except BackendUnavailable as e:  # no OpenCL platform or device: the reference runs instead
            logging.getLogger(__name__).warning("OpenCL unavailable (%s); using the NumPy backend", e)
            return NumpyBackend()
    if name == "opencl":
        from .opencl import OpenCLBackend

        return OpenCLBackend(device=device, profile=profile, variant=variant, autotune=autotune)
    raise InputError(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")


__all__ = ["Backend", "EdgeResult", "ModelTables", "PreparedModel", "PreparedWarp", "ResidualResult", "SampleResult", "ScoreResult",
           "SearchResult", "SearchTables", "UploadedImage", "WarpTables", "NumpyBackend", "get_backend", "BACKENDS"]
