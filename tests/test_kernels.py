"""The OpenCL kernels against the NumPy reference on every OpenCL device found (PoCL in CI)."""

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from aamtrack import shapes as shapes_mod
from aamtrack.backends import ModelTables, NumpyBackend, SearchTables, WarpTables
from aamtrack.backends.base import group_by_triangle
from aamtrack.mesh import build_texture_table, delaunay
from aamtrack.texture import FLAT_TEXTURE_STD, standardise

from conftest import opencl_devices
from tolerances import (E_RTOL, FIELD_E_RTOL, JACOBIAN_RTOL, OUTSIDE_ATOL, RESIDUAL_ATOL, RHO_RTOL, ROBUST_E_RTOL, SAMPLE_ATOL,
                        STATE_TOL)

cl = pytest.importorskip("pyopencl")
from aamtrack.backends.opencl import (  # noqa: E402
    ESTIMATE_RUNS, KERNEL_FILES, OpenCLBackend, build_options, choose_variant, estimate_runs, kernel_dir, list_devices,
    triangle_runs)

# Listed at collection, without failing it: with no OpenCL platform the device tests skip.
DEVICES = opencl_devices()


def random_tables(rng, n_points=14, target_pixels=997, n_modes=5, sliver=False):
    """A random mesh (awkward sizes) with a random mean texture and basis."""
    pts = rng.uniform(0, 1, size=(n_points, 2))
    if sliver:  # a nearly collinear triple: sliver triangles in the mesh
        pts[2] = 0.5 * (pts[0] + pts[1]) + [1e-3, -1e-3]
    area = max(np.ptp(pts[:, 0]) * np.ptp(pts[:, 1]), 1e-6)
    pts *= np.sqrt(target_pixels / (0.6 * area))
    table = build_texture_table(pts, delaunay(pts))
    m = table.n_pixels
    mean = rng.normal(size=m)
    basis = rng.normal(size=(m, n_modes)) / np.sqrt(m) * 3
    return pts, ModelTables(WarpTables(table.pixel_vertices, table.pixel_weights, n_points), mean, basis)


def random_shapes(rng, ref, n, w, h, off_fraction=0.2):
    """Shapes placed by random similarities; some partly, some wholly off the image."""
    c = ref.mean(axis=0)
    out = np.empty((n, len(ref), 2))
    for i in range(n):
        a = rng.uniform(-0.5, 0.5)
        s = rng.uniform(0.5, 1.5) * min(w, h) / (2 * np.ptp(ref))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * s
        t = rng.uniform([0, 0], [w, h])
        u = rng.uniform()
        if u < off_fraction / 2:
            t += rng.choice([-1, 1], 2) * [w, h] * 3  # wholly off
        elif u < off_fraction:
            t = rng.choice([0.0, w - 1.0]), rng.uniform(0, h)  # straddling a border
        out[i] = (ref - c) @ R.T + t + rng.normal(0, 0.5, size=ref.shape)
    return out


def frame_of(rng, w, h):
    return (rng.uniform(0, 255, size=(h, w)) * 0.5 + 60 * np.sin(np.arange(w) / 7.0)[None, :] + 60).astype(np.float32)


def check_close(name, got, ref, rtol):
    got = np.asarray(got, dtype=np.float64)
    assert np.all(np.isfinite(got)), f"{name}: non-finite outputs at {np.flatnonzero(~np.isfinite(got))[:10]}"
    rel = np.abs(got - ref) / np.maximum(np.abs(ref), 1e-30)
    i = int(np.argmax(rel))
    assert rel[i] < rtol, f"{name}: max relative error {rel[i]:.3g} at particle {i} (got {got[i]}, reference {ref[i]})"


@pytest.fixture(scope="module", params=DEVICES or [pytest.param(None, marks=pytest.mark.skip(reason="no OpenCL device"))])
def device(request):
    return request.param


@pytest.mark.parametrize("fname", KERNEL_FILES)
@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
def test_every_kernel_file_builds(device, fname, variant):
    """Every .cl file builds with its default -D set and with each variant's, with compiler output."""
    be = backend_or_skip(device, variant)
    rng = np.random.default_rng(0)
    _, tables = random_tables(rng)
    be.program(fname, [f"-I{kernel_dir()}"])
    be.program(fname, build_options(tables, be.variant))


def test_scalar_argument_types_are_read_from_the_sources(device):
    """Every kernel's argument list, as read from its source for pyopencl's scalar packing, has
    the kernel's argument count (CL_KERNEL_NUM_ARGS), pointers as None and scalars typed; a
    signature the reader cannot type is an error, not a guess."""
    import re

    from aamtrack.backends.opencl import kernel_scalar_dtypes
    be = backend_or_skip(device, None)
    rng = np.random.default_rng(1)
    _, tables = random_tables(rng)
    seen = 0
    for fname in KERNEL_FILES:
        src = (kernel_dir() / fname).read_text()
        for name in re.findall(r"__kernel\b[^;{]*?\bvoid\s+(\w+)\s*\(", src):
            variant = choose_variant(be.device, "group" if "_group" in name or name.endswith("sample") else None)
            opts = (build_options(tables, variant) if fname in ("aam_sample.cl", "aam_score.cl", "aam_search.cl")
                    else [f"-I{kernel_dir()}"])
            if "_runs" in name and variant.kernel != "runs":
                continue  # the runs kernels build only where their variant runs
            knl = be.kernel(fname, opts, name)
            dtypes = kernel_scalar_dtypes(src, name)
            assert len(dtypes) == knl.num_args, name
            assert dtypes[0] is None and any(t is not None for t in dtypes), name  # a buffer first, a count somewhere
            seen += 1
    assert seen >= 7
    assert kernel_scalar_dtypes("__kernel void k(__global float *a, const int n, float s) {}", "k") == [None, np.int32, np.float32]
    with pytest.raises(ValueError, match="neither a pointer"):
        kernel_scalar_dtypes("__kernel void k(__global float *a, const double x) {}", "k")
    with pytest.raises(ValueError, match="not found"):
        kernel_scalar_dtypes("__kernel void k(__global float *a) {}", "other")


def test_a_cpu_device_limits_the_host_blas_to_one_thread(device):
    """On a CPU device the backend limits the host's BLAS to one thread (its spinning threads
    would take the kernels' cores); ``blas_threads=None`` leaves it as it was."""
    from threadpoolctl import threadpool_info, threadpool_limits

    if not OpenCLBackend(device=device, blas_threads=None).device.type & cl.device_type.CPU:
        pytest.skip("not a CPU device")
    blas = lambda: [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]  # noqa: E731
    if not blas():
        pytest.skip("no BLAS that threadpoolctl controls")
    threadpool_limits(limits=2, user_api="blas")
    before = blas()
    OpenCLBackend(device=device, blas_threads=None)
    assert blas() == before
    OpenCLBackend(device=device)
    assert blas() == [1] * len(before)


def backend_or_skip(device, variant):
    """An OpenCL backend running ``variant`` (``runs-pairs``, ``runs-4byte``: the runs kernel
    with either load style), with NaN-prefilled outputs; skips where the device cannot run
    that variant (the vector kernel is for CPU devices), as the backend refuses it."""
    from aamtrack.errors import BackendUnavailable
    try:
        be = OpenCLBackend(device=device, variant=variant)
    except BackendUnavailable as e:
        pytest.skip(str(e))
    be.prefill_outputs = True
    return be


def backend_for(device, variant, tables):
    """:func:`backend_or_skip` and its handle of ``tables``."""
    be = backend_or_skip(device, variant)
    return be, be.prepare(tables)


def reference(tables):
    ref = NumpyBackend()
    return ref, ref.prepare(tables)


def random_score_case(rng, n_particles):
    """Random tables (300-2500 pixels, 1-15 modes), a frame of awkward size, shapes partly off
    it and appearance parameters: ``(tables, frame, shapes, c)``, float32 inputs."""
    ref_pts, tables = random_tables(rng, target_pixels=int(rng.integers(300, 2500)), n_modes=int(rng.integers(1, 16)))
    w, h = int(rng.integers(40, 160)), int(rng.integers(30, 120))
    frame = frame_of(rng, w, h)
    shapes = random_shapes(rng, ref_pts, n_particles, w, h).astype(np.float32)
    c = rng.normal(size=(n_particles, tables.n_modes)).astype(np.float32)
    return tables, frame, shapes, c


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_particles", [1, 7, 8, 9, 63, 64, 65, 1000])  # local sizes: 8 (runs), 64 (group)
def test_score_matches_reference(device, variant, n_particles):
    rng = np.random.default_rng(1000 + n_particles)
    tables, frame, shapes, c = random_score_case(rng, n_particles)
    be, h = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    sigma_s = float(rng.uniform(1, 30))
    got = be.score(h, be.upload(frame), shapes, c, sigma_s)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), sigma_s)
    assert got.E.dtype == got.rho.dtype == np.float32 and exp.E.dtype == np.float64
    check_close("E", got.E, exp.E, E_RTOL)
    check_close("rho", got.rho, exp.rho, RHO_RTOL)
    assert np.all(got.n_outside >= 0)
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_particles", [1, 9, 65, 300])
def test_robust_score_matches_reference(device, variant, n_particles):
    """The per-pixel robust error (the _robust kernels) against the reference, on random tables, frames,
    shapes partly off the image and scales from tight to loose."""
    rng = np.random.default_rng(2000 + n_particles)
    tables, frame, shapes, c = random_score_case(rng, n_particles)
    be, hd = backend_for(device, variant, tables)  # outputs NaN-prefilled
    ref, rh = reference(tables)
    for sigma_p in (0.2, 0.7, 3.0):
        got = be.score(hd, be.upload(frame), shapes, c, 7.0, robust_scale=sigma_p)
        exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 7.0, robust_scale=sigma_p)
        check_close(f"robust E (sigma_p {sigma_p})", got.E, exp.E, ROBUST_E_RTOL)
        check_close(f"robust rho (sigma_p {sigma_p})", got.rho, exp.rho, ROBUST_E_RTOL)
        assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL
        assert np.all(exp.E <= tables.n_pixels * sigma_p**2 + 1e-9)  # each pixel counts at most sigma_p^2
    plain = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 7.0)
    assert np.all(exp.E < plain.E)  # the robust error is below the total error, pixel by pixel


