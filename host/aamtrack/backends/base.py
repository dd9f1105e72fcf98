"""The backend contract: the per-shape work of a whole frame at once, with no hidden state.

A backend samples the textures of many shapes (``sample``), scores many particles in one fused
pass (``score``: sample, normalise, synthesise the model texture, the error ``E`` of eq. 4 and
the Lorentzian ``rho`` of eq. 16 of Hoffmann et al. 2007) and returns a search's residuals
(``residuals``: the normalised textures minus eq. 3's model textures, with ``E``) and runs
a search's regression phase for many states (``search``: the damped updates of eqs. 5 and 6
until none lowers ``E``). The trackers never loop over particles. Everything a backend holds for the caller is a *handle*
that the caller keeps and passes back, as pyopencl's programs and buffers are:

- ``prepare_warp(WarpTables) -> PreparedWarp``: what ``sample`` needs (the warp tables);
- ``prepare(ModelTables) -> PreparedModel``: what ``score`` needs (and ``sample``: it carries
  its warp); two models prepared on one backend never disturb each other;
- ``upload(frame) -> UploadedImage``: a frame, once per frame. Every operation also takes a
  plain ``(rows, cols)`` array (grey, or BGR colour as OpenCV reads it) and uploads it itself.

The one out-of-image rule, shared by every backend: a sample position (x, y) is clamped to
``[0, W-1] x [0, H-1]`` (replicate border) and sampled bilinearly there; a position outside that
box, or not a number, is counted as *outside* (a NaN coordinate is sampled at 0). Photometric
normalisation is :func:`aamtrack.texture.standardise`.

Result dtypes: the OpenCL backend returns float32 textures, ``E`` and ``rho`` (the kernels are
float32); the NumPy reference returns float64. Counts are int32, ``found`` is bool, everywhere.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .. import shapes as sh
from ..checks import as_frame
from ..texture import residuals as texture_residuals


@dataclass(frozen=True)
class SampleResult:
    """Textures of ``N`` shapes: ``textures (N, m)`` raw grey levels (float32 from OpenCL,
    float64 from NumPy), ``n_outside (N,) int32`` samples off the image."""

    textures: np.ndarray
    n_outside: np.ndarray


@dataclass(frozen=True)
class ScoreResult:
    """Per particle: ``E (N,)`` (eq. 4), ``rho (N,)`` (eq. 16), both float32 from OpenCL and
    float64 from NumPy, and ``n_outside (N,) int32`` samples off the image."""

    E: np.ndarray
    rho: np.ndarray
    n_outside: np.ndarray
    #: ``(N,) float64``: the error eq. 4 leaves once each particle is fitted a smooth
    #: illumination field (:func:`aamtrack.illumination.field_error`); ``None`` unless asked
    #: for (``score(..., field=True)``)
    field_E: np.ndarray | None = None


@dataclass(frozen=True)
class ResidualResult:
    """Per shape: ``r (N, m)`` its standardised texture minus eq. 3's model texture, ``E (N,)
    float64`` the sum of ``r`` squared (eq. 4), ``n_outside (N,) int32`` samples off the image.
    ``r`` is float32 from OpenCL, float64 from NumPy."""

    r: np.ndarray
    E: np.ndarray
    n_outside: np.ndarray


@dataclass(frozen=True)
class SearchResult:
    """The regression phase of ``N`` searches (:meth:`Backend.search`): the final states ``P
    (N, 4)`` and ``C (N, k)`` float64 with their residuals ``r (N, m)`` (the backend's result
    dtype), ``E (N,)`` float64 and ``n_outside (N,) int32``; ``iterations (N,) int32`` (the
    iteration it stopped at, as :meth:`aamtrack.fitting.Fitter.fit` counts), ``steps (N,)
    int32`` accepted regression steps, ``converged (N,) bool`` (the regression stopped because
    no factor lowered ``E`` or the decrease fell below ``tol``), ``lm_steps (N,) int32``
    accepted Levenberg-Marquardt steps, and ``history (N, max_iter + 1 + lm_steps) float64``:
    ``E`` at the start and after each accepted step, NaN after the last (``history[i,
    :steps[i] + lm_steps[i] + 1]``)."""

    P: np.ndarray
    C: np.ndarray
    r: np.ndarray
    E: np.ndarray
    n_outside: np.ndarray
    iterations: np.ndarray
    steps: np.ndarray
    converged: np.ndarray
    lm_steps: np.ndarray
    history: np.ndarray


@dataclass(frozen=True)
class EdgeResult:
    """Per particle and point: ``dist (N, M) float32`` (steps to the nearest edge, ``length``
    where none) and ``found (N, M) bool``."""

    dist: np.ndarray
    found: np.ndarray


@dataclass(frozen=True)
class WarpTables:
    """The piecewise-affine warp of a model's texture pixels, in the layout the kernels read.

    Attributes
    ----------
    pixel_vertices : ``(m, 3) int32``  vertex indices of each texture pixel's triangle.
    pixel_weights : ``(m, 3) float64``  its barycentric coordinates (they sum to 1).
    n_points : int  landmarks per shape.
    """

    pixel_vertices: np.ndarray
    pixel_weights: np.ndarray
    n_points: int

    @property
    def n_pixels(self) -> int:
        return int(self.pixel_vertices.shape[0])


#: Pixels per group of a pixel subset (:meth:`ModelTables.subset`): the OpenCL runs kernels'
#: vector width (``RUNS_VECTOR``), so that a subset fills their vectors.
SUBSET_GROUP = 8


def group_by_triangle(pixel_vertices: np.ndarray):
    """The texture pixels grouped by their triangle: ``(triangles (T, 3), order (m,), counts
    (T,))``, the distinct vertex triples (sorted), the pixels ordered triangle by triangle (in
    texture order within each) and the pixels per triangle."""
    verts = np.asarray(pixel_vertices, dtype=np.int64).reshape(-1, 3)
    if len(verts) and verts.min() < 0:
        raise ValueError("pixel vertices must be non-negative landmark indices")
    # one integer per triple, in the rows' lexicographic order: a 1-D unique is ~40x faster
    # than np.unique(axis=0), which sorts a structured view (8 ms of a 5000-pixel model)
    base = int(verts.max()) + 1 if len(verts) else 1
    keys, tri_of = np.unique((verts[:, 0] * base + verts[:, 1]) * base + verts[:, 2], return_inverse=True)
    tri_of = tri_of.ravel()
    tris = np.stack([keys // (base * base), keys // base % base, keys % base], axis=1)
    return tris, np.argsort(tri_of, kind="stable"), np.bincount(tri_of, minlength=len(tris))


@dataclass(frozen=True)
class SearchTables:
    """What a search needs of a model beyond its texture model (:meth:`Backend.search`).

    Attributes
    ----------
    mean_shape : ``(n, 2) float64``  eq. 2's mean shape in the reference frame, (x, y).
    shape_basis : ``(k, n, 2) float64``  its change per appearance parameter: the reference shape
        of ``c`` is ``mean_shape + sum_k c_k shape_basis[k]``, placed in the image by the pose
        ``p`` as :meth:`aamtrack.model.AppearanceModel.image_shape` does.
    update_matrix : ``(4 + k, m) float64``  ``R`` of eqs. 5 and 6: ``[dp; dc] = R r``.
    appearance_limit : ``(k,) float64``  each appearance parameter is clipped to ``+-`` it.
    """

    mean_shape: np.ndarray
    shape_basis: np.ndarray
    update_matrix: np.ndarray
    appearance_limit: np.ndarray

    def image_shapes(self, P: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Image shapes ``(N, n, 2)`` (x, y pixels) of poses ``P (N, 4)`` and ``C (N, k)``."""
        ref = self.mean_shape + np.tensordot(np.asarray(C, dtype=np.float64), self.shape_basis, axes=(-1, 0))
        return sh.apply_pose(P, ref)


