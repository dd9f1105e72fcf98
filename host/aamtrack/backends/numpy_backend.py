"""The NumPy reference backend: the oracle of the kernel tests and the CPU fallback.

It computes, in float64, exactly the functions the OpenCL kernels compute (Hoffmann, Herbst and
Hunter, "Occlusions and Active Appearance Models", VISAPP 2007: the texture error of eq. 4 and the
Lorentzian of eq. 16), with the out-of-image rule of :mod:`aamtrack.backends.base`. It favours
clarity over speed, but is vectorised over particles (chunked to bound memory).
"""

from __future__ import annotations

import numpy as np

from ..illumination import basis_products, field_error, monomials
from ..mesh import warp_positions
from ..texture import lorentzian, robust_error, standardise
from .base import (Backend, EdgeResult, ModelTables, PreparedModel, PreparedWarp, SampleResult, ScoreResult,
                   SearchResult, UploadedImage, WarpTables)
from .host_search import reference_jacobian, reference_search

#: Particles per chunk: bounds the ``(chunk, m, 3, 2)`` float64 temporaries to ~100 MB at m = 20000.
_CHUNK_ELEMENTS = 4_000_000


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray):
    """Sample ``image (rows, cols)`` at (x, y) with the one out-of-image rule.

    Returns ``(values, outside)``: float64 values of ``x``'s shape and a boolean mask of the
    positions outside ``[0, W-1] x [0, H-1]`` (NaN counts as outside and is sampled at 0).
    """
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        outside = ~((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1))
    xc = np.where(np.isnan(x), 0.0, np.clip(x, 0, w - 1))
    yc = np.where(np.isnan(y), 0.0, np.clip(y, 0, h - 1))
    x0 = np.minimum(np.floor(xc), w - 2).astype(np.intp)
    y0 = np.minimum(np.floor(yc), h - 2).astype(np.intp)
    fx = xc - x0
    fy = yc - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bot = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bot * fy, outside