def with_field(tables, rng):
    """``tables`` with field coordinates of random reference-frame positions (any positions:
    the kernels read them as given)."""
    from aamtrack.illumination import field_coords

    xy = rng.uniform(0, 60, size=(tables.n_pixels, 2))
    return ModelTables(tables.warp, tables.mean_texture, tables.texture_basis, field_coords=field_coords(xy))


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_particles", [1, 9, 65, 1000])
def test_field_score_matches_reference(device, variant, n_particles):
    """The field score's E, rho and the error left after each particle's illumination field
    against the reference (which forms each residual and fits the field to it), on random
    tables, frames and shapes partly off the image; E is the plain score's function."""
    rng = np.random.default_rng(4000 + n_particles)
    tables, frame, shapes, c = random_score_case(rng, n_particles)
    tables = with_field(tables, rng)
    be, hd = backend_for(device, variant, tables)  # outputs NaN-prefilled
    ref, rh = reference(tables)
    got = be.score(hd, be.upload(frame), shapes, c, 7.0, field=True)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 7.0, field=True)
    check_close("E", got.E, exp.E, E_RTOL)
    check_close("rho", got.rho, exp.rho, RHO_RTOL)
    check_close("field E", got.field_E, exp.field_E, FIELD_E_RTOL)
    assert got.field_E.dtype == np.float64 and got.field_E.shape == (n_particles,)
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL
    assert np.all(exp.field_E <= exp.E * (1 + 1e-12))  # a field never adds error
    plain = be.score(hd, be.upload(frame), shapes, c, 7.0)
    check_close("E (plain score)", got.E, np.asarray(plain.E, np.float64), E_RTOL)
    assert plain.field_E is None


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("seed", [7, 8])
def test_field_score_on_lit_good_fits_and_flat_frames(device, variant, seed):
    """A good fit under a smooth gain and offset: eq. 4's E is large, the field leaves about
    the noise (the cancelling case: most of E removed); a flat frame: nothing explained."""
    from aamtrack.illumination import field_coords

    rng = np.random.default_rng(seed)
    ref_pts, tables = random_tables(rng, target_pixels=3001, n_modes=4)
    w, h = 90, 70
    frame = frame_of(rng, w, h)
    ref = NumpyBackend()
    shapes = random_shapes(rng, ref_pts, 30, w, h, off_fraction=0.0)
    tex = ref.sample(ref.prepare_warp(tables.warp), frame, shapes).textures
    xy = build_texture_table(ref_pts, delaunay(ref_pts)).pixel_xy
    good = ModelTables(tables.warp, standardise(tex[0]) + rng.normal(0, 0.02, tables.n_pixels),
                       tables.texture_basis * 1e-3, field_coords=field_coords(xy))
    yy, xx = np.mgrid[0:h, 0:w]
    lit = (frame * (0.6 + 0.8 * xx / w) + 30 * yy / h).astype(np.float32)
    be, gh = backend_for(device, variant, good)
    rh = ref.prepare(good)
    # the true shape with small appearance changes, then the other shapes (poor fits)
    c = np.vstack([rng.normal(0, 0.3, (10, good.n_modes)), rng.normal(0, 1, (len(shapes) - 10, good.n_modes))])
    s = np.vstack([np.repeat(shapes[:1], 10, axis=0), shapes[10:]]).astype(np.float32)
    c = c.astype(np.float32)
    got = be.score(gh, lit, s, c, 5.0, field=True)
    exp = ref.score(rh, lit, s.astype(np.float64), c.astype(np.float64), 5.0, field=True)
    assert np.all(exp.field_E[:10] < 0.2 * exp.E[:10])  # the light explained, down to the noise
    check_close("field E (lit)", got.field_E, exp.field_E, FIELD_E_RTOL)
    check_close("E (lit)", got.E, exp.E, E_RTOL)
    flat = np.full((h, w), 77.0, np.float32)
    got = be.score(gh, flat, s, c, 5.0, field=True)
    exp = ref.score(rh, flat, s.astype(np.float64), c.astype(np.float64), 5.0, field=True)
    np.testing.assert_array_equal(exp.field_E, exp.E)  # the field would switch the texture off
    check_close("field E (flat)", got.field_E, exp.field_E, FIELD_E_RTOL)


def test_field_score_refuses_what_it_cannot_do():
    rng = np.random.default_rng(5)
    _, tables = random_tables(rng, target_pixels=400, n_modes=2)
    frame = frame_of(rng, 50, 40)
    ref = NumpyBackend()
    shapes, c = np.full((1, tables.n_points, 2), 20.0), np.zeros((1, 2))
    with pytest.raises(ValueError, match="field_coords"):
        ref.score(ref.prepare(tables), frame, shapes, c, 5.0, field=True)
    with pytest.raises(ValueError, match="robust_scale"):
        ref.score(ref.prepare(with_field(tables, rng)), frame, shapes, c, 5.0, robust_scale=0.5, field=True)
    empty = ref.score(ref.prepare(with_field(tables, rng)), frame, shapes[:0], c[:0], 5.0, field=True)
    assert empty.field_E.shape == (0,)


def test_robust_error_is_the_total_error_for_a_loose_scale():
    rng = np.random.default_rng(3)
    from aamtrack.texture import robust_error

    r = rng.normal(size=(4, 500))
    np.testing.assert_allclose(robust_error(r, 1e6), np.sum(r * r, axis=1), rtol=1e-9)
    assert np.all(robust_error(r, 0.1) <= 500 * 0.01)


@pytest.mark.parametrize("subset", [1, 8])
@pytest.mark.parametrize("seed", [7, 8, 9, 13])
def test_score_on_good_fits_and_flat_textures(device, seed, subset):
    """Near-perfect fits (E much smaller than 2m: the cancelling case) and flat textures; on a
    pixel subset too, whose runs kernel estimates the mean and sd from fewer runs
    (:func:`aamtrack.backends.opencl.estimate_runs`)."""
    rng = np.random.default_rng(seed)
    ref_pts, tables = random_tables(rng, target_pixels=3001, n_modes=4)
    w, h = 90, 70
    frame = frame_of(rng, w, h)
    ref = NumpyBackend()
    shapes = random_shapes(rng, ref_pts, 20, w, h, off_fraction=0.0)
    tex = ref.sample(ref.prepare_warp(tables.warp), frame, shapes).textures
    good = ModelTables(tables.warp, standardise(tex[0]) + rng.normal(0, 0.02, tables.n_pixels), tables.texture_basis * 1e-3)
    if subset > 1:
        good = good.subset(subset)[0]
        assert estimate_runs(triangle_runs(good, 8)) < ESTIMATE_RUNS
    for variant in ("runs-pairs", "runs-4byte", "group"):
        be, gh = backend_for(device, variant, good)
        rh = ref.prepare(good)
        c = np.zeros((1, good.n_modes), np.float32)
        s1 = shapes[:1].astype(np.float32)
        got = be.score(gh, frame, s1, c, 5.0)
        exp = ref.score(rh, frame, s1.astype(np.float64), c.astype(np.float64), 5.0)
        assert exp.E[0] < 0.01 * good.n_pixels
        check_close(f"E ({variant}, good fit)", got.E, exp.E, E_RTOL)
        flat = np.full((h, w), 77.0, np.float32)
        got = be.score(gh, flat, s1, c, 5.0)
        exp = ref.score(rh, flat, s1.astype(np.float64), c.astype(np.float64), 5.0)
        check_close(f"E ({variant}, flat)", got.E, exp.E, E_RTOL)
        for texture in (frame, flat):  # the robust build on the same two cases
            got = be.score(gh, texture, s1, c, 5.0, robust_scale=0.5)
            exp = ref.score(rh, texture, s1.astype(np.float64), c.astype(np.float64), 5.0, robust_scale=0.5)
            check_close(f"robust E ({variant})", got.E, exp.E, ROBUST_E_RTOL)


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("sliver", [False, True])
@pytest.mark.parametrize("n_shapes", [1, 19, 65])
def test_sample_matches_reference(device, n_shapes, sliver, variant):
    """Both sample kernels (aam_sample_runs, with either load style, and aam_sample) against
    the reference, shapes partly off the image, outputs NaN-prefilled."""
    rng = np.random.default_rng(n_shapes + 10 * sliver)
    ref_pts, tables = random_tables(rng, target_pixels=1237, sliver=sliver)
    w, h = 131, 77
    frame = frame_of(rng, w, h)
    shapes = random_shapes(rng, ref_pts, n_shapes, w, h, off_fraction=0.4).astype(np.float32)
    be = backend_or_skip(device, variant)
    assert be.sample_variant.name == variant
    ref = NumpyBackend()
    got = be.sample(be.prepare_warp(tables.warp), be.upload(frame), shapes)  # a warp handle is all sample needs
    exp = ref.sample(ref.prepare(tables), frame, shapes.astype(np.float64))  # a model handle serves too
    assert got.textures.dtype == np.float32 and exp.textures.dtype == np.float64
    assert got.textures.flags.c_contiguous  # rows in memory order: the search reads them row by row
    assert np.all(np.isfinite(got.textures))
    err = np.abs(got.textures - exp.textures)
    i, j = np.unravel_index(np.argmax(err), err.shape)
    assert err[i, j] < SAMPLE_ATOL, f"max sample error {err[i, j]:.3g} at shape {i}, pixel {j}"
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_shapes", [1, 4, 9, 70])
def test_residuals_match_reference(device, n_shapes, variant):
    """A search's residuals (aam_residuals_runs on CPU devices; the group variant's samples
    standardised on the host in float32) against the reference's float64: random tables of
    awkward sizes and 1-15 modes, shapes partly and wholly off the image, a flat texture (a
    shape on a constant patch), outputs NaN-prefilled."""
    rng = np.random.default_rng(300 + n_shapes)
    ref_pts, tables = random_tables(rng, target_pixels=int(rng.integers(200, 3000)), n_modes=int(rng.integers(1, 16)))
    w, h = 173, 91
    frame = frame_of(rng, w, h)
    frame[:, :40] = 33.0  # a constant patch
    shapes = random_shapes(rng, ref_pts, n_shapes, w, h, off_fraction=0.3)
    flat = ref_pts - ref_pts.min(axis=0)
    shapes[0] = flat * (30.0 / max(np.ptp(flat), 1e-9)) + [3.0, 40.0]  # inside the constant patch
    if n_shapes > 1:
        shapes[1] = ref_pts + 1e4  # wholly off the image
    shapes = shapes.astype(np.float32)
    c = (0.5 * rng.normal(size=(n_shapes, tables.n_modes))).astype(np.float32)
    be, hdl = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    got = be.residuals(hdl, be.upload(frame), shapes, c)
    exp = ref.residuals(rh, frame, shapes.astype(np.float64), c.astype(np.float64))
    assert got.r.dtype == np.float32 and got.E.dtype == np.float64 and exp.r.dtype == np.float64
    assert got.r.shape == exp.r.shape == (n_shapes, tables.n_pixels) and got.r.flags.c_contiguous
    assert np.all(np.isfinite(got.r))
    raw = ref.sample(rh, frame, shapes.astype(np.float64)).textures
    model_tex = tables.mean_texture + c.astype(np.float64) @ tables.texture_basis.T  # eq. 3
    np.testing.assert_allclose(exp.r, standardise(raw) - model_tex, rtol=0, atol=1e-12)  # the reference's definition
    np.testing.assert_allclose(exp.E, np.sum(exp.r ** 2, axis=1), rtol=1e-12)
    sd = raw.std(axis=1)
    assert sd[0] <= FLAT_TEXTURE_STD  # the flat case is exercised: r = -model texture
    tol = np.where(sd > FLAT_TEXTURE_STD, SAMPLE_ATOL / np.maximum(sd, FLAT_TEXTURE_STD), 0.0) + RESIDUAL_ATOL
    err = np.abs(got.r - exp.r) / tol[:, None]
    i, j = np.unravel_index(np.argmax(err), err.shape)
    assert err[i, j] < 1, f"residual error {abs(got.r[i, j] - exp.r[i, j]):.3g} at shape {i}, pixel {j} (bound {tol[i]:.3g})"
    check_close("E", got.E, exp.E, E_RTOL)
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL
    empty = be.residuals(hdl, frame, shapes[:0], c[:0])
    assert empty.r.shape == (0, tables.n_pixels) and empty.E.shape == (0,)


