import numpy as np
import pytest

from aamtrack.backends import NumpyBackend, get_backend
from aamtrack.evaluation import score_track
from aamtrack.trackers import AAMParticleFilter, AAMTracker, PFOptions, make_tracker
from aamtrack import shapes as sh
from aamtrack import synthetic
from aamtrack.training import train


def run(tracker, seq, n=None):
    frames = seq.frames[:n] if n else seq.frames
    res = list(tracker.track(frames.astype(np.float32), seq.landmarks[0]))
    shapes = np.array([r.shape for r in res])
    occ = np.array([r.occluded for r in res])
    return res, shapes, occ


@pytest.mark.slow
def test_particle_filter_tracks_through_the_occlusion(model, sequence):
    # seed 0: the seed on which frame 65 (20% still covered) was reported occluded before the
    # occlusion could end on a fit that passes the check
    tracker = AAMParticleFilter(model, get_backend("opencl"), PFOptions(n_particles=1000, seed=0))
    res, shapes, occ = run(tracker, sequence)
    assert len(res) == sequence.n_frames and np.all(np.isfinite(shapes))  # an estimate on every frame
    s = score_track(shapes, occ, sequence.landmarks, sequence.occluded(0.25))
    assert s.tracked_outside >= 0.95
    assert s.tracked_after == 1.0
    assert s.precision >= 0.8 and s.recall >= 0.8
    # the occlusion ends as soon as a fit passes the check again, not when most particles have
    # caught up with the object
    assert s.precision == 1.0
    # the deterministic tracker beside it on the same sequence does not recover
    det = AAMTracker(model, get_backend("opencl"))
    _, dshapes, docc = run(det, sequence)
    assert score_track(dshapes, docc, sequence.landmarks, sequence.occluded(0.25)).tracked_after < 0.2


def test_same_seed_same_track(model, sequence):
    a = run(AAMParticleFilter(model, get_backend("opencl"), PFOptions(n_particles=200, seed=5)), sequence, 25)[1]
    b = run(AAMParticleFilter(model, get_backend("opencl"), PFOptions(n_particles=200, seed=5)), sequence, 25)[1]
    np.testing.assert_array_equal(a, b)


def test_opencl_and_numpy_backends_give_the_same_track(model, sequence):
    """Float32 kernels vs the float64 reference: the weights differ by ~1e-5 relative, which can
    flip a resampled copy now and then; the estimates stay within 0.2% of the object size."""
    from aamtrack.shapes import normalised_error
    a = run(AAMParticleFilter(model, get_backend("opencl"), PFOptions(n_particles=150, seed=2)), sequence, 20)[1]
    b = run(AAMParticleFilter(model, NumpyBackend(), PFOptions(n_particles=150, seed=2)), sequence, 20)[1]
    assert np.max(normalised_error(a, b)) < 2e-3


def test_all_particles_off_the_image_is_flagged_and_finite(model, sequence):
    tracker = AAMParticleFilter(model, get_backend("opencl"), PFOptions(n_particles=100, seed=0))
    tracker.start(sequence.frames[0].astype(np.float32), sequence.landmarks[0])
    tracker.p_est = tracker.p_est + [0, 0, 5000, 5000]  # move everything far off the image
    tracker.P = tracker.P + [0, 0, 5000, 5000]
    r = tracker.step(sequence.frames[1].astype(np.float32))
    assert r.occluded and r.info["degenerate"] and np.all(np.isfinite(r.shape))


def test_options_are_checked(model):
    from aamtrack.errors import InputError
    with pytest.raises(InputError):
        AAMParticleFilter(model, NumpyBackend(), PFOptions(n_particles=0))
    with pytest.raises(InputError):
        AAMParticleFilter(model, NumpyBackend(), PFOptions(resampler="nope"))
    with pytest.raises(InputError):
        AAMParticleFilter(model, NumpyBackend(), PFOptions(sigma=-1.0))


