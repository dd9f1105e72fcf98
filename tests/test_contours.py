import numpy as np
import pytest

from aamtrack.contours import BSpline, ShapeSpace, cardinal_bspline
from aamtrack.errors import InputError

#: A cubic (quadratic) closed B-spline through 16 points of a circle stays within this fraction
#: of the radius of the circle between the points (the interpolation error of a smooth curve).
CIRCLE_RTOL = {3: 1e-4, 2: 3e-4}


@pytest.mark.parametrize("degree", [2, 3])
def test_closed_spline_through_circle_points_is_a_circle(degree):
    n, r = 16, 50.0
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.stack([100 + r * np.cos(th), 80 + r * np.sin(th)], axis=1)
    b = BSpline(n, degree, closed=True)
    Q = b.control_points_through(pts)
    np.testing.assert_allclose(b.knot_points(Q), pts, atol=1e-9)
    s = np.linspace(0, b.length, 1000)
    c = b.points(Q, s)
    rad = np.hypot(c[:, 0] - 100, c[:, 1] - 80)
    assert np.max(np.abs(rad - r)) / r < CIRCLE_RTOL[degree]
    nrm = b.normals(Q, s)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    radial = (c - [100, 80]) / rad[:, None]
    assert np.min(np.abs(np.sum(nrm * radial, axis=1))) > 1 - 1e-5


def test_open_spline_through_an_ellipse_arc():
    n = 17
    th = np.linspace(0.2, np.pi - 0.2, n)
    pts = np.stack([60 * np.cos(th), 30 * np.sin(th)], axis=1)
    b = BSpline(n, 3, closed=False)
    Q = b.control_points_through(pts)
    c = b.points(Q, np.linspace(0, b.length, 800))
    resid = (c[:, 0] / 60) ** 2 + (c[:, 1] / 30) ** 2 - 1
    assert np.max(np.abs(resid)) < 5e-3  # within 0.25% of the semi-axes, worst at the ends
    np.testing.assert_allclose(c[[0, -1]], pts[[0, -1]], atol=1e-9)


def test_basis_is_a_partition_of_unity():
    for degree in (2, 3):
        t = np.linspace(-3, 3, 601)
        total = sum(cardinal_bspline(t - k, degree) for k in range(-6, 7))
        np.testing.assert_allclose(total, 1.0, atol=1e-12)
        for closed in (True, False):
            b = BSpline(9, degree, closed)
            np.testing.assert_allclose(b.basis(np.linspace(0, b.length, 50)).sum(axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("kind", ["similarity", "affine"])
def test_shape_space_round_trip_is_exact_inside_the_space(kind):
    rng = np.random.default_rng(0)
    Q0 = rng.normal(size=(14, 2)) * 30 + 100
    space = ShapeSpace(Q0, kind)
    X = rng.normal(size=(5, space.dim))
    Q = space.to_control_points(X)
    np.testing.assert_allclose(space.from_control_points(Q), X, atol=1e-9)
    np.testing.assert_allclose(space.to_control_points(np.zeros(space.dim)), Q0)
    # a similarity of the template lies in both spaces
    a = 0.3
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * 1.2
    Qs = (Q0 - Q0.mean(0)) @ R.T + Q0.mean(0) + [5, -7]
    np.testing.assert_allclose(space.to_control_points(space.from_control_points(Qs)), Qs, atol=1e-9)


def test_bad_splines_and_spaces_are_input_errors():
    with pytest.raises(InputError):
        BSpline(2, 3)
    with pytest.raises(InputError):
        BSpline(8, 4)
    with pytest.raises(InputError):
        ShapeSpace(np.zeros((4, 2)), "projective")


@pytest.mark.parametrize("closed", [True, False])
def test_knot_and_sample_points_are_the_curve_at_their_parameters(closed):
    """The bases kept for the knots and for each sampling density give the curve's points there,
    call after call, for control points of any leading shape."""
    rng = np.random.default_rng(4)
    spline = BSpline(9, 3, closed)
    for lead in [(), (5,), (2, 3)]:
        Q = rng.normal(0, 20, lead + (9, 2))
        for _ in range(2):
            np.testing.assert_array_equal(spline.knot_points(Q), spline.points(Q, np.arange(9)))
            for per_span in (1, 8):
                np.testing.assert_array_equal(spline.sample_points(Q, per_span),
                                              spline.points(Q, spline.sample_parameters(per_span)))


def test_unit_normals_turn_tangents_a_quarter_and_keep_zero_ones_zero():
    from aamtrack.contours import unit_normals

    rng = np.random.default_rng(8)
    t = rng.normal(0, 5, (7, 11, 2))
    t[2, 3] = 0.0
    n = unit_normals(t)
    assert n.shape == t.shape and n.dtype == np.float64
    ok = np.ones(t.shape[:2], bool)
    ok[2, 3] = False
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1)[ok], 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.sum(n * t, axis=-1), 0.0, atol=1e-12)  # perpendicular
    assert np.all(t[..., 0] * n[..., 1] - t[..., 1] * n[..., 0] >= 0)  # +90 degrees: (-ty, tx)
    np.testing.assert_array_equal(n[2, 3], [0.0, 0.0])
    np.testing.assert_array_equal(unit_normals(t[0, 0]), n[0, 0])  # one tangent alone