def random_search_tables(rng, ref_pts, tables, step_scale):
    """Random :class:`SearchTables` for ``tables``: shape modes of a few pixels, an update matrix
    whose steps move a shape by about ``step_scale`` of a pixel per unit residual, limits."""
    n, k, m = len(ref_pts), tables.n_modes, tables.n_pixels
    basis = rng.normal(0, 1.0, size=(k, n, 2))
    R = rng.normal(size=(4 + k, m)) / np.sqrt(m) * step_scale
    R[:2] *= 1e-2  # the pose's scale and rotation terms are relative
    return SearchTables(ref_pts - ref_pts.mean(axis=0), basis, R, rng.uniform(0.5, 2.0, k))


def check_state(name, got, exp, tol=STATE_TOL):
    """States (poses or appearance parameters) within ``tol`` of ``1 + |value|``."""
    err = np.abs(got - exp) / (1 + np.abs(exp))
    assert np.all(np.isfinite(got)) and err.max(initial=0) < tol, f"{name}: error {err.max():.3g} of 1 + |value|"


def reference_step_margin(ref, rh, frame, P, C, damping):
    """Per state, the smallest relative gap ``|E_k - E_0| / E_0`` between the reference's
    start and the candidates that its damped step compares (up to the one it takes): states
    whose gap exceeds a float32 rounding decide the same on every backend."""
    s = rh.tables.search
    E0 = ref.residuals(rh, frame, s.image_shapes(P, C), C)
    delta = E0.r @ s.update_matrix.T
    gaps = np.full(len(P), np.inf)
    open_ = np.ones(len(P), bool)
    for f in damping:
        Pk = shapes_mod.compose_poses(P, f * delta[:, :4])
        Ck = np.clip(C + f * delta[:, 4:], -s.appearance_limit, s.appearance_limit)
        Ek = ref.residuals(rh, frame, s.image_shapes(Pk, Ck), Ck).E
        gap = np.abs(Ek - E0.E) / np.maximum(E0.E, 1e-30)
        gaps[open_] = np.minimum(gaps[open_], gap[open_])
        open_ &= ~(Ek < E0.E)
    return gaps


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_states", [1, 6, 23])
def test_search_step_matches_reference(device, n_states, variant):
    """One iteration of a search (aam_search_runs on CPU devices, the host loop over the
    residuals elsewhere) against the float64 reference: random tables of awkward sizes and
    1-15 modes, random shape modes and update matrix, states partly and wholly off the image,
    outputs NaN-prefilled. Where the reference's accept-or-reject gaps exceed float32
    rounding, the same damping factor is taken and the state, residuals, E and history agree;
    both outcomes occur."""
    rng = np.random.default_rng(700 + n_states)
    ref_pts, tables = random_tables(rng, target_pixels=int(rng.integers(200, 2500)), n_modes=int(rng.integers(1, 16)))
    w, h = 151, 97
    frame = frame_of(rng, w, h)
    tables = ModelTables(tables.warp, tables.mean_texture, tables.texture_basis,
                         random_search_tables(rng, ref_pts, tables, step_scale=3.0))
    k = tables.n_modes
    P = np.zeros((n_states, 4))
    P[:, 0] = rng.uniform(-0.3, 0.3, n_states)
    P[:, 1] = rng.uniform(-0.3, 0.3, n_states)
    P[:, 2:] = rng.uniform([10, 10], [w - 10, h - 10], (n_states, 2))
    if n_states > 1:
        P[1, 2:] = [-1e4, 5e3]  # wholly off the image
        P[-1, 2] = 0.0  # straddling a border
    C = np.clip(rng.normal(size=(n_states, k)), -tables.search.appearance_limit, tables.search.appearance_limit)
    P, C = P.astype(np.float32).astype(np.float64), C.astype(np.float32).astype(np.float64)
    damping = np.array([1.0, 0.5, 0.25, 0.125])
    be, hdl = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    got = be.search(hdl, be.upload(frame), P, C, damping=damping, tol=0.0, max_iter=1)
    exp = ref.search(rh, frame, P, C, damping=damping, tol=0.0, max_iter=1)
    assert got.r.shape == (n_states, tables.n_pixels) and got.history.shape == (n_states, 2)
    assert got.P.dtype == got.C.dtype == got.E.dtype == np.float64 and got.converged.dtype == bool
    np.testing.assert_array_equal(got.iterations, 1)
    np.testing.assert_array_equal(got.converged, got.steps == 0)  # tol 0: only a step that no factor improves
    sure = reference_step_margin(ref, rh, frame, P, C, damping) > 1e-3
    assert sure.sum() >= max(1, n_states // 2)
    np.testing.assert_array_equal(got.steps[sure], exp.steps[sure])
    if n_states > 6:
        assert 0 < exp.steps[sure].sum() < sure.sum()  # steps taken and refused
    check_state("P", got.P[sure], exp.P[sure])
    check_state("C", got.C[sure], exp.C[sure])
    check_close("E", got.E[sure], exp.E[sure], E_RTOL)
    assert np.max(np.abs(got.n_outside[sure] - exp.n_outside[sure])) <= OUTSIDE_ATOL
    sd = ref.sample(rh, frame, tables.search.image_shapes(exp.P, exp.C)).textures.std(axis=1)
    tol = np.where(sd > FLAT_TEXTURE_STD, SAMPLE_ATOL / np.maximum(sd, FLAT_TEXTURE_STD), 0.0) + RESIDUAL_ATOL
    err = (np.abs(got.r - exp.r) / tol[:, None])[sure]
    assert np.all(np.isfinite(got.r)) and err.max() < 1, f"residual error bound exceeded ({err.max():.3g} of it)"
    check_close("history", got.history[sure, 0], exp.history[sure, 0], E_RTOL)
    assert np.all(np.isnan(got.history[got.steps == 0, 1]))


def reference_lm_candidates(ref, rh, frame, P, C, lm_damping, step=0.5):
    """Per state, the reference's Levenberg-Marquardt candidates from the start: ``(E0 (N,),
    [(P (D, 4), C (D, k), E (D,))])``."""
    s = rh.tables.search
    start = ref.residuals(rh, frame, s.image_shapes(P, C), C)
    Jt = ref.jacobian(rh, frame, P, C, step)
    out = []
    for i in range(len(P)):
        JtJ, g = Jt[i] @ Jt[i].T, Jt[i] @ start.r[i]
        x = np.array([-np.linalg.solve(JtJ + mu * np.diag(np.diag(JtJ) + 1e-12), g) for mu in lm_damping])
        Pk = shapes_mod.compose_poses(np.repeat(P[i:i + 1], len(x), axis=0), x[:, :4])
        Ck = np.clip(C[i] + x[:, 4:], -s.appearance_limit, s.appearance_limit)
        out.append((Pk, Ck, ref.residuals(rh, frame, s.image_shapes(Pk, Ck), Ck).E))
    return start.E, out


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_states", [1, 9])
def test_search_lm_step_matches_reference(device, n_states, variant):
    """One Levenberg-Marquardt step of a search (aam_search_runs with no regression iteration:
    the gradient Jacobian, J J^T and J r on the device, four systems solved there, the best
    candidate) against the float64 reference: random tables of awkward sizes and 1-15 modes,
    states partly and wholly off the image, outputs NaN-prefilled. Where the reference's gaps
    between candidates exceed float32 rounding the same candidate (or none) is taken and the
    state, E and residuals agree; steps are taken and refused."""
    rng = np.random.default_rng(1100 + n_states)
    ref_pts, tables = random_tables(rng, target_pixels=int(rng.integers(300, 2500)), n_modes=int(rng.integers(1, 16)))
    w, h = 149, 101
    frame = frame_of(rng, w, h)
    # the left half smooth enough for a step to help, the right half noise where it mostly does not
    frame[:, :w // 2] = cv2.GaussianBlur(frame, (0, 0), 2.0)[:, :w // 2]
    st = random_search_tables(rng, ref_pts, tables, step_scale=1.0)
    # the appearance held near 0 (a step's appearance part, which always helps, is clipped
    # away): the pose part decides
    st = SearchTables(st.mean_shape, st.shape_basis, st.update_matrix, np.full(tables.n_modes, 1e-3))
    tables = ModelTables(tables.warp, tables.mean_texture, tables.texture_basis, st)
    k = tables.n_modes
    P = np.zeros((n_states, 4))
    P[:, 0] = rng.uniform(-0.2, 0.2, n_states)
    P[:, 1] = rng.uniform(-0.2, 0.2, n_states)
    P[:, 2:] = rng.uniform([30, 25], [w - 30, h - 25], (n_states, 2))
    if n_states > 1:
        P[1, 2:] = [-1e4, 5e3]  # wholly off the image
        P[-1, 2] = 1.0  # straddling a border
    C = np.clip(0.3 * rng.normal(size=(n_states, k)), -tables.search.appearance_limit, tables.search.appearance_limit)
    P, C = P.astype(np.float32).astype(np.float64), C.astype(np.float32).astype(np.float64)
    lm = np.array([1e-3, 1e-2, 1e-1, 1.0])
    be, hdl = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    # a coarse gradient (4 pixels each side): on the noise its steps overshoot and are refused
    kw = dict(damping=[1.0], tol=0.0, max_iter=0, lm_steps=1, lm_damping=lm, gradient_step=4.0)
    got = be.search(hdl, be.upload(frame), P, C, **kw)
    exp = ref.search(rh, frame, P, C, **kw)
    assert got.history.shape == (n_states, 2) and got.lm_steps.dtype == np.int32
    np.testing.assert_array_equal(got.steps, 0)
    E0, cands = reference_lm_candidates(ref, rh, frame, P, C, lm, step=4.0)
    best = np.array([E.min() for _, _, E in cands])
    sure = np.abs(best - E0) > 1e-3 * E0  # accepted or refused by more than float32 rounding
    assert sure.sum() >= max(1, n_states // 2)
    np.testing.assert_array_equal(got.lm_steps[sure], exp.lm_steps[sure])
    if n_states > 1:
        assert 0 < exp.lm_steps[sure].sum() < sure.sum()  # steps taken and refused
    for i in np.flatnonzero(sure):
        if exp.lm_steps[i] == 0:  # refused: the start, with its residuals
            check_state("P", got.P[i], P[i])
            check_close("E", got.E[i:i + 1], E0[i:i + 1], E_RTOL)
            continue
        # taken: one of the reference's candidates within a near-tie of its best (the small
        # damping values' candidates differ by about 1e-4 in E)
        Pk, Ck, Ek = cands[i]
        near = np.flatnonzero(Ek <= best[i] * (1 + 1e-3))
        err = [max(np.max(np.abs(got.P[i] - Pk[j]) / (1 + np.abs(Pk[j]))), np.max(np.abs(got.C[i] - Ck[j]) / (1 + np.abs(Ck[j]))))
               for j in near]
        j = near[int(np.argmin(err))]
        assert min(err) < STATE_TOL, f"state {i}: no reference candidate within {STATE_TOL} (closest {min(err):.3g})"
        check_close("E", got.E[i:i + 1], Ek[j:j + 1], E_RTOL)
        check_close("history", got.history[i, 1:2], Ek[j:j + 1], E_RTOL)
    assert np.all(np.isnan(got.history[got.lm_steps == 0, 1]))
    assert np.all(np.isfinite(got.r))


def test_a_search_history_past_its_steps_is_nan_whatever_the_buffer_held(device, model, sequence):
    """The records' unwritten history slots hold what the device buffer held before: filled
    with signalling-NaN bits, the history past each state's last step is NaN and the copy back
    raises no floating-point warning."""
    import warnings

    tables = model.backend_tables()
    be, hdl = backend_for(device, "runs-pairs", tables)
    frame = be.upload(sequence.frames[9])
    p, b_s = model.pose_and_shape_from_points(sequence.landmarks[9])
    P, C = np.repeat(p[None], 5, 0), np.repeat(model.appearance_from(b_s, None)[None], 5, 0)
    P[:, 2] += np.arange(5)  # different starts, different step counts
    kw = dict(damping=[1.0, 0.5], tol=1e-3, max_iter=20)
    be.search(hdl, frame, P, C, **kw)  # makes the record buffer
    buf = be._bufs["record"]
    cl.enqueue_fill_buffer(be.queue, buf, np.uint32(0x7FA00001), 0, buf.size).wait()  # signalling NaN
    be.prefill_outputs = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = be.search(hdl, frame, P, C, **kw)
    for i in range(len(P)):
        last = res.steps[i] + res.lm_steps[i]
        assert np.all(np.isfinite(res.history[i, :last + 1])) and np.all(np.isnan(res.history[i, last + 1:]))


@pytest.mark.parametrize("variant", ["runs-pairs", "group"])
@pytest.mark.parametrize("lm_steps", [0, 3])
def test_search_converges_as_the_reference(device, variant, lm_steps, model, sequence):
    """Whole searches of a trained model from displaced starts on a frame it has not seen (the
    trackers' tolerance, 30 iterations, then none or three Levenberg-Marquardt steps): the
    device's searches end where the reference's do (within a hundredth of a pixel), as
    converged, with E within 1e-3; every history falls; max_iter 0 returns the start with its
    residuals."""
    from conftest import similarity_jitter
    rng = np.random.default_rng(11)
    frame = sequence.frames[9]
    tables = model.backend_tables()
    be, hdl = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    P, C = [], []
    for _ in range(7):
        pts = similarity_jitter(sequence.landmarks[9], rng, translation=0.05, scale=0.05, rotation_deg=5)
        p, b_s = model.pose_and_shape_from_points(pts)
        P.append(p)
        C.append(model.appearance_from(b_s, None))
    P, C = np.array(P, np.float32).astype(np.float64), np.array(C, np.float32).astype(np.float64)
    kw = dict(damping=[1.0, 0.5, 0.25, 0.125], tol=1e-4, max_iter=30, lm_steps=lm_steps)
    got = be.search(hdl, be.upload(frame), P, C, **kw)
    exp = ref.search(rh, frame, P, C, **kw)
    assert np.all(exp.converged) and np.all(got.converged)
    assert np.all(exp.steps >= 2)
    if lm_steps:
        assert np.all(exp.lm_steps >= 1) and np.all(got.lm_steps >= 1)
    shapes_got, shapes_exp = model.image_shape(got.P, got.C), model.image_shape(exp.P, exp.C)
    assert np.max(np.abs(shapes_got - shapes_exp)) < 1e-2
    check_close("E", got.E, exp.E, 1e-3)
    for res in (got, exp):
        for i in range(len(P)):
            last = res.steps[i] + res.lm_steps[i]
            hist = res.history[i, :last + 1]
            assert np.all(np.diff(hist) < 0) and np.isclose(hist[-1], res.E[i])
            assert np.all(np.isnan(res.history[i, last + 1:]))
        assert np.all(res.iterations >= res.steps) and np.all(res.iterations <= 30)
    start = be.search(hdl, frame, P, C, damping=[1.0], tol=0.0, max_iter=0)
    resid = be.residuals(hdl, frame, model.image_shape(P, C), C)
    np.testing.assert_array_equal(start.iterations, 0)
    np.testing.assert_array_equal(start.steps, 0)
    assert not start.converged.any() and start.history.shape == (len(P), 1)
    check_state("P", start.P, P)
    check_close("E", start.E, resid.E, E_RTOL)
    np.testing.assert_allclose(start.r, resid.r, rtol=0, atol=RESIDUAL_ATOL)


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
@pytest.mark.parametrize("n_states", [1, 5])
def test_jacobian_matches_reference(device, n_states, variant):
    """The gradient Jacobian (aam_jacobian_runs on CPU devices, the reference's float32 host
    arithmetic elsewhere) against the float64 reference: random tables of awkward sizes and
    1-15 modes, random shape modes, turned and scaled poses, a state partly off the image, one
    wholly off and one on a constant patch (a flat texture: no image part), outputs
    NaN-prefilled. Each row agrees to JACOBIAN_RTOL of its norm."""
    rng = np.random.default_rng(900 + n_states)
    ref_pts, tables = random_tables(rng, target_pixels=int(rng.integers(200, 2500)), n_modes=int(rng.integers(1, 16)))
    w, h = 167, 103
    frame = frame_of(rng, w, h)
    frame[:, :45] = 50.0  # a constant patch
    tables = ModelTables(tables.warp, tables.mean_texture, tables.texture_basis,
                         random_search_tables(rng, ref_pts, tables, step_scale=1.0))
    k, extent = tables.n_modes, np.ptp(ref_pts, axis=0).max()
    P = np.zeros((n_states, 4))
    P[:, 0] = rng.uniform(-0.2, 0.3, n_states)
    P[:, 1] = rng.uniform(-0.3, 0.3, n_states)
    P[:, 2:] = rng.uniform([70, 30], [w - 20, h - 30], (n_states, 2))
    C = 0.3 * rng.normal(size=(n_states, k))
    if n_states > 1:
        P[1, 2:] = [-1e4, 3e3]  # wholly off the image
        P[2] = [30.0 / extent - 1, 0.0, 22.0, 50.0]  # small, inside the constant patch
        C[2] = 0.0
        P[3, 2] = w - 2.0  # straddling the right border
    P, C = P.astype(np.float32).astype(np.float64), C.astype(np.float32).astype(np.float64)
    be, hdl = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    got = be.jacobian(hdl, be.upload(frame), P, C, step=0.5)
    exp = ref.jacobian(rh, frame, P, C, step=0.5)
    assert got.dtype == np.float32 and exp.dtype == np.float64
    assert got.shape == exp.shape == (n_states, 4 + k, tables.n_pixels)
    assert np.all(np.isfinite(got))
    err = np.linalg.norm(got - exp, axis=2) / np.maximum(np.linalg.norm(exp, axis=2), 1e-12)
    i, j = np.unravel_index(np.argmax(err), err.shape)
    assert err[i, j] < JACOBIAN_RTOL, f"state {i}, row {j}: relative error {err[i, j]:.3g}"
    if n_states > 1:  # the flat texture: rows 0-3 zero, the others minus the basis
        np.testing.assert_array_equal(got[2, :4], 0.0)
        np.testing.assert_allclose(got[2, 4:], -tables.texture_basis.T, rtol=0, atol=1e-6)
    assert np.all(np.abs(exp[0, :4]).max(axis=1) > 0)  # an image part to compare
    with pytest.raises(ValueError, match="step"):
        be.jacobian(hdl, frame, P, C, step=0.0)
    assert be.jacobian(hdl, frame, P[:0], C[:0]).shape == (0, 4 + k, tables.n_pixels)


def test_search_arguments_are_checked(device, model):
    """search refuses a bad state, damping, tolerance or iteration count, and tables with no
    SearchTables, with messages that name the argument."""
    be = backend_or_skip(device, None)
    tables = model.backend_tables()
    hdl = be.prepare(tables)
    frame = np.zeros((40, 50), np.float32)
    P, C = np.zeros((2, 4)), np.zeros((2, model.n_modes))
    ok = dict(damping=[1.0], tol=0.0, max_iter=1)
    with pytest.raises(ValueError, match="P must"):
        be.search(hdl, frame, P[:, :3], C, **ok)
    with pytest.raises(ValueError, match="C must"):
        be.search(hdl, frame, P, C[:1], **ok)
    for bad, match in (({"damping": []}, "damping"), ({"damping": [1.0, -0.5]}, "damping"),
                       ({"tol": -1.0}, "tol"), ({"tol": np.nan}, "tol"), ({"max_iter": -1}, "max_iter"),
                       ({"max_iter": 1.5}, "max_iter")):
        with pytest.raises(ValueError, match=match):
            be.search(hdl, frame, P, C, **{**ok, **bad})
    bare = be.prepare(ModelTables(tables.warp, tables.mean_texture, tables.texture_basis))
    with pytest.raises(ValueError, match="SearchTables"):
        be.search(bare, frame, P, C, **ok)
    with pytest.raises(TypeError, match="PreparedModel"):
        be.search(hdl.warp, frame, P, C, **ok)
    empty = be.search(hdl, frame, P[:0], C[:0], **ok)
    assert empty.P.shape == (0, 4) and empty.r.shape == (0, model.n_pixels)


def test_wholly_off_and_nan_shapes_stay_finite(device):
    rng = np.random.default_rng(3)
    ref_pts, tables = random_tables(rng)
    frame = frame_of(rng, 64, 48)
    shapes = np.stack([ref_pts + 1e4, ref_pts - 1e6, np.full_like(ref_pts, np.nan), ref_pts * 1e-6]).astype(np.float32)
    be, h = backend_for(device, None, tables)
    ref, rh = reference(tables)
    c = np.zeros((4, tables.n_modes), np.float32)
    got = be.score(h, frame, shapes, c, 3.0)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 3.0)
    assert np.all(np.isfinite(got.E)) and np.all(np.isfinite(got.rho))
    np.testing.assert_array_equal(got.n_outside[:3], tables.n_pixels)
    check_close("E", got.E, exp.E, E_RTOL)
    got_s = be.sample(h, frame, shapes)
    exp_s = ref.sample(rh, frame, shapes.astype(np.float64))
    assert np.all(np.isfinite(got_s.textures))
    np.testing.assert_array_equal(got_s.n_outside[:3], tables.n_pixels)
    assert np.max(np.abs(got_s.textures - exp_s.textures)) < SAMPLE_ATOL


@pytest.mark.parametrize("variant", ["runs-4byte", "group"])
def test_inputs_read_in_host_memory_give_what_copied_inputs_give(device, variant, monkeypatch):
    """On a CPU device, inputs of HOST_PTR_BYTES or more are read where they lie in host memory
    instead of copied: every operation gives the same outputs bit for bit either way (the
    threshold moved so that all inputs go one way, then the other), on a cloud above the
    real threshold too, which also matches the reference."""
    from aamtrack.backends import opencl as ocl
    from aamtrack.backends.numpy_backend import edge_search
    rng = np.random.default_rng(91)
    ref_pts, tables = random_tables(rng, target_pixels=701, n_modes=4)
    w, h = 97, 83
    frame = frame_of(rng, w, h)
    n_big = -(-ocl.HOST_PTR_BYTES // (8 * len(ref_pts))) + 3  # float32 shapes just over the threshold
    shapes = random_shapes(rng, ref_pts, n_big, w, h).astype(np.float32)
    c = rng.normal(size=(n_big, tables.n_modes)).astype(np.float32)
    edges = rng.uniform(size=(h, w)) < 0.05
    nrm = np.broadcast_to([[0.6, 0.8]], shapes[:50].shape).astype(np.float32)
    P = np.zeros((6, 4))
    P[:, 2:] = rng.uniform([20, 20], [w - 20, h - 20], (6, 2))
    C = np.zeros((6, tables.n_modes))
    be, hdl = backend_for(device, variant, tables)
    if not be.host_memory:
        pytest.skip("not a CPU device")
    be.prefill_outputs = True

    def run():
        fr = be.upload(frame)
        score = be.score(hdl, fr, shapes, c, 3.0)
        robust = be.score(hdl, fr, shapes[:200], c[:200], 3.0, 0.5)
        sample = be.sample(hdl, fr, shapes[:300])
        res = be.residuals(hdl, fr, shapes[:40], c[:40])
        edge = be.edge_search(be.upload_edges(edges), shapes[:50], nrm, 6)
        out = [score.E, score.rho, score.n_outside, robust.E, sample.textures, sample.n_outside, res.r, res.E,
               edge.dist, edge.found]
        if tables.search is not None:
            found = be.search(hdl, fr, P, C, damping=(1.0, 0.5), tol=0.0, max_iter=3, lm_steps=1)
            out += [found.P, found.C, found.E, found.history, be.jacobian(hdl, fr, P[:2], C[:2])]
        return out

    monkeypatch.setattr(ocl, "HOST_PTR_BYTES", 0)
    in_place = run()
    monkeypatch.setattr(ocl, "HOST_PTR_BYTES", 1 << 62)
    copied = run()
    for a, b in zip(in_place, copied):
        np.testing.assert_array_equal(a, b)
    monkeypatch.undo()
    got = be.score(hdl, be.upload(frame), shapes, c, 3.0)
    np.testing.assert_array_equal(got.E, copied[0])
    ref, rh = reference(tables)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 3.0)
    check_close("E", got.E, exp.E, E_RTOL)
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL
    exp_e = edge_search(edges, shapes[:50], nrm, 6)
    np.testing.assert_array_equal(in_place[-1], exp_e.found)


def test_collection_without_an_opencl_platform_skips(tmp_path):
    """A machine with pyopencl but no OpenCL platform: the device tests skip, nothing errors."""
    env = dict(os.environ, OCL_ICD_VENDORS=str(tmp_path / "no-such-folder"), PYOPENCL_CTX="")  # the ICD loader finds nothing
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k", "builds or selection or variant"],
                       capture_output=True, text=True, env=env, cwd=os.path.dirname(__file__))
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "skipped" in p.stdout and "error" not in p.stdout.lower()


def test_no_device_error_names_the_fix(monkeypatch):
    from aamtrack.backends import opencl
    from aamtrack.errors import BackendUnavailable

    def none():
        raise cl.LogicError("clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR")
    monkeypatch.setattr(cl, "get_platforms", none)
    with pytest.raises(BackendUnavailable, match=r'pip install "pyopencl\[pocl\]"'):
        opencl.choose_device(None)


def test_device_selection_syntax(device):
    from aamtrack.backends.opencl import choose_device
    from aamtrack.errors import BackendUnavailable
    assert choose_device("0:0").int_ptr == list_devices()[0][3].int_ptr
    with pytest.raises(BackendUnavailable, match="no OpenCL device 9:9"):
        choose_device("9:9")


@pytest.mark.parametrize("n_particles,n_points", [(1, 1), (7, 28), (65, 13), (1000, 29)])
def test_edge_search_matches_reference(device, n_particles, n_points):
    from aamtrack.backends.numpy_backend import edge_search
    rng = np.random.default_rng(n_particles * 31 + n_points)
    w, h = int(rng.integers(30, 140)), int(rng.integers(20, 100))
    edges = rng.uniform(size=(h, w)) < 0.03
    pts = rng.uniform([-20, -20], [w + 20, h + 20], size=(n_particles, n_points, 2)).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, size=(n_particles, n_points))
    nrm = np.stack([np.cos(ang), np.sin(ang)], axis=-1).astype(np.float32)
    pts[0, 0] = np.nan  # a NaN point finds nothing
    length = int(rng.integers(1, 15))
    be = OpenCLBackend(device=device)
    be.prefill_outputs = True
    got = be.edge_search(be.upload_edges(edges), pts, nrm, length)
    exp = edge_search(edges, pts, nrm, length)
    # Integer-valued outputs from identical float32 operations: no tolerance.
    np.testing.assert_array_equal(got.found, exp.found)
    np.testing.assert_array_equal(got.dist, exp.dist)
    assert not exp.found[0, 0] and exp.dist[0, 0] == length
    assert np.all(got.dist[~got.found] == length) and np.all(got.dist <= length)


