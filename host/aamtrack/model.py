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

from dataclasses import dataclass, field

import numpy as np

from . import shapes as sh
from .backends.base import ModelTables, standardise
from .errors import InputError
from .mesh import TextureTable


@dataclass(frozen=True)
class ContourSpec:
    """Which landmarks form the object's outline, in order, and whether it is closed."""

    indices: tuple[int, ...]
    closed: bool = True

    @classmethod
    def parse(cls, spec: str | None, n_points: int) -> "ContourSpec":
        """Parse ``"0-13:closed"``, ``"0-16:open"`` or ``"0,2,5-9:open"``; ``None`` is all points, closed."""
        if spec is None or spec == "":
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
    table : the texture-pixel table of the reference frame (:class:`~aamtrack.mesh.TextureTable`).
    mean_texture : ``(m,)`` standardised ``g_bar``; ``texture_modes (m, kg)`` ``Phi_g``; ``texture_variances (kg,)``.
    shape_weight : ``r`` of ``Psi_s = r I`` (texture units per reference-frame pixel).
    combined_modes : ``(ks + kg, k)`` ``Phi_c``; ``combined_variances (k,)``.
    update_pose : ``(4, m)`` ``R_p``; ``update_appearance : (k, m)`` ``R_c``; the update for a
        residual ``r = g_image - g_model`` is ``dp = R_p r``, ``dc = R_c r`` with ``dp`` composed
        in the reference frame (``p_new = p o dp``).
    contour : the outline spec.
    stats : training measurements (residual errors, sizes) used for tracker defaults.
    options : the training options, as given.
    """

    mean_shape: np.ndarray
    shape_modes: np.ndarray
    shape_variances: np.ndarray
    table: TextureTable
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

    def __post_init__(self):
        ks = self.shape_modes.shape[1]
        phi_cs = self.combined_modes[:ks]
        phi_cg = self.combined_modes[ks:]
        self.shape_basis = self.shape_modes @ phi_cs / self.shape_weight  # (2n, k)
        self.texture_basis = self.texture_modes @ phi_cg  # (m, k)
        self._tables = None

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

    def tables(self) -> ModelTables:
        """The constants a backend uploads once per model."""
        if self._tables is None:
            self._tables = ModelTables(
                pixel_vertices=self.table.pixel_vertices,
                pixel_weights=self.table.pixel_weights,
                mean_texture=self.mean_texture,
                texture_basis=self.texture_basis,
                n_points=self.n_points,
            )
        return self._tables

    # -- synthesis (eqs. 2, 3) --------------------------------------------------------------------
    def reference_shape(self, c: np.ndarray) -> np.ndarray:
        """Eq. 2: reference-frame shapes ``(..., n, 2)`` of appearance ``c (..., k)``."""
        c = np.asarray(c, dtype=np.float64)
        vec = sh.to_vector(self.mean_shape) + c @ self.shape_basis.T
        return sh.to_points(vec)

    def image_shape(self, p: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Image-frame shapes ``(..., n, 2)`` (x, y pixels) of poses ``p (..., 4)`` and ``c (..., k)``."""
        return sh.apply_pose(p, self.reference_shape(c))

    def model_texture(self, c: np.ndarray) -> np.ndarray:
        """Eq. 3: standardised model textures ``(..., m)`` of ``c (..., k)``."""
        return self.mean_texture + np.asarray(c, dtype=np.float64) @ self.texture_basis.T

    def clip_appearance(self, c: np.ndarray, n_sd: float = 3.0) -> np.ndarray:
        """Clip each appearance parameter to ``+-n_sd`` training standard deviations."""
        lim = n_sd * self.appearance_sd
        return np.clip(c, -lim, lim)

    # -- projections --------------------------------------------------------------------------------
    def pose_and_shape_from_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose ``(4,)`` and shape parameters ``b_s (ks,)`` that best explain image points ``(n, 2)``."""
        p = sh.fit_pose(self.mean_shape, points)
        ref = sh.apply_pose(sh.invert_pose(p), points)
        b_s = self.shape_modes.T @ (sh.to_vector(ref) - sh.to_vector(self.mean_shape))
        return p, b_s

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
