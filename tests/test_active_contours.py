import numpy as np

from aamtrack.backends import get_backend
from aamtrack.evaluation import score_track
from aamtrack.trackers import ACAAMTracker, ACOptions, ACTracker
from aamtrack.trackers.ac import contour_points_of, shape_from_contour


def test_ac_aam_switches_the_aam_off_under_occlusion_and_resumes(model, sequence):
    tracker = ACAAMTracker(model, get_backend("opencl"), ACOptions(n_particles=500, seed=4))
    res = list(tracker.track(sequence.frames.astype(np.float32), sequence.landmarks[0]))
    shapes = np.array([r.shape if r.shape is not None else np.full((model.n_points, 2), np.nan) for r in res])
    occ = np.array([r.occluded for r in res])
    est = np.isfinite(shapes[:, 0, 0])
    truly = sequence.occluded_fraction > 0.5
    outside = ~sequence.occluded(0.25)
    assert np.mean(~est[truly]) >= 0.8  # no AAM estimate on the truly occluded frames
    assert np.mean(est[outside]) >= 0.95  # an estimate outside the occlusion
    s = score_track(shapes, occ, sequence.landmarks, sequence.occluded(0.25))
    assert np.mean(s.errors[est] < 0.05) >= 0.9
    after = np.arange(len(res)) >= np.flatnonzero(sequence.occluded(0.25))[-1] + 6
    assert np.all(s.errors[after] < 0.05)
    assert s.precision >= 0.8 and s.recall >= 0.8
    assert all(r.info["contour"] is not None for r in res)


def test_ac_tracker_detects_the_occlusion(model, sequence):
    tracker = ACTracker(model, get_backend("opencl"), ACOptions(n_particles=300, seed=1))
    res = list(tracker.track(sequence.frames[:70].astype(np.float32), sequence.landmarks[0]))
    occ = np.array([r.occluded for r in res])
    assert not occ[:50].any() and occ[sequence.occluded_fraction[:70] > 0.9].all()
    assert all(np.all(np.isfinite(r.shape)) for r in res)


def test_shape_from_contour_inverts_contour_points(model, sequence):
    s = sequence.landmarks[12]
    np.testing.assert_allclose(shape_from_contour(model, contour_points_of(model, s)), s)
