import cv2
import numpy as np
import pytest

from aamtrack import shapes as sh
from aamtrack.backends import NumpyBackend, WarpTables
from aamtrack.backends.numpy_backend import bilinear
from aamtrack.errors import InputError
from aamtrack.fitting import TRACKING_TOL, Fitter
from aamtrack.mesh import build_texture_table, delaunay
from aamtrack.model import ContourSpec
from aamtrack.texture import robust_error, standardise
from aamtrack.training import TrainingOptions, train

from conftest import similarity_jitter


def test_pca_reconstructs_the_training_data_at_full_variance(sequence):
    idx = sequence.training_frames
    frames = [sequence.frames[i] for i in idx]
    lms = [sequence.landmarks[i] for i in idx]
    model = train(frames, lms, TrainingOptions(variance=1.0, n_perturbations=60), contour=sequence.contour)
    be = NumpyBackend()
    h = be.prepare(model.backend_tables())
    for i, (f, lm) in enumerate(zip(frames, lms)):
        p, c = np.array(model.stats["training_poses"][i]), np.array(model.stats["training_appearance"][i])
        np.testing.assert_allclose(model.image_shape(p, c), lm, atol=1e-6)
        tex = standardise(be.sample(h, f.astype(np.float32), lm[None]).textures)[0]
        np.testing.assert_allclose(model.model_texture(c), tex, atol=1e-6)


