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
