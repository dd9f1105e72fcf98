"""The global search and the fit check: found where the object is, refused where it is not."""

from __future__ import annotations

import numpy as np
import pytest

from aamtrack.backends import NumpyBackend, get_backend
from aamtrack.detection import CheckOptions, DetectionOptions, Detector, FitCheck
from aamtrack.errors import InputError
from aamtrack.fitting import Fitter
from aamtrack.shapes import normalised_error, shape_size

from conftest import opencl_devices

BACKENDS = ["numpy"] + (["opencl"] if opencl_devices() else [])


@pytest.mark.parametrize("backend", BACKENDS)
def test_detection_finds_the_object_anywhere_in_the_frame(sequence, model, backend):
    det = Detector(Fitter(model, get_backend(backend)))
    for t in (5, 90):  # before the occlusion, and after it where the object has moved left
        found = det.detect(sequence.frames[t])
        assert normalised_error(found.fit.shape, sequence.landmarks[t]) < 0.05
        assert found.verdict.good
        assert found.n_hypotheses >= 1000
        assert found.fits[0] is found.fit and all(f.error >= found.fit.error for f in found.fits)


def test_detection_refuses_a_frame_without_the_object(sequence, model):
    bg = np.full_like(sequence.frames[0], 0)
    bg[:] = sequence.frames[60]  # the object fully hidden by the occluder
    found = Detector(Fitter(model, NumpyBackend())).detect(bg)
    assert not found.verdict.good
    rng = np.random.default_rng(0)
    noise = rng.uniform(0, 255, size=sequence.frames[0].shape).astype(np.float32)
    assert not Detector(Fitter(model, NumpyBackend())).detect(noise).verdict.good


def test_a_restricted_search_stays_near_its_centre(sequence, model):
    det = Detector(Fitter(model, NumpyBackend()), DetectionOptions(n_scales=1, n_angles=1, n_candidates=2))
    centre = sequence.landmarks[5].mean(axis=0)
    size = float(shape_size(sequence.landmarks[5]))
    grid = det._grid(320, 240, det.scale, centre, 0.5 * size)
    whole = det._grid(320, 240, det.scale)
    assert len(grid) < len(whole) / 4
    assert np.all(np.abs(grid.centres() - centre).max(axis=0) < 0.5 * size + 0.2 * size)
    found = det.detect(sequence.frames[5], centre=centre, radius=0.5 * size)
    assert normalised_error(found.fit.shape, sequence.landmarks[5]) < 0.05


def test_the_grid_makes_each_hypothesis_and_the_candidates_as_the_whole_product_would(model):
    """Hypothesis h is base h // P at offset h % P, at a coarser level halved per level; the
    candidates are the greedy choice over every hypothesis's shape in order of E (the loop
    below, over the shapes made all at once)."""
    det = Detector(Fitter(model, NumpyBackend()), DetectionOptions(n_candidates=4))
    grid = det._grid(320, 240, det.scale)
    every = (grid.base[:, None] + grid.offsets[None, :, None, :]).reshape(-1, *grid.base.shape[1:])
    assert len(grid) == len(every)
    rng = np.random.default_rng(3)
    idx = rng.integers(0, len(grid), 500)
    assert np.array_equal(grid.shapes(idx), every[idx])
    assert np.array_equal(grid.shapes(idx, 2), every[idx] * 0.5 * 0.5)
    np.testing.assert_allclose(grid.centres(idx), every[idx].mean(axis=1), rtol=0, atol=1e-9)
    for size in (1000, 7, len(grid), 10 * len(grid)):  # chunks across and within base shapes
        seen = 0
        for first, part in grid.chunks(size, 1):
            assert first == seen and part.dtype == np.float32 and len(part) == min(size, len(grid) - first)
            assert np.array_equal(part, (every[first:first + len(part)] * 0.5).astype(np.float32))
            seen += len(part)
        assert seen == len(grid)
    size = float(shape_size(every[0]))
    centres = every.mean(axis=1)
    for trial in range(7):
        E = rng.uniform(0, 1, len(grid))
        E[rng.random(len(grid)) < 0.3] = np.inf
        if trial == 3:
            E[:] = np.inf  # nothing on the image
        if trial >= 4:  # one basin: the best hypotheses crowd together, beyond any short prefix
            E = np.linalg.norm(centres - centres[rng.integers(len(grid))], axis=1) + 1e-3 * rng.random(len(grid))
            E[rng.random(len(grid)) < 0.1] = np.inf
        if trial == 6:
            E = np.round(E, 1)  # ties: taken in index order
        det.CANDIDATE_PREFIX = (40, 7, 1000)[trial % 3]
        chosen = []
        for j in np.argsort(E, kind="stable"):
            if not np.isfinite(E[j]) or len(chosen) >= 4:
                break
            if all(np.linalg.norm(centres[j] - centres[c]) > 0.3 * size for c in chosen):
                chosen.append(j)
        got = det._candidates(grid, E, 4)
        assert len(got) == len(chosen) and all(np.array_equal(g, every[c]) for g, c in zip(got, chosen))


