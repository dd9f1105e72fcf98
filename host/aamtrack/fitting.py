"""The AAM search: linear updates with step damping, then a Gauss-Newton fine-tuning.

1. From ``(p, c)`` the residual ``r = g_image - g_model`` (standardised texture sampled at the
   shape of eq. 2 placed by ``p``, minus eq. 3). The update ``[dp; dc] = [R_p; R_c] r`` (eqs. 5, 6)
   is tried with damping k = 1, 0.5, 0.25, 0.125 (all candidates sampled in one backend call);
   the first that lowers ``E = |r|^2`` (eq. 4) is taken. Iterate until no step lowers ``E``, the
   relative decrease falls below ``tol`` or ``max_iter`` is reached.
2. Fine-tuning: Levenberg-Marquardt steps on ``E`` with a central-difference Jacobian of ``r``
   with respect to the state (again one backend call for all the differences).

Samples off the image follow the backend's out-of-image rule; nothing here raises or gives NaN
for a start anywhere in (or off) the image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .backends import Backend, NumpyBackend
from .backends.base import standardise
from .checks import as_points
from .model import AppearanceModel, apply_update


@dataclass
class FitResult:
    """Result of one search.

    shape : ``(n, 2)`` (x, y) image pixels. pose : ``(4,)``. appearance : ``(k,)``.
    error : final ``E`` (eq. 4). iterations : regression iterations used. converged : whether it
    stopped because no damped step lowered ``E`` (or the decrease fell below ``tol``).
    n_outside : texture samples that fell off the image. history : ``E`` after each accepted step.
    """

    shape: np.ndarray
    pose: np.ndarray
    appearance: np.ndarray
    error: float
    iterations: int
    converged: bool
    n_outside: int
    history: list = field(default_factory=list)


DAMPING = (1.0, 0.5, 0.25, 0.125)


class Fitter:
    """AAM search on one frame at a time. ``backend`` defaults to the NumPy reference."""

    def __init__(self, model: AppearanceModel, backend: Backend | None = None, max_iter: int = 30,
                 tol: float = 1e-4, fine_tune_steps: int = 2, damping=DAMPING):
        self.model = model
        self.backend = backend or NumpyBackend()
        self.backend.prepare(model.tables())
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.fine_tune_steps = int(fine_tune_steps)
        self.damping = np.asarray(damping, dtype=np.float64)
        self.R = model.update_matrix()
        sd = model.appearance_sd
        size = model.reference_size
        # Central-difference steps: 0.5% in scale/rotation terms, 0.5% of the size, 5% of a mode's sd.
        self.jacobian_steps = np.concatenate([[5e-3, 5e-3, 5e-3 * size, 5e-3 * size], 0.05 * sd])

    def residuals(self, frame, p: np.ndarray, c: np.ndarray):
        """Residuals ``(N, m)``, errors ``(N,)`` and outside counts ``(N,)`` of states ``p (N, 4)``, ``c (N, k)``."""
        shapes = self.model.image_shape(p, c)
        res = self.backend.sample(frame, shapes)
        r = standardise(res.textures) - self.model.model_texture(c)
        return r, np.sum(r * r, axis=1), res.n_outside

    def initial_state(self, frame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose and appearance from a starting shape ``(n, 2)``: Procrustes and projection onto the
        shape model, the appearance's texture part from the texture sampled there."""
        m = self.model
        points = as_points(points, "initial shape", m.n_points)
        p, b_s = m.pose_and_shape_from_points(points)
        c0 = m.appearance_from(b_s, None)
        tex = self.backend.sample(frame, m.image_shape(p, c0)[None]).textures[0]
        return p, m.appearance_from(b_s, tex)

    def fit(self, frame, p: np.ndarray, c: np.ndarray, max_iter: int | None = None) -> FitResult:
        """Search from pose ``p (4,)`` and appearance ``c (k,)`` on an uploaded frame
        (``max_iter`` overrides the fitter's for this search)."""
        m = self.model
        p = np.asarray(p, dtype=np.float64).copy()
        c = m.clip_appearance(np.asarray(c, dtype=np.float64).copy())
        r, E, nout = self.residuals(frame, p[None], c[None])
        r, E, nout = r[0], float(E[0]), int(nout[0])
        history = [E]
        converged = False
        it = 0
        for it in range(1, (self.max_iter if max_iter is None else int(max_iter)) + 1):
            delta = self.R @ r
            P, C = apply_update(p[None], c[None], self.damping[:, None] * delta[None])
            C = m.clip_appearance(C)
            rr, EE, nn = self.residuals(frame, P, C)
            better = np.flatnonzero(EE < E)
            if better.size == 0:
                converged = True
                break
            j = better[0]
            rel = (E - EE[j]) / max(E, 1e-300)
            p, c, r, E, nout = P[j], C[j], rr[j], float(EE[j]), int(nn[j])
            history.append(E)
            if rel < self.tol:
                converged = True
                break
        for _ in range(self.fine_tune_steps):
            step = self._lm_step(frame, p, c, r, E)
            if step is None:
                break
            p, c, r, E, nout = step
            history.append(E)
        return FitResult(m.image_shape(p, c), p, c, E, it, converged, nout, history)

    def _lm_step(self, frame, p, c, r, E):
        m = self.model
        K = m.n_params
        h = self.jacobian_steps
        deltas = np.vstack([np.diag(h), -np.diag(h)])
        P, C = apply_update(p[None], c[None], deltas)
        rr, _, _ = self.residuals(frame, P, C)
        J = ((rr[:K] - rr[K:]) / (2 * h[:, None])).T  # (m, K)
        JtJ = J.T @ J
        g = J.T @ r
        dia = np.diag(np.diag(JtJ) + 1e-12)
        steps = []
        for mu in (1e-3, 1e-2, 1e-1, 1.0):
            try:
                steps.append(-np.linalg.solve(JtJ + mu * dia, g))
            except np.linalg.LinAlgError:
                continue
        if not steps:
            return None
        P, C = apply_update(p[None], c[None], np.array(steps))
        C = m.clip_appearance(C)
        rr, EE, nn = self.residuals(frame, P, C)
        j = int(np.argmin(EE))
        if not EE[j] < E:
            return None
        return P[j], C[j], rr[j], float(EE[j]), int(nn[j])

    def fit_from_shape(self, frame, points: np.ndarray) -> FitResult:
        """Search from a starting shape ``(n, 2)`` (x, y image pixels)."""
        p, c = self.initial_state(frame, points)
        return self.fit(frame, p, c)