@pytest.mark.parametrize("n_particles,n_points", [(1, 1), (9, 13), (70, 33)])
def test_oriented_edge_search_matches_reference(device, n_particles, n_points):
    """Direction codes 1-8, codes of no direction (255) and random per-point masks."""
    from aamtrack.backends.numpy_backend import edge_search
    rng = np.random.default_rng(500 + n_particles)
    w, h = int(rng.integers(30, 140)), int(rng.integers(20, 100))
    codes = np.where(rng.uniform(size=(h, w)) < 0.08, rng.integers(1, 9, size=(h, w)), 0).astype(np.uint8)
    codes[rng.uniform(size=(h, w)) < 0.005] = 255
    pts = rng.uniform([-20, -20], [w + 20, h + 20], size=(n_particles, n_points, 2)).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, size=(n_particles, n_points))
    nrm = np.stack([np.cos(ang), np.sin(ang)], axis=-1).astype(np.float32)
    accept = rng.integers(0, 256, size=(n_particles, n_points)).astype(np.uint8)
    length = int(rng.integers(1, 15))
    be = OpenCLBackend(device=device)
    be.prefill_outputs = True
    got = be.edge_search(be.upload_edges(codes), pts, nrm, length, accept)
    exp = edge_search(codes, pts, nrm, length, accept)
    np.testing.assert_array_equal(got.found, exp.found)
    np.testing.assert_array_equal(got.dist, exp.dist)
    every = edge_search(codes, pts, nrm, length)
    assert np.all(exp.dist >= every.dist)  # accepting fewer directions never finds a nearer edge
    none = edge_search(np.where(codes == 255, 0, codes), pts, nrm, length, np.zeros_like(accept))
    assert not none.found.any()  # a point accepting no direction finds only edges of none


