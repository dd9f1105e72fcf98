"""Tracking quality against ground truth: per-frame normalised landmark error and occlusion
detection precision and recall."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shapes import normalised_error

GOOD_FIT = 0.05  #: normalised error below which a frame counts as tracked


@dataclass
class TrackScores:
    """Summary of one tracker on one sequence.

    errors : ``(T,)`` normalised error per frame (NaN where no estimate).
    estimated : ``(T,) bool`` frames with an estimate. occluded_declared : ``(T,) bool``.
    """

    errors: np.ndarray
    estimated: np.ndarray
    occluded_declared: np.ndarray
    truth_occluded: np.ndarray

    def _frac(self, mask):
        e = self.errors[mask]
        return float(np.mean(np.nan_to_num(e, nan=np.inf) < GOOD_FIT)) if e.size else float("nan")

    @property
    def tracked_before(self) -> float:
        """Fraction of frames before the first occluded frame with error below 0.05."""
        first = np.flatnonzero(self.truth_occluded)
        end = first[0] if first.size else len(self.errors)
        return self._frac(np.arange(len(self.errors)) < end)

    @property
    def tracked_outside(self) -> float:
        """Fraction of the frames outside the occlusion with error below 0.05."""
        return self._frac(~self.truth_occluded)

    @property
    def tracked_after(self) -> float:
        """Fraction of frames from 5 after the occlusion's end with error below 0.05."""
        occ = np.flatnonzero(self.truth_occluded)
        if not occ.size:
            return float("nan")
        return self._frac(np.arange(len(self.errors)) >= occ[-1] + 6)

    @property
    def precision(self) -> float:
        d = self.occluded_declared
        return float(np.sum(d & self.truth_occluded) / np.sum(d)) if np.any(d) else float("nan")

    @property
    def recall(self) -> float:
        t = self.truth_occluded
        return float(np.sum(self.occluded_declared & t) / np.sum(t)) if np.any(t) else float("nan")

    def summary(self) -> dict:
        return {
            "median_error": float(np.nanmedian(self.errors)) if np.any(self.estimated) else float("nan"),
            "tracked_before": self.tracked_before,
            "tracked_outside": self.tracked_outside,
            "tracked_after": self.tracked_after,
            "estimated_fraction": float(np.mean(self.estimated)),
            "occlusion_precision": self.precision,
            "occlusion_recall": self.recall,
        }


def score_track(shapes: np.ndarray, occluded_declared: np.ndarray, truth: np.ndarray, truth_occluded: np.ndarray) -> TrackScores:
    """Scores of a track ``shapes (T, n, 2)`` (NaN rows: no estimate) against ``truth (T, n, 2)``."""
    shapes = np.asarray(shapes, dtype=np.float64)
    est = np.all(np.isfinite(shapes.reshape(len(shapes), -1)), axis=1)
    err = np.full(len(shapes), np.nan)
    err[est] = normalised_error(shapes[est], truth[est])
    return TrackScores(err, est, np.asarray(occluded_declared, dtype=bool), np.asarray(truth_occluded, dtype=bool))


#: Normalised error below which a frame of a real-imagery sequence counts as tracked.
TRACKED = 0.10
#: Truth occluded fraction above which a frame counts as occluded; at or below FALSE_ALARM_BELOW
#: a declared occlusion is a false alarm (in between, a partial cover, either answer is fair).
OCCLUDED_ABOVE = 0.25
FALSE_ALARM_BELOW = 0.10
#: Truth occluded fraction at or above which a frame counts as fully occluded.
FULLY_OCCLUDED = 0.95


def occlusion_events(occluded_fraction: np.ndarray, threshold: float = OCCLUDED_ABOVE) -> list[tuple[int, int]]:
    """The runs of frames whose occluded fraction exceeds ``threshold``: ``[(first, last), ...]``
    (inclusive frame numbers)."""
    occ = np.asarray(occluded_fraction) > threshold
    edges = np.diff(np.concatenate([[0], occ.astype(np.int8), [0]]))
    return [(int(a), int(b) - 1) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))]


def real_scores(shapes: np.ndarray, declared: np.ndarray, truth: np.ndarray, occluded_fraction: np.ndarray) -> dict:
    """The real-imagery benchmark's scores of one track.

    shapes : ``(T, n, 2)`` the track (NaN rows: no estimate); declared : ``(T,) bool`` occlusion
    declared; truth : ``(T, n, 2)``; occluded_fraction : ``(T,)`` the truth's.

    Returns a dict: ``visible`` (fraction tracked, error < :data:`TRACKED`, of the frames with
    occluded fraction <= :data:`OCCLUDED_ABOVE`); ``after`` (the smallest, over the occlusions,
    fraction tracked of the frames from an occlusion's end to the next occlusion or the end);
    ``lag`` (the largest, over the occlusions, number of frames from the end to the first
    tracked frame; the window's length where it never tracks again); ``estimate_lag`` (the same
    to the first frame with any estimate); ``precision``, ``recall``, ``f1`` of the declared
    occlusion against the truth (> :data:`OCCLUDED_ABOVE`); ``false_alarms`` (declared frames
    with occluded fraction <= :data:`FALSE_ALARM_BELOW`); ``estimated_when_full`` (frames with
    an estimate though at least :data:`FULLY_OCCLUDED` covered); ``no_estimate`` (frames
    without one); ``median_error`` of the visible frames with an estimate.
    """
    shapes = np.asarray(shapes, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    frac = np.asarray(occluded_fraction, dtype=np.float64)
    declared = np.asarray(declared, dtype=bool)
    T = len(frac)
    estimated = np.all(np.isfinite(shapes.reshape(T, -1)), axis=1)
    err = np.full(T, np.inf)
    err[estimated] = normalised_error(shapes[estimated], truth[estimated])
    tracked = err < TRACKED
    visible = frac <= OCCLUDED_ABOVE
    events = occlusion_events(frac)
    after, lag, est_lag = [], [], []
    for j, (_, last) in enumerate(events):
        end = events[j + 1][0] if j + 1 < len(events) else T
        window = np.arange(last + 1, end)
        if not window.size:
            continue
        after.append(float(np.mean(tracked[window])))
        hit = np.flatnonzero(tracked[window])
        lag.append(int(hit[0]) if hit.size else int(window.size))
        hit = np.flatnonzero(estimated[window])
        est_lag.append(int(hit[0]) if hit.size else int(window.size))
    truth_occ = frac > OCCLUDED_ABOVE
    tp = int(np.sum(declared & truth_occ))
    precision = tp / int(np.sum(declared)) if np.any(declared) else float("nan")
    recall = tp / int(np.sum(truth_occ)) if np.any(truth_occ) else float("nan")
    if np.any(truth_occ):
        f1 = 2 * tp / (int(np.sum(declared)) + int(np.sum(truth_occ)))
    else:
        f1 = float("nan")
    good = err[visible & estimated]
    return {
        "frames": T,
        "visible": float(np.mean(tracked[visible])) if np.any(visible) else float("nan"),
        "after": min(after) if after else float("nan"),
        "lag": max(lag) if lag else 0,
        "estimate_lag": max(est_lag) if est_lag else 0,
        "precision": float(precision), "recall": float(recall), "f1": float(f1),
        "false_alarms": int(np.sum(declared & (frac <= FALSE_ALARM_BELOW))),
        "estimated_when_full": int(np.sum(estimated & (frac >= FULLY_OCCLUDED))),
        "no_estimate": int(np.sum(~estimated)),
        "median_error": float(np.median(good)) if good.size else float("nan"),
    }
