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
from ..device_model import DeviceModel
from ..checks import check_memory
from ..contours import BSpline, ShapeSpace, unit_normals
from ..edgemap import EdgeMapper, direction_masks
from ..model import AppearanceModel
from ..options import COUNT, FRACTION, NON_NEGATIVE, ON_OFF, POSITIVE, check_fields, option, with_overrides
from .base import (FrameResult, Tracker, particles_option, resampler_option, rotation_noise_option, scale_noise_option,
                   seed_option, translation_noise_option)


@dataclass(frozen=True)
class ACOptions:
    """Options of the AC tracker; ``None``: a default derived from the object's size. Each
    field's help says what it is; values are checked when the options are made."""

    n_particles: int = particles_option(500)
    shape_space: str = option("similarity", "contour shape space: similarity (4 dimensions, the paper's) or affine (6)",
                              choices=("similarity", "affine"))
    degree: int = option(3, "B-spline degree", choices=(2, 3), flag="--spline-degree")
    samples_per_span: int = option(2, "measurement points per B-spline span", COUNT)
    normal_length: float | None = option(None, "edge search length along each normal, pixels", POSITIVE, metavar="PX",
                                         default_text="8% of the object size, at least 5")
    translation_noise: float | None = translation_noise_option("2.5% of the object size")
    scale_noise: float = scale_noise_option(0.02)
    rotation_noise: float = rotation_noise_option(0.02)
    affine_noise: float = option(0.02, "process noise std of the other linear terms of the affine shape space",
                                 NON_NEGATIVE, metavar="REL")
    sigma: float | None = option(None, "sigma of eq. 12, pixels", POSITIVE, flag="--contour-sigma", metavar="PX",
                                 default_text="the number of measurement points")
    occlusion_fraction: float = option(0.5, "occlusion when the normals that find no edge exceed this fraction of all",
                                       FRACTION)
    edges: str = option("any", "edges the normals accept: any Canny edge (the paper's), or oriented: only those whose "
                        "gradient lies within 67.5 degrees of the normal, on the side the training images' grey "
                        "levels rise to", choices=("any", "oriented"))
    dynamics: str = option("random-walk", "contour process model: random-walk (eq. 11) or constant-velocity",
                           choices=("random-walk", "constant-velocity"))
    canny_low: float | None = option(None, "Canny low threshold", NON_NEGATIVE, default_text="half the high one")
    canny_high: float | None = option(None, "Canny high threshold", NON_NEGATIVE,
                                      default_text="4x the frame's median gradient magnitude")
    uniform_when_occluded: bool = option(True, "while the contour is occluded its particles weigh the same and only "
                                         "random-walk, since the edges found are the occluder's (off: eq. 12's "
                                         "weights on every frame, the paper's)", choices=ON_OFF)
    resampler: str = resampler_option()
    seed: int = seed_option()

    def __post_init__(self):
        check_fields(self)


