import numpy as np
import pytest

from aamtrack.backends import get_backend
from aamtrack.evaluation import score_track
from aamtrack.trackers import ACAAMTracker, ACOptions, ACTracker


@pytest.mark.slow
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
    np.testing.assert_allclose(model.shape_from_contour(model.contour_points(s)), s)


def test_shape_from_a_partial_open_contour(sequence):
    """The least-squares branch (an open contour over part of the points, like the iBUG jaw):
    a model shape is recovered exactly from its contour points, under any pose; a training
    shape closely; and the contour points themselves are followed."""
    from aamtrack import shapes as sh
    from aamtrack.training import TrainingOptions, train
    idx = sequence.training_frames
    model = train([sequence.frames[i] for i in idx], [sequence.landmarks[i] for i in idx], TrainingOptions(n_levels=1),
                  contour="0-8:open")
    assert not model.contour.closed and len(model.contour.indices) == 9 < model.n_points
    rng = np.random.default_rng(5)
    for _ in range(5):
        c = rng.normal(size=model.n_modes) * model.appearance_sd * 0.5
        p = sh.pose_from_similarity(rng.uniform(0.5, 2), rng.uniform(-0.5, 0.5), *rng.uniform(50, 200, 2))
        truth = model.image_shape(p, c)
        got = model.shape_from_contour(model.contour_points(truth))
        assert np.max(sh.normalised_error(got, truth)) < 1e-6
    for i in idx:  # a training shape lies near the model: within 0.5% (the mean shape posed there: 0.5-3%)
        truth = sequence.landmarks[i]
        got = model.shape_from_contour(model.contour_points(truth))
        assert sh.normalised_error(got, truth) < 5e-3
        assert sh.normalised_error(model.contour_points(got), model.contour_points(truth)) < 5e-3


@pytest.mark.parametrize("size", [1, 2, 7, 1000, 1001, 172_801, 262_143, 262_144, 1_555_200])
def test_edge_thresholds_median_is_numpys(size):
    """The edge map's median (one partition; on large arrays a sample's bracket, the values in
    it sorted, all of them where it misses) is np.median's value: ties, odd and even sizes,
    heavy tails, sorted, one-valued, two-valued and mostly zero arrays, and ones whose strided
    samples lie above the middle or see one value, of a copy or in place."""
    from aamtrack.edgemap import _median

    rng = np.random.default_rng(size)
    misleading = rng.random(size)
    one_seen = rng.random(size)
    for d in (4096, 16384):  # a strided sample of 4096 or 16384 sees values above the middle, or only 50
        if size // d > 1:
            misleading[::size // d] += 10.0
            one_seen[::size // d] = 50.0
    for a in (rng.random(size), rng.integers(0, 4, size), rng.standard_cauchy(size), np.sort(rng.random(size)),
              np.full(size, 3.0), np.where(rng.random(size) < 0.5, 0.0, 7.0), misleading, one_seen,
              np.where(rng.random(size) < 0.8, 0.0, rng.random(size))):
        a = a.astype(np.float32)
        want = float(np.median(a))
        assert _median(a.reshape(1, -1)) == want
        work = a.copy()
        assert _median(work, in_place=True) == want


def test_oriented_edge_map_codes_only_the_edges(sequence):
    """Each Canny edge pixel carries 1 + its gradient's direction bin; the others 0."""
    import cv2

    from aamtrack.edgemap import BLUR_SIGMA, direction_bins, edge_map, oriented_edge_map

    frame = sequence.frames[3]
    edges, codes = edge_map(frame), oriented_edge_map(frame)
    img = cv2.GaussianBlur(frame.astype(np.float32), (0, 0), BLUR_SIGMA)
    gx, gy = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    assert edges.any()
    np.testing.assert_array_equal(codes, np.where(edges != 0, direction_bins(gx, gy) + 1, 0))
