import numpy as np
import pytest

from aamtrack import shapes as sh


def random_shapes(rng, l=6, n=14):
    base = rng.normal(size=(n, 2)) * 30
    return np.stack([base + rng.normal(scale=2.0, size=(n, 2)) for _ in range(l)])


def random_pose(rng):
    return sh.pose_from_similarity(rng.uniform(0.5, 2.0), rng.uniform(-np.pi, np.pi), *rng.uniform(-100, 100, 2))


def test_pose_compose_invert_apply():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(9, 2)) * 10
    p, q = random_pose(rng), random_pose(rng)
    np.testing.assert_allclose(sh.apply_pose(sh.compose_poses(p, q), pts), sh.apply_pose(p, sh.apply_pose(q, pts)), atol=1e-9)
    np.testing.assert_allclose(sh.apply_pose(sh.invert_pose(p), sh.apply_pose(p, pts)), pts, atol=1e-9)
    np.testing.assert_allclose(sh.fit_pose(pts, sh.apply_pose(p, pts)), p, atol=1e-9)
    s, a = sh.pose_scale_angle(sh.pose_from_similarity(1.3, 0.4, 0, 0))
    assert s == pytest.approx(1.3) and a == pytest.approx(0.4)


def test_vector_layout_is_x_then_y():
    pts = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    np.testing.assert_array_equal(sh.to_vector(pts), [1, 2, 3, 10, 20, 30])
    np.testing.assert_array_equal(sh.to_points(sh.to_vector(pts)), pts)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_procrustes_invariant_to_similarities_of_the_inputs(seed):
    rng = np.random.default_rng(seed)
    shapes = random_shapes(rng)
    aligned, mean, poses = sh.generalised_procrustes(shapes)
    moved = np.stack([sh.apply_pose(random_pose(rng), s) for s in shapes])
    aligned2, mean2, _ = sh.generalised_procrustes(moved)
    # The frame's orientation follows the inputs' mean orientation (a gauge): remove one common
    # rotation, then the aligned shapes must be the same.
    g = sh.fit_pose(mean2, mean)
    s, _ = sh.pose_scale_angle(g)
    assert s == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(sh.apply_pose(g, aligned2), aligned, atol=1e-9)
    # Translating, scaling, rotating all inputs together leaves the mean's shape unchanged.
    common = random_pose(rng)
    aligned3, mean3, _ = sh.generalised_procrustes(sh.apply_pose(common, shapes))
    g3 = sh.fit_pose(mean3, mean)
    np.testing.assert_allclose(sh.apply_pose(g3, aligned3), aligned, atol=1e-9)


def test_procrustes_poses_reproduce_the_inputs():
    rng = np.random.default_rng(3)
    shapes = random_shapes(rng)
    aligned, mean, poses = sh.generalised_procrustes(shapes)
    for a, p, s in zip(aligned, poses, shapes):
        np.testing.assert_allclose(sh.apply_pose(p, a), s, atol=1e-9)
    np.testing.assert_allclose(np.sum(mean**2), 1.0)
    np.testing.assert_allclose(aligned.mean(axis=1), 0.0, atol=1e-12)
    # upright gauge: the mean rotation from the mean to the inputs is zero
    angles = [sh.pose_scale_angle(sh.fit_pose(mean, s))[1] for s in shapes]
    assert abs(np.arctan2(np.mean(np.sin(angles)), np.mean(np.cos(angles)))) < 1e-9


def test_normalised_error():
    truth = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 40.0], [0.0, 40.0]])
    est = truth + [3.0, 4.0]
    assert sh.normalised_error(est, truth) == pytest.approx(5.0 / 20.0)
