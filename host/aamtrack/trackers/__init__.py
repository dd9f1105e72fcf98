"""Trackers of Hoffmann, Herbst and Hunter (VISAPP 2007), one class each, one result type."""

from __future__ import annotations

from .aam import AAMTracker
from .ac import ACOptions, ACTracker
from .ac_aam import ACAAMTracker
from .aam_pf import AAMParticleFilter, PFOptions
from .base import FrameResult, Tracker

TRACKERS = {"aam": AAMTracker, "ac": ACTracker, "ac-aam": ACAAMTracker, "aam-pf": AAMParticleFilter}


def make_tracker(name: str, model, backend=None, **options) -> Tracker:
    """Build a tracker by its command-line name (``aam``, ...)."""
    from ..errors import InputError

    try:
        cls = TRACKERS[name]
    except KeyError:
        raise InputError(f"unknown tracker {name!r}; choose one of {', '.join(TRACKERS)}") from None
    if cls is ACTracker:
        options.pop("max_iter", None)
    return cls(model, backend, **options)


__all__ = ["ACAAMTracker", "ACOptions", "ACTracker", "AAMParticleFilter", "PFOptions", "AAMTracker", "FrameResult", "Tracker", "TRACKERS", "make_tracker"]