def test_direction_masks_and_polarity():
    from aamtrack.edgemap import contour_polarity, direction_bins, direction_masks, oriented_edge_map

    assert list(direction_bins(np.array([1, 0, -1, 0, 1]), np.array([0, 1, 0, -1, 1]))) == [0, 2, 4, 6, 1]
    n = np.array([[1.0, 0.0]])
    assert direction_masks(n, 1)[0] == 0b10000011  # bins 7, 0, 1
    assert direction_masks(n, -1)[0] == 0b00111000  # bins 3, 4, 5
    assert direction_masks(n, 0)[0] == 0b10111011
    # a bright disc on a dark ground: its edges' gradients point inwards
    img = np.zeros((100, 100), np.float32)
    yy, xx = np.mgrid[0:100, 0:100]
    img[(xx - 50) ** 2 + (yy - 50) ** 2 < 30 ** 2] = 200.0
    codes = oriented_edge_map(img)
    assert set(np.unique(codes)) <= set(range(9)) and codes[50, 20] == 1 and codes[50, 79] == 5  # left: +x, right: -x
    t = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([50 + 30 * np.cos(t), 50 + 30 * np.sin(t)], axis=1)  # counter-clockwise in (x, y)
    pol = contour_polarity([img], [ring], range(12), closed=True)
    # unit_normals turns the tangent +90 degrees: inwards for this order, where the disc is bright
    assert np.all(pol == 1)
    assert np.all(contour_polarity([img], [ring[::-1]], range(12), closed=True) == -1)


def test_edge_search_finds_a_known_line(device):
    from aamtrack.backends.numpy_backend import edge_search
    edges = np.zeros((50, 60), np.uint8)
    edges[:, 30] = 255  # a vertical edge at x = 30
    pts = np.array([[[25.2, 10.0], [33.0, 20.0], [10.0, 5.0]]], np.float32)
    nrm = np.array([[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]], np.float32)
    be = OpenCLBackend(device=device)
    for res in (edge_search(edges, pts, nrm, 8), be.edge_search(be.upload_edges(edges), pts, nrm, 8)):
        np.testing.assert_array_equal(res.dist[0], [5.0, 3.0, 8.0])
        np.testing.assert_array_equal(res.found[0], [True, True, False])


