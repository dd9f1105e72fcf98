"""What the paper's trackers do on the built-in sequence (Hoffmann et al. 2007, Fig. 1 and
section 5), and what the defaults add: each test fails when the behaviour it names is switched
off (``bench/mutants.py`` switches them off and checks)."""

import numpy as np
import pytest

from aamtrack import shapes as sh
from aamtrack import synthetic
from aamtrack.backends import get_backend
from aamtrack.trackers import make_tracker
from aamtrack.training import train

#: tracked: RMS point error over sqrt(bbox area) below this (as bench/real.py counts it)
TRACKED = 0.10


def errors(results, landmarks) -> np.ndarray:
    """Per frame, the normalised point error of the estimate (NaN where there is none)."""
    out = np.full(len(results), np.nan)
    for r in results:
        if r.shape is not None and np.all(np.isfinite(r.shape)):
            out[r.index] = sh.normalised_error(r.shape, landmarks[r.index])
    return out


def run(name, model, sequence, paper, **options):
    tracker = make_tracker(name, model, get_backend("auto"), paper=paper, **options)
    return list(tracker.track(sequence.frames, sequence.landmarks[0]))


def recall(results, truth) -> float:
    declared = np.array([r.occluded for r in results])
    return float(np.sum(declared & truth) / max(np.sum(truth), 1))


def test_paper_aam_pf_estimates_every_frame_and_flags_the_occlusion(model, sequence):
    """The paper's AAM-PF (section 4): an estimate on every frame, the occlusion declared by
    eq. 16's criterion (more than half the particles fit badly) on at least 90% of the
    occluded frames, and the object tracked again after it."""
    res = run("aam-pf", model, sequence, paper=True, n_particles=300, seed=0)
    err = errors(res, sequence.landmarks)
    assert np.all(np.isfinite(err)), "the AAM-PF gives an estimate on every frame"
    truth = sequence.occluded()
    assert recall(res, truth) >= 0.9
    end = int(np.flatnonzero(truth).max())
    assert np.mean(err[end + 5:] < TRACKED) >= 0.9


def test_paper_ac_aam_switches_the_aam_off_under_occlusion(model, sequence):
    """The paper's AC-AAM (section 3): while the contour tracker declares an occlusion the
    AAM is off, so no estimate on at least 85% of the occluded frames; an estimate elsewhere."""
    res = run("ac-aam", model, sequence, paper=True, n_particles=300, seed=0)
    truth = sequence.occluded()
    none = np.array([r.shape is None for r in res])
    assert np.sum(none & truth) >= 0.85 * np.sum(truth)
    assert np.mean(none[~truth]) <= 0.05
    assert recall(res, truth) >= 0.85


def test_the_aam_tracker_is_lost_after_the_occlusion(model, sequence):
    """The deterministic AAM tracker (the paper's Fig. 1, its baseline): it follows the object
    before the occlusion, is drawn off by the occluder and does not find it again."""
    res = run("aam", model, sequence, paper=True)
    err = errors(res, sequence.landmarks)
    truth = sequence.occluded()
    start, end = int(np.flatnonzero(truth).min()), int(np.flatnonzero(truth).max())
    assert np.mean(err[:start - 2] < TRACKED) >= 0.95
    assert np.mean(err[end + 5:] < TRACKED) <= 0.1
    assert not any(r.occluded for r in res)  # it never says so


@pytest.fixture(scope="module")
def moved_while_hidden():
    """The built-in sequence with a long occlusion (frames 56-84): the object drifts 55 px to
    the left while it is hidden."""
    seq = synthetic.make_sequence(seed=0, occlusion=(56, 84))
    idx = seq.training_frames
    return seq, train([seq.frames[i] for i in idx], [seq.landmarks[i] for i in idx], contour=seq.contour)


