"""Light is not occlusion: the built-in sequence under a gain that swings from x0.5 to x1.5 and a
shadow edge (60% dark) sweeping across it twice. With no occluder the default trackers report
(almost) nothing, and it is the fit check's light test that keeps them quiet; with the occluder
they still report it."""

import numpy as np
import pytest

from aamtrack import shapes as sh
from aamtrack import synthetic
from aamtrack.backends import get_backend
from aamtrack.trackers import make_tracker
from conftest import bench_module

cp = bench_module("composite")

SWEEP = cp.Keyframes((0, 40, 80, 114), ((1.1, 0.6), (-0.1, 0.6), (1.1, 0.6), (-0.1, 0.6)))
GAIN = cp.Keyframes((0, 40, 80, 114), ((0.5,), (1.5,), (0.6,), (1.4,)))


def lit(seq):
    """The sequence's frames under :data:`GAIN` and :data:`SWEEP` (clipped to 0-255)."""
    h, w = seq.frames.shape[1:3]
    return np.stack([np.clip(f * cp.shadow_mask((w, h), *SWEEP.at(t)) * GAIN.at(t)[0], 0, 255)
                     for t, f in enumerate(seq.frames.astype(np.float32))]).astype(np.float32)


@pytest.fixture(scope="module")
def clear():
    """The built-in sequence with its occluder out of sight, under the light."""
    seq = synthetic.make_sequence(seed=0, occlusion=(500, 501))
    assert seq.occluded_fraction.max() == 0.0
    return seq, lit(seq)


def track(name, model, frames, init, **options):
    return list(make_tracker(name, model, get_backend("auto"), seed=0, **options).track(frames, init))


@pytest.mark.parametrize("name", ["aam-pf", "ac-aam"])
def test_light_and_a_shadow_are_not_reported_as_occlusion(name, model, clear):
    seq, frames = clear
    res = track(name, model, frames, seq.landmarks[0])
    err = np.array([sh.normalised_error(r.shape, seq.landmarks[r.index]) for r in res if not r.occluded])
    assert sum(r.occluded for r in res) <= 2 and np.all(err < 0.1)  # and tracked wherever it reports the object
    # the fit check's error alone takes the light for an occluder
    plain = track(name, model, frames, seq.landmarks[0], accept_light=0.0)
    assert sum(r.occluded for r in plain) >= 6


@pytest.mark.parametrize("name", ["aam-pf", "ac-aam"])
def test_an_occluder_under_the_same_light_is_still_reported(name, model, sequence):
    truth = sequence.occluded_fraction > 0.5
    res = track(name, model, lit(sequence), sequence.landmarks[0])
    declared = np.array([r.occluded for r in res])
    assert np.sum(declared & truth) / np.sum(truth) >= 0.9
