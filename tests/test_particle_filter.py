import numpy as np
import pytest

from aamtrack.backends import NumpyBackend, get_backend
from aamtrack.evaluation import score_track
from aamtrack.trackers import AAMParticleFilter, AAMTracker, PFOptions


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
    a full one they stay close to uniform, and with ``partial_weights`` off they are uniform."""
    from aamtrack.shapes import normalised_error

    be = get_backend("opencl")
    partial = int(np.flatnonzero((sequence.occluded_fraction > 0.3) & (sequence.occluded_fraction < 0.5))[0])
    full = int(np.flatnonzero(sequence.occluded_fraction > 0.99)[0])
    for on in (True, False):
        pf = AAMParticleFilter(model, be, PFOptions(n_particles=300, seed=1, occlusion_threshold=1e-6,
                                                    translation_noise=4.0, partial_weights=on))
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
                assert np.sum(w * err) < 0.8 * np.mean(err)  # the weight is on the particles near the object
            elif on:  # wholly hidden: nothing to follow, the weights stay (close to) uniform
                assert 1.0 / np.sum(w * w) > 0.8 * len(w)
            else:
                np.testing.assert_allclose(w, 1.0 / len(w))