@pytest.mark.parametrize("p_lead,c_lead", [((), ()), ((7,), (7,)), ((), (5,)), ((6,), ()), ((2, 3), (3,)), ((0,), (0,))])
def test_image_shape_is_eq_2_placed_by_the_pose(model, p_lead, c_lead):
    """The shapes of poses and appearances of broadcasting leading shapes: the reference shape
    of eq. 2 mapped by each pose, point by point."""
    rng = np.random.default_rng(len(p_lead) * 10 + len(c_lead))
    p = np.concatenate([rng.normal(0, 0.2, p_lead + (2,)), rng.normal(100, 30, p_lead + (2,))], axis=-1)
    c = rng.normal(0, 1, c_lead + (model.n_modes,)) * model.appearance_sd
    got = model.image_shape(p, c)
    lead = np.broadcast_shapes(p_lead, c_lead)
    assert got.shape == lead + (model.n_points, 2) and got.dtype == np.float64
    ref = model.reference_shape(c)  # (..., n, 2)
    pb = np.broadcast_to(p, lead + (4,))
    rb = np.broadcast_to(ref, lead + ref.shape[-2:])
    s, b, tx, ty = (pb[..., i, None] for i in range(4))
    x, y = rb[..., 0], rb[..., 1]
    exp = np.stack([(1 + s) * x - b * y + tx, b * x + (1 + s) * y + ty], axis=-1)
    np.testing.assert_allclose(got, exp, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(got, sh.apply_pose(pb, rb), rtol=1e-12, atol=1e-9)


def test_warp_reproduces_a_painted_texture():
    rng = np.random.default_rng(0)
    ref = np.array([[0, 0], [40, 2], [45, 38], [3, 42], [22, 20]], dtype=float)
    table = build_texture_table(ref, delaunay(ref))
    texture = rng.uniform(0, 255, table.n_pixels)
    # Paint the texture into an image through the mesh at a known pose; sample it back there.
    pose = sh.pose_from_similarity(1.0, 0.0, 30.0, 20.0)  # integer translation keeps pixels on pixels
    img = np.zeros((100, 120))
    xy = table.pixel_xy + np.floor(ref.min(axis=0)).astype(int) + [30, 20]
    img[xy[:, 1], xy[:, 0]] = texture
    be = NumpyBackend()
    warp = be.prepare_warp(WarpTables(table.pixel_vertices, table.pixel_weights, len(ref)))
    out = be.sample(warp, img.astype(np.float32), sh.apply_pose(pose, ref)[None])
    np.testing.assert_allclose(out.textures[0], texture, atol=1e-9)
    assert out.n_outside[0] == 0
    np.testing.assert_allclose(table.to_image(texture)[table.pixel_xy[:, 1], table.pixel_xy[:, 0]], texture)


def test_bilinear_out_of_image_rule():
    img = np.arange(12, dtype=float).reshape(3, 4)
    v, out = bilinear(img, np.array([-5.0, 3.0, 1.5, np.nan, 10.0]), np.array([0.0, 2.0, 0.5, 1.0, 10.0]))
    np.testing.assert_allclose(v, [0.0, 11.0, 3.5, img[1, 0], 11.0])
    np.testing.assert_array_equal(out, [True, False, False, True, True])


def test_regression_update_lowers_the_error(model, sequence):
    fitter = Fitter(model)
    rng = np.random.default_rng(5)
    lowered = 0
    trials = 0
    for f in (3, 20, 90):
        fh = fitter.backend.upload(sequence.frames[f])
        p0, c0 = fitter.initial_state(fh, sequence.landmarks[f])
        for _ in range(10):
            dp = sh.pose_from_similarity(1 + rng.uniform(-0.05, 0.05), np.deg2rad(rng.uniform(-5, 5)),
                                         *rng.uniform(-0.05, 0.05, 2) * model.reference_size)
            p = sh.compose_poses(p0, dp)
            res = fitter.residuals(fh, p[None], c0[None])
            delta = model.update_matrix() @ res.r[0]
            from aamtrack.model import apply_update
            p1, c1 = apply_update(p, c0, delta)
            lowered += fitter.residuals(fh, p1[None], c1[None]).E[0] < res.E[0]
            trials += 1
    assert lowered / trials >= 0.9


@pytest.mark.parametrize("which", ["training", "unseen"])
def test_search_converges_from_random_starts(model, sequence, which):
    frames = list(sequence.training_frames) if which == "training" else [2, 9, 23, 37, 48, 71, 85, 97, 110]
    fitter = Fitter(model)
    rng = np.random.default_rng(11)
    errors = []
    for f in frames:
        fh = fitter.backend.upload(sequence.frames[f])
        for _ in range(6):
            init = similarity_jitter(sequence.landmarks[f], rng)
            res = fitter.fit_from_shape(fh, init)
            assert np.all(np.isfinite(res.shape))
            errors.append(sh.normalised_error(res.shape, sequence.landmarks[f]))
    assert np.mean(np.array(errors) < 0.05) >= 0.9


def test_search_from_a_start_off_the_image_stays_finite(model, sequence):
    fitter = Fitter(model)
    fh = fitter.backend.upload(sequence.frames[0])
    for shift in ([-400, 0], [0, 900], [5000, -5000]):
        res = fitter.fit_from_shape(fh, sequence.landmarks[0] + shift)
        assert np.all(np.isfinite(res.shape)) and np.isfinite(res.error)
        assert res.n_outside > 0


def test_training_input_errors(sequence):
    f = [sequence.frames[i] for i in sequence.training_frames]
    lm = [sequence.landmarks[i] for i in sequence.training_frames]
    with pytest.raises(InputError, match="at least 3"):
        train(f[:2], lm[:2])
    with pytest.raises(InputError, match="same points"):
        train(f[:3], [lm[0], lm[1], lm[2][:10]])
    off = lm[0].copy(); off[0] = [-20, 5]
    with pytest.raises(InputError, match="outside"):
        train(f[:3], [off, lm[1], lm[2]])
    line = np.stack([np.arange(14.0) * 5 + 10, np.arange(14.0) * 3 + 10], axis=1)
    with pytest.raises(InputError, match="collinear"):
        train(f[:3], [line, lm[1], lm[2]])


def real_annotation_quirks(sequence, frame, k=0):
    """The sequence's 14 landmarks of ``frame`` and 5 more, as real annotations come: one that
    coincides with landmark 2 in every image (a closed mouth's inner lips), one that coincides
    with landmark 7 in the first three training images only, and three exactly collinear ones on
    the outline between landmarks 4 and 5 (a straight jaw)."""
    lm = sequence.landmarks[frame]
    a, b = lm[4], lm[5]
    extra = [lm[2], lm[7] if k < 3 else lm[7] + [0.25, 0.0], a + 0.25 * (b - a), a + 0.5 * (b - a), a + 0.75 * (b - a)]
    return np.vstack([lm, extra])


def test_training_takes_coincident_and_collinear_landmarks(sequence):
    idx = sequence.training_frames
    frames = [sequence.frames[i] for i in idx]
    lms = [real_annotation_quirks(sequence, i, k) for k, i in enumerate(idx)]
    model = train(frames, lms, TrainingOptions(n_perturbations=600), contour="0-13:closed")
    assert model.n_points == 19 and model.n_pixels > 1000
    fitter = Fitter(model)
    rng = np.random.default_rng(3)
    errs = []
    for f in (9, 23, 71, 97):  # frames it was not trained on
        truth = real_annotation_quirks(sequence, f, 5)
        res = fitter.fit_from_shape(sequence.frames[f], similarity_jitter(truth, rng, 0.05, 0.05, 5.0))
        errs.append(sh.normalised_error(res.shape, truth))
    assert max(errs) < 0.05, errs


def test_a_given_triangulation_is_used_as_it_is(sequence, tmp_path):
    """``triangles=``: the model's mesh is the one given (oriented), not Delaunay's."""
    idx = sequence.training_frames
    frames = [sequence.frames[i] for i in idx]
    lms = [sequence.landmarks[i] for i in idx]
    fan = np.array([[0, i, i + 1] for i in range(1, 13)])  # a fan from landmark 0 over the outline
    fan[::2] = fan[::2, ::-1]  # some clockwise: they are reoriented
    model = train(frames, lms, TrainingOptions(n_perturbations=120), contour="0-13:closed", triangles=fan)
    assert sorted(map(tuple, np.sort(model.texture_table.triangles, axis=1))) == sorted(map(tuple, np.sort(fan, axis=1)))
    from aamtrack.mesh import triangle_areas
    assert np.all(triangle_areas(model.mean_shape, model.texture_table.triangles) >= 0)
    for bad, match in (([[0, 1, 99]], "outside 0..13"), ([[0, 1, 1]], "twice"), ([[0, 1]], "shape"), ([[0, 1, 2.5]], "whole")):
        with pytest.raises(InputError, match=match):
            train(frames, lms, TrainingOptions(n_perturbations=60), triangles=bad)


def test_pyramid_levels(sequence, model):
    """Two levels by default: the coarser at half the resolution with a quarter of the texture
    and wider perturbations; one level on request; none coarser than the smallest object size."""
    from aamtrack import pyramid
    assert len(model.levels) == 2
    coarse = model.coarser
    assert coarse.n_points == model.n_points and coarse.contour == model.contour
    assert 0.4 < coarse.reference_size / model.reference_size < 0.6
    assert 0.15 < coarse.n_pixels / model.n_pixels < 0.35
    assert coarse.options["translation_range"] == model.options["translation_range"] * pyramid.COARSER_TRANSLATION_RANGE
    assert coarse.stats["ridge_penalty"] == model.stats["ridge_penalty"]
    idx = sequence.training_frames[:3]
    frames, lms = [sequence.frames[i] for i in idx], [sequence.landmarks[i] for i in idx]
    assert train(frames, lms, TrainingOptions(n_levels=1, n_perturbations=60)).coarser is None
    small = [cv2.resize(f, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA) for f in frames]
    tiny = train(small, [lm * 0.25 for lm in lms], TrainingOptions(n_levels=3, n_perturbations=60))
    assert len(tiny.levels) == 1  # the object is about 30 px: a 15 px level would be too small


def test_the_pyramid_search_reaches_further(model, sequence):
    """From starts 25% of the object size away, coarse to fine converges more often than the
    finest level alone (bench/fit_real.py measures this on real faces)."""
    from aamtrack.backends import get_backend
    be = get_backend("auto")
    rng = np.random.default_rng(11)
    ok = {True: 0, False: 0}
    n = 0
    for f in (9, 23, 37, 71, 97):
        for _ in range(6):
            ang = rng.uniform(0, 2 * np.pi)
            start = sequence.landmarks[f] + 0.25 * sh.shape_size(sequence.landmarks[f]) * np.array([np.cos(ang), np.sin(ang)])
            for pyr in (True, False):
                res = Fitter(model, be, pyramid=pyr).fit_from_shape(sequence.frames[f], start)
                ok[pyr] += sh.normalised_error(res.shape, sequence.landmarks[f]) < 0.05
            n += 1
    assert ok[True] >= 0.8 * n and ok[True] >= ok[False] + 0.1 * n, ok


def test_a_frames_coarser_level_is_made_once_for_its_searches(model, sequence):
    """Searches of one uploaded frame share its coarser level (made at the first), and end
    where searches of fresh uploads of the frame do."""
    from aamtrack.backends import get_backend
    from aamtrack.pyramid import downsample
    be = get_backend("auto")
    fitter = Fitter(model, be)
    fh = be.upload(sequence.frames[23])
    rng = np.random.default_rng(5)
    starts = [similarity_jitter(sequence.landmarks[23], rng) for _ in range(3)]
    shared = [fitter.fit_from_shape(fh, s) for s in starts]
    coarser = fh.derived["coarser"]
    np.testing.assert_array_equal(coarser.source, downsample(sequence.frames[23].astype(np.float32)))
    assert fitter.fit_from_shape(fh, starts[0]).shape.tobytes() == shared[0].shape.tobytes()
    assert fh.derived["coarser"] is coarser
    for s, res in zip(starts, shared):
        np.testing.assert_array_equal(fitter.fit_from_shape(be.upload(sequence.frames[23]), s).shape, res.shape)


def test_contour_spec():
    assert ContourSpec.parse("0-13:closed", 14) == ContourSpec(tuple(range(14)), True)
    assert ContourSpec.parse("0-16:open", 68).closed is False
    assert ContourSpec.parse(None, 5) == ContourSpec((0, 1, 2, 3, 4), True)
    assert str(ContourSpec.parse("2,0-1:open", 5)) == "2,0,1:open"
    for bad in ("0-20:closed", "a-b", "0-5:shut", "0,1"):
        with pytest.raises(InputError):
            ContourSpec.parse(bad, 14)


def test_concave_outline_drops_the_triangles_outside(model, sequence):
    # The neck is concave: no texture pixel may lie outside the mean outline polygon.
    import cv2
    poly = model.mean_shape.astype(np.float32).reshape(-1, 1, 2)
    pos = model.texture_table.positions(model.mean_shape[None])[0]
    inside = [cv2.pointPolygonTest(poly, (float(x), float(y)), True) >= -0.75 for x, y in pos]
    assert all(inside)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_search_residuals_are_the_plain_expression_to_the_bit(dtype):
    """texture.residuals (in place, the search's hot path) gives the bits of
    standardise(t) - g and their squared sums, flat rows included."""
    from aamtrack.texture import residuals
    rng = np.random.default_rng(4)
    t = rng.uniform(0, 255, size=(37, 1001)).astype(dtype)
    t[3] = 7.0  # flat
    t[5] = (t[5] * 1e-7 + 3).astype(dtype)  # nearly flat
    g = rng.normal(size=t.shape)
    g_before = g.copy()
    r, E = residuals(t, g)
    plain = standardise(t) - g
    np.testing.assert_array_equal(r, plain)
    np.testing.assert_array_equal(E, np.sum(plain * plain, axis=1))
    np.testing.assert_array_equal(g, g_before)
    assert r.dtype == E.dtype == np.float64


def test_float32_search_residuals_are_close_to_float64(model, sequence):
    """The float32 residuals (a float32 backend's search) are within 1e-5 of float64's, their
    squared sums within a relative 1e-5, flat rows the model texture negated; a search keeps
    the backend's precision (OpenCL: float32, the NumPy reference: float64)."""
    from aamtrack.backends import NumpyBackend, get_backend
    from aamtrack.errors import BackendUnavailable
    from aamtrack.texture import residuals
    rng = np.random.default_rng(5)
    t = (rng.uniform(0, 255, size=(9, 4999)) + 1000.0).astype(np.float32)  # an offset that would cancel
    t[2] = 7.0  # flat
    g = rng.normal(size=t.shape)
    r64, E64 = residuals(t, g)
    r32, E32 = residuals(t, g.astype(np.float32), np.float32)
    assert r32.dtype == np.float32 and E32.dtype == np.float64
    assert np.max(np.abs(r32 - r64)) < 1e-5
    np.testing.assert_allclose(E32, E64, rtol=1e-5)
    np.testing.assert_array_equal(r32[2], -g[2].astype(np.float32))
    assert Fitter(model, NumpyBackend()).single is False
    try:
        be = get_backend("opencl")
    except BackendUnavailable:
        pytest.skip("no OpenCL device")
    ref, f = Fitter(model, NumpyBackend()), Fitter(model, be)
    assert f.single is True
    frame = sequence.frames[0].astype(np.float32)
    p, c = ref.initial_state(frame, sequence.landmarks[0])
    a, b = ref.residuals(frame, p[None], c[None]), f.residuals(be.upload(frame), p[None], c[None])
    assert a.r.dtype == np.float64 and b.r.dtype == np.float32 and b.E.dtype == np.float64
    assert np.max(np.abs(b.r - a.r)) < 1e-3  # float32 samples and float32 arithmetic
    np.testing.assert_allclose(b.E, a.E, rtol=1e-3)


def test_robust_search_minimises_the_robust_error(model, sequence):
    """With ``robust_scale`` the search lowers the per-pixel robust error at every accepted
    step, reports ``E`` of eq. 4 as its error, and converges on clean frames (less precisely
    than the plain search: median error about 0.02 against 0.005 here, the weights discounting
    the pixels that fit least). Built as ``aam-pf --error robust`` builds it (the trackers'
    tolerance)."""
    sp = float(np.sqrt(model.stats["E_small_perturbation_median"] / model.n_pixels))
    fitter = Fitter(model, robust_scale=sp, tol=TRACKING_TOL)
    rng = np.random.default_rng(7)
    errors = []
    for f in (3, 37, 97):
        fh = fitter.backend.upload(sequence.frames[f])
        for _ in range(4):
            res = fitter.fit_from_shape(fh, similarity_jitter(sequence.landmarks[f], rng, 0.05, 0.05, 5))
            assert len(res.history) > 1 and np.all(np.diff(res.history) <= 0)
            final = fitter.residuals(fh, res.pose[None], res.appearance[None])
            assert res.history[-1] == pytest.approx(robust_error(final.r, sp)[0], rel=1e-12)
            assert res.error == pytest.approx(final.E[0], rel=1e-12)
            assert res.history[-1] < res.error  # the robust error is below E wherever r != 0
            errors.append(sh.normalised_error(res.shape, sequence.landmarks[f]))
    assert np.mean(np.array(errors) < 0.05) >= 0.9


def test_robust_pixel_weights(model):
    """IRLS weights of the Geman-McClure function: 1 at r = 0, 1/4 at r = sigma_p, about
    (sigma_p / r)^4 far out; the plain search has none. A bad scale is refused."""
    r = np.array([[0.0, 0.5, -0.5, 10.0]])
    w = Fitter(model, robust_scale=0.5).objective.weights(r)
    np.testing.assert_allclose(w, [[1.0, 0.25, 0.25, 1 / (1 + 400) ** 2]])
    assert Fitter(model).objective.weights(r) is None
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="robust_scale"):
            Fitter(model, robust_scale=bad)