def test_partial_occlusion_weights_come_from_the_visible_part(model, sequence):
    """Every particle fits badly by its total error (a threshold no particle passes): under a
    partial occluder the robust error still weighs the particles near the object highest; under
    a full one they stay close to uniform, and with ``partial_weights`` off they are uniform.
    The robust error on every pixel (``score_subset=1``) carries the bar; the default's
    hierarchical one (the cloud on a pixel subset, its best fifth on every pixel) must give
    nearly its weights."""
    from aamtrack.shapes import normalised_error

    be = get_backend("opencl")
    partial = int(np.flatnonzero((sequence.occluded_fraction > 0.3) & (sequence.occluded_fraction < 0.5))[0])
    full = int(np.flatnonzero(sequence.occluded_fraction > 0.99)[0])
    exact = {}
    for on, subset in ((True, 1), (True, PFOptions().score_subset), (False, PFOptions().score_subset)):
        pf = AAMParticleFilter(model, be, PFOptions(n_particles=300, seed=1, occlusion_threshold=1e-6,
                                                    translation_noise=4.0, partial_weights=on, score_subset=subset))
        fit = pf.fitter.fit_from_shape(sequence.frames[partial], sequence.landmarks[partial])
        P, C = pf._around(fit.pose, fit.appearance)
        for t in (partial, full):
            frame = be.as_frame(sequence.frames[t])
            meas = pf._measure(frame, P, C)
            assert np.all(meas.bad)
            w = pf._weights(meas, frame).w
            if on and t == partial:
                err = normalised_error(model.image_shape(P, C), sequence.landmarks[t])
                assert w.max() > 2.0 / len(w)  # not uniform
                ratio = np.sum(w * err) / np.mean(err)
                if subset == 1:
                    assert ratio < 0.8  # the weight is on the particles near the object
                    exact = {"w": w, "ratio": ratio}
                else:  # the subset's weights: within 0.1 of the exact ones (L1; uniform ones are 0.57 off)
                    assert np.abs(w - exact["w"]).sum() < 0.1 and abs(ratio - exact["ratio"]) < 0.02
            elif on:  # wholly hidden: nothing to follow, the weights stay (close to) uniform
                assert 1.0 / np.sum(w * w) > 0.8 * len(w)
            else:
                np.testing.assert_allclose(w, 1.0 / len(w))


@pytest.mark.parametrize("group", [1, 3, 8])
@pytest.mark.parametrize("step", [2, 5, 8])
def test_pixel_subset_is_whole_groups_shared_by_triangle_size(model, step, group):
    """One in ``step`` pixels, each triangle's share whole groups of ``group`` (or all its
    pixels), in proportion to its size and spread over its pixels; the default group is the
    OpenCL runs kernels' vector width, so a subset fills their vectors."""
    from aamtrack.backends.base import SUBSET_GROUP, group_by_triangle
    from aamtrack.backends.opencl import RUNS_VECTOR

    assert SUBSET_GROUP == RUNS_VECTOR
    tables = model.backend_tables()
    m = tables.n_pixels
    sub, keep = tables.subset(step, group)
    assert np.all(np.diff(keep) > 0) and keep[0] >= 0 and keep[-1] < m
    np.testing.assert_array_equal(sub.pixel_vertices, tables.pixel_vertices[keep])
    np.testing.assert_array_equal(sub.pixel_weights, tables.pixel_weights[keep])
    np.testing.assert_array_equal(sub.mean_texture, tables.mean_texture[keep])
    np.testing.assert_array_equal(sub.texture_basis, tables.texture_basis[keep])
    n_groups = max(1, round(m / (step * group)))
    tris, order, counts = group_by_triangle(tables.pixel_vertices)
    first = np.concatenate([[0], np.cumsum(counts)])
    kept = np.isin(order, keep)
    per_pixel = n_groups * group / m  # the kept share of a triangle's pixels, before whole groups
    short = 0  # pixels the groups of triangles smaller than a group lack
    for t in range(len(tris)):
        ranks = np.flatnonzero(kept[first[t]:first[t + 1]])  # places in the triangle's texture order
        n, c = len(ranks), counts[t]
        if n == c and n % group:  # a triangle smaller than its one group keeps all its pixels
            assert c < group
            short += group - c
        else:
            assert n % group == 0 and abs(n - c * per_pixel) < group  # whole groups, in proportion
        if n > 1:  # spread over the triangle: even gaps between the kept places
            gaps = np.diff(ranks)
            assert gaps.min() >= np.floor(c / n) and gaps.max() <= np.ceil(c / n)
    assert len(keep) + short == n_groups * group and abs(n_groups * group - m / step) <= group / 2
    assert tables.subset(1)[1].tolist() == list(range(m))
    with pytest.raises(ValueError, match="positive integer"):
        tables.subset(0)
    with pytest.raises(ValueError, match="positive integer"):
        tables.subset(4, 0)