def test_aam_pf_redetects_an_object_that_moved_while_hidden(moved_while_hidden):
    """With its defaults, AAM-PF searches the whole frame once the object stays lost, finds it
    where it came back and tracks it from there (the random walk alone does not reach it:
    ``redetect_after=0`` tracked 14% of the frames after the occlusion)."""
    seq, model = moved_while_hidden
    res = run("aam-pf", model, seq, paper=False, n_particles=300, seed=0)
    assert any(r.info.get("redetected") is True for r in res)
    err = errors(res, seq.landmarks)
    assert np.mean(err[84 + 3:] < TRACKED) >= 0.9
    # its states: seen before the occluder, occluded under it, lost once the global search is due
    # (from redetect_after frames on), seen again where the search finds it; every state but
    # seen is reported occluded
    states = [r.info["state"] for r in res]
    assert all(r.occluded == (st != "seen") for r, st in zip(res, states))
    runs = [st for i, st in enumerate(states[40:100]) if i == 0 or st != states[40 + i - 1]]
    assert runs == ["seen", "occluded", "lost", "seen"]
    assert states.count("occluded") == 4  # redetect_after - 1, then lost
    back = states.index("lost") + states[states.index("lost"):].index("seen")
    assert res[back].info["redetected"] is True


def test_paper_ac_aam_with_uniform_weights_under_occlusion_tracks_after_it(model, sequence):
    """The paper does not say how the contour filter weighs its particles while it declares an
    occlusion. Under eq. 12's weights the occluder's edges can drag the contour off (this
    sequence, 500 particles, seed 0: the paper's AC-AAM tracks none of the frames after the
    occlusion; bench/paper.py); with uniform weights (``uniform_when_occluded``, the default)
    the contour random-walks where the object was hidden and the AAM finds it again."""
    res = run("ac-aam", model, sequence, paper=True, n_particles=500, seed=0, uniform_when_occluded=True)
    err = errors(res, sequence.landmarks)
    end = int(np.flatnonzero(sequence.occluded()).max())
    assert np.mean(err[end + 5:] < TRACKED) >= 0.9


def measurement(n, bad, logw):
    from aamtrack.trackers.aam_pf import Measurement

    return Measurement(np.zeros((n, 4)), np.zeros((n, 2)), np.ones(n), np.ones(n), logw, bad, np.zeros(n, np.int32))


@pytest.mark.parametrize("uniform", [True, False])
def test_when_every_particle_fits_badly_the_weights_are_uniform_or_eq_17s(model, uniform):
    """``uniform_when_bad`` (the default): the differences in rho of particles that all fit
    badly are the occluder's, so they weigh the same; off (the paper's): eq. 17's weights."""
    n = 37
    pf = make_tracker("aam-pf", model, get_backend("auto"), n_particles=n, seed=0, partial_weights=False,
                      uniform_when_bad=uniform)
    logw = -np.random.default_rng().uniform(1.0, 5.0, n)
    w = pf._weights(measurement(n, np.ones(n, bool), logw)).w
    expected = np.full(n, 1.0 / n) if uniform else np.exp(logw - logw.max()) / np.exp(logw - logw.max()).sum()
    np.testing.assert_allclose(w, expected, rtol=1e-12)
    # where some fit, eq. 17's weights either way
    some = np.zeros(n, bool)
    some[:30] = True
    np.testing.assert_allclose(pf._weights(measurement(n, some, logw)).w, np.exp(logw) / np.exp(logw).sum(), rtol=1e-12)


@pytest.mark.parametrize("resume", [True, False])
def test_eq_14_resumes_under_the_occlusion_flag_only_with_resume_early(model, sequence, resume):
    """While the flag is up (most particles fit badly) and the estimate itself fits the frame,
    ``resume_early`` (the default) predicts by eq. 14 again; off (the paper's), eq. 15's random
    walk goes on until the flag is down."""
    pf = make_tracker("aam-pf", model, get_backend("auto"), n_particles=100, seed=0, resume_early=resume)
    frame = sequence.frames[0].astype(np.float32)
    pf.start(frame, sequence.landmarks[0])
    pf.occluded = True
    fh = pf.backend.as_frame(frame)
    assert pf._estimate_fits(fh, pf.p_est, pf.c_est) is resume
    pf.occluded = False
    assert pf._estimate_fits(fh, pf.p_est, pf.c_est) is True