@dataclass(frozen=True)
class ModelTables:
    """What ``score`` needs of a model: its warp and its texture model (and, for
    :meth:`Backend.search`, its search tables).

    Attributes
    ----------
    warp : :class:`WarpTables`.
    mean_texture : ``(m,) float64``  ``g_bar`` in the standardised texture space.
    texture_basis : ``(m, k) float64``  ``Phi_g Phi_c,g`` (eq. 3), so ``g_model = g_bar + basis @ c``.
    search : :class:`SearchTables` or ``None`` (a pixel subset's tables have none).
    field_coords : ``(m, 2) float64`` or ``None``: each pixel's illumination-field coordinates
        (u, v) (:func:`aamtrack.illumination.field_coords` of the reference frame's pixels),
        which ``score(..., field=True)`` needs.
    """

    warp: WarpTables
    mean_texture: np.ndarray
    texture_basis: np.ndarray
    search: SearchTables | None = None
    field_coords: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        return self.warp.n_points

    @property
    def n_pixels(self) -> int:
        return int(self.mean_texture.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.texture_basis.shape[1])

    @property
    def pixel_vertices(self) -> np.ndarray:
        return self.warp.pixel_vertices

    @property
    def pixel_weights(self) -> np.ndarray:
        return self.warp.pixel_weights

    @cached_property
    def reference_positions(self) -> np.ndarray:
        """``(2, 1 + k, m) float64``: the reference-frame position (x, then y) of every texture
        pixel for the search's mean shape (``[:, 0]``) and its change per appearance parameter
        (``[:, 1:]``): the warp is linear in the shape, so a pixel's position for ``c`` is
        ``[:, 0] + c @ [:, 1:]`` (needs :attr:`search`)."""
        s = self.search
        shapes = np.concatenate([s.mean_shape[None], s.shape_basis])  # (1 + k, n, 2)
        pos = np.einsum("nmkd,mk->nmd", shapes[:, self.pixel_vertices, :], np.asarray(self.pixel_weights, np.float64))
        return np.ascontiguousarray(pos.transpose(2, 0, 1))

    @cached_property
    def field_moments(self):
        """The illumination field's constant sums (:class:`aamtrack.illumination.FieldMoments`),
        made at the first field score (needs :attr:`field_coords`)."""
        from ..illumination import FieldMoments

        return FieldMoments(self.mean_texture, self.texture_basis, self.field_coords)

    def subset(self, step: int, group: int = SUBSET_GROUP) -> tuple["ModelTables", np.ndarray]:
        """About one in ``step`` of the texture pixels, in whole groups of ``group`` pixels of one
        triangle: ``(tables, pixels)``, the tables of those pixels and their indices ``(m_sub,)
        int64`` (ascending). Scoring on it is the same function on fewer pixels; its ``E`` times
        ``m / m_sub`` estimates the whole texture's.

        The ``G = round(m / (step group))`` groups (at least one) are shared out among the
        triangles systematically, in proportion to their pixel counts: group ``i`` goes to the
        triangle holding pixel ``(i + 1/2) m / G`` with the pixels counted triangle by triangle
        (in :func:`group_by_triangle`'s order). A triangle's share is spread over its pixels in
        texture order (every ``c / n``-th, half a step in); one with fewer pixels than its share
        keeps them all. Why groups: a vectorised kernel (the OpenCL runs kernels, ``group`` =
        their 8-lane vectors) pads each triangle's pixels to whole vectors, and one in ``step``
        of each triangle's pixels left the vectors of a 68-point model's 112 triangles about half
        empty (0.53 full at 1 in 8), so the subset cost nearly twice its pixels. ``group=1``: each
        triangle's share in single pixels, about one in ``step`` of its own. ``step=1``: every
        pixel."""
        step, group = int(step), int(group)
        if step < 1:
            raise ValueError(f"step must be a positive integer, got {step}")
        if group < 1:
            raise ValueError(f"group must be a positive integer, got {group}")
        m = self.n_pixels
        if step == 1 or m == 0:
            keep = np.arange(m)
        else:
            _, order, counts = group_by_triangle(self.pixel_vertices)
            first = np.concatenate([[0], np.cumsum(counts)])  # triangle t's pixels: order[first[t]:first[t + 1]]
            n_groups = max(1, int(round(m / (step * group))))
            tri_of_group = np.searchsorted(first, (np.arange(n_groups) + 0.5) * (m / n_groups), side="right") - 1
            share = np.minimum(group * np.bincount(tri_of_group, minlength=len(counts)), counts)
            tri = np.repeat(np.arange(len(counts)), share)
            rank = np.arange(len(tri)) - np.repeat(np.cumsum(share) - share, share)  # place in the triangle's share
            at = np.floor((rank + 0.5) * (counts[tri] / share[tri])).astype(np.int64)  # < counts: spread over them
            keep = np.sort(order[first[tri] + at])
        warp = WarpTables(self.pixel_vertices[keep], self.pixel_weights[keep], self.n_points)
        coords = None if self.field_coords is None else self.field_coords[keep]
        return ModelTables(warp, self.mean_texture[keep], self.texture_basis[keep], field_coords=coords), keep