def test_pixel_subset_fills_the_run_vectors():
    """A mesh of 68 points (many small triangles, as a face model's): one in 8 pixels in groups of 8 takes about
    one vector of the runs kernels per 8 pixels, where one in 8 of each triangle's own pixels
    (``group=1``) left a third of their lanes empty or more."""
    from test_kernels import random_tables
    from aamtrack.backends.opencl import RUNS_VECTOR, triangle_runs

    _, tables = random_tables(np.random.default_rng(5), n_points=68, target_pixels=5000)
    vectors = {}
    for group in (1, RUNS_VECTOR):
        sub, keep = tables.subset(8, group)
        vectors[group] = triangle_runs(sub).n_run_pixels // RUNS_VECTOR
    small = np.sum(np.unique(tables.pixel_vertices, axis=0, return_counts=True)[1] < RUNS_VECTOR)
    assert vectors[RUNS_VECTOR] <= np.ceil(len(keep) / RUNS_VECTOR) + small
    assert vectors[RUNS_VECTOR] < 0.7 * vectors[1]


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_hierarchical_scoring_rescores_the_best_on_every_pixel(model, sequence, backend):
    """The cloud scored on 1 pixel in 4: the best tenth by that score carries its score on every
    pixel, the rest their subset score scaled to the whole texture; ``score_subset=1`` (the
    paper's) scores every particle on every pixel, and the default is 1 in 8."""
    be = get_backend(backend)
    full = AAMParticleFilter(model, be, PFOptions(n_particles=200, seed=1, score_subset=1))
    hier = AAMParticleFilter(model, be, PFOptions(n_particles=200, seed=1, score_subset=4, rescore=0.1))
    assert full.subset is None and hier.subset[1] < model.n_pixels / 3
    assert PFOptions().score_subset == 8 and AAMParticleFilter(model, be, PFOptions(n_particles=10)).subset is not None
    assert make_tracker("aam-pf", model, be, paper=True).subset is None
    frame = be.upload(sequence.frames[3].astype(np.float32))
    full.start(sequence.frames[0].astype(np.float32), sequence.landmarks[0])
    P, C = full._predict(frame)
    a = full._measure(frame, P, C, cloud=True)
    b = hier._measure(frame, P, C, cloud=True)
    handle, m_sub = hier.subset
    sub = be.score(handle, frame, model.image_shape(P, model.clip_appearance(C)), model.clip_appearance(C), hier.opt.sigma_s)
    best = np.argsort(np.asarray(sub.rho, np.float64), kind="stable")[:20]
    rest = np.setdiff1d(np.arange(200), best)
    np.testing.assert_allclose(b.E[best], a.E[best], rtol=1e-6)
    np.testing.assert_allclose(b.rho[best], a.rho[best], rtol=1e-6)
    np.testing.assert_allclose(b.E[rest], model.n_pixels / m_sub * np.asarray(sub.E, np.float64)[rest], rtol=1e-6)
    # the subset's estimate of E is close to the whole texture's
    assert np.median(np.abs(b.E[rest] / a.E[rest] - 1)) < 0.15
    # the few states of a check are scored on every pixel
    np.testing.assert_allclose(hier._measure(frame, P[:3], C[:3]).E, a.E[:3], rtol=1e-6)
    # the robust error (the partial-occlusion weights') the same way: the best tenth by the
    # subset's robust error on every pixel, the rest scaled
    Cc = model.clip_appearance(C)
    shapes = model.image_shape(P, Cc)
    robust = np.asarray(hier._hierarchical_scores(frame, shapes, Cc, 0.5)[0])
    sub_r = np.asarray(be.score(handle, frame, shapes, Cc, 1.0, 0.5).E, np.float64)
    full_r = np.asarray(be.score(hier.prepared, frame, shapes, Cc, 1.0, 0.5).E, np.float64)
    best_r = np.argsort(sub_r, kind="stable")[:20]
    rest_r = np.setdiff1d(np.arange(200), best_r)
    np.testing.assert_allclose(robust[best_r], full_r[best_r], rtol=1e-6)
    np.testing.assert_allclose(robust[rest_r], model.n_pixels / m_sub * sub_r[rest_r], rtol=1e-6)
    assert not np.allclose(full_r, a.E)  # it is the robust error, not eq. 4's


