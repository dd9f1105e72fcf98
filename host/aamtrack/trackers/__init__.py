"""Trackers of Hoffmann, Herbst and Hunter (VISAPP 2007), one class each, one result type."""

from __future__ import annotations

from .aam import AAMTracker
from .aam_pf import AAMParticleFilter, PFOptions
from .ac import ACOptions, ACTracker
from .ac_aam import ACAAMOptions, ACAAMTracker
from .base import FrameResult, Tracker

TRACKERS = {"aam": AAMTracker, "ac": ACTracker, "ac-aam": ACAAMTracker, "aam-pf": AAMParticleFilter}
#: The tracker the command line and the API run unless told: the one that keeps and finds the
#: object through occlusions on the real-imagery benchmark (bench/real.py).
DEFAULT_TRACKER = "aam-pf"

#: The options dataclass of each tracker that has one (the command line builds its flags from these).
TRACKER_OPTIONS = {"ac": ACOptions, "ac-aam": ACAAMOptions, "aam-pf": PFOptions}

#: The trackers that run the AAM search, and so take ``max_iter``.
AAM_SEARCHING = ("aam", "ac-aam", "aam-pf")


#: The options that give each tracker exactly as Hoffmann, Herbst and Hunter (2007) wrote it
#: (docs/paper.md): aam-pf without the fit check, re-detection, refinement, recovery updates,
#: growing noise, partial-occlusion weights, hierarchical scoring, the light test, uniform
#: weights when every particle fits badly and eq. 14 resumed under the occlusion flag; ac-aam
#: with the contour's own occlusion test, no restarts, and eq. 12's weights under occlusion
#: (as ac). ``aam`` is the paper's already.
PAPER_OPTIONS = {
    "aam-pf": {"verify": False, "redetect_after": 0, "refine_iterations": 0, "recovery_updates": 0,
               "occlusion_spread": 0.0, "partial_weights": False, "score_subset": 1,
               "light_field": 0.0, "uniform_when_bad": False, "resume_early": False, "velocity": False},
    "ac-aam": {"verify": False, "restarts": 0, "uniform_when_occluded": False},
    "ac": {"uniform_when_occluded": False},
}


def make_tracker(name: str, model, backend=None, max_iter: int | None = None, paper: bool = False,
                 **options) -> Tracker:
    """Build a tracker by its command-line name (``aam``, ``ac``, ``ac-aam``, ``aam-pf``).

    ``options``: fields of the tracker's options dataclass (:data:`TRACKER_OPTIONS`); a name
    that is not one of them is a ``TypeError``. ``max_iter``: for the trackers that search.
    ``paper``: start from the paper's options (:data:`PAPER_OPTIONS`) instead of the defaults;
    ``options`` still override them.
    """
    from ..errors import InputError

    try:
        cls = TRACKERS[name]
    except KeyError:
        raise InputError(f"unknown tracker {name!r}; choose one of {', '.join(TRACKERS)}") from None
    if name not in TRACKER_OPTIONS and options:
        raise TypeError(f"the {name} tracker takes no options, got {', '.join(map(repr, sorted(options)))}")
    kw = {} if max_iter is None or name not in AAM_SEARCHING else {"max_iter": max_iter}
    if paper:
        options = {**PAPER_OPTIONS.get(name, {}), **options}
    return cls(model, backend, **kw, **options)


__all__ = ["DEFAULT_TRACKER", "ACAAMOptions", "ACAAMTracker", "ACOptions", "ACTracker", "AAMParticleFilter", "PFOptions", "AAMTracker", "FrameResult", "Tracker",
           "TRACKERS", "TRACKER_OPTIONS", "PAPER_OPTIONS", "make_tracker"]
