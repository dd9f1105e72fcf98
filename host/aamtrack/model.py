"""The appearance model: shape, texture and combined PCAs, synthesis (eqs. 1-3) and updates.

Coordinates: the model's *reference frame* is in texture pixels, the mean shape centred at the
origin; a pose ``p`` (see :mod:`aamtrack.shapes`) maps it into the image. Shape vectors stack
``[x1..xn, y1..yn]``. Textures are standardised (zero mean, unit variance over the ``m`` pixels).

References
----------
Cootes, Edwards, Taylor, "Active Appearance Models", ECCV 1998.
Hoffmann, Herbst, Hunter, "Occlusions and Active Appearance Models", VISAPP 2007, eqs. 1-6.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from . import shapes as sh
from .backends.base import ModelTables, SearchTables, WarpTables
from .errors import InputError
from .illumination import field_coords
from .mesh import TextureTable
from .texture import standardise

log = logging.getLogger(__name__)

#: The outline of a 68-point iBUG face where none is named: its jaw line, open at the top.
IBUG68_POINTS = 68
IBUG68_OUTLINE = "0-16:open"


@dataclass(frozen=True)
class ContourSpec:
    """Which landmarks form the object's outline, in order, and whether it is closed."""

    indices: tuple[int, ...]
    closed: bool = True

    @classmethod
    def parse(cls, spec: str | None, n_points: int) -> "ContourSpec":
        """Parse ``"0-13:closed"``, ``"0-16:open"`` or ``"0,2,5-9:open"``. ``None``: all points in
        order, closed; but for 68 points (the iBUG face, whose points in index order cross
        themselves) the jaw, :data:`IBUG68_OUTLINE`, said in a warning."""
        if spec is None or spec == "":
            if n_points == IBUG68_POINTS:
                log.warning("68 landmarks and no contour named: taking the iBUG jaw, %s, as the outline "
                            "(--contour or contour= names another)", IBUG68_OUTLINE)
                return cls.parse(IBUG68_OUTLINE, n_points)
            return cls(tuple(range(n_points)), True)
        body, _, kind = str(spec).partition(":")
        kind = kind.strip().lower() or "closed"
        if kind not in ("closed", "open"):
            raise InputError(f"contour spec {spec!r}: the part after ':' must be 'closed' or 'open', got {kind!r}")
        idx: list[int] = []
        try:
            for part in body.split(","):
                part = part.strip()
                if "-" in part:
                    a, b = (int(v) for v in part.split("-", 1))
                    step = 1 if b >= a else -1
                    idx.extend(range(a, b + step, step))
                else:
                    idx.append(int(part))
        except ValueError:
            raise InputError(f"contour spec {spec!r} is not like '0-13:closed' or '0-16:open'") from None
        if len(idx) < 3:
            raise InputError(f"contour spec {spec!r} names {len(idx)} points; a contour needs at least 3")
        bad = [i for i in idx if not 0 <= i < n_points]
        if bad:
            raise InputError(f"contour spec {spec!r} names point(s) {bad} outside 0..{n_points - 1}")
        if len(set(idx)) != len(idx):
            raise InputError(f"contour spec {spec!r} names a point twice")
        return cls(tuple(idx), kind == "closed")

    def __str__(self) -> str:
        return ",".join(str(i) for i in self.indices) + (":closed" if self.closed else ":open")