def test_redetection_searches_at_the_scale_last_reported(model, sequence):
    """While the object is lost the estimate random-walks (and can settle on an occluder of
    another size); the re-detection's scale range is centred on the last estimate reported as
    the object, and the search finds it there."""
    be = get_backend("opencl")
    pf = AAMParticleFilter(model, be, PFOptions(n_particles=100, seed=0))
    frames = sequence.frames.astype(np.float32)
    pf.start(frames[0], sequence.landmarks[0])
    for t in range(1, 4):
        r = pf.step(frames[t])
    assert not r.occluded
    reported = float(pf.relocator.last_scale)
    np.testing.assert_allclose(reported, pf.p_est[:2] @ [1, 0] + 1, rtol=0.05)
    # the estimate wandered to 0.6 of that scale (as onto a smaller face)
    s = 1 + pf.p_est[0]
    pf.p_est = pf.p_est.copy()
    pf.p_est[:2] = [0.6 * s - 1, 0.6 * pf.p_est[1]]
    seen = []
    detect = pf.detector.detect
    pf.detector.detect = lambda frame, scale=None, **kw: seen.append(scale) or detect(frame, scale=scale, **kw)
    pf.relocator.lost_frames = pf.opt.redetect_after - 1
    assert pf._redetect(be.as_frame(frames[4]), r) is r and seen == []  # not lost long enough
    pf.relocator.lost_frames += 1
    res = pf._redetect(be.as_frame(frames[4]), r)
    assert seen == [reported]
    assert res.info["redetected"] and not res.occluded
    assert pf.relocator.last_scale == pytest.approx(float(np.hypot(1 + res.pose[0], res.pose[1])))


