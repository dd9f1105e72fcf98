"""Compute backends: ``numpy`` (the float64 reference) and ``opencl`` (the kernels)."""

from __future__ import annotations

from .base import Backend, ModelTables, SampleResult, ScoreResult, lorentzian, standardise
from .numpy_backend import NumpyBackend

BACKENDS = ("auto", "opencl", "numpy")


def get_backend(name: str = "opencl", device: str | None = None, profile: bool = False) -> Backend:
    """Make a backend by name: ``"numpy"`` or ``"opencl"`` (``device`` in ``PYOPENCL_CTX`` syntax)."""
    from ..errors import InputError

    if name == "numpy":
        return NumpyBackend()
    if name == "auto":
        import logging

        try:
            from .opencl import OpenCLBackend

            return OpenCLBackend(device=device, profile=profile)
        except Exception as e:  # no OpenCL platform or device: the reference runs instead
            logging.getLogger(__name__).warning("OpenCL unavailable (%s); using the NumPy backend", e)
            return NumpyBackend()
    if name == "opencl":
        from .opencl import OpenCLBackend

        return OpenCLBackend(device=device, profile=profile)
    raise InputError(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")


__all__ = ["Backend", "ModelTables", "SampleResult", "ScoreResult", "NumpyBackend", "get_backend", "lorentzian", "standardise", "BACKENDS"]
