"""The AAM search: linear updates with step damping, then Levenberg-Marquardt fine-tuning.

1. From ``(p, c)`` the residual ``r = g_image - g_model`` (standardised texture sampled at the
   shape of eq. 2 placed by ``p``, minus eq. 3). The update ``[dp; dc] = [R_p; R_c] r`` (eqs. 5, 6)
   is tried with damping k = 1, 0.5, 0.25, 0.125; the first that lowers ``E = |r|^2`` (eq. 4)
   is taken. Iterate until no step lowers ``E``, the relative decrease falls below ``tol`` or
   ``max_iter`` is reached. The whole phase is one backend call
   (:meth:`~aamtrack.backends.Backend.search`: on a CPU OpenCL device one kernel launch, no
   host round trip per step); :meth:`Fitter.damped_step`, one iteration of many states at
   once, serves the particle filter.
2. Fine-tuning: ``fine_tune_steps`` (default 2) Levenberg-Marquardt steps on ``E`` with the
   Jacobian of ``r`` with respect to the state (from the image gradient, or by central
   differences), the best of four damping values each step; with the gradient Jacobian they
   are part of the same backend call.

With ``robust_scale`` (``sigma_p``) the search minimises the per-pixel robust error instead
(:func:`aamtrack.texture.robust_error`, Geman-McClure, after Gross, Matthews and Baker 2006), by
iteratively reweighted least squares: each pixel's residual is weighed by
``w = 1 / (1 + r^2 / sigma_p^2)^2`` (the function's ``psi(r) / 2r``), the regression update is
``R (w r)``, the Levenberg-Marquardt step solves ``(J^T W J + mu D) dx = -J^T W r``, and a step is
taken where it lowers the robust error. An occluded pixel then pulls the fit no more than a
pixel that fits, so the search follows the visible part of a partly covered object.

3. From a starting shape (:meth:`Fitter.fit_from_shape`), a model with pyramid levels is
   searched coarse to fine (:mod:`aamtrack.pyramid`): the regression search at each coarser
   level, on the frame at that level's resolution, starts the next finer one; the finest does
   the whole search above.

Samples off the image follow the backend's out-of-image rule; nothing here raises or gives NaN
for a start anywhere in (or off) the image.

References
----------
Cootes, Edwards, Taylor, "Active Appearance Models", ECCV 1998 / PAMI 2001.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import pyramid as levels
from .backends import Backend
from .backends.host_search import Objective, Regression, Residuals, fine_tune, regression
from .checks import as_shape
from .device_model import DeviceModel
from .model import AppearanceModel, apply_update
from .texture import standardise

#: Search iterations per fit, unless told otherwise (the trackers' and the command line's default).
DEFAULT_MAX_ITER = 30

#: The regression phase's stopping tolerance (relative decrease of the objective per step) of a
#: single fit: its late steps lower E by 1-2% each while the two Levenberg-Marquardt steps do
#: the final convergence, so stopping at a 3% step keeps convergence and precision at about
#: two thirds of the time (bench/fit_real.py; docs/measurements.md).
DEFAULT_TOL = 0.03
#: The aam and aam-pf trackers' tolerance (AC-AAM's search has its own: trackers.ac_aam.SEARCH_TOL).
TRACKING_TOL = 1e-4

DAMPING = (1.0, 0.5, 0.25, 0.125)
#: The Levenberg-Marquardt damping values ``mu`` each step tries (the best is kept).
LM_DAMPING = np.array([1e-3, 1e-2, 1e-1, 1.0])

#: How the Levenberg-Marquardt steps get their Jacobian (:meth:`Fitter.jacobian_t`).
JACOBIANS = ("gradient", "differences")
#: The image gradient's central difference, pixels each side.
GRADIENT_STEP = 0.5


@dataclass
class FitResult:
    """Result of one search.

    shape : ``(n, 2)`` (x, y) image pixels. pose : ``(4,)``. appearance : ``(k,)``.
    error : final ``E`` (eq. 4, also after a robust search). iterations : regression iterations
    used. converged : whether it stopped because no damped step lowered the objective (or the
    decrease fell below ``tol``). n_outside : texture samples that fell off the image.
    history : the objective (``E``, or the robust error) after each accepted step.
    residual : the final residual ``r (m,)`` in the backend's precision (``None`` where not kept).
    """

    shape: np.ndarray
    pose: np.ndarray
    appearance: np.ndarray
    error: float
    iterations: int
    converged: bool
    n_outside: int
    history: list = field(default_factory=list)
    residual: np.ndarray | None = None


@dataclass(frozen=True)
class DampedStep:
    """The outcome of one damped update of ``K`` states: the new states ``P (K, 4)``,
    ``C (K, k)`` with their :class:`Residuals` (a state that no damping improved is unchanged),
    and ``improved (K,) bool``."""

    P: np.ndarray
    C: np.ndarray
    res: Residuals
    improved: np.ndarray


class Fitter:
    """AAM search on one frame at a time. ``model``: an :class:`~aamtrack.model.AppearanceModel`
    (prepared here on ``backend``, the NumPy reference by default) or a
    :class:`~aamtrack.device_model.DeviceModel` (already prepared: ``backend`` is then its own,
    or ``None``).

    Frames may be plain ``(rows, cols)`` arrays (grey, or BGR colour) or frames already
    uploaded to ``backend``; a search uploads a plain array once. ``pyramid``: search a model's
    coarser levels first in :meth:`fit_from_shape` (``coarse``: the next coarser level's
    fitter, which stops at a relative decrease of ``COARSE_TOL`` and does no fine-tuning).
    ``robust_scale``: ``None`` to minimise ``E`` (eq. 4), or ``sigma_p > 0`` (standardised grey
    levels) to minimise the per-pixel robust error (the module docstring).
    """

    #: The coarser levels' stopping tolerance: they only need to bring the start close.
    COARSE_TOL = 1e-3

    def __init__(self, model: AppearanceModel | DeviceModel, backend: Backend | None = None, max_iter: int = DEFAULT_MAX_ITER,
                 tol: float = DEFAULT_TOL, fine_tune_steps: int = 2, damping=DAMPING, pyramid: bool = True,
                 robust_scale: float | None = None, jacobian: str = "gradient"):
        if jacobian not in JACOBIANS:
            raise ValueError(f"jacobian must be one of {', '.join(JACOBIANS)}, got {jacobian!r}")
        self.jacobian = jacobian
        #: the model on the backend (every level prepared once, shared with the coarser fitters)
        self.device = DeviceModel.of(model, backend)
        self.model = model = self.device.model
        self.backend = self.device.backend
        if robust_scale is not None and not (np.isfinite(robust_scale) and robust_scale > 0):
            raise ValueError(f"robust_scale must be a positive number or None, got {robust_scale}")
        self.robust_scale = None if robust_scale is None else float(robust_scale)
        #: what the search lowers (E, or the robust error)
        self.objective = Objective(self.robust_scale)
        self.coarse = (Fitter(self.device.coarser, None, max_iter, self.COARSE_TOL, 0, damping,
                              robust_scale=self.robust_scale)
                       if pyramid and self.device.coarser is not None else None)
        self.prepared = self.device.prepared
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.fine_tune_steps = int(fine_tune_steps)
        self.damping = np.asarray(damping, dtype=np.float64)
        #: the texture basis ``(k, m)`` in float32, the model's part of the Jacobian
        self.texture_basis_t = np.ascontiguousarray(model.texture_basis.T, dtype=np.float32)
        #: residuals in float32 (the backend's results are float32): the update matrix
        #: ``(m, 4 + k)`` in float32 for them
        self.single = np.dtype(self.backend.result_dtype) == np.float32
        self.R_t = np.ascontiguousarray(model.update_matrix().T, dtype=np.float32 if self.single else np.float64)
        sd = model.appearance_sd
        size = model.reference_size
        # Central-difference steps: 0.5% in scale/rotation terms, 0.5% of the size, 5% of a mode's sd.
        self.jacobian_steps = np.concatenate([[5e-3, 5e-3, 5e-3 * size, 5e-3 * size], 0.05 * sd])

    def residuals(self, frame, P: np.ndarray, C: np.ndarray) -> Residuals:
        """Residuals of states ``P (K, 4)``, ``C (K, k)`` on a frame (one backend call,
        :meth:`~aamtrack.backends.Backend.residuals`), in the backend's precision: the OpenCL
        backend's in float32 (on a CPU device computed by a kernel of the score program, else its
        samples standardised on the host in float32), the NumPy reference's in float64."""
        res = self.backend.residuals(self.prepared, frame, self.model.image_shape(P, C), C)
        return self.objective.residuals(res.r, res.E, res.n_outside)

    def _update(self, P: np.ndarray, C: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States ``P (K, 4)``, ``C (K, k)`` moved by ``delta (K, 4 + k)``, the appearance clipped."""
        Pk, Ck = apply_update(P, C, delta)
        return Pk, self.model.clip_appearance(Ck)

    def _regression(self, frame, P, C, max_iter: int, tol: float, res: Residuals | None = None) -> Regression:
        """The robust search's regression phase (:func:`~aamtrack.backends.host_search.regression`
        with this fitter's objective and the backend's residuals)."""
        return regression(lambda Pk, Ck: self.residuals(frame, Pk, Ck), self._update, self.R_t, P, C, self.damping,
                          tol, max_iter, self.objective, res)

    def damped_step(self, frame, P: np.ndarray, C: np.ndarray, res: Residuals | None = None) -> DampedStep:
        """One AAM update of each of ``K`` states (eqs. 5, 6): ``[dp; dc] = R r``, tried with
        the damping factors in turn; each state takes the first factor that lowers its
        objective, or stays. The plain search's is one iteration of the backend's
        :meth:`~aamtrack.backends.Backend.search`; the robust search's one iteration of the host
        loop (all ``K x len(damping)`` candidates in one backend call; ``res``: the states'
        residuals if known)."""
        P = np.asarray(P, dtype=np.float64)
        C = np.asarray(C, dtype=np.float64)
        if self.objective.robust_scale is None:
            out = self.backend.search(self.prepared, frame, P, C, damping=self.damping, tol=0.0, max_iter=1)
            return DampedStep(out.P, out.C, Residuals(out.r, out.E, out.n_outside, out.E), out.steps > 0)
        reg = self._regression(frame, P, C, 1, 0.0, res)
        return DampedStep(reg.P, reg.C, reg.res, reg.steps > 0)

    def initial_state(self, frame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose and appearance from a starting shape ``(n, 2)`` (x, y image pixels): Procrustes
        and projection onto the shape model, the appearance's texture part from the texture
        sampled there."""
        m = self.model
        points = as_shape(points, "initial shape", m.n_points)
        p, b_s = m.pose_and_shape_from_points(points)
        c0 = m.appearance_from(b_s, None)
        tex = self.backend.sample(self.prepared, frame, m.image_shape(p, c0)[None]).textures[0]
        return p, m.appearance_from(b_s, tex)

    def fit(self, frame, p: np.ndarray, c: np.ndarray, max_iter: int | None = None) -> FitResult:
        """Search from pose ``p (4,)`` and appearance ``c (k,)`` (``max_iter`` overrides the
        fitter's for this search)."""
        m = self.model
        frame = self.backend.as_frame(frame)
        P = np.asarray(p, dtype=np.float64).reshape(1, 4).copy()
        C = m.clip_appearance(np.asarray(c, dtype=np.float64).reshape(1, m.n_modes).copy())
        max_iter = self.max_iter if max_iter is None else int(max_iter)
        host_lm_steps = self.fine_tune_steps
        if self.robust_scale is None:  # the whole search in one backend call (its LM steps too, by the gradient)
            lm = self.fine_tune_steps if self.jacobian == "gradient" else 0
            out = self.backend.search(self.prepared, frame, P, C, damping=self.damping, tol=self.tol, max_iter=max_iter,
                                      lm_steps=lm, lm_damping=LM_DAMPING, gradient_step=GRADIENT_STEP)
            P, C, res = out.P, out.C, Residuals(out.r, out.E, out.n_outside, out.E)
            it, converged, n_history = int(out.iterations[0]), bool(out.converged[0]), out.steps[0] + out.lm_steps[0] + 1
            history = out.history[0, :n_history]
            host_lm_steps -= lm
        else:
            reg = self._regression(frame, P, C, max_iter, self.tol)
            P, C, res = reg.P, reg.C, reg.res
            it, converged, history = int(reg.iterations[0]), bool(reg.converged[0]), reg.history[0, :reg.steps[0] + 1]
        history = [float(e) for e in history]
        if host_lm_steps > 0:
            # J^T (K, m) in float32: its products are 18 x 18 and 18 numbers, each a sum over m
            # pixels (relative error about 1e-7), at 0.6 of the float64 time
            P, C, res, taken = fine_tune(lambda Pk, Ck: self.jacobian_t(frame, Pk, Ck),
                                         lambda Pk, Ck: self.residuals(frame, Pk, Ck), self._update, P, C, res,
                                         host_lm_steps, LM_DAMPING, np.float32, self.objective)
            history += taken
        return FitResult(m.image_shape(P[0], C[0]), P[0], C[0], float(res.E[0]), it, converged, int(res.n_outside[0]),
                         history, res.r[0])

    def jacobian_t(self, frame, P: np.ndarray, C: np.ndarray) -> np.ndarray:
        """``J^T (K, m)`` in the backend's precision (float32 on OpenCL), ``K = 4 + k``: the
        derivative of the residual of the state ``P (1, 4)``, ``C (1, k)`` with respect to an
        update of it (:func:`~aamtrack.model.apply_update`).

        - ``"gradient"`` (the default): from the image gradient by the chain rule,
          :meth:`~aamtrack.backends.Backend.jacobian` (five textures; on a CPU OpenCL device
          one kernel launch that also does the standardisation);
        - ``"differences"``: central differences, ``2K`` textures sampled at the state moved by
          ``+-jacobian_steps`` (the model's part, minus the texture basis, exact).
        """
        m = self.model
        K = m.n_params
        if self.jacobian == "gradient":
            return self.backend.jacobian(self.prepared, frame, P, C, step=GRADIENT_STEP)[0]
        h = self.jacobian_steps
        deltas = np.vstack([np.diag(h), -np.diag(h)])
        Pd, Cd = apply_update(np.repeat(P, 2 * K, axis=0), np.repeat(C, 2 * K, axis=0), deltas)
        # float32 standardisation: 2K textures in float64 cost more than the rest of the step
        S = standardise(self.backend.sample(self.prepared, frame, m.image_shape(Pd, Cd)).textures, np.float32)
        Jt = S[:K] - S[K:]
        Jt *= (1.0 / (2 * h)).astype(np.float32)[:, None]
        Jt[4:] -= self.texture_basis_t
        return Jt

    def _coarser_frame(self, frame):
        """The next coarser level of an uploaded frame, made and uploaded at its first search
        (a tracker's or detector's several searches of a frame share it)."""
        coarser = frame.derived.get("coarser")
        if coarser is None:
            coarser = frame.derived["coarser"] = self.backend.upload(levels.downsample(frame.source))
        return coarser

    def fit_from_shape(self, frame, points: np.ndarray, max_iter: int | None = None, pyramid: bool = True) -> FitResult:
        """Search from a starting shape ``(n, 2)`` (x, y image pixels), coarse to fine where the
        model has pyramid levels (and ``pyramid``: ``False`` searches the finest level only, as
        a tracker does from one frame's estimate to the next). ``iterations`` of the result
        counts the finest level's."""
        frame = self.backend.as_frame(frame)
        points = as_shape(points, "initial shape", self.model.n_points)
        if pyramid and self.coarse is not None and frame.source is not None:
            coarse = self.coarse.fit_from_shape(self._coarser_frame(frame), levels.to_coarser(points), max_iter)
            points = levels.to_finer(coarse.shape)
        p, c = self.initial_state(frame, points)
        return self.fit(frame, p, c, max_iter=max_iter)