@pytest.mark.parametrize("limit, rescored", [(20, 20), (0, 100), (500, 100)])
def test_hierarchical_scoring_rescores_at_most_the_limit(model, sequence, limit, rescored):
    """``rescore_limit`` caps how many of the best by the subset's score are scored again on
    every pixel (0: no cap); the others keep the subset's score scaled. The default cap is
    2000, which 0.2 of 10,000 particles reaches and no default cloud below it."""
    be = get_backend("opencl")
    assert PFOptions().rescore_limit == 2000
    pf = AAMParticleFilter(model, be, PFOptions(n_particles=200, seed=3, rescore=0.5, rescore_limit=limit))
    frame = be.upload(sequence.frames[5].astype(np.float32))
    fit = pf.fitter.fit_from_shape(sequence.frames[5], sequence.landmarks[5])
    P, C = pf._around(fit.pose, fit.appearance)
    C = model.clip_appearance(C)
    shapes = model.image_shape(P, C)
    E = np.asarray(pf._hierarchical_scores(frame, shapes, C, None)[0])
    handle, m_sub = pf.subset
    sub = be.score(handle, frame, shapes, C, pf.opt.sigma_s)
    full = np.asarray(be.score(pf.prepared, frame, shapes, C, pf.opt.sigma_s).E, np.float64)
    best = np.argsort(np.asarray(sub.rho, np.float64), kind="stable")[:rescored]
    rest = np.setdiff1d(np.arange(200), best)
    np.testing.assert_allclose(E[best], full[best], rtol=1e-6)
    np.testing.assert_allclose(E[rest], model.n_pixels / m_sub * np.asarray(sub.E, np.float64)[rest], rtol=1e-6)
    assert not np.allclose(E[rest], full[rest], rtol=1e-3)  # the subset's estimate is not the full score


def test_the_frame_median_is_numpys():
    from aamtrack.trackers.aam_pf import median

    rng = np.random.default_rng()
    for n in (1, 2, 3, 100, 101, 1000):
        x = rng.normal(size=n)
        assert median(x) == float(np.median(x))
        ints = rng.integers(0, 50, n).astype(np.int32)
        assert median(ints) == float(np.median(ints))
        x[rng.integers(n)] = np.nan
        assert np.isnan(median(x)) and np.isnan(np.median(x))
        x[:] = np.inf
        assert median(x) == np.inf


def test_an_estimate_that_fails_the_fit_check_is_partly_seen(model, sequence):
    """Most particles fit, but the estimate is not the object as trained (here: a fit check no
    fit passes): the frame is partly seen, reported occluded, and the next prediction
    random-walks instead of following the AAM update; without verification it is seen."""
    be = get_backend("opencl")
    frames = sequence.frames.astype(np.float32)
    for verify, expected in ((True, "partly seen"), (False, "seen")):
        pf = AAMParticleFilter(model, be, PFOptions(n_particles=100, seed=0, accept_error=1e-6, accept_light=0.0,
                                                    accept_field=0.0, verify=verify))
        pf.start(frames[0], sequence.landmarks[0])
        for t in range(1, 4):
            r = pf.step(frames[t])
            assert r.info["n_bad"] < 50  # most particles fit: not the paper's occlusion
            assert r.info["state"] == expected and r.occluded == verify
            assert pf.estimate_fits is not verify


@pytest.fixture(scope="module")
def fast_motion():
    """Every 4th frame of the built-in sequence at 2.5 times its speed, its occluder out of
    sight: the object moves up to 21 px (17% of its size) a frame."""
    seq = synthetic.make_sequence(seed=0, speed=2.5, occlusion=(500, 501))
    idx = seq.training_frames
    model = train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)
    return model, seq.frames[::4], seq.landmarks[::4]


def test_fast_motion_is_followed_by_the_estimate_s_velocity(fast_motion):
    """The prediction starts from the last estimate moved as it moved over the frame before
    (``velocity``, the default): the object is tracked on every frame and nothing is called
    occluded; from the last estimate alone (the paper's eq. 14) the AAM update does not reach
    it and the track slips."""
    model, frames, truth = fast_motion

    def run(velocity):
        tr = make_tracker("aam-pf", model, get_backend("auto"), n_particles=300, seed=0, velocity=velocity)
        res = list(tr.track(frames, truth[0]))
        err = np.array([sh.normalised_error(r.shape, truth[r.index]) for r in res])
        return float(np.mean(err < 0.05)), sum(r.occluded for r in res)

    tracked, flagged = run(True)
    assert tracked == 1.0 and flagged == 0
    tracked_still, flagged_still = run(False)
    assert tracked_still < 0.9 and flagged_still >= 3
