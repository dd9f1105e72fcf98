import numpy as np
import pytest

from aamtrack import particles as pf


def random_weights(rng, n):
    w = rng.gamma(0.3, size=n)
    return w / w.sum()


@pytest.mark.parametrize("scheme", sorted(pf.RESAMPLERS))
@pytest.mark.parametrize("n", [1, 7, 100, 1001])
def test_indices_in_range_and_sorted(scheme, n):
    rng = np.random.default_rng(n)
    w = random_weights(rng, n)
    idx = pf.resample(w, rng, scheme)
    assert idx.shape == (n,) and idx.min() >= 0 and idx.max() < n
    assert np.all(np.diff(idx) >= 0)


@pytest.mark.parametrize("scheme", ["systematic", "residual"])
def test_copy_counts_are_floor_or_ceil(scheme):
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(2, 300))
        w = random_weights(rng, n)
        counts = np.bincount(pf.resample(w, rng, scheme), minlength=n)
        if scheme == "systematic":
            assert np.all((counts == np.floor(n * w)) | (counts == np.ceil(n * w)))
        else:  # residual: at least floor(N w) copies of each
            assert np.all(counts >= np.floor(n * w))
        assert counts.sum() == n


@pytest.mark.parametrize("scheme", sorted(pf.RESAMPLERS))
def test_unbiased(scheme):
    """E[copies_i] = N w_i. Over R draws the mean count has std <= sqrt(N w_i (1 - w_i) / R)
    (multinomial, the worst case); allow 5 of those, plus 1e-9."""
    rng = np.random.default_rng(42)
    n, R = 50, 4000
    w = random_weights(rng, n)
    total = np.zeros(n)
    for _ in range(R):
        total += np.bincount(pf.resample(w, rng, scheme), minlength=n)
    mean = total / R
    tol = 5 * np.sqrt(n * w * (1 - w) / R) + 1e-9
    assert np.all(np.abs(mean - n * w) <= tol), np.max(np.abs(mean - n * w) / tol)


def test_equal_and_one_hot_weights():
    rng = np.random.default_rng(1)
    n = 64
    for scheme in pf.RESAMPLERS:
        if scheme in ("systematic", "residual"):
            np.testing.assert_array_equal(pf.resample(np.full(n, 1 / n), rng, scheme), np.arange(n))
        w = np.zeros(n)
        w[17] = 1.0
        np.testing.assert_array_equal(pf.resample(w, rng, scheme), np.full(n, 17))


def test_log_weights_normalise_without_underflow():
    lw = np.array([-1000.0, -1001.0, -2000.0])
    res = pf.normalise(lw)
    np.testing.assert_allclose(res.w, [1 / (1 + np.exp(-1)), np.exp(-1) / (1 + np.exp(-1)), 0.0], atol=1e-12)
    assert not res.degenerate and np.isfinite(res.log_norm)
    assert 1.0 <= res.ess <= 3.0


@pytest.mark.parametrize("lw", [np.full(5, -np.inf), np.full(5, np.nan), np.array([np.nan, -np.inf, np.nan])])
def test_all_implausible_is_a_handled_state(lw):
    res = pf.normalise(lw)
    assert res.degenerate
    np.testing.assert_allclose(res.w, 1 / len(lw))
    assert res.log_norm == -np.inf
    rng = np.random.default_rng(0)
    idx = pf.resample(res.w, rng)
    assert np.all((idx >= 0) & (idx < len(lw)))


def test_estimates():
    x = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    w = np.array([0.2, 0.3, 0.5])
    np.testing.assert_allclose(pf.weighted_mean(x, w), [2.6, 3.6])
    np.testing.assert_array_equal(pf.best_particle(x, w), [4.0, 5.0])


def test_unknown_resampler_is_an_input_error():
    from aamtrack.errors import InputError
    with pytest.raises(InputError, match="systematic"):
        pf.resample(np.ones(3) / 3, np.random.default_rng(0), "bogus")
