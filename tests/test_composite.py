"""The real-imagery generator: exact landmarks, occluded fractions from the alpha masks, and the
benchmark's scores on hand-made tracks."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import bench_module
from aamtrack.evaluation import occlusion_events, real_scores

cp = bench_module("composite")  # the scenes' compositor: benchmark code, in bench/


def test_keyframes_ease_between_keys_and_hold_outside():
    k = cp.Keyframes((0, 10, 20), ((0.0, 0.0), (10.0, 20.0), (10.0, 20.0)))
    assert np.allclose(k.at(-5), [0, 0]) and np.allclose(k.at(30), [10, 20])
    assert np.allclose(k.at(5), [5, 10])  # the smoothstep's midpoint
    assert np.allclose(k.at(1), [10 * (3 * 0.01 - 2 * 0.001), 20 * (3 * 0.01 - 2 * 0.001)])
    assert np.allclose(k.at(15), [10, 20])


def _textured_layer(n=120, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, size=(n, n, 3)).astype(np.float32)
    return cp.Layer(img, np.ones((n, n), np.float32))


def test_landmarks_follow_the_drawn_layer_exactly():
    """A pixel-sized bright dot drawn at each landmark of the layer lands at that landmark's
    ground-truth position in the frame, deformation and rotation included."""
    n = 120
    img = np.zeros((n, n, 3), np.float32)
    pts = np.array([[40.0, 40.0], [80.0, 45.0], [60.0, 85.0]])
    for x, y in pts:
        img[int(y) - 1:int(y) + 2, int(x) - 1:int(x) + 2] = 255.0
    layer = cp.Layer(img, np.ones((n, n), np.float32))
    pose = cp.Keyframes((0, 4), ((100, 80, 1.2, 0), (110, 85, 1.2, 20)))
    scene = cp.Scene((200, 160), 5, layer, pts, pose, np.zeros((160, 200, 3)), deformation=0.03, noise=0.0)
    seq = cp.render(scene)
    for t in (0, 2, 4):
        frame = seq.frames[t].astype(np.float64).mean(axis=2)
        for x, y in seq.landmarks[t]:
            patch = frame[int(round(y)) - 3:int(round(y)) + 4, int(round(x)) - 3:int(round(x)) + 4]
            yy, xx = np.mgrid[-3:4, -3:4]
            cx = (patch * xx).sum() / patch.sum() + round(x)
            cy = (patch * yy).sum() / patch.sum() + round(y)
            assert abs(cx - x) < 0.5 and abs(cy - y) < 0.5  # pixel centres: a 3x3 dot's centroid


def test_occluded_fraction_comes_from_the_occluders_alpha():
    layer = _textured_layer()
    pts = np.array([[30.0, 30.0], [90.0, 30.0], [90.0, 90.0], [30.0, 90.0]])
    pose = cp.Keyframes((0,), ((100, 80, 1.0, 0),))
    board = cp.Layer(np.full((100, 100, 3), 128, np.float32), np.ones((100, 100), np.float32))
    # the board's centre: far away, half over the object (its left edge at the object's centre), on it
    fractions, frames = [], []
    for x in (400, 150, 100):  # a still board each time: a moving one would be motion-blurred
        seq = cp.render(cp.Scene((200, 160), 1, layer, pts, pose, np.zeros((160, 200, 3)),
                                 (cp.Occluder(board, cp.Keyframes((0,), ((x, 80),))),), deformation=0.0, noise=0.0))
        fractions.append(seq.occluded_fraction[0])
        frames.append(seq.frames[0])
    assert fractions[0] == 0.0
    assert fractions[1] == pytest.approx(0.5, abs=0.03)
    assert fractions[2] == pytest.approx(1.0, abs=1e-6)
    assert np.all(frames[2][60:100, 80:120] == 128)  # drawn over the object


def test_real_scores_on_a_hand_made_track():
    T = 20
    truth = np.zeros((T, 4, 2))
    truth[:] = [[0, 0], [10, 0], [10, 10], [0, 10]]
    frac = np.zeros(T)
    frac[8:12] = 1.0
    frac[12] = 0.2
    shapes = truth.copy()
    shapes[8:14] = np.nan  # no estimate under the occlusion and for two frames after
    shapes[16] += 5.0  # lost for a frame: error 0.5
    declared = np.zeros(T, bool)
    declared[8:13] = True
    declared[3] = True  # a false alarm
    assert occlusion_events(frac) == [(8, 11)]
    s = real_scores(shapes, declared, truth, frac)
    assert s["visible"] == pytest.approx(13 / 16)  # 16 visible frames; 12, 13 and 16 are not tracked
    assert s["after"] == pytest.approx(5 / 8)
    assert s["lag"] == 2 and s["estimate_lag"] == 2
    assert s["precision"] == pytest.approx(4 / 6) and s["recall"] == 1.0
    assert s["f1"] == pytest.approx(2 * 4 / (6 + 4))
    assert s["false_alarms"] == 1 and s["estimated_when_full"] == 0 and s["no_estimate"] == 6


def test_planar_layer_points_lie_on_and_inside_its_outline():
    """A poster's 12 landmarks: 8 on the rectangle's outline in order (corners and edge
    midpoints), 4 inside; the layer's sqrt(area) is the size asked for; the alpha is 1 inside."""
    img = np.random.default_rng(3).uniform(0, 255, size=(90, 160, 3)).astype(np.uint8)
    layer, pts = cp.planar_layer(img, 80.0)
    lo, hi = pts[:8].min(axis=0), pts[:8].max(axis=0)
    assert np.sqrt(np.prod(hi - lo + 1)) == pytest.approx(80.0, abs=1.0)
    on_edge = np.isclose(pts[:8, 0], lo[0]) | np.isclose(pts[:8, 0], hi[0]) | np.isclose(pts[:8, 1], lo[1]) | \
        np.isclose(pts[:8, 1], hi[1])
    assert on_edge.all() and np.all((pts[8:] > lo) & (pts[8:] < hi))
    assert np.allclose(pts[[0, 2, 4, 6]], [lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
    inner = layer.alpha[int(lo[1]) + 5:int(hi[1]) - 5, int(lo[0]) + 5:int(hi[0]) - 5]  # past the 1.5 px feather
    assert inner.min() > 0.99 and layer.alpha[0, 0] < 0.01


def test_shadow_mask_darkens_beyond_its_edge_by_its_depth():
    m = cp.shadow_mask((200, 100), 0.5, 0.6, angle=0.0, softness=5.0)
    assert m.shape == (100, 200) and m.dtype == np.float32
    assert np.allclose(m[:, :60], 1.0, atol=1e-3) and np.allclose(m[:, 140:], 0.4, atol=1e-3)
    assert m[50, 100] == pytest.approx(0.7, abs=0.01)  # half the depth at the edge
    assert np.all(np.diff(m[50]) <= 0)