def _chunks(n: int, m: int):
    step = max(1, _CHUNK_ELEMENTS // (6 * m))
    for start in range(0, n, step):
        yield slice(start, min(n, start + step))


class NumpyBackend(Backend):
    """Reference backend (float64 throughout; results are float64). It holds no state: a
    prepared handle is the tables themselves, an uploaded frame is a float64 copy."""

    name = "numpy"
    result_dtype = np.float64

    def __repr__(self):
        return "NumpyBackend()"

    def _prepare_warp(self, warp: WarpTables):
        return None

    def _prepare_model(self, tables: ModelTables, warp: PreparedWarp, variant=None):
        return None

    def _upload(self, frame):
        return np.asarray(frame, dtype=np.float64)

    def _upload_edges(self, edges):
        return edges

    @staticmethod
    def _sample_chunk(warp: WarpTables, image, shapes):
        pos = warp_positions(shapes, warp.pixel_vertices, warp.pixel_weights)
        values, outside = bilinear(image, pos[..., 0], pos[..., 1])
        return values, outside.sum(axis=1).astype(np.int32)

    def _sample(self, warp: PreparedWarp, frame: UploadedImage, shapes) -> SampleResult:
        shapes = np.asarray(shapes, dtype=np.float64)
        n, m = shapes.shape[0], warp.tables.n_pixels
        tex = np.empty((n, m))
        nout = np.empty(n, dtype=np.int32)
        for sl in _chunks(n, m):
            tex[sl], nout[sl] = self._sample_chunk(warp.tables, frame.data, shapes[sl])
        return SampleResult(tex, nout)

    def _score(self, model: PreparedModel, frame: UploadedImage, shapes, c, sigma_s, robust_scale=None) -> ScoreResult:
        t = model.tables
        shapes = np.asarray(shapes, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        n = shapes.shape[0]
        E = np.empty(n)
        nout = np.empty(n, dtype=np.int32)
        for sl in _chunks(n, t.n_pixels):
            values, nout[sl] = self._sample_chunk(t.warp, frame.data, shapes[sl])
            g_model = t.mean_texture[None, :] + c[sl] @ t.texture_basis.T
            if robust_scale is None:
                E[sl] = np.sum((g_model - standardise(values)) ** 2, axis=1)
            else:
                E[sl] = robust_error(standardise(values) - g_model, robust_scale)
        return ScoreResult(E, lorentzian(E, sigma_s), nout)

    def _field_score(self, model: PreparedModel, frame: UploadedImage, shapes, c, sigma_s) -> ScoreResult:
        """The reference: each particle's residual formed, the field fitted to it directly
        (:func:`aamtrack.illumination.field_error`)."""
        t = model.tables
        shapes = np.asarray(shapes, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        n = shapes.shape[0]
        E, field_E = np.empty(n), np.empty(n)
        nout = np.empty(n, dtype=np.int32)
        basis = monomials(t.field_coords)
        products = basis_products(basis)
        for sl in _chunks(n, t.n_pixels):
            values, nout[sl] = self._sample_chunk(t.warp, frame.data, shapes[sl])
            g_model = t.mean_texture[None, :] + c[sl] @ t.texture_basis.T
            r = standardise(values) - g_model
            E[sl] = np.sum(r * r, axis=1)
            field_E[sl] = field_error(r, g_model, basis, products)
        return ScoreResult(E, lorentzian(E, sigma_s), nout, field_E)

    def _search(self, model: PreparedModel, frame: UploadedImage, P, C, damping, tol, max_iter, lm_steps, lm_damping,
                gradient_step) -> SearchResult:
        return reference_search(self, model, frame, P, C, damping, tol, max_iter, lm_steps, lm_damping, gradient_step)

    def _jacobian(self, model: PreparedModel, frame: UploadedImage, P, C, step) -> np.ndarray:
        return reference_jacobian(self, model, frame, P, C, step)

    def _edge_search(self, edges: UploadedImage, points, normals, length, accept=None) -> EdgeResult:
        return edge_search(edges.data, points, normals, length, accept)


def edge_search(edges: np.ndarray, points: np.ndarray, normals: np.ndarray, length: int,
                accept: np.ndarray | None = None) -> EdgeResult:
    """Reference of ``aam_edge_search`` (kernels/aam_edges.cl): for every point, step k = 0..L
    visits p + k n then p - k n, rounded to the nearest pixel; the first edge pixel it accepts
    gives the distance k, else L. Positions are computed with the kernel's float32 operations so
    that the rounding to pixels is the same. Edge codes: 0 none, 1-8 a direction bin (accepted
    where bit ``code - 1`` of the point's ``accept`` mask is set), other values any direction."""
    codes = np.asarray(edges).astype(np.int32)
    h, w = codes.shape
    p = np.asarray(points, dtype=np.float32)
    n = np.asarray(normals, dtype=np.float32)
    shape = p.shape[:-1]
    dist = np.full(shape, np.float32(length), dtype=np.float32)
    found = np.zeros(shape, dtype=bool)
    mask = np.full(shape, 0xFF, np.int32) if accept is None else np.asarray(accept).astype(np.int32)
    half = np.float32(0.5)
    for k in range(int(length) + 1):
        for sk in ((np.float32(k),) if k == 0 else (np.float32(k), np.float32(-k))):
            with np.errstate(invalid="ignore"):
                x = (p[..., 0] + sk * n[..., 0]) + half
                y = (p[..., 1] + sk * n[..., 1]) + half
                inside = (x >= 0) & (x < np.float32(w)) & (y >= 0) & (y < np.float32(h))
            ix = np.where(inside, np.floor(np.where(inside, x, 0)), 0).astype(np.intp)
            iy = np.where(inside, np.floor(np.where(inside, y, 0)), 0).astype(np.intp)
            code = codes[iy, ix]
            ok = (code != 0) & ((code > 8) | (((mask >> np.maximum(code - 1, 0)) & 1) == 1))
            hit = inside & ok & ~found
            dist[hit] = k
            found |= hit
    return EdgeResult(dist, found)