@pytest.mark.parametrize("variant", ["runs-pairs", "runs-4byte", "group"])
def test_score_interior_and_border_particles(device, variant):
    """Triangles wholly inside the image take the vector kernel's fast path (no clamping or
    counting); triangles that touch the border within the margin, or sit exactly on it, take
    the general one. Shapes whose every landmark is inside skip the per-triangle test; one
    landmark at the border puts each triangle back to its own test, and those away from the
    border still take the fast path. Both must agree with the reference."""
    rng = np.random.default_rng(77)
    ref_pts, tables = random_tables(rng, target_pixels=1501, n_modes=6)
    w, h = 120, 90
    frame = frame_of(rng, w, h)
    base = (ref_pts - ref_pts.min(axis=0)) / np.ptp(ref_pts, axis=0).max() * 40
    shapes = []
    for i in range(40):
        s = base + rng.uniform(5, 40, size=2)  # well inside
        shapes.append(s)
    for gap in (0.02, 0.005, 0.0, -0.003):  # right and bottom edges at W-1-gap, H-1-gap
        s = base + rng.uniform(5, 40, size=2)
        s = s + [w - 1 - gap - s[:, 0].max(), 0]
        shapes.append(s)
        s2 = base + rng.uniform(5, 40, size=2)
        s2 = s2 + [0, h - 1 - gap - s2[:, 1].max()]
        shapes.append(s2)
        s3 = base + [gap + 0.0, 10.0] - [base[:, 0].min(), 0]
        shapes.append(s3)
    shapes = np.array(shapes, dtype=np.float32)
    c = rng.normal(size=(len(shapes), tables.n_modes)).astype(np.float32)
    be, h = backend_for(device, variant, tables)
    ref, rh = reference(tables)
    got = be.score(h, frame, shapes, c, 4.0)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 4.0)
    check_close("E", got.E, exp.E, E_RTOL)
    assert np.all(got.n_outside[:40] == 0) and np.all(exp.n_outside[:40] == 0)
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_triangle_runs_layout(seed):
    """The score kernel's pixel runs: every texture pixel once, each run in one triangle and
    starting on a vector boundary, the model texture carried along and zero in the padding."""
    rng = np.random.default_rng(300 + seed)
    _, tables = random_tables(rng, n_points=int(rng.integers(5, 40)), target_pixels=int(rng.integers(50, 3000)),
                              n_modes=int(rng.integers(1, 9)))
    runs = triangle_runs(tables, 8)
    m = tables.n_pixels
    assert sorted(runs.order.tolist()) == list(range(m))
    starts, counts = runs.tri_run[:, 0], runs.tri_run[:, 1]
    assert np.all(starts % 8 == 0) and np.all(counts > 0) and counts.sum() == m
    assert runs.n_run_pixels % 8 == 0 and runs.n_run_pixels == int((-(-counts // 8) * 8).sum())
    dest = np.concatenate([s + np.arange(n) for s, n in zip(starts, counts)])
    pad = np.ones(runs.n_run_pixels, bool)
    pad[dest] = False
    owner = np.repeat(np.arange(len(counts)), counts)
    np.testing.assert_array_equal(tables.pixel_vertices[runs.order], runs.tri_vert[owner])
    np.testing.assert_allclose(runs.run_ab[:, dest].T, tables.pixel_weights[runs.order, 1:], atol=1e-7)
    np.testing.assert_allclose(runs.run_mean[dest], tables.mean_texture[runs.order], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(runs.run_basis[:, dest].T, tables.texture_basis[runs.order], rtol=1e-6, atol=1e-6)
    assert not np.any(runs.run_ab[:, pad]) and not np.any(runs.run_mean[pad]) and not np.any(runs.run_basis[:, pad])
    model = runs.run_model(8)  # the score kernel's table: per vector, the mean then each basis column
    assert model.shape == (runs.n_run_pixels // 8, tables.n_modes + 1, 8) and model.flags.c_contiguous
    np.testing.assert_array_equal(model[:, 0].ravel(), runs.run_mean)
    for k in range(tables.n_modes):
        np.testing.assert_array_equal(model[:, k + 1].ravel(), runs.run_basis[k])
    np.testing.assert_array_equal(runs.run_dst[dest], runs.order)  # where the sample kernel stores each run pixel
    assert np.all(runs.run_dst[pad] == -1)
    warp_runs = triangle_runs(tables.warp, 8)  # a warp alone: the same layout, no model texture
    assert warp_runs.run_mean is None and warp_runs.run_basis is None
    np.testing.assert_array_equal(warp_runs.run_ab, runs.run_ab)
    np.testing.assert_array_equal(warp_runs.run_dst, runs.run_dst)


def test_the_estimate_of_mean_and_sd_takes_at_most_an_eighth_of_the_vectors():
    rng = np.random.default_rng(11)
    for target, expect in ((5000, ESTIMATE_RUNS), (400, None), (40, 4)):
        _, tables = random_tables(rng, target_pixels=target)
        runs = triangle_runs(tables, 8)
        vectors = runs.n_run_pixels // 8
        got = estimate_runs(runs)
        assert 4 <= got <= ESTIMATE_RUNS and (got == 4 or got <= vectors // 8)
        assert expect is None or got == expect


@pytest.mark.parametrize("n_points,n_pixels", [(3, 1), (5, 7), (68, 5000), (300, 20000)])
def test_pixels_grouped_by_triangle(n_points, n_pixels):
    """The distinct vertex triples in lexicographic order, each pixel's triangle, the pixels
    triangle by triangle in texture order within each (as np.unique over rows would give)."""
    rng = np.random.default_rng(n_points)
    verts = rng.integers(0, n_points, (n_pixels, 3))
    tris, order, counts = group_by_triangle(verts)
    assert np.all(np.diff(tris[:, 0]) >= 0) and len(np.unique(tris, axis=0)) == len(tris)
    np.testing.assert_array_equal(tris, np.unique(verts, axis=0))
    assert counts.sum() == n_pixels and np.all(counts > 0)
    owner = np.repeat(np.arange(len(tris)), counts)
    np.testing.assert_array_equal(verts[order], tris[owner])
    for t in range(min(len(tris), 20)):  # texture order within a triangle
        assert np.all(np.diff(order[owner == t]) > 0)


@pytest.mark.parametrize("target_pixels", [61, 400, 1203])
@pytest.mark.parametrize("loads", ["pairs", "4byte"])
def test_score_with_many_small_triangles(device, target_pixels, loads):
    """Many points and few pixels: runs shorter than, equal to and just over a vector, most of
    them padded, on particles inside, straddling and wholly off the image."""
    rng = np.random.default_rng(target_pixels)
    ref_pts, tables = random_tables(rng, n_points=48, target_pixels=target_pixels, n_modes=3)
    counts = triangle_runs(tables, 8).tri_run[:, 1]
    assert np.any(counts < 8) and np.any(counts % 8 != 0)
    w, h = 70, 50
    frame = frame_of(rng, w, h)
    shapes = random_shapes(rng, ref_pts, 65, w, h, off_fraction=0.5).astype(np.float32)
    c = rng.normal(size=(len(shapes), tables.n_modes)).astype(np.float32)
    be, h = backend_for(device, f"runs-{loads}", tables)
    ref, rh = reference(tables)
    got = be.score(h, frame, shapes, c, 6.0)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 6.0)
    assert np.any(exp.n_outside > 0) and np.any(exp.n_outside == 0)
    check_close("E", got.E, exp.E, E_RTOL)
    check_close("rho", got.rho, exp.rho, RHO_RTOL)
    assert np.max(np.abs(got.n_outside - exp.n_outside)) <= OUTSIDE_ATOL
    got_s = be.sample(h, frame, shapes)  # aam_sample_runs: the same short and padded runs
    exp_s = ref.sample(rh, frame, shapes.astype(np.float64))
    assert np.all(np.isfinite(got_s.textures))
    assert np.max(np.abs(got_s.textures - exp_s.textures)) < SAMPLE_ATOL
    assert np.max(np.abs(got_s.n_outside - exp_s.n_outside)) <= OUTSIDE_ATOL


def test_triangle_runs_rejects_weights_that_do_not_sum_to_one():
    rng = np.random.default_rng(5)
    _, tables = random_tables(rng)
    bad = ModelTables(WarpTables(tables.pixel_vertices, tables.pixel_weights * 1.01, tables.n_points), tables.mean_texture,
                      tables.texture_basis)
    with pytest.raises(ValueError, match="sum to 1"):
        triangle_runs(bad, 8)


def test_two_models_on_one_backend_keep_their_own_tables(device):
    """Handles, not bindings: preparing a second model does not re-target the first."""
    rng = np.random.default_rng(21)
    pts_a, ta = random_tables(rng, n_points=14, target_pixels=800, n_modes=3)
    pts_b, tb = random_tables(rng, n_points=9, target_pixels=1500, n_modes=6)
    frame = frame_of(rng, 100, 80)
    be = OpenCLBackend(device=device)
    ref = NumpyBackend()
    ha = be.prepare(ta)
    hb = be.prepare(tb)
    sa = random_shapes(rng, pts_a, 11, 100, 80).astype(np.float32)
    sb = random_shapes(rng, pts_b, 5, 100, 80).astype(np.float32)
    ca = rng.normal(size=(11, 3)).astype(np.float32)
    cb = rng.normal(size=(5, 6)).astype(np.float32)
    fh = be.upload(frame)
    for h, t, s, c in ((ha, ta, sa, ca), (hb, tb, sb, cb), (ha, ta, sa, ca)):
        got = be.score(h, fh, s, c, 5.0)
        exp = ref.score(ref.prepare(t), frame, s.astype(np.float64), c.astype(np.float64), 5.0)
        check_close("E", got.E, exp.E, E_RTOL)
        assert be.sample(h, fh, s).textures.shape == (len(s), t.n_pixels)


def test_handles_and_frames_are_checked(device):
    rng = np.random.default_rng(22)
    pts, tables = random_tables(rng)
    a, b = OpenCLBackend(device=device), OpenCLBackend(device=device)
    ha = a.prepare(tables)
    frame = frame_of(rng, 60, 50)
    shapes = random_shapes(rng, pts, 3, 60, 50)
    c = np.zeros((3, tables.n_modes))
    with pytest.raises(ValueError, match="belongs to another backend"):
        b.score(ha, frame, shapes, c, 1.0)
    with pytest.raises(ValueError, match="belongs to another backend"):
        a.score(ha, b.upload(frame), shapes, c, 1.0)
    with pytest.raises(TypeError, match="PreparedModel"):
        a.score(ha.warp, frame, shapes, c, 1.0)
    with pytest.raises(ValueError, match="shapes must have shape"):
        a.score(ha, frame, shapes[:, :3], c, 1.0)
    with pytest.raises(ValueError, match="c must have shape"):
        a.score(ha, frame, shapes, c[:2], 1.0)
    with pytest.raises(ValueError, match="sigma_s"):
        a.score(ha, frame, shapes, c, 0.0)
    # residuals take the same checks
    with pytest.raises(ValueError, match="belongs to another backend"):
        b.residuals(ha, frame, shapes, c)
    with pytest.raises(TypeError, match="residuals takes a PreparedModel"):
        a.residuals(ha.warp, frame, shapes, c)
    with pytest.raises(ValueError, match="shapes must have shape"):
        a.residuals(ha, frame, shapes[:, :3], c)
    with pytest.raises(ValueError, match="c must have shape"):
        a.residuals(ha, frame, shapes, c[:2])
    # a plain array, a colour frame and an uploaded one give the same scores
    colour = np.repeat(frame[:, :, None], 3, axis=2)
    e1 = a.score(ha, frame, shapes, c, 1.0).E
    np.testing.assert_array_equal(e1, a.score(ha, a.upload(frame), shapes, c, 1.0).E)
    np.testing.assert_allclose(e1, a.score(ha, colour, shapes, c, 1.0).E, rtol=1e-5)


def test_explicit_variant_that_cannot_run_raises(device):
    from aamtrack.errors import BackendUnavailable
    be = OpenCLBackend(device=device)
    if be.variant.kernel == "runs":
        assert OpenCLBackend(device=device, variant="runs-4byte").variant.name == "runs-4byte"
        assert OpenCLBackend(device=device, variant="runs-pairs").variant.name == "runs-pairs"
    else:  # a GPU, or a CPU device with less aligned buffers: the runs kernel is refused, not replaced
        with pytest.raises(BackendUnavailable, match="cannot run"):
            OpenCLBackend(device=device, variant="runs")
    assert OpenCLBackend(device=device, variant="group").variant.kernel == "group"
    with pytest.raises(ValueError, match="variant must be one of"):
        OpenCLBackend(device=device, variant="fast")


def test_variant_table():
    """The decision table of choose_variant on described devices (no OpenCL call needed)."""
    from types import SimpleNamespace

    from aamtrack.errors import BackendUnavailable
    cpu, gpu = cl.device_type.CPU, cl.device_type.GPU

    def dev(kind, align=1024, version="OpenCL 3.0 PoCL 3.1+Debian"):
        return SimpleNamespace(type=kind, mem_base_addr_align=align, name="test device",
                               platform=SimpleNamespace(version=version, name="Portable Computing Language"))
    assert choose_variant(dev(cpu)).name == "runs-pairs"
    assert choose_variant(dev(cpu, version="OpenCL 3.0 PoCL 3.0")).name == "runs-4byte"
    assert choose_variant(dev(cpu, version="OpenCL 3.0 Intel")).name == "runs-pairs"
    assert choose_variant(dev(cpu, align=128)).name == "group"
    assert choose_variant(dev(gpu)).name == "group"
    assert choose_variant(dev(cpu), "runs-4byte").name == "runs-4byte"
    for d in (dev(gpu), dev(cpu, align=128)):
        with pytest.raises(BackendUnavailable):
            choose_variant(d, "runs")
        assert choose_variant(d, "group").name == "group"


def test_programs_are_cached_per_backend(device):
    """Programs live on the backend (so with its context), built once per source, options and
    device, at a kernel's first launch on a device: a prepared model whose kernels never run
    builds nothing, and a launch on the other queue builds for that queue's device."""
    import gc
    import weakref

    from aamtrack.backends import opencl
    rng = np.random.default_rng(23)
    ref_pts, tables = random_tables(rng)
    be = OpenCLBackend(device=device, autotune=False)
    handle = be.prepare(tables)
    assert len(be.programs._programs) == 0
    frame = frame_of(rng, 90, 70)
    shapes = random_shapes(rng, ref_pts, 3, 90, 70)
    c = rng.normal(size=(3, tables.n_modes))

    def run(be, handle):
        be.sample(handle, frame, shapes)
        be.score(handle, frame, shapes, c, 1.0)

    run(be, handle)
    n = len(be.programs._programs)
    assert n == 2
    run(be, be.prepare(tables))
    assert len(be.programs._programs) == n
    if be.small_queue is not be.queue:  # the same kernels launched on the threaded device
        be.small_queue, saved = be.queue, be.small_queue
        run(be, handle)
        assert len(be.programs._programs) == 2 * n
        be.small_queue = saved
    del handle  # a handle holds its backend
    from aamtrack.backends.opencl import backend, device as device_module, programs, runs, variants
    for module in (opencl, backend, device_module, programs, runs, variants):
        assert not any(isinstance(v, dict) and v for k, v in vars(module).items() if k.isupper() and k.startswith("_"))
    ctx = weakref.ref(be.context)
    del be
    gc.collect()
    assert ctx() is None, "a dropped backend's context must not be kept alive"


def test_one_program_serves_every_table_and_error_of_a_model(device):
    """The table sizes are kernel arguments and the robust error a kernel of the same program:
    scoring a model, its pixel subset and tables of other landmark and pixel counts but as many
    modes, with either error, on one queue, builds one score program; and each table's scores
    are its own (as the reference computes them)."""
    rng = np.random.default_rng(29)
    ref_pts, tables = random_tables(rng)
    other_pts, other = random_tables(rng, n_points=11, target_pixels=613)
    be = OpenCLBackend(device=device, autotune=False)
    be.small_queue = be.queue  # every launch on one device
    be.prefill_outputs = True
    ref = NumpyBackend()
    w, h = 90, 70
    frame = frame_of(rng, w, h)
    sub_tables, _ = tables.subset(4)
    for t, pts in ((tables, ref_pts), (sub_tables, ref_pts), (other, other_pts)):
        shapes = random_shapes(rng, pts, 9, w, h).astype(np.float32)
        c = (0.3 * rng.normal(size=(9, t.n_modes))).astype(np.float32)
        handle, rh = be.prepare(t), ref.prepare(t)
        for robust in (None, 0.5):
            got = be.score(handle, frame, shapes, c, 1.0, robust)
            want = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 1.0, robust)
            check_close("E", got.E, want.E, E_RTOL if robust is None else ROBUST_E_RTOL)
            assert np.max(np.abs(got.n_outside - want.n_outside)) <= OUTSIDE_ATOL
    score_programs = [key for key in be.programs._programs if any(o.startswith("-DN_MODES=") for o in key[1])]
    assert len(score_programs) == 1, score_programs


def test_the_variant_is_chosen_by_measurement_and_cached(device, tmp_path, monkeypatch):
    """Tuning decides a prepared model's variant when it is prepared, never later, among the
    variants that give the same bits as the rule's; the choice is cached, an unreadable cache
    (or entry) is measured again, and tuning off keeps the rule."""
    from aamtrack.backends import tuning
    from aamtrack.backends.opencl import interchangeable_variants

    monkeypatch.setenv("AAMTRACK_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("AAMTRACK_AUTOTUNE", raising=False)
    rng = np.random.default_rng(77)
    tables, frame, shapes, c = random_score_case(rng, 300)
    ref, rh = reference(tables)
    exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 5.0)
    rule = OpenCLBackend(device=device, autotune=False)
    names = interchangeable_variants(rule.device, rule.variant)

    be = OpenCLBackend(device=device)
    assert be.autotune == (len(names) > 1) and be.tuning is None
    h = be.prepare(tables)
    if len(names) == 1:
        assert be.tuning is None and h.data.variant == be.variant
        return
    t = be.tuning  # decided by prepare, before any score
    assert t["source"] == "measured" and set(t["times_ms"]) == set(names)
    assert t["variant"] == min(t["times_ms"], key=t["times_ms"].get) == h.data.variant.name
    assert tuning.read_cache()[t["key"]]["variant"] == t["variant"]
    chosen = h.data.variant
    got = be.score(h, be.upload(frame), shapes, c, 5.0)
    check_close("E (tuned variant)", got.E, exp.E, E_RTOL)
    assert h.data.variant is chosen  # the score changed nothing
    # and the same bits as the rule's
    np.testing.assert_array_equal(got.E, rule.score(rule.prepare(tables), rule.upload(frame), shapes, c, 5.0).E)

    be2 = OpenCLBackend(device=device)
    h2 = be2.prepare(tables)
    check_close("E (cached variant)", be2.score(h2, be2.upload(frame), shapes, c, 5.0).E, exp.E, E_RTOL)
    assert be2.tuning["source"] == "cache" and h2.data.variant.name == t["variant"]

    for bad in ("{not json", '{"%s": "runs-4byte"}' % t["key"],
                '{"%s": {"variant": "runs-4byte", "times_ms": "fast"}}' % t["key"],
                '{"%s": {"variant": "group", "times_ms": {"group": 1.0}}}' % t["key"]):
        tuning.cache_path().write_text(bad)
        be3 = OpenCLBackend(device=device)
        be3.prepare(tables)
        assert be3.tuning["source"] == "measured", bad

    for off in (rule, OpenCLBackend(device=device, variant="group")):
        hd = off.prepare(tables)
        assert off.tuning is None and hd.data.variant == off.variant
    monkeypatch.setenv("AAMTRACK_AUTOTUNE", "0")
    assert not OpenCLBackend(device=device).autotune


def test_the_devices_report_survives_a_cache_of_odd_entries(device, tmp_path, monkeypatch):
    """aamtrack devices lists a cache entry it cannot read as such (it is measured again at its
    next use), whatever the entry holds, and goes on."""
    import json as _json

    from aamtrack.backends import tuning
    from aamtrack.backends.opencl import device_report

    monkeypatch.setenv("AAMTRACK_CACHE", str(tmp_path / "cache"))
    d = OpenCLBackend(device=device, autotune=False).device
    head = " | ".join((d.platform.name.strip(), d.platform.version.strip(), d.name.strip(), d.driver_version.strip()))
    odd = {f"{head} | m1024-k5-n1000": "runs-4byte",
           f"{head} | m2048-k5-n1000": {"variant": "runs-4byte", "times_ms": {"runs-4byte": "fast"}},
           f"{head} | m4096-k5-n1000": {"variant": "runs-4byte", "times_ms": {"runs-4byte": True}},
           f"{head} | odd": {"variant": "runs-4byte", "times_ms": {"runs-4byte": 1.5}}}
    tuning.cache_path().parent.mkdir(parents=True)
    tuning.cache_path().write_text(_json.dumps(odd))
    text = device_report()
    assert text.count("an unreadable entry") == 3 and "runs-4byte is used (runs-4byte 1.50 ms)" in text


def test_a_cache_lock_held_elsewhere_is_waited_for_a_bounded_time(device, tmp_path, monkeypatch, caplog):
    """Another process holding the tuning cache's lock (one stopped with Ctrl-Z while it
    measured) delays a prepare by at most LOCK_WAIT_SECONDS, said in warnings; the rule's
    variant is taken, nothing is written to the cache, and the results are the same bits."""
    import logging
    import subprocess
    import sys
    import time as _time

    from aamtrack.backends import tuning
    from aamtrack.backends.opencl import interchangeable_variants

    monkeypatch.setenv("AAMTRACK_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("AAMTRACK_AUTOTUNE", raising=False)
    rule = OpenCLBackend(device=device, autotune=False)
    if len(interchangeable_variants(rule.device, rule.variant)) < 2:
        pytest.skip("nothing to tune on this device")
    lock = tuning.cache_path().with_name(tuning.cache_path().name + ".lock")
    lock.parent.mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a'); "
                               "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)", str(lock)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        monkeypatch.setattr(tuning, "LOCK_WAIT_SECONDS", 1.5)
        monkeypatch.setattr(tuning, "LOCK_NOTICE_SECONDS", 0.5)
        rng = np.random.default_rng(78)
        tables, frame, shapes, c = random_score_case(rng, 200)
        be = OpenCLBackend(device=device)
        t0 = _time.monotonic()
        with caplog.at_level(logging.WARNING):
            h = be.prepare(tables)
        waited = _time.monotonic() - t0
    finally:
        holder.kill()
        holder.wait()
    assert 1.5 <= waited < 10 and "waiting for" in caplog.text and "going on without the cache" in caplog.text
    assert h.data.variant == be.variant and be.tuning["source"] == "rule" and not tuning.cache_path().exists()
    np.testing.assert_array_equal(be.score(h, be.upload(frame), shapes, c, 5.0).E,
                                  rule.score(rule.prepare(tables), rule.upload(frame), shapes, c, 5.0).E)
    t0 = _time.monotonic()
    be.prepare(tables)  # decided for this size already: no second wait
    assert _time.monotonic() - t0 < 1.0


@pytest.mark.parametrize("op", ["score", "robust", "sample", "residuals", "search"])
def test_the_runs_load_variants_give_the_same_bits(device, op):
    """The runs kernel's two ways of loading the frame (8-byte pairs, 4-byte loads) compute the
    same bits, so tuning between them never changes a result."""
    from aamtrack.backends.opencl import applicable_variants

    if "runs-pairs" not in applicable_variants(OpenCLBackend(device=device, autotune=False).device):
        pytest.skip("the runs kernels do not run on this device")
    rng = np.random.default_rng(81)
    ref_pts, tables = random_tables(rng, target_pixels=1700, n_modes=5)
    tables = ModelTables(tables.warp, tables.mean_texture, tables.texture_basis,
                         random_search_tables(rng, ref_pts, tables, step_scale=1.0))
    w, h = 101, 87
    frame = frame_of(rng, w, h)
    shapes = random_shapes(rng, ref_pts, 37, w, h, off_fraction=0.3).astype(np.float32)
    c = rng.normal(size=(len(shapes), tables.n_modes)).astype(np.float32)
    P = np.tile([0.0, 0.0, w / 2, h / 2], (5, 1)) + rng.normal(0, [0.02, 0.02, 2, 2], (5, 4))
    out = []
    for variant in ("runs-pairs", "runs-4byte"):
        be = OpenCLBackend(device=device, variant=variant)
        hd, fh = be.prepare(tables), be.upload(frame)
        if op == "score":
            r = be.score(hd, fh, shapes, c, 5.0)
            out.append((r.E, r.rho, r.n_outside))
        elif op == "robust":
            r = be.score(hd, fh, shapes, c, 5.0, robust_scale=0.7)
            out.append((r.E, r.rho, r.n_outside))
        elif op == "sample":
            r = be.sample(hd, fh, shapes)
            out.append((r.textures, r.n_outside))
        elif op == "residuals":
            r = be.residuals(hd, fh, shapes, c)
            out.append((r.r, r.E, r.n_outside))
        else:
            r = be.search(hd, fh, P, np.zeros((5, tables.n_modes)), damping=(1.0, 0.5), tol=1e-4, max_iter=5, lm_steps=2)
            out.append((r.P, r.C, r.E, r.r, r.history))
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("variant", ["runs-4byte", "group"])
def test_both_queues_compute_the_same(device, variant):
    """Where PoCL's single-threaded device serves the small launches, every operation run on
    either queue matches the reference (outputs NaN-prefilled): the routing is a speed choice."""
    from aamtrack.backends.numpy_backend import edge_search
    be = backend_or_skip(device, variant)
    if be.small_queue is be.queue:
        pytest.skip("no host-thread queue beside this device")
    rng = np.random.default_rng(77)
    ref_pts, tables = random_tables(rng, target_pixels=1500, n_modes=4)
    w, h = 97, 83
    frame = frame_of(rng, w, h)
    shapes = random_shapes(rng, ref_pts, 23, w, h, off_fraction=0.3).astype(np.float32)
    c = rng.normal(size=(len(shapes), tables.n_modes)).astype(np.float32)
    edges = rng.uniform(size=(h, w)) < 0.05
    pts = rng.uniform([-5, -5], [w + 5, h + 5], size=(9, 17, 2)).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, size=(9, 17))
    nrm = np.stack([np.cos(ang), np.sin(ang)], axis=-1).astype(np.float32)
    ref, rh = reference(tables)
    exp_s = ref.sample(rh, frame, shapes.astype(np.float64))
    exp_E = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 4.0)
    exp_e = edge_search(edges, pts, nrm, 9)
    for queue in (be.queue, be.small_queue):
        be.queue_for = lambda samples, limit=None, q=queue: q
        hd, fh = be.prepare(tables), be.upload(frame)
        got_s = be.sample(hd, fh, shapes)
        assert np.max(np.abs(got_s.textures - exp_s.textures)) < SAMPLE_ATOL
        assert np.max(np.abs(got_s.n_outside - exp_s.n_outside)) <= OUTSIDE_ATOL
        check_close(f"E ({queue.device.name})", be.score(hd, fh, shapes, c, 4.0).E, exp_E.E, E_RTOL)
        got_e = be.edge_search(be.upload_edges(edges), pts, nrm, 9)
        np.testing.assert_array_equal(got_e.found, exp_e.found)
        np.testing.assert_array_equal(got_e.dist, exp_e.dist)


def test_an_image_buffer_is_reused_only_once_no_handle_holds_it(device):
    """A frame's (or edge map's) buffer goes back to the backend when its handle is dropped, and
    the next image of that size is copied into it: what either queue computes there is the new
    image's, not the old one's, and a buffer whose handle is alive is not handed out again."""
    from aamtrack.backends.numpy_backend import edge_search
    be = backend_or_skip(device, "runs-4byte")
    rng = np.random.default_rng(78)
    ref_pts, tables = random_tables(rng, target_pixels=1500, n_modes=4)
    w, h = 97, 83
    frames = [frame_of(rng, w, h) for _ in range(3)]
    shapes = random_shapes(rng, ref_pts, 23, w, h, off_fraction=0.3).astype(np.float32)
    c = rng.normal(size=(len(shapes), tables.n_modes)).astype(np.float32)
    ref, rh = reference(tables)
    hd = be.prepare(tables)
    first = be.upload(frames[0])
    buf = first.data
    kept = be.upload(frames[1])
    assert kept.data is not buf
    del first
    third = be.upload(frames[2])
    assert third.data is buf
    edge_maps = [rng.uniform(size=(h, w)) < 0.05 for _ in range(2)]
    pts = rng.uniform([-5, -5], [w + 5, h + 5], size=(9, 17, 2)).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi, size=(9, 17))
    nrm = np.stack([np.cos(ang), np.sin(ang)], axis=-1).astype(np.float32)
    old_edges = be.upload_edges(edge_maps[0])
    ebuf = old_edges.data
    del old_edges
    edges = be.upload_edges(edge_maps[1])
    assert edges.data is ebuf
    exp_e = edge_search(edge_maps[1], pts, nrm, 9)
    for queue in {be.queue, be.small_queue}:
        be.queue_for = lambda samples, limit=None, q=queue: q
        for fh, frame in ((kept, frames[1]), (third, frames[2])):
            exp = ref.score(rh, frame, shapes.astype(np.float64), c.astype(np.float64), 4.0)
            check_close(f"E ({queue.device.name})", be.score(hd, fh, shapes, c, 4.0).E, exp.E, E_RTOL)
        got_e = be.edge_search(edges, pts, nrm, 9)
        np.testing.assert_array_equal(got_e.found, exp_e.found)
        np.testing.assert_array_equal(got_e.dist, exp_e.dist)


def test_small_launches_take_the_host_thread_queue(device):
    be = OpenCLBackend(device=device)
    if be.small_queue is be.queue:
        pytest.skip("no host-thread queue beside this device")
    from aamtrack.backends.opencl import SMALL_LAUNCH_SAMPLES, SMALL_SCORE_SAMPLES
    assert be.queue_for(SMALL_LAUNCH_SAMPLES) is be.small_queue
    assert be.queue_for(SMALL_LAUNCH_SAMPLES + 1) is be.queue
    assert be.queue_for(SMALL_SCORE_SAMPLES, SMALL_SCORE_SAMPLES) is be.small_queue
    assert be.queue_for(SMALL_SCORE_SAMPLES + 1, SMALL_SCORE_SAMPLES) is be.queue
    # the score's launches take the limit of their own
    seen = []
    be.queue_for = lambda samples, limit=SMALL_LAUNCH_SAMPLES: seen.append(limit) or be.queue
    tables = random_tables(np.random.default_rng(1), n_points=9, target_pixels=300, n_modes=2)[1]
    frame = np.zeros((40, 50), np.float32)
    be.score(be.prepare(tables), be.upload(frame), np.zeros((2, 9, 2)), np.zeros((2, 2)), 1.0)
    assert seen[-1] == SMALL_SCORE_SAMPLES
    # and the edge search's
    from aamtrack.backends.opencl import SMALL_EDGE_SAMPLES
    be.edge_search(be.upload_edges(np.zeros((40, 50), bool)), np.zeros((2, 3, 2)), np.ones((2, 3, 2)), 5)
    assert seen[-1] == SMALL_EDGE_SAMPLES < SMALL_SCORE_SAMPLES
    assert be.small_queue.device.int_ptr == be.host_thread_device.int_ptr != be.device.int_ptr


def test_host_thread_device_is_asked_for_only_where_it_is_safe(tmp_path):
    """A fresh process asks PyPI's PoCL for the single-threaded device beside the threaded one
    and hides it from the device list; it does not where the user set POCL_DEVICES (their
    choice stands, every device listed) or AAMTRACK_HOST_QUEUE=0."""
    pytest.importorskip("pocl_binary_distribution")
    from pathlib import Path
    vendors = Path("/etc/OpenCL/vendors")
    if vendors.is_dir() and any(vendors.glob("*.icd")):
        pytest.skip("a system OpenCL ICD is installed: the host-thread device is not asked for")
    code = ("import os; from aamtrack.backends.opencl import list_devices, host_thread_companion;"
            "devs = list_devices();"
            "print(os.environ.get('POCL_DEVICES'), '|', [d.name.split('-')[0] for _, _, _, d in devs], '|',"
            " host_thread_companion(devs[0][3]) is not None)")
    base = {k: v for k, v in os.environ.items() if k not in ("POCL_DEVICES", "AAMTRACK_HOST_QUEUE", "AAMTRACK_POCL_DEVICES_SET")}

    def run(**extra):
        p = subprocess.run([sys.executable, "-c", code], env={**base, **extra}, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        return [part.strip() for part in p.stdout.strip().split("|")]

    assert run() == ["pthread basic", "['pthread']", "True"]
    assert run(AAMTRACK_HOST_QUEUE="0") == ["None", "['pthread']", "False"]
    user = run(POCL_DEVICES="pthread basic")  # asked for by the user: both listed, nothing routed
    assert user[0] == "pthread basic" and "basic" in user[1] and "pthread" in user[1] and user[2] == "False"


def test_pocl_threads_are_pinned_only_where_it_is_safe(monkeypatch):
    """POCL_AFFINITY=1 is asked for where this process may run on every core and PoCL starts a
    thread per core; not where the user set POCL_AFFINITY, AAMTRACK_PIN_THREADS=0, a CPU mask
    (taskset) or fewer PoCL threads than cores (a batch worker); an inherited request that is not
    safe in this process is taken back."""
    from aamtrack.backends import opencl

    for name in ("POCL_AFFINITY", "AAMTRACK_POCL_AFFINITY_SET", "AAMTRACK_PIN_THREADS", "POCL_MAX_PTHREAD_COUNT",
                 "POCL_CPU_MAX_CU_NUM"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    mask = {0, 1, 2, 3}
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(mask), raising=False)

    def pinned(**env):
        for k in ("POCL_AFFINITY", "AAMTRACK_POCL_AFFINITY_SET", "AAMTRACK_PIN_THREADS", "POCL_MAX_PTHREAD_COUNT"):
            monkeypatch.delenv(k, raising=False)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        opencl.request_pinned_pocl_threads()
        return os.environ.get("POCL_AFFINITY"), opencl.pocl_threads_pinned()

    assert pinned() == ("1", True)
    assert pinned(POCL_AFFINITY="0") == ("0", False)  # the user's choice stands
    assert pinned(AAMTRACK_PIN_THREADS="0") == (None, False)
    assert pinned(POCL_MAX_PTHREAD_COUNT="1") == (None, False)
    assert pinned(POCL_MAX_PTHREAD_COUNT="4") == ("1", True)
    # inherited from a parent that pinned, in a process with one PoCL thread: taken back
    assert pinned(POCL_AFFINITY="1", AAMTRACK_POCL_AFFINITY_SET="1", POCL_MAX_PTHREAD_COUNT="1") == (None, False)
    assert "AAMTRACK_POCL_AFFINITY_SET" not in os.environ
    mask = {2, 3}  # taskset: cores 0 and 1 are not this process's
    assert pinned() == (None, False)


def test_a_batch_cluster_pins_no_worker_that_shares_the_cores():
    """aamtrack batch's local workers with fewer PoCL threads than cores are told
    POCL_AFFINITY=0 (whatever the client's environment says); one worker with every core is not."""
    from aamtrack.batch import worker_environment

    env = worker_environment(1, 4)
    assert env["POCL_AFFINITY"] == "0" and env["POCL_MAX_PTHREAD_COUNT"] == "1" and env["OPENBLAS_NUM_THREADS"] == "1"
    assert "POCL_AFFINITY" not in worker_environment(4, 4)


def test_launches_bind_arguments_by_the_signatures_names(device):
    """A launch names its arguments as the kernel's signature does: each kernel's names are read
    from its source (distinct, as many as it has arguments), an argument that is not the
    kernel's or one left out is an error that names it, and a table record may hold more than a
    kernel takes."""
    import re

    from aamtrack.backends.opencl import kernel_params
    be = backend_or_skip(device, None)
    for fname in KERNEL_FILES:
        src = (kernel_dir() / fname).read_text()
        for name in re.findall(r"__kernel\b[^;{]*?\bvoid\s+(\w+)\s*\(", src):
            names = [n for n, _ in kernel_params(src, name)]
            assert len(set(names)) == len(names) and all(re.fullmatch(r"[A-Za-z_]\w*", n) for n in names), name
    assert kernel_params("__kernel void k(__global const float *restrict_a, const int n) {}", "k") == \
        [("restrict_a", None), ("n", np.int32)]
    knl = be.kernel("aam_edges.cl", build_options(None, None), "aam_edge_search")
    assert knl.param_names[:3] == ("edges", "w", "h") and knl.param_names[-2:] == ("dist", "found")
    edges = be.upload_edges(np.zeros((5, 6), bool))
    args = dict(edges=edges.data, w=np.int32(6), h=np.int32(5), total=np.int32(0), length=np.int32(1))
    bufs = {n: be._buffer(n, 64) for n in ("points", "normals", "accept", "dist", "found")}
    with pytest.raises(TypeError, match="no argument colour"):
        knl.launch(be.queue, (64,), (64,), **args, **bufs, colour=np.int32(1))
    with pytest.raises(TypeError, match="no value for its argument length"):
        knl.launch(be.queue, (64,), (64,), {k: v for k, v in args.items() if k != "length"}, **bufs)
    knl.launch(be.queue, (64,), (64,), {**args, "unused": 1}, **bufs)  # a record may hold more
    be.queue.finish()