def test_robust_search_is_the_plain_search_with_weights(model, sequence):
    """One loop, two objectives: with a robust scale far above every residual (every weight 1,
    the robust error E to 1e-12) the robust search, run by the fitter's host loop, takes the
    same steps as the reference backend's plain search, to float64 rounding."""
    frame = sequence.frames[3]
    p, c = Fitter(model).initial_state(frame, sequence.landmarks[3] + 4.0)
    plain = Fitter(model, fine_tune_steps=0).fit(frame, p, c)
    robust = Fitter(model, fine_tune_steps=0, robust_scale=1e7).fit(frame, p, c)
    assert plain.iterations == robust.iterations and len(plain.history) == len(robust.history) > 2
    np.testing.assert_allclose(robust.pose, plain.pose, rtol=0, atol=1e-9)
    np.testing.assert_allclose(robust.history, plain.history, rtol=1e-9)
    # ... and the Levenberg-Marquardt steps (the fitter's by differences, the backend's by the gradient)
    plain = Fitter(model, jacobian="differences").fit(frame, p, c)
    robust = Fitter(model, jacobian="differences", robust_scale=1e7).fit(frame, p, c)
    assert len(plain.history) == len(robust.history)
    np.testing.assert_allclose(robust.pose, plain.pose, rtol=0, atol=1e-6)  # pixels: the weights 1 - 2e-14 r^2 round otherwise


