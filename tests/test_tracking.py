import numpy as np
import pytest

from aamtrack import synthetic
from aamtrack.backends import get_backend
from aamtrack.evaluation import score_track
from aamtrack.trackers import AAMTracker


@pytest.mark.slow
def test_deterministic_tracker_is_lost_by_the_occlusion_and_only_by_it(model, sequence):
    """The paper's Fig. 1: the deterministic tracker follows the object until the occluder
    arrives and is lost after it. The same tracker on the same sequence without the occluder
    tracks those frames, so what loses it is the occlusion, not a broken search."""
    clear = synthetic.make_sequence(seed=0, occlusion=(10_000, 10_013))  # the occluder never comes
    assert clear.occluded_fraction.max() == 0 and np.allclose(clear.landmarks, sequence.landmarks)
    first_occluded = np.flatnonzero(sequence.occluded_fraction > 0)[0]
    after = np.arange(sequence.n_frames) > np.flatnonzero(sequence.occluded_fraction > 0)[-1] + 5
    errors = {}
    for name, seq in (("occluded", sequence), ("clear", clear)):
        tracker = AAMTracker(model, get_backend("auto"))
        shapes = np.array([r.shape for r in tracker.track(seq.frames.astype(np.float32), seq.landmarks[0])])
        s = score_track(shapes, np.zeros(len(shapes), bool), seq.landmarks, seq.occluded())
        errors[name] = s.errors
        assert np.all(s.errors[:first_occluded] < 0.05), name  # tracked before the occlusion
    assert np.all(errors["clear"][after] < 0.05)  # without the occluder: tracked throughout
    assert np.mean(errors["occluded"][after] > 0.1) >= 0.9  # with it: lost after, and stays lost
