"""The active-contour (AC) tracker: a B-spline contour particle filter on an edge map
(Isard and Blake 1998; Hoffmann, Herbst and Hunter 2007, section 3.2).

State ``x = X`` in a shape space (eq. 10); process model: random walk (eq. 11) or, as an option,
constant velocity (the last estimate's displacement added before the noise); measurement: for
each particle, the contour's points search along their normals for an edge of the Canny map
(the backend's ``edge_search``); ``d_i`` is the sum of the distances (the normal's length where
no edge is found) and the log-weight is ``-(d_i / sigma)^2`` (eq. 12); occlusion is declared when
the total number of misses over all particles exceeds a fraction of ``N x points``; then the
weights are uniform (the edges found are the occluder's) and the contour only random-walks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import particles as pf
from .. import shapes as sh
from ..backends import Backend, NumpyBackend
from ..contours import BSpline, ShapeSpace
from ..edgemap import edge_map
from ..errors import InputError
from ..model import AppearanceModel
from .base import FrameResult, Tracker


@dataclass(frozen=True)
class ACOptions:
    """Options of the AC tracker; ``None``: a default derived from the object's size.

    n_particles : contour particles.
    shape_space : ``"similarity"`` (4 dims, the paper's simplified space) or ``"affine"`` (6).
    degree : B-spline degree, 2 or 3. samples_per_span : measurement points per span.
    normal_length : search length along each normal, pixels (default 8% of the object size, >= 5).
    translation_noise : std of the translation noise, pixels (default 2.5% of the object size).
    scale_noise, rotation_noise : std of the relative scale and of the rotation (radians), 0.02.
    affine_noise : std of the other linear terms of the affine space, 0.02.
    sigma : eq. 12's sigma, pixels (default: the number of measurement points, i.e. 1 pixel each).
    occlusion_fraction : occlusion when misses exceed this fraction of N x points (default 0.5).
    dynamics : ``"random-walk"`` (eq. 11) or ``"constant-velocity"``.
    canny_low, canny_high : Canny thresholds (default: from each frame's median gradient).
    resampler : a name of :data:`aamtrack.particles.RESAMPLERS`. seed : the random seed.
    """

    n_particles: int = 500
    shape_space: str = "similarity"
    degree: int = 3
    samples_per_span: int = 2
    normal_length: float | None = None
    translation_noise: float | None = None
    scale_noise: float = 0.02
    rotation_noise: float = 0.02
    affine_noise: float = 0.02
    sigma: float | None = None
    occlusion_fraction: float = 0.5
    dynamics: str = "random-walk"
    canny_low: float | None = None
    canny_high: float | None = None
    resampler: str = "systematic"
    seed: int = 0


def contour_points_of(model: AppearanceModel, shape: np.ndarray) -> np.ndarray:
    """The model's contour landmarks ``(n_contour, 2)`` of a full shape ``(n, 2)``."""
    return np.asarray(shape, dtype=np.float64)[list(model.contour.indices)]


def shape_from_contour(model: AppearanceModel, points: np.ndarray) -> np.ndarray:
    """A full model shape ``(n, 2)`` from its contour landmarks ``(n_contour, 2)``: the contour
    points where the contour covers the model, the rest from the pose and shape parameters that
    best explain the contour points (least squares on those rows, shape parameters within 3 sd)."""
    idx = np.array(model.contour.indices)
    n = model.n_points
    if len(idx) == n and np.array_equal(np.sort(idx), np.arange(n)):
        out = np.empty((n, 2))
        out[idx] = points
        return out
    mean = model.mean_shape
    p = sh.fit_pose(mean[idx], points)
    ref = sh.apply_pose(sh.invert_pose(p), points)
    rows = np.concatenate([idx, idx + n])
    Phi = model.shape_modes[rows]
    d = sh.to_vector(ref) - sh.to_vector(mean[idx])
    lam = 1e-3 * np.trace(Phi.T @ Phi) / max(Phi.shape[1], 1)
    b = np.linalg.solve(Phi.T @ Phi + lam * np.eye(Phi.shape[1]), Phi.T @ d)
    lim = 3 * np.sqrt(model.shape_variances)
    b = np.clip(b, -lim, lim)
    full = sh.to_points(sh.to_vector(mean) + model.shape_modes @ b)
    return sh.apply_pose(p, full)


class ACTracker(Tracker):
    """The AC tracker; its estimate is the model shape that fits the estimated contour."""

    name = "ac"

    def __init__(self, model: AppearanceModel, backend: Backend | None = None, options: ACOptions | None = None, **kwargs):
        opt = options or ACOptions(**{k: v for k, v in kwargs.items() if k in ACOptions.__dataclass_fields__})
        if opt.n_particles < 1:
            raise InputError(f"--particles must be at least 1, got {opt.n_particles}")
        if opt.dynamics not in ("random-walk", "constant-velocity"):
            raise InputError(f"dynamics must be 'random-walk' or 'constant-velocity', got {opt.dynamics!r}")
        if opt.resampler not in pf.RESAMPLERS:
            raise InputError(f"unknown resampler {opt.resampler!r}; choose one of {', '.join(pf.RESAMPLERS)}")
        if not 0 < opt.occlusion_fraction <= 1:
            raise InputError(f"occlusion fraction must lie in (0, 1], got {opt.occlusion_fraction}")
        self.model = model
        self.opt = opt
        self.backend = backend or NumpyBackend()
        self.spline = BSpline(len(model.contour.indices), opt.degree, model.contour.closed)
        self.params = self.spline.sample_parameters(max(1, int(opt.samples_per_span)))
        # The measurement points' basis rows, computed once: points = B Q, tangents = dB Q.
        self.B = self.spline.basis(self.params)
        self.dB = self.spline.basis_derivative(self.params)
        self.rng = np.random.default_rng(opt.seed)
        self.index = -1

    # -- set-up and re-initialisation ----------------------------------------------------------------
    def reset(self, shape: np.ndarray, keep_template: bool = False) -> None:
        """Put every particle on the contour of a full shape ``(n, 2)`` (the AAM's result)."""
        Q = self.spline.control_points_through(contour_points_of(self.model, shape))
        if not keep_template or not hasattr(self, "space"):
            self.space = ShapeSpace(Q, self.opt.shape_space)
            size = float(sh.shape_size(shape))
            o = self.opt
            self.length = int(round(o.normal_length if o.normal_length is not None else max(5.0, 0.08 * size)))
            self.sigma = o.sigma if o.sigma is not None else float(len(self.params))
            t = o.translation_noise if o.translation_noise is not None else 0.025 * size
            if o.shape_space == "similarity":
                self.noise = np.array([t, t, o.scale_noise, o.rotation_noise])
            else:
                self.noise = np.array([t, t, o.scale_noise, o.scale_noise, o.affine_noise, o.affine_noise])
            # Measurement points and tangents are linear in the state: [px; py] = P0 + G X.
            blk_B = np.kron(np.eye(2), self.B)
            blk_dB = np.kron(np.eye(2), self.dB)
            q0 = np.concatenate([self.space.template[:, 0], self.space.template[:, 1]])
            self._P0, self._G = blk_B @ q0, blk_B @ self.space.W
            self._T0, self._H = blk_dB @ q0, blk_dB @ self.space.W
        X = self.space.from_control_points(Q)
        self.X = np.broadcast_to(X, (self.opt.n_particles, self.space.dim)).copy()
        self.estimate = X
        self.velocity = np.zeros_like(X)

    # -- one frame --------------------------------------------------------------------------------
    def contour(self, X: np.ndarray) -> np.ndarray:
        """Contour landmarks ``(..., n_contour, 2)`` of states ``(..., N_X)``."""
        return self.spline.knot_points(self.space.to_control_points(X))

    def curve(self, X: np.ndarray, per_span: int = 8) -> np.ndarray:
        """The smooth contour ``(n_samples, 2)`` of a state, for drawing."""
        return self.spline.points(self.space.to_control_points(X), self.spline.sample_parameters(per_span))

    def measure(self, frame, X):
        """Distances summed per particle ``(N,)``, misses per particle ``(N,)`` and the points."""
        M = len(self.params)
        pv = self._P0 + X @ self._G.T  # (N, 2M): [x..., y...]
        tv = self._T0 + X @ self._H.T
        pts = np.stack([pv[:, :M], pv[:, M:]], axis=-1)
        nrm = np.stack([-tv[:, M:], tv[:, :M]], axis=-1)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        edges = edge_map(frame, self.opt.canny_low, self.opt.canny_high)
        res = self.backend.edge_search(self.backend.upload_edges(edges), pts, nrm, self.length)
        return res.dist.sum(axis=1, dtype=np.float64), (~res.found).sum(axis=1)

    def advance(self, frame) -> tuple[np.ndarray, bool, dict]:
        """Predict, measure, estimate and resample on one frame; returns ``(X_e, occluded, info)``."""
        n = self.opt.n_particles
        drift = self.velocity if self.opt.dynamics == "constant-velocity" else 0.0
        X = self.X + drift + self.rng.standard_normal(self.X.shape) * self.noise
        d, misses = self.measure(frame, X)
        total = int(misses.sum())
        M = len(self.params)
        occluded = total > self.opt.occlusion_fraction * n * M
        # Under occlusion the edges found belong to the occluder: weighting by them would drag
        # the contour along with it, so the particles keep equal weights and only random-walk.
        weights = pf.normalise(np.zeros(n) if occluded else -(d / self.sigma) ** 2)
        est = pf.weighted_mean(X, weights.w)
        self.last_particles, self.last_weights = X, weights.w
        self.velocity = est - self.estimate
        self.estimate = est
        self.X = X[pf.resample(weights.w, self.rng, self.opt.resampler)]
        return est, occluded, {"miss_fraction": total / (n * M), "ess": weights.ess, "min_distance": float(d.min())}

    # -- the tracker interface -------------------------------------------------------------------------
    def start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        self.reset(np.asarray(init_shape, dtype=np.float64))
        return self._result(*self.advance(frame))

    def step(self, frame) -> FrameResult:
        self.index += 1
        return self._result(*self.advance(frame))

    def _result(self, X, occluded, info) -> FrameResult:
        info["contour"] = self.curve(X)
        return FrameResult(self.index, shape_from_contour(self.model, self.contour(X)), occluded, None, None, None, info)
