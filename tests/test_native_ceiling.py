"""The benchmark's C gather loop (aamtrack.microbench.native) samples what it claims to."""

import numpy as np
import pytest

from aamtrack.microbench import native as native_ceiling


def test_c_gather_loop_samples_bilinearly_inside_the_frame():
    """On a constant frame every bilinear sample is that constant, on a ramp it is the ramp at a
    position inside the frame: the sums count n_samples samples, all inside."""
    if not native_ceiling._compilers():
        pytest.skip("no C compiler")
    n_items, n_samples = 37, 160
    ones = native_ceiling.gather_sums(np.ones((61, 83)), n_items, n_samples)
    if ones is None:
        pytest.skip("the C compiler found does not build the loop")
    np.testing.assert_array_equal(ones, float(n_samples))
    h, w = 61, 83
    ramp = np.tile(np.arange(w, dtype=np.float32), (h, 1))  # value = x
    sums = native_ceiling.gather_sums(ramp, n_items, n_samples)
    mean_x = sums / n_samples
    assert np.all((mean_x > 0) & (mean_x < w - 1))  # positions spread over the inside
    assert abs(float(np.mean(mean_x)) - (w - 2) / 2) < 2.0  # uniformly over [0, w - 2)


def test_measure_reports_a_rate_and_the_isa():
    if not native_ceiling._compilers():
        pytest.skip("no C compiler")
    got = native_ceiling.measure(n_items=64, n_samples=1024, repeats=1)
    if got is None:
        pytest.skip("the C compiler found does not build the loop")
    assert got.samples_per_s > 0 and got.threads >= 1 and got.isa and got.compiler
