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