@dataclass(frozen=True, eq=False)
class PreparedWarp:
    """A backend's handle of :class:`WarpTables` (from :meth:`Backend.prepare_warp`)."""

    owner: "Backend"
    tables: WarpTables
    data: object

    def __repr__(self):
        return f"PreparedWarp({self.tables.n_pixels} pixels, {self.tables.n_points} points, on {self.owner!r})"


@dataclass(frozen=True, eq=False)
class PreparedModel:
    """A backend's handle of :class:`ModelTables` (from :meth:`Backend.prepare`); its ``warp``
    serves ``sample``."""

    owner: "Backend"
    tables: ModelTables
    warp: PreparedWarp
    data: object

    def __repr__(self):
        t = self.tables
        variant = getattr(self.data, "variant", None)
        return (f"PreparedModel({t.n_pixels} pixels, {t.n_points} points, {t.n_modes} modes"
                f"{', search tables' if t.search is not None else ''}"
                f"{f', variant {variant.name}' if variant is not None else ''}, on {self.owner!r})")


@dataclass(frozen=True, eq=False)
class UploadedImage:
    """A frame (``kind == "frame"``) or a binary edge map (``"edges"``) on a backend;
    ``width`` and ``height`` in pixels; ``source``: the grey ``(rows, cols) float32`` frame it
    was made from (kept by reference, for the coarser levels of a pyramid search);
    ``derived``: what was made of it once for every use of the frame (its coarser level), kept
    as long as the handle."""

    owner: "Backend"
    kind: str
    width: int
    height: int
    data: object
    source: np.ndarray | None = None
    derived: dict = field(default_factory=dict, repr=False)

    def __repr__(self):
        return f"UploadedImage({self.kind}, {self.width} x {self.height}, on {self.owner!r})"