class ACTracker(Tracker):
    """The AC tracker; its estimate is the model shape that fits the estimated contour.

    ``options`` (:class:`ACOptions`) and keyword ``overrides`` of its fields; an unknown name
    is a ``TypeError``.
    """

    name = "ac"

    def __init__(self, model: AppearanceModel | DeviceModel, backend: Backend | None = None,
                 options: ACOptions | None = None, **overrides):
        opt = with_overrides(options, ACOptions, overrides)
        if isinstance(model, DeviceModel):  # the contour tracker prepares nothing: it needs the model alone
            backend = DeviceModel.of(model, backend).backend
            model = model.model
        self.model = model
        self.opt = opt
        self.backend = backend or NumpyBackend()
        self.spline = BSpline(len(model.contour.indices), opt.degree, model.contour.closed)
        self.params = self.spline.sample_parameters(max(1, int(opt.samples_per_span)))
        # per particle and frame: the state with its noise, and points, normals and distances
        check_memory(opt.n_particles * 8 * (12 + 12 * len(self.params)), f"a contour tracker of {opt.n_particles} particles")
        # The measurement points' basis rows, computed once: points = B Q, tangents = dB Q.
        self.B = self.spline.basis(self.params)
        self.dB = self.spline.basis_derivative(self.params)
        self.rng = np.random.default_rng(opt.seed)
        self.index = -1
        #: the edge maps' work buffers, kept from frame to frame
        self.edge_mapper = EdgeMapper()
        # each measurement point takes the polarity of its nearest contour landmark (0: either
        # side, for a model trained before polarities were kept)
        n_c = len(model.contour.indices)
        pol = np.asarray(model.stats.get("contour_polarity", np.zeros(n_c)), dtype=np.int8)
        nearest = np.round(self.params).astype(int)
        nearest = nearest % n_c if model.contour.closed else np.clip(nearest, 0, n_c - 1)
        self.point_polarity = pol[nearest] if len(pol) == n_c else np.zeros(len(self.params), np.int8)

    # -- set-up and re-initialisation ----------------------------------------------------------------
    def reset(self, shape: np.ndarray, keep_template: bool = False) -> None:
        """Put every particle on the contour of a full shape ``(n, 2)`` (the AAM's result);
        without ``keep_template`` a new track begins: a new template, and the random stream from
        the seed again (the same video, the same track)."""
        Q = self.spline.control_points_through(self.model.contour_points(shape))
        if not keep_template:
            self.rng = np.random.default_rng(self.opt.seed)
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
        return self.spline.sample_points(self.space.to_control_points(X), per_span)

    def measure(self, frame, X):
        """Distances summed per particle ``(N,)``, misses per particle ``(N,)`` and the points."""
        M = len(self.params)
        pv = self._P0 + X @ self._G.T  # (N, 2M): [x..., y...]
        tv = self._T0 + X @ self._H.T
        pts = np.stack([pv[:, :M], pv[:, M:]], axis=-1)
        nrm = unit_normals(np.stack([tv[:, :M], tv[:, M:]], axis=-1))
        if self.opt.edges == "oriented":
            edges = self.edge_mapper.oriented_edge_map(frame, self.opt.canny_low, self.opt.canny_high)
            accept = direction_masks(nrm, self.point_polarity[None, :])
        else:
            edges, accept = self.edge_mapper.edge_map(frame, self.opt.canny_low, self.opt.canny_high), None
        res = self.backend.edge_search(edges, pts, nrm, self.length, accept)
        return res.dist.sum(axis=1, dtype=np.float64), (~res.found).sum(axis=1)

    def advance(self, frame, spread: float = 1.0, blind: bool = False) -> tuple[np.ndarray, bool, dict]:
        """Predict, measure, estimate and resample on one frame; returns ``(X_e, occluded, info)``.

        ``spread`` multiplies the process noise; ``blind``: weigh every particle alike, as under
        occlusion, whatever the edges say (the caller knows the object is hidden)."""
        n = self.opt.n_particles
        drift = self.velocity if self.opt.dynamics == "constant-velocity" else 0.0
        X = self.X + drift + self.rng.standard_normal(self.X.shape) * (self.noise * spread)
        d, misses = self.measure(frame, X)
        total = int(misses.sum())
        M = len(self.params)
        occluded = blind or total > self.opt.occlusion_fraction * n * M
        # Under occlusion the edges found belong to the occluder: weighting by them would drag
        # the contour along with it, so the particles keep equal weights and only random-walk.
        uniform = blind or (occluded and self.opt.uniform_when_occluded)
        weights = pf.normalise(np.zeros(n) if uniform else -(d / self.sigma) ** 2)
        est = pf.weighted_mean(X, weights.w)
        self.last_particles, self.last_weights = X, weights.w
        self.velocity = est - self.estimate
        self.estimate = est
        self.X = X[pf.resample(weights.w, self.rng, self.opt.resampler)]
        return est, occluded, {"miss_fraction": total / (n * M), "ess": weights.ess, "min_distance": float(d.min())}

    # -- the tracker interface -------------------------------------------------------------------------
    def _start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        self.reset(np.asarray(init_shape, dtype=np.float64))
        return self._result(*self.advance(frame))

    def _step(self, frame) -> FrameResult:
        self.index += 1
        return self._result(*self.advance(frame))

    def _result(self, X, occluded, info) -> FrameResult:
        info["contour"] = self.curve(X)
        return FrameResult(self.index, self.model.shape_from_contour(self.contour(X)), occluded, None, None, None, info)