@dataclass
class AppearanceModel:
    """A trained AAM. Array shapes use ``n`` points, ``m`` texture pixels, ``k`` combined modes.

    Attributes
    ----------
    mean_shape : ``(n, 2)`` reference-frame (x, y), texture pixels, centred at the origin.
    shape_modes : ``(2n, ks)`` orthonormal shape modes ``Phi_s``; ``shape_variances (ks,)``.
    texture_table : the texture-pixel table of the reference frame (:class:`~aamtrack.mesh.TextureTable`).
    mean_texture : ``(m,)`` standardised ``g_bar``; ``texture_modes (m, kg)`` ``Phi_g``; ``texture_variances (kg,)``.
    shape_weight : ``r`` of ``Psi_s = r I`` (texture units per reference-frame pixel).
    combined_modes : ``(ks + kg, k)`` ``Phi_c``; ``combined_variances (k,)``.
    update_pose : ``(4, m)`` ``R_p``; ``update_appearance : (k, m)`` ``R_c``; the update for a
        residual ``r = g_image - g_model`` is ``dp = R_p r``, ``dc = R_c r`` with ``dp`` composed
        in the reference frame (``p_new = p o dp``).
    contour : the outline spec.
    stats : training measurements (residual errors, sizes) used for tracker defaults.
    options : the training options, as given.
    coarser : the model of the next coarser pyramid level (half the resolution), or ``None``.
    """

    mean_shape: np.ndarray
    shape_modes: np.ndarray
    shape_variances: np.ndarray
    texture_table: TextureTable
    mean_texture: np.ndarray
    texture_modes: np.ndarray
    texture_variances: np.ndarray
    shape_weight: float
    combined_modes: np.ndarray
    combined_variances: np.ndarray
    update_pose: np.ndarray
    update_appearance: np.ndarray
    contour: ContourSpec
    stats: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    coarser: "AppearanceModel | None" = None

    def __post_init__(self):
        ks = self.shape_modes.shape[1]
        phi_cs = self.combined_modes[:ks]
        phi_cg = self.combined_modes[ks:]
        self.shape_basis = self.shape_modes @ phi_cs / self.shape_weight  # (2n, k)
        self.texture_basis = self.texture_modes @ phi_cg  # (m, k)
        self._backend_tables = None
        self._shape_matrix = None
        # eq. 2 as one product: the mean shape vector and the basis transposed (k, 2n)
        self._mean_vector = sh.to_vector(self.mean_shape).astype(np.float64)
        self._shape_basis_t = np.ascontiguousarray(self.shape_basis.T)

    @property
    def levels(self) -> list["AppearanceModel"]:
        """The pyramid's models, finest (this one) first."""
        out, m = [], self
        while m is not None:
            out.append(m)
            m = m.coarser
        return out

    # -- sizes --------------------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return int(self.mean_shape.shape[0])

    @property
    def n_pixels(self) -> int:
        return int(self.mean_texture.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.combined_modes.shape[1])

    @property
    def n_params(self) -> int:
        """Length of the state ``[p, c]``: 4 pose parameters and ``k`` appearance parameters."""
        return 4 + self.n_modes

    @property
    def appearance_sd(self) -> np.ndarray:
        """Standard deviation of each appearance parameter over the training set, ``(k,)``."""
        return np.sqrt(np.maximum(self.combined_variances, 1e-12))

    @property
    def reference_size(self) -> float:
        """Size (sqrt of the bounding-box area) of the mean shape in the reference frame, pixels."""
        return float(sh.shape_size(self.mean_shape))

    @property
    def reference_error(self) -> float:
        """``E_ref``: the median ``E`` (eq. 4) of small perturbations of the training images
        (``stats["E_small_perturbation_median"]``, written by training; ``0.4 m`` where a model
        has none). The Lorentzian's scale, the occlusion threshold and the fit check derive
        from it."""
        m = self.n_pixels
        return float(self.stats.get("E_small_perturbation_median", 0.4 * m)) or 0.4 * m

    def backend_tables(self) -> ModelTables:
        """The constants a backend's ``prepare`` takes (made once, then the same object)."""
        if self._backend_tables is None:
            self._backend_tables = ModelTables(
                warp=WarpTables(self.texture_table.pixel_vertices, self.texture_table.pixel_weights, self.n_points),
                mean_texture=self.mean_texture,
                texture_basis=self.texture_basis,
                search=SearchTables(self.mean_shape.astype(np.float64), sh.to_points(self._shape_basis_t),
                                    self.update_matrix(), self.APPEARANCE_CLIP_SD * self.appearance_sd),
                field_coords=field_coords(self.texture_table.pixel_xy),
            )
        return self._backend_tables

    # -- synthesis (eqs. 2, 3) --------------------------------------------------------------------
    def reference_shape(self, c: np.ndarray) -> np.ndarray:
        """Eq. 2: reference-frame shapes ``(..., n, 2)`` of appearance ``c (..., k)``."""
        return sh.to_points(self._shape_vectors(c))

    def _shape_vectors(self, c: np.ndarray) -> np.ndarray:
        """Eq. 2 as vectors ``(..., 2n)`` ``[x1..xn, y1..yn]`` of ``c (..., k)``."""
        vec = np.asarray(c, dtype=np.float64) @ self._shape_basis_t
        vec += self._mean_vector
        return vec

    def image_shape(self, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Image-frame shapes ``(..., n, 2)`` (x, y pixels) of poses ``p (..., 4)`` and ``c (..., k)``
        (leading dimensions broadcast): eq. 2 placed by the pose.

        The shape is bilinear in the pose's ``(1 + a, b)`` and ``c``, so it is one matrix product
        of ``f = [(1 + a) c, b c, 1 + a, b, t_x, t_y]`` ``(2k + 4)`` with a constant matrix
        whose columns are the points' x and y interleaved: a search and the particle filter make
        shapes on every step, and elementwise passes took several times as long
        (docs/measurements.md)."""
        p = np.asarray(p, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        k, n = self.n_modes, self.n_points
        lead = p.shape[:-1]
        if c.shape[:-1] != lead:
            lead = np.broadcast_shapes(lead, c.shape[:-1])
            p, c = np.broadcast_to(p, lead + (4,)), np.broadcast_to(c, lead + (k,))
        P, C = p.reshape(-1, 4), c.reshape(-1, k)
        # f written in place: the products and a concatenation took a third of the time
        f = np.empty((len(P), 2 * k + 4))
        np.add(P[:, 0:1], 1.0, out=f[:, 2 * k:2 * k + 1])  # 1 + a
        f[:, 2 * k + 1:] = P[:, 1:]  # b, t_x, t_y
        np.multiply(f[:, 2 * k:2 * k + 1], C, out=f[:, :k])
        np.multiply(P[:, 1:2], C, out=f[:, k:2 * k])
        return (f @ self._pose_shape_matrix()).reshape(lead + (n, 2))

    def _pose_shape_matrix(self) -> np.ndarray:
        """:meth:`image_shape`'s ``(2k + 4, 2n)`` matrix: rows ``(1 + a) c_k``, ``b c_k``,
        ``1 + a``, ``b``, ``t_x``, ``t_y``; columns ``x_1, y_1, x_2, ...``. ``x = (1 + a) X - b Y
        + t_x`` and ``y = b X + (1 + a) Y + t_y`` of the reference shape ``(X, Y) = mean +
        modes c`` (eq. 2)."""
        if self._shape_matrix is None:
            k, n = self.n_modes, self.n_points
            bx, by = self._shape_basis_t[:, :n], self._shape_basis_t[:, n:]
            mx, my = self._mean_vector[:n], self._mean_vector[n:]
            M = np.zeros((2 * k + 4, n, 2))
            M[:k, :, 0], M[:k, :, 1] = bx, by
            M[k:2 * k, :, 0], M[k:2 * k, :, 1] = -by, bx
            M[2 * k, :, 0], M[2 * k, :, 1] = mx, my
            M[2 * k + 1, :, 0], M[2 * k + 1, :, 1] = -my, mx
            M[2 * k + 2, :, 0] = 1.0
            M[2 * k + 3, :, 1] = 1.0
            self._shape_matrix = M.reshape(2 * k + 4, 2 * n)
        return self._shape_matrix

    def model_texture(self, c: np.ndarray) -> np.ndarray:
        """Eq. 3: standardised model textures ``(..., m)`` of ``c (..., k)``."""
        return self.mean_texture + np.asarray(c, dtype=np.float64) @ self.texture_basis.T

    #: A search's appearance parameters stay within this many training standard deviations.
    APPEARANCE_CLIP_SD = 3.0

    def clip_appearance(self, c: np.ndarray, n_sd: float = APPEARANCE_CLIP_SD) -> np.ndarray:
        """Clip each appearance parameter to ``+-n_sd`` training standard deviations."""
        lim = n_sd * self.appearance_sd
        return np.clip(c, -lim, lim)

    # -- projections --------------------------------------------------------------------------------
    def pose_and_shape_from_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose ``(4,)`` and shape parameters ``b_s (ks,)`` that best explain image points ``(n, 2)``
        (x, y pixels): Procrustes onto the mean shape, then projection onto the shape modes."""
        p = sh.fit_pose(self.mean_shape, points)
        ref = sh.apply_pose(sh.invert_pose(p), points)
        b_s = self.shape_modes.T @ (sh.to_vector(ref) - sh.to_vector(self.mean_shape))
        return p, b_s

    def contour_points(self, shape: np.ndarray) -> np.ndarray:
        """The contour's landmarks ``(n_contour, 2)`` of a full shape ``(n, 2)``, in contour order."""
        return np.asarray(shape, dtype=np.float64)[list(self.contour.indices)]

    def shape_from_contour(self, points: np.ndarray) -> np.ndarray:
        """A full image shape ``(n, 2)`` (x, y pixels) from its contour landmarks ``(n_contour, 2)``.

        Where the contour names every landmark, they are put back in landmark order. Otherwise
        (an open or partial contour, such as the iBUG jaw) the pose and shape parameters that
        best explain the contour points are found by least squares on those rows of the shape
        model (linearised, then two pose/shape alternations; a tiny ridge term, the shape
        parameters clipped to 3 standard deviations), and the other landmarks come from that
        model shape. A shape of the model is recovered exactly (to rounding) where its contour
        rows determine it.
        """
        idx = np.array(self.contour.indices)
        n = self.n_points
        points = np.asarray(points, dtype=np.float64)
        if len(idx) == n:  # a contour spec names each point once: a permutation
            out = np.empty((n, 2))
            out[idx] = points
            return out
        mean = self.mean_shape
        rows = np.concatenate([idx, idx + n])
        Phi = self.shape_modes[rows]  # (2c, ks): the contour's rows, [x..; y..]
        ks, c2 = Phi.shape[1], len(rows)
        lim = 3 * np.sqrt(self.shape_variances)
        # points = M (mean + Phi b) + t, M = [[a, -e], [e, a]], is bilinear in (a, e) and b. With
        # u = a b and v = e b it is linear: points = a m + e J m + t + Phi u + J Phi v (J turns
        # by 90 degrees), solved by least squares with a tiny ridge term on u and v; then
        # b = (a u + e v) / (a^2 + e^2). Exact for a shape of the model whose contour rows
        # determine it; two pose/shape alternations then settle the rest.
        m = sh.to_vector(mean[idx])
        half = c2 // 2

        def turn(v):  # J on stacked [x..; y..] vectors: (x, y) -> (-y, x)
            return np.concatenate([-v[half:], v[:half]], axis=0)

        ones_x = np.concatenate([np.ones(half), np.zeros(half)])
        A = np.column_stack([m, turn(m), ones_x, 1 - ones_x, Phi, turn(Phi)])
        y = sh.to_vector(points)
        reg = np.zeros(A.shape[1])
        reg[4:] = 1e-8 * np.trace(Phi.T @ Phi) / max(ks, 1)
        sol = np.linalg.solve(A.T @ A + np.diag(reg), A.T @ y)
        a, e = sol[0], sol[1]
        d = a * a + e * e
        b = (a * sol[4:4 + ks] + e * sol[4 + ks:]) / d if d > 1e-24 else np.zeros(ks)
        b = np.clip(b, -lim, lim)
        G = Phi.T @ Phi + reg[4] * np.eye(ks)
        for _ in range(2):
            p = sh.fit_pose(sh.to_points(sh.to_vector(mean) + self.shape_modes @ b)[idx], points)
            ref = sh.apply_pose(sh.invert_pose(p), points)
            b = np.clip(np.linalg.solve(G, Phi.T @ (sh.to_vector(ref) - m)), -lim, lim)
        full = sh.to_points(sh.to_vector(mean) + self.shape_modes @ b)
        return sh.apply_pose(sh.fit_pose(full[idx], points), full)

    def appearance_from(self, b_s: np.ndarray, texture: np.ndarray | None) -> np.ndarray:
        """Combined parameters ``c (k,)`` from shape parameters and a raw sampled texture ``(m,)``.

        With no texture the texture part is taken as the mean (``b_g = 0``).
        """
        kg = self.texture_modes.shape[1]
        b_g = np.zeros(kg) if texture is None else self.texture_modes.T @ (standardise(texture) - self.mean_texture)
        b = np.concatenate([self.shape_weight * np.asarray(b_s, dtype=np.float64), b_g])
        return self.clip_appearance(self.combined_modes.T @ b)

    def update_matrix(self) -> np.ndarray:
        """``[R_p; R_c]`` stacked, ``(4 + k, m)``."""
        return np.vstack([self.update_pose, self.update_appearance])


def apply_update(p: np.ndarray, c: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a state update ``delta (..., 4 + k)`` learned in the reference frame.

    The pose part is composed (``p o dp``, Cootes 2001), so a step learned at the reference scale
    is right at any scale and rotation in the image; the appearance part is added.
    """
    delta = np.asarray(delta, dtype=np.float64)
    return sh.compose_poses(p, delta[..., :4]), np.asarray(c, dtype=np.float64) + delta[..., 4:]
