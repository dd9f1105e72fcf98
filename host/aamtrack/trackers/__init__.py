"""Trackers of Hoffmann, Herbst and Hunter (VISAPP 2007), one class each, one result type."""

from __future__ import annotations

from .aam import AAMTracker
from .aam_pf import AAMParticleFilter, PFOptions
from .base import FrameResult, Tracker

TRACKERS = {"aam": AAMTracker, "aam-pf": AAMParticleFilter}


def make_tracker(name: str, model, backend=None, **options) -> Tracker:
    """Build a tracker by its command-line name (``aam``, ...)."""
    from ..errors import InputError

    try:
        cls = TRACKERS[name]
    except KeyError:
        raise InputError(f"unknown tracker {name!r}; choose one of {', '.join(TRACKERS)}") from None
    return cls(model, backend, **options)


__all__ = ["AAMParticleFilter", "PFOptions", "AAMTracker", "FrameResult", "Tracker", "TRACKERS", "make_tracker"]
