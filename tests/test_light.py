"""Light is not occlusion: the built-in sequence under a gain that swings from x0.5 to x1.5 and a
shadow edge (60% dark) sweeping across it twice. With no occluder the default trackers report
(almost) nothing, and it is the light tests (few outliers; a smooth illumination field) that keep
them quiet; with the occluder they still report it."""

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
    # either light test alone keeps it quiet: few outliers, or a smooth illumination field
    # explaining the error (and, for aam-pf, its particles)
    field_off = {"accept_field": 0.0, **({"light_field": 0.0} if name == "aam-pf" else {})}
    for alone in ({"accept_light": 0.0}, field_off):
        assert sum(r.occluded for r in track(name, model, frames, seq.landmarks[0], **alone)) <= 2, alone
    # the fit check's error alone takes the light for an occluder
    plain = track(name, model, frames, seq.landmarks[0], accept_light=0.0, **field_off)
    assert sum(r.occluded for r in plain) >= 6


@pytest.mark.parametrize("name", ["aam-pf", "ac-aam"])
def test_an_occluder_under_the_same_light_is_still_reported(name, model, sequence):
    truth = sequence.occluded_fraction > 0.5
    res = track(name, model, lit(sequence), sequence.landmarks[0])
    declared = np.array([r.occluded for r in res])
    assert np.sum(declared & truth) / np.sum(truth) >= 0.9


#: the normal equations (with a 1e-9 ridge) against lstsq, relative to ``||r||^2``: the ridge
#: moves the fit by about 1e-9 of it
FIELD_RTOL = 1e-7


def lstsq_field_error(r, t, basis):
    """The reference: the least-squares fit of ``r`` by ``[B t, B]``, by NumPy's lstsq; all of
    ``r`` where the fitted gain ``1 + B x[:6]``, averaged over the pixels, is below ``MIN_GAIN``."""
    from aamtrack.illumination import MIN_GAIN

    A = np.hstack([basis * t[:, None], basis])
    x, *_ = np.linalg.lstsq(A, r, rcond=None)
    if np.mean(1.0 + basis @ x[:6]) < MIN_GAIN:
        return float(r @ r)
    return float(np.sum((r - A @ x) ** 2))


def test_the_illumination_field_error_is_the_least_squares_fit():
    from aamtrack.illumination import field_basis, field_error

    rng = np.random.default_rng()
    for m, K in ((37, 1), (500, 3), (2311, 7)):
        xy = rng.integers(0, 97, (m, 2))
        B = field_basis(xy)
        assert B.shape == (m, 6) and np.allclose(np.abs(B[:, :3]).max(axis=0), 1.0) and np.all(np.abs(B) <= 1)
        # a residual partly explained by a random smooth field, on a random model texture
        t = rng.normal(size=(K, m))
        gain = 1.0 + rng.uniform(-0.6, 0.6, (K, 6)) @ B.T / 6
        r = (gain - 1.0) * t + rng.normal(size=(K, 6)) @ B.T + rng.normal(0.0, rng.uniform(0.1, 2.0), (K, m))
        got = field_error(r, t, B)
        assert got.shape == (K,)
        for k in range(K):
            assert got[k] == pytest.approx(lstsq_field_error(r[k], t[k], B), abs=FIELD_RTOL * float(r[k] @ r[k]))
        assert field_error(r[0], t[0], B) == pytest.approx(got[0], rel=1e-12)  # one state: a scalar
        assert np.ndim(field_error(r[0], t[0], B)) == 0


def shadowed_and_covered(model):
    """Residuals of the mean texture under a smooth shadow (a gain ramp from x0.5 to x1 across
    the object) and under a block of noise over a third of it."""
    from aamtrack.texture import standardise

    t = model.model_texture(np.zeros(model.n_modes))
    x = model.texture_table.pixel_xy[:, 0].astype(np.float64)
    u = (x - x.min()) / (x.max() - x.min())
    lit = standardise(t * (0.5 + 0.5 * u) + 0.2)
    covered = t.copy()
    block = u < 1 / 3
    covered[block] = np.random.default_rng(0).normal(size=int(block.sum()))
    return t, lit - t, standardise(covered) - t