def test_float32_standardise_matches_float64():
    """The Jacobian's float32 standardisation: float32 rounding off the float64 one, flat
    textures to zero, any leading shape."""
    from aamtrack.texture import FLAT_TEXTURE_STD, standardise
    rng = np.random.default_rng(4)
    t = rng.uniform(0, 255, size=(3, 7, 1237)).astype(np.float32)
    t[1, 2] = 17.0  # flat
    t[2, 5] = 17.0 + rng.uniform(-FLAT_TEXTURE_STD, FLAT_TEXTURE_STD, 1237) * 0.5  # flat within the limit
    t[0, 3] = 1e4 + rng.normal(0, 2, 1237)  # a large offset: the mean must not cancel in float32
    a = standardise(t)
    b = standardise(t, np.float32)
    assert a.dtype == np.float64 and b.dtype == np.float32 and b.shape == t.shape
    np.testing.assert_allclose(b, a, atol=2e-5)
    assert not np.any(b[1, 2]) and not np.any(b[2, 5])
    np.testing.assert_allclose(b.mean(axis=-1)[[0, 0, 2], [0, 3, 1]], 0, atol=1e-5)


@pytest.mark.parametrize("scale, angle_deg", [(1.0, 0.0), (1.3, 25.0)])
def test_gradient_jacobian_matches_central_differences(model, sequence, scale, angle_deg):
    """The Levenberg-Marquardt steps' Jacobian from the image gradient (chain rule through the
    warp, the pose composition and the standardisation) against central differences of the
    residual, column by column, at a pose turned and scaled (the frame warped to match)."""
    i = sequence.training_frames[0]
    p = np.array(model.stats["training_poses"][0])
    c = np.array(model.stats["training_appearance"][0])
    frame = sequence.frames[i].astype(np.float32)
    centre = sequence.landmarks[i].mean(axis=0)
    sim = sh.pose_from_similarity(scale, np.deg2rad(angle_deg), 0.0, 0.0)
    sim[2:] = centre - sh.apply_pose(sim, centre[None])[0]  # about the object's centre
    a, b = 1 + sim[0], sim[1]
    frame = cv2.warpAffine(frame, np.array([[a, -b, sim[2]], [b, a, sim[3]]]), frame.shape[::-1], flags=cv2.INTER_LINEAR)
    P, C = sh.compose_poses(sim, p)[None], c[None]
    grad = Fitter(model, jacobian="gradient").jacobian_t(frame, P, C).astype(np.float64)
    diff = Fitter(model, jacobian="differences").jacobian_t(frame, P, C).astype(np.float64)
    assert grad.shape == diff.shape == (model.n_params, model.n_pixels)
    # the image part only (the model's part, minus the texture basis, is the same in both)
    grad[4:] += model.texture_basis.T
    diff[4:] += model.texture_basis.T
    cos = np.sum(grad * diff, axis=1) / (np.linalg.norm(grad, axis=1) * np.linalg.norm(diff, axis=1))
    ratio = np.linalg.norm(grad, axis=1) / np.linalg.norm(diff, axis=1)
    assert np.all(cos > GRADIENT_JACOBIAN_COS), cos
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


def test_jacobian_choice_is_checked(model):
    with pytest.raises(ValueError, match="jacobian"):
        Fitter(model, jacobian="analytic")


#: Cosine between a column of the gradient Jacobian and the central differences' (both
#: approximate the derivative of a bilinearly interpolated image, which is not smooth at pixel
#: boundaries: they differ by the smoothing of each).
GRADIENT_JACOBIAN_COS = 0.9