@pytest.mark.parametrize("backend", BACKENDS)
def test_hierarchical_grid_scoring_finds_what_every_pixel_finds(sequence, model, backend):
    """The grid scored on one in 8 of the pixels, then its best twentieth on every pixel: the same
    candidates' fits as every hypothesis on every pixel, on frames with the object and without."""
    be = get_backend(backend)
    fitter = Fitter(model, be)
    hier = Detector(fitter)
    full = Detector(fitter)
    full.score_subset = 1  # what SCORE_SUBSET = 1 makes
    assert hier.score_subset == 8 and hier.search_device.subset(8)[1] < model.levels[-1].n_pixels / 6
    for t in (5, 60, 90):  # the object, the object fully covered, the object moved
        a, b = hier.detect(sequence.frames[t]), full.detect(sequence.frames[t])
        assert a.n_hypotheses == b.n_hypotheses and a.verdict.good == b.verdict.good
        np.testing.assert_allclose(a.fit.shape, b.fit.shape, atol=1e-6)


def test_fit_check_limits(model):
    check = FitCheck(model)
    assert check(0.1 * check.e_ref, np.zeros(model.n_modes)).good
    assert not check(0.7 * check.e_ref, np.zeros(model.n_modes)).good  # too large an error
    assert not check(0.1 * check.e_ref, 2.5 * model.appearance_sd).good  # an implausible appearance
    assert not check(float("nan"), np.zeros(model.n_modes)).good
    loose = FitCheck(model, CheckOptions(accept_error=1.0, accept_appearance=3.0))
    assert loose(0.7 * check.e_ref, 2.5 * model.appearance_sd).good
    v = check(0.25 * check.e_ref, model.appearance_sd)
    assert v.error_ratio == pytest.approx(0.25) and v.appearance_sd == pytest.approx(1.0)
    with pytest.raises(InputError):
        CheckOptions(accept_error=0)
    with pytest.raises(InputError):
        DetectionOptions(n_scales=0)


def test_a_fit_raised_by_light_passes_where_few_of_its_pixels_are_outliers(model):
    """Above accept_error but below accept_light, a fit passes where at most accept_outliers of
    its pixels have |r| > 1 (light spreads its error thin), not where more do (an occluder's
    region), nor without its residual, nor with accept_light 0; the appearance limit holds."""
    check = FitCheck(model)
    m, k = model.n_pixels, model.n_modes
    rng = np.random.default_rng()
    thin = rng.uniform(-0.9, 0.9, m)  # every pixel a little off
    region = thin.copy()
    region[rng.choice(m, int(0.2 * m), replace=False)] = 2.0  # a fifth of them far off
    E = 0.8 * check.e_ref
    v = check(E, np.zeros(k), thin)
    assert v.good and v.outliers == 0.0 and v.error_ratio == pytest.approx(0.8)
    v = check(E, np.zeros(k), region)
    assert not v.good and v.outliers == pytest.approx(0.2, abs=1.0 / m)
    assert not check(E, np.zeros(k)).good  # no residual: the error alone
    assert not check(1.2 * check.e_ref, np.zeros(k), thin).good  # beyond accept_light
    assert not check(E, 2.5 * model.appearance_sd, thin).good
    assert not FitCheck(model, CheckOptions(accept_light=0.0))(E, np.zeros(k), thin).good
    edge = thin.copy()
    edge[:int(0.12 * m)] = 2.0
    assert check(E, np.zeros(k), edge).good  # exactly the share allowed
    assert np.isnan(check(0.1 * check.e_ref, np.zeros(k), region).outliers)  # passed by E: not looked at
    with pytest.raises(InputError):
        CheckOptions(accept_outliers=0)


def test_the_check_of_one_fit_is_the_check_of_many(model):
    check = FitCheck(model)
    rng = np.random.default_rng()
    E = check.e_ref * np.concatenate([rng.uniform(0, 4, 40), [np.nan, np.inf, 0.0]])
    C = rng.normal(size=(len(E), model.n_modes)) * model.appearance_sd * rng.uniform(0, 3, (len(E), 1))
    C[-1] = 0.0  # the last fit is the mean appearance with no error: it passes; the NaN one does not
    good, ratio, app = check._check(E, C)
    assert good[-1] and not good[-3]
    for i in range(len(E)):
        v = check(E[i], C[i])
        assert v.good == good[i] and v.appearance_sd == app[i]
        assert v.error_ratio == ratio[i] or (np.isnan(v.error_ratio) and np.isnan(ratio[i]))