class Backend(ABC):
    """A compute backend (see the module docstring). Subclasses implement the ``_``-methods;
    the public ones check their arguments once, here."""

    name = "abstract"

    # -- handles -------------------------------------------------------------------------------
    def prepare_warp(self, warp: WarpTables) -> PreparedWarp:
        """Take a model's warp tables (uploaded once); the handle serves :meth:`sample`."""
        if not isinstance(warp, WarpTables):
            raise TypeError(f"prepare_warp takes WarpTables, got {type(warp).__name__}")
        return PreparedWarp(self, warp, self._prepare_warp(warp))

    def prepare(self, tables: ModelTables, variant=None) -> PreparedModel:
        """Take a model's constant tables (uploaded once); the handle serves :meth:`score` and
        :meth:`sample`. ``variant``: how a backend with several kernels computes for this model
        (the OpenCL backend's :meth:`~aamtrack.backends.opencl.OpenCLBackend.decide_variant`),
        fixed for the handle's life; ``None``: the backend decides. A model's every table (its
        pyramid levels, pixel subsets) is prepared once by :class:`aamtrack.device_model.DeviceModel`."""
        if not isinstance(tables, ModelTables):
            raise TypeError(f"prepare takes ModelTables, got {type(tables).__name__}")
        warp = self.prepare_warp(tables.warp)
        return PreparedModel(self, tables, warp, self._prepare_model(tables, warp, variant))

    def upload(self, frame) -> UploadedImage:
        """Take one frame: grey ``(rows, cols)`` or colour ``(rows, cols, 3)`` (BGR), any real
        dtype (:func:`aamtrack.checks.as_frame`); returns its handle."""
        f = as_frame(frame)
        return UploadedImage(self, "frame", f.shape[1], f.shape[0], self._upload(f), f)

    def upload_edges(self, edges) -> UploadedImage:
        """Take one edge map ``(rows, cols)``: binary (non-zero: an edge; a bool map, or uint8
        255), or the direction codes of :func:`aamtrack.edgemap.oriented_edge_map` (uint8
        1-8); returns its handle."""
        e = np.asarray(edges)
        if e.ndim != 2:
            raise ValueError(f"edges must be a (rows, cols) map, got shape {e.shape}")
        if e.dtype == np.uint8:
            e = np.ascontiguousarray(e)
        else:  # any other map is binary: an edge of no known direction
            e = np.ascontiguousarray(np.where(e != 0, 255, 0).astype(np.uint8))
        return UploadedImage(self, "edges", e.shape[1], e.shape[0], self._upload_edges(e))

    def as_frame(self, frame) -> UploadedImage:
        """``frame`` itself if it is this backend's uploaded frame, else :meth:`upload` of it."""
        return self._own(frame, "frame") if isinstance(frame, UploadedImage) else self.upload(frame)

    # -- operations ----------------------------------------------------------------------------
    def sample(self, warp: PreparedWarp | PreparedModel, frame, shapes: np.ndarray) -> SampleResult:
        """Textures of ``(N, n, 2)`` shapes (x, y image pixels) on a frame (a handle or an array)."""
        if isinstance(warp, PreparedModel):
            warp = self._own(warp, None).warp
        warp = self._own(warp, None)
        if not isinstance(warp, PreparedWarp):
            raise TypeError(f"sample takes a PreparedWarp or PreparedModel, got {type(warp).__name__}")
        f = self.as_frame(frame)
        shapes = _check_shapes(shapes, warp.tables.n_points)
        if len(shapes) == 0:
            return SampleResult(np.zeros((0, warp.tables.n_pixels), self.result_dtype), np.zeros(0, np.int32))
        return self._sample(warp, f, shapes)

    def score(self, model: PreparedModel, frame, shapes: np.ndarray, c: np.ndarray, sigma_s: float,
              robust_scale: float | None = None, field: bool = False) -> ScoreResult:
        """Fused per-particle score of ``(N, n, 2)`` shapes (x, y image pixels) with appearance
        ``c (N, k)`` on a frame (a handle or an array); ``sigma_s > 0`` is eq. 16's scale.
        ``robust_scale``: ``None`` for the paper's total error (eq. 4), or ``sigma_p > 0`` for
        the per-pixel robust error (:func:`aamtrack.texture.robust_error`). ``field``: also the
        error left after each particle's illumination field (:attr:`ScoreResult.field_E`; eq.
        4's error only, and tables with ``field_coords``)."""
        model, f, shapes, c = self._particles(model, frame, shapes, c, "score")
        if field and robust_scale is not None:
            raise ValueError("the illumination field is fitted to eq. 4's error: robust_scale must be None with field=True")
        if field and model.tables.field_coords is None:
            raise ValueError("these tables have no field_coords (ModelTables.field_coords): no illumination field")
        n = len(shapes)
        sigma_s = float(sigma_s)
        if not (np.isfinite(sigma_s) and sigma_s > 0):
            raise ValueError(f"sigma_s must be a positive number, got {sigma_s}")
        if robust_scale is not None:
            robust_scale = float(robust_scale)
            if not (np.isfinite(robust_scale) and robust_scale > 0):
                raise ValueError(f"robust_scale must be a positive number or None, got {robust_scale}")
        if n == 0:
            z = np.zeros(0, self.result_dtype)
            return ScoreResult(z, z, np.zeros(0, np.int32), np.zeros(0) if field else None)
        if field:
            return self._field_score(model, f, shapes, c, sigma_s)
        return self._score(model, f, shapes, c, sigma_s, robust_scale)

    def residuals(self, model: PreparedModel, frame, shapes: np.ndarray, c: np.ndarray) -> ResidualResult:
        """A search's residuals of ``(N, n, 2)`` shapes (x, y image pixels) with appearance
        ``c (N, k)`` on a frame (a handle or an array): each shape's texture sampled and
        standardised (:func:`aamtrack.texture.standardise`), minus eq. 3's model texture
        ``g_bar + Phi c``, as :func:`aamtrack.texture.residuals`."""
        model, f, shapes, c = self._particles(model, frame, shapes, c, "residuals")
        if len(shapes) == 0:
            return ResidualResult(np.zeros((0, model.tables.n_pixels), self.result_dtype), np.zeros(0), np.zeros(0, np.int32))
        return self._residuals(model, f, shapes, c)

    def search(self, model: PreparedModel, frame, P: np.ndarray, C: np.ndarray, *, damping, tol: float,
               max_iter: int, lm_steps: int = 0, lm_damping=(1e-3, 1e-2, 1e-1, 1.0),
               gradient_step: float = 0.5) -> SearchResult:
        """``N`` AAM searches on a frame (a handle or an array), from poses ``P (N, 4)`` and
        appearance ``C (N, k)`` (already clipped to the model's ``appearance_limit``).

        1. The regression phase: each iteration computes ``delta = R r`` (eqs. 5, 6) and tries
           the ``damping`` factors ``f`` in turn: the state ``p o (f delta_p)``, ``clip(c + f
           delta_c)`` (:func:`aamtrack.model.apply_update`) is taken at the first that lowers
           ``E`` (eq. 4). It stops when no factor lowers ``E``, when the relative decrease falls
           below ``tol``, or after ``max_iter`` iterations.
        2. Up to ``lm_steps`` Levenberg-Marquardt steps: with ``J`` the gradient Jacobian at the
           state (:meth:`jacobian`, ``gradient_step``), ``(J J^T + mu D) x = -J r`` (``D`` the
           diagonal of ``J J^T``) for each ``mu`` of ``lm_damping``; the candidate of lowest
           ``E`` is taken where it lowers ``E``, else the search ends (so does it where a
           candidate's ``E`` is not a number).

        The model's tables need :class:`SearchTables`."""
        model, f, P, C = self._states(model, frame, P, C, "search")
        damping = np.asarray(damping, dtype=np.float64).ravel()
        if not _positive_finite(damping):
            raise ValueError(f"damping must be positive factors, got {damping}")
        tol = float(tol)
        if not (np.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be a non-negative number, got {tol}")
        for name, v in (("max_iter", max_iter), ("lm_steps", lm_steps)):
            if int(v) != v or v < 0:
                raise ValueError(f"{name} must be a non-negative whole number, got {v}")
        lm_damping = np.asarray(lm_damping, dtype=np.float64).ravel()
        if not _positive_finite(lm_damping):
            raise ValueError(f"lm_damping must be positive numbers, got {lm_damping}")
        gradient_step = float(gradient_step)
        if not (np.isfinite(gradient_step) and gradient_step > 0):
            raise ValueError(f"gradient_step must be a positive number of pixels, got {gradient_step}")
        n, max_iter, lm_steps = len(P), int(max_iter), int(lm_steps)
        if n == 0:
            z, zi = np.zeros(0), np.zeros(0, np.int32)
            return SearchResult(P, C, np.zeros((0, model.tables.n_pixels), self.result_dtype), z, zi, zi, zi,
                                np.zeros(0, bool), zi, np.zeros((0, max_iter + 1 + lm_steps)))
        return self._search(model, f, P, C, damping, tol, max_iter, lm_steps, lm_damping, gradient_step)

    def jacobian(self, model: PreparedModel, frame, P: np.ndarray, C: np.ndarray, step: float = 0.5) -> np.ndarray:
        """``J^T (N, 4 + k, m)`` in the result dtype: for each state ``P (N, 4)``, ``C (N, k)``
        the derivative of its residual ``r`` (:meth:`residuals`) with respect to an update of
        the state (:func:`aamtrack.model.apply_update`: the pose composed, ``c`` added), from
        the image gradient.

        ``r = standardise(texture) - model_texture(c)``; the model texture is linear in ``c``, so
        its part of ``J`` is minus the texture basis. The image's part, by the chain rule: the
        image gradient at each texture pixel (central differences over ``+-step`` pixels, four
        textures of the shape shifted in x and y), turned into the reference frame by the pose
        (``g = A(p)^T grad I``), times the pixel's reference position's derivative (the pose
        terms: ``A(p) ref`` and its rotation, the translation; the shape's: the position per
        appearance parameter, :attr:`ModelTables.reference_positions`), then through the
        standardisation ``d t' = (d t - mean(d t) - t' mean(t' d t)) / sd``. A flat texture
        (sd at most :data:`aamtrack.texture.FLAT_TEXTURE_STD`) has no image part. These are
        the steepest-descent images ``grad I dW/dp`` of Baker and Matthews, "Lucas-Kanade 20
        Years On" (IJCV 2004), at the current state. The model's tables need
        :class:`SearchTables`."""
        model, f, P, C = self._states(model, frame, P, C, "jacobian")
        step = float(step)
        if not (np.isfinite(step) and step > 0):
            raise ValueError(f"step must be a positive number of pixels, got {step}")
        if len(P) == 0:
            return np.zeros((0, 4 + model.tables.n_modes, model.tables.n_pixels), self.result_dtype)
        return self._jacobian(model, f, P, C, step)

    def _states(self, model, frame, P, C, op: str):
        """The checked arguments of ``op`` (``search``, ``jacobian``): this backend's
        :class:`PreparedModel` with :class:`SearchTables`, the uploaded frame, ``P (N, 4)`` and
        ``C (N, k)`` float64."""
        model = self._own(model, None)
        if not isinstance(model, PreparedModel):
            raise TypeError(f"{op} takes a PreparedModel, got {type(model).__name__}")
        f = self.as_frame(frame)
        P, C = np.asarray(P, dtype=np.float64), np.asarray(C, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 4:
            raise ValueError(f"P must have shape (N, 4), got {P.shape}")
        if C.shape != (len(P), model.tables.n_modes):
            raise ValueError(f"C must have shape ({len(P)}, {model.tables.n_modes}), got {C.shape}")
        if model.tables.search is None:
            raise ValueError(f"{op} needs a model's SearchTables (ModelTables.search is None)")
        return model, f, P, C

    def _particles(self, model, frame, shapes, c, op: str):
        """The checked arguments of ``op`` (``score``, ``residuals``): this backend's
        :class:`PreparedModel`, the uploaded frame, shapes ``(N, n, 2)`` and ``c (N, k)``."""
        model = self._own(model, None)
        if not isinstance(model, PreparedModel):
            raise TypeError(f"{op} takes a PreparedModel, got {type(model).__name__}")
        f = self.as_frame(frame)
        shapes = _check_shapes(shapes, model.tables.n_points)
        n, k = len(shapes), model.tables.n_modes
        c = np.asarray(c)
        if c.size != n * k:
            raise ValueError(f"c must have shape ({n}, {k}), got {c.shape}")
        return model, f, shapes, c.reshape(n, k)

    def edge_search(self, edges, points: np.ndarray, normals: np.ndarray, length: int,
                    accept: np.ndarray | None = None) -> EdgeResult:
        """For ``(N, M, 2)`` points and unit normals (x, y), the nearest edge along each normal,
        both ways, within ``length`` one-pixel steps; ``edges`` a handle or an edge map (binary,
        or the direction codes of :func:`aamtrack.edgemap.oriented_edge_map`). ``accept``:
        ``(N, M)`` masks of the direction bins each point accepts (bit b: bin b; ``None``: all)."""
        e = self._own(edges, "edges") if isinstance(edges, UploadedImage) else self.upload_edges(edges)
        p = np.asarray(points)
        nrm = np.asarray(normals)
        if p.shape != nrm.shape or p.ndim < 1 or p.shape[-1] != 2:
            raise ValueError(f"points and normals must both be (..., 2), got {p.shape} and {nrm.shape}")
        if int(length) != length or length < 0:
            raise ValueError(f"length must be a non-negative whole number of steps, got {length}")
        if accept is None:
            accept = np.full(p.shape[:-1], 0xFF, np.uint8)
        accept = np.asarray(accept)
        if accept.shape != p.shape[:-1]:
            raise ValueError(f"accept must have shape {p.shape[:-1]}, got {accept.shape}")
        if p.size == 0:
            return EdgeResult(np.zeros(p.shape[:-1], np.float32), np.zeros(p.shape[:-1], bool))
        return self._edge_search(e, p, nrm, int(length), accept.astype(np.uint8))

    # -- what a backend implements --------------------------------------------------------------
    #: dtype of the floating-point results
    result_dtype = np.float64

    @abstractmethod
    def _prepare_warp(self, warp: WarpTables) -> object: ...

    @abstractmethod
    def _prepare_model(self, tables: ModelTables, warp: PreparedWarp, variant=None) -> object: ...

    @abstractmethod
    def _upload(self, frame: np.ndarray) -> object:
        """``frame``: ``(rows, cols) float32``, C-contiguous, at least 2 x 2."""

    @abstractmethod
    def _upload_edges(self, edges: np.ndarray) -> object:
        """``edges``: ``(rows, cols) bool``, C-contiguous."""

    @abstractmethod
    def _sample(self, warp: PreparedWarp, frame: UploadedImage, shapes: np.ndarray) -> SampleResult: ...

    @abstractmethod
    def _score(self, model: PreparedModel, frame: UploadedImage, shapes: np.ndarray, c: np.ndarray,
               sigma_s: float, robust_scale: float | None) -> ScoreResult: ...

    @abstractmethod
    def _field_score(self, model: PreparedModel, frame: UploadedImage, shapes: np.ndarray, c: np.ndarray,
                     sigma_s: float) -> ScoreResult: ...

    def _residuals(self, model: PreparedModel, frame: UploadedImage, shapes: np.ndarray, c: np.ndarray) -> ResidualResult:
        """The reference: :meth:`_sample`, then the host's :func:`aamtrack.texture.residuals` in
        float64 (the model texture as :meth:`aamtrack.model.AppearanceModel.model_texture`)."""
        res = self._sample(model.warp, frame, shapes)
        t = model.tables
        r, E = texture_residuals(res.textures, t.mean_texture + np.asarray(c, dtype=np.float64) @ t.texture_basis.T)
        return ResidualResult(r, E, res.n_outside)

    @abstractmethod
    def _search(self, model: PreparedModel, frame: UploadedImage, P: np.ndarray, C: np.ndarray, damping: np.ndarray,
                tol: float, max_iter: int, lm_steps: int, lm_damping: np.ndarray, gradient_step: float) -> SearchResult:
        """:meth:`search` of checked arguments (the reference:
        :func:`aamtrack.backends.host_search.reference_search`)."""

    @abstractmethod
    def _jacobian(self, model: PreparedModel, frame: UploadedImage, P: np.ndarray, C: np.ndarray, step: float) -> np.ndarray:
        """:meth:`jacobian` of checked arguments (the reference:
        :func:`aamtrack.backends.host_search.reference_jacobian`)."""

    @abstractmethod
    def _edge_search(self, edges: UploadedImage, points: np.ndarray, normals: np.ndarray, length: int,
                     accept: np.ndarray) -> EdgeResult: ...

    def _own(self, handle, kind):
        """``handle`` if this backend made it (and, for images, it is of ``kind``)."""
        owner = getattr(handle, "owner", None)
        if owner is not None and owner is not self:
            raise ValueError(f"this {type(handle).__name__} belongs to another backend ({owner!r}), not to {self!r}")
        if kind is not None and handle.kind != kind:
            raise ValueError(f"expected an uploaded {kind} map, got an uploaded {handle.kind}")
        return handle


def _positive_finite(values: np.ndarray) -> bool:
    """Whether a short 1-D array (a search's damping factors) is non-empty, finite and positive;
    in Python floats: a search is called several times a frame, and the array reductions took
    four times as long."""
    v = values.tolist()
    return bool(v) and all(math.isfinite(x) and x > 0 for x in v)


def _check_shapes(shapes, n_points: int) -> np.ndarray:
    s = np.asarray(shapes)
    if s.ndim != 3 or s.shape[1:] != (n_points, 2):
        raise ValueError(f"shapes must have shape (N, {n_points}, 2), got {s.shape}")
    return s
