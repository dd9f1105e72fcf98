import numpy as np

from aamtrack.backends import NumpyBackend
from aamtrack.evaluation import score_track
from aamtrack.trackers import AAMTracker


def test_deterministic_tracker_before_and_after_the_occlusion(model, sequence):
    tracker = AAMTracker(model, NumpyBackend())
    shapes = np.array([r.shape for r in tracker.track(sequence.frames.astype(np.float32), sequence.landmarks[0])])
    s = score_track(shapes, np.zeros(len(shapes), bool), sequence.landmarks, sequence.occluded())
    first_occluded = np.flatnonzero(sequence.occluded_fraction > 0)[0]
    assert np.all(s.errors[:first_occluded] < 0.05)
    # The paper's Fig. 1: the deterministic tracker loses the target under occlusion and does not recover.
    assert s.tracked_after < 0.2