def test_a_smooth_shadow_is_explained_by_the_field_and_an_occluder_is_not(model):
    from aamtrack.detection import FIELD_CAP, CheckOptions, FitCheck

    t, shadow, cover = shadowed_and_covered(model)
    check = FitCheck(model)
    e_ref = model.reference_error
    assert check.field(shadow, np.zeros(model.n_modes)) < 1e-6 * float(shadow @ shadow)
    assert check.field(cover, np.zeros(model.n_modes)) > 0.5 * float(cover @ cover)
    # a flat frame (the standardised texture all 0) is not the object at gain 0
    assert check.field(-t, np.zeros(model.n_modes)) == pytest.approx(float(t @ t), rel=1e-12)
    c = np.zeros(model.n_modes)
    # an error that fails accept_error but not the cap: the field decides
    v = check(1.5 * e_ref, c, shadow)
    assert v.good and v.field_ratio < check.opt.accept_field
    v = check(1.5 * e_ref, c, cover)
    assert not v.good and v.field_ratio >= check.opt.accept_field
    # above the cap, or with the test off, the field is not looked at
    v = check(1.01 * FIELD_CAP * e_ref, c, shadow)
    assert not v.good and np.isnan(v.field_ratio)
    v = FitCheck(model, CheckOptions(accept_light=0.0, accept_field=0.0))(1.5 * e_ref, c, shadow)
    assert not v.good and np.isnan(v.field_ratio)


def test_aam_pf_takes_a_lit_frame_for_light_and_a_covered_one_for_occlusion(model, sequence):
    """Where most particles fit badly (here forced: a rho threshold no particle passes), aam-pf
    fits a smooth illumination field to the best few: on a frame under a shadow edge the field
    explains their error and the frame is not occluded; on a covered frame it does not, and the
    frame is occluded; with ``light_field`` off both are (the paper's criterion alone)."""
    h, w = sequence.frames.shape[1:3]
    # a gain from x0.3 to x1.3 across the object: eq. 4's error of the best particles is 0.85
    # of E_ref (a shadow edge that misses most of the object raises it to 0.2 only), the
    # error the field leaves 0.11
    x0, x1 = sequence.landmarks[5][:, 0].min(), sequence.landmarks[5][:, 0].max()
    shade = np.clip(0.3 + (np.arange(w) - x0) / (x1 - x0), 0.3, 1.3)[None, :].astype(np.float32)
    covered = int(np.argmax(sequence.occluded_fraction))
    assert sequence.occluded_fraction[covered] > 0.5

    def step(t, light_field, shaded):
        pf = make_tracker("aam-pf", model, get_backend("auto"), n_particles=200, seed=0, occlusion_threshold=1e-6,
                          light_field=light_field)
        pf.start(sequence.frames[t - 1].astype(np.float32), sequence.landmarks[t - 1])
        frame = sequence.frames[t].astype(np.float32)
        return pf.step(np.clip(frame * shade, 0, 255) if shaded else frame), pf

    lit, pf = step(5, 0.3, True)
    assert not lit.occluded and lit.info["particle_field"] < 0.3 and lit.info["n_bad"] == 0
    # eq. 4's error alone would not have passed: it is the field that explains the light
    assert np.exp(lit.info["min_rho"]) - 1 > 0.5 * pf.model.reference_error / (2 * pf.opt.sigma_s**2)
    assert sh.normalised_error(lit.shape, sequence.landmarks[5]) < 0.05
    assert step(5, 0.0, True)[0].occluded
    hidden = step(covered, 0.3, False)[0]
    assert hidden.occluded and not hidden.info["particle_field"] < 0.3 and hidden.info["n_bad"] == 200
