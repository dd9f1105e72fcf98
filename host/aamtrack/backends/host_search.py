"""The AAM search's loop on the host, one loop for both objectives.

1. :func:`regression`: from states ``(p, c)`` the update ``[dp; dc] = R (w r)`` (eqs. 5, 6 of
   Cootes et al.; ``w`` the per-pixel weights, 1 for the plain search), tried with each damping
   factor in turn; a state takes the first candidate that lowers its objective, until none
   does, the relative decrease falls below ``tol`` or ``max_iter`` is reached.
2. :func:`fine_tune`: Levenberg-Marquardt steps of one state, ``(J^T W J + mu D) x = -J^T W r``
   for each ``mu``, the best candidate kept where it lowers the objective.

The plain objective is ``E = |r|^2`` (eq. 4, every pixel weighs 1); the robust one
(``robust_scale`` ``sigma_p``) is :func:`aamtrack.texture.robust_error`, minimised by
iteratively reweighted least squares with ``w = 1 / (1 + r^2 / sigma_p^2)^2`` (the
Geman-McClure function's ``psi(r) / 2r``; Gross, Matthews and Baker 2006).

The loops are told how to evaluate states, how to apply an update and how to differentiate, so
one loop serves the reference backend's :meth:`~aamtrack.backends.Backend.search` (the plain
objective, the backend's own residuals) and the robust search of
:class:`aamtrack.fitting.Fitter` (any backend's residuals). :func:`reference_search` and
:func:`reference_jacobian` are the reference backend's search and Jacobian, which a device
backend also runs where its kernels do not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import shapes as sh
from ..texture import FLAT_TEXTURE_STD, robust_error
from .base import SearchResult


@dataclass(frozen=True)
class Residuals:
    """Residuals of ``K`` states: ``r (K, m)`` in the backend's precision (float32 for OpenCL,
    float64 for the NumPy reference), ``E (K,)`` float64 (eq. 4), ``n_outside (K,) int32``, and
    ``objective (K,)`` float64: what the search minimises (``E``, or the robust error)."""

    r: np.ndarray
    E: np.ndarray
    n_outside: np.ndarray
    objective: np.ndarray

    def take(self, rows) -> "Residuals":
        return Residuals(self.r[rows], self.E[rows], self.n_outside[rows], self.objective[rows])


@dataclass(frozen=True)
class Objective:
    """What a search lowers: ``E`` where ``robust_scale`` is ``None``, else the robust error
    with that ``sigma_p`` (standardised grey levels)."""

    robust_scale: float | None = None

    def value(self, r: np.ndarray, E: np.ndarray) -> np.ndarray:
        """The objective ``(K,)`` float64 of residuals ``r (K, m)`` with their ``E (K,)``."""
        if self.robust_scale is None:
            return np.asarray(E, dtype=np.float64)
        return robust_error(r, self.robust_scale)

    def weights(self, r: np.ndarray) -> np.ndarray | None:
        """The per-pixel weights ``(..., m)`` of residuals ``r (..., m)``, in their dtype
        (``None``: every pixel weighs 1)."""
        if self.robust_scale is None:
            return None
        return 1.0 / np.square(1.0 + np.square(r) / self.robust_scale**2)

    def residuals(self, r, E, n_outside) -> Residuals:
        """:class:`Residuals` of a backend's ``r``, ``E``, ``n_outside`` under this objective."""
        E = np.asarray(E, dtype=np.float64)
        return Residuals(r, E, np.asarray(n_outside, dtype=np.int32), self.value(r, E))


#: ``evaluate(P (K, 4), C (K, k)) -> Residuals``: the states' residuals under the objective.
Evaluate = Callable[[np.ndarray, np.ndarray], Residuals]
#: ``update(P (K, 4), C (K, k), delta (K, 4 + k)) -> (P, C)``: the updated states, clipped.
Update = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Regression:
    """The regression phase of ``N`` searches: the states ``P (N, 4)``, ``C (N, k)`` float64
    and their :class:`Residuals`; per state ``iterations``, accepted ``steps`` (int32) and
    ``converged`` (bool: no damped step lowered the objective, or the decrease fell below
    ``tol``); ``history (N, columns)`` float64: the objective at the start and after each
    accepted step, NaN past the last (the caller's extra columns for later steps too)."""

    P: np.ndarray
    C: np.ndarray
    res: Residuals
    iterations: np.ndarray
    steps: np.ndarray
    converged: np.ndarray
    history: np.ndarray


def regression(evaluate: Evaluate, update: Update, R_t: np.ndarray, P: np.ndarray, C: np.ndarray,
               damping: np.ndarray, tol: float, max_iter: int, objective: Objective = Objective(),
               res: Residuals | None = None, extra_columns: int = 0) -> Regression:
    """The regression phase (module docstring, 1.) of states ``P (N, 4)``, ``C (N, k)``:
    every still active state and all its damped candidates evaluated in one call per iteration.
    ``R_t``: the update matrix transposed, ``(m, 4 + k)``, in the residuals' precision;
    ``damping (D,)`` the factors in the order tried; ``res`` the states' residuals if known."""
    N, D = len(P), len(damping)
    P, C = np.array(P, dtype=np.float64), np.array(C, dtype=np.float64)
    res = evaluate(P, C) if res is None else res
    r, E, n_outside, obj = np.array(res.r), np.array(res.E), np.array(res.n_outside), np.array(res.objective)
    history = np.full((N, max_iter + 1 + extra_columns), np.nan)
    history[:, 0] = obj
    iterations, steps, converged = np.zeros(N, np.int32), np.zeros(N, np.int32), np.zeros(N, bool)
    active = np.arange(N)
    for it in range(1, max_iter + 1):
        if active.size == 0:
            break
        iterations[active] = it
        ra = r[active]
        w = objective.weights(ra)
        delta = ((ra if w is None else w * ra) @ R_t).astype(np.float64)  # (A, 4 + k)
        step = (damping[None, :, None] * delta[:, None, :]).reshape(len(active) * D, -1)
        Pk, Ck = update(np.repeat(P[active], D, axis=0), np.repeat(C[active], D, axis=0), step)
        cand = evaluate(Pk, Ck)
        better = cand.objective.reshape(len(active), D) < obj[active, None]
        found = better.any(axis=1)
        rows = (np.arange(len(active)) * D + np.argmax(better, axis=1))[found]
        took = active[found]
        rel = (obj[took] - cand.objective[rows]) / np.maximum(obj[took], 1e-300)
        P[took], C[took], r[took], E[took] = Pk[rows], Ck[rows], cand.r[rows], cand.E[rows]
        n_outside[took], obj[took] = cand.n_outside[rows], cand.objective[rows]
        steps[took] += 1
        history[took, steps[took]] = obj[took]
        stop = np.concatenate([active[~found], took[rel < tol]])
        converged[stop] = True
        active = np.setdiff1d(active, stop)
    return Regression(P, C, Residuals(r, E, n_outside, obj), iterations, steps, converged, history)


def fine_tune(jacobian: Callable[[np.ndarray, np.ndarray], np.ndarray], evaluate: Evaluate, update: Update,
              P: np.ndarray, C: np.ndarray, res: Residuals, n_steps: int, lm_damping: np.ndarray, dtype,
              objective: Objective = Objective()) -> tuple[np.ndarray, np.ndarray, Residuals, list]:
    """Up to ``n_steps`` Levenberg-Marquardt steps (module docstring, 2.) of one state ``P (1,
    4)``, ``C (1, k)`` with residuals ``res``: ``jacobian(P, C) -> J^T (4 + k, m)``; ``J^T W J``
    and ``J^T W r`` in ``dtype`` (``r`` and the weights cast to it), the systems solved in
    float64 (:func:`lm_solutions`). Stops where no candidate lowers the objective (or its
    objective is not a number). Returns ``(P, C, res, objectives of the steps taken)``."""
    dt = np.dtype(dtype)
    taken = []
    for _ in range(n_steps):
        Jt = jacobian(P, C)
        w = objective.weights(res.r[0])
        WJt = Jt if w is None else Jt * w.astype(dt)
        x = lm_solutions((WJt @ Jt.T).astype(np.float64), (WJt @ np.asarray(res.r[0], dtype=dt)).astype(np.float64),
                         lm_damping)
        if len(x) == 0:
            break
        Pk, Ck = update(np.repeat(P, len(x), axis=0), np.repeat(C, len(x), axis=0), x)
        cand = evaluate(Pk, Ck)
        j = int(np.argmin(cand.objective))  # a NaN is the minimum here: the search ends
        if not cand.objective[j] < res.objective[0]:
            break
        P, C, res = Pk[j:j + 1], Ck[j:j + 1], cand.take(slice(j, j + 1))
        taken.append(float(res.objective[0]))
    return P, C, res, taken


def lm_solutions(JtJ: np.ndarray, g: np.ndarray, lm_damping: np.ndarray) -> np.ndarray:
    """The Levenberg-Marquardt steps ``x (D', K)`` float64 of ``(JtJ + mu D) x = -g`` for each
    ``mu`` of ``lm_damping (D,)``, ``D`` the diagonal of ``JtJ (K, K)`` (plus 1e-12): all in one
    batched solve, or, where one system is singular, each on its own with the singular ones left
    out (``D' <= D``, in the order of ``lm_damping``)."""
    dia = np.diag(np.diag(JtJ) + 1e-12)
    try:
        rhs = np.broadcast_to(g, (len(lm_damping), len(g)))[..., None]
        return -np.linalg.solve(JtJ + np.asarray(lm_damping)[:, None, None] * dia, rhs)[..., 0]
    except np.linalg.LinAlgError:
        x = []
        for mu in lm_damping:
            try:
                x.append(-np.linalg.solve(JtJ + mu * dia, g))
            except np.linalg.LinAlgError:
                continue
        return np.array(x).reshape(len(x), len(g))


# -- the reference backend's search and Jacobian ------------------------------------------------------
def reference_search(backend, model, frame, P, C, damping, tol, max_iter, lm_steps, lm_damping,
                     gradient_step) -> SearchResult:
    """:meth:`~aamtrack.backends.Backend.search` on the host: ``backend``'s ``_residuals`` of
    every state and its damped candidates at once per iteration (``R r`` in the result dtype,
    the states in float64), then each state's Levenberg-Marquardt steps with ``backend``'s
    ``_jacobian``. Arguments as checked by ``search``."""
    s = model.tables.search
    dt = np.dtype(backend.result_dtype)
    plain = Objective()

    def evaluate(Pk, Ck):
        res = backend._residuals(model, frame, s.image_shapes(Pk, Ck), Ck)
        return plain.residuals(res.r, res.E, res.n_outside)

    def update(Pk, Ck, delta):
        return (sh.compose_poses(Pk, delta[:, :4]),
                np.clip(Ck + delta[:, 4:], -s.appearance_limit, s.appearance_limit))

    reg = regression(evaluate, update, np.asarray(s.update_matrix.T, dtype=dt), P, C, damping, tol, max_iter,
                     extra_columns=lm_steps)
    P, C, res, history = reg.P, reg.C, reg.res, reg.history
    r, E, n_outside = res.r, res.E, res.n_outside
    lm_taken = np.zeros(len(P), np.int32)
    for i in range(len(P) if lm_steps else 0):
        row = slice(i, i + 1)
        Pi, Ci, ri, taken = fine_tune(lambda Pj, Cj: backend._jacobian(model, frame, Pj, Cj, gradient_step)[0],
                                      evaluate, update, P[row], C[row], res.take(row), lm_steps, lm_damping, dt)
        P[row], C[row], r[row], E[row], n_outside[row] = Pi, Ci, ri.r, ri.E, ri.n_outside
        history[i, reg.steps[i] + 1:reg.steps[i] + 1 + len(taken)] = taken
        lm_taken[i] = len(taken)
    return SearchResult(P, C, r, E, n_outside, reg.iterations, reg.steps, reg.converged, lm_taken, history)


def reference_jacobian(backend, model, frame, P: np.ndarray, C: np.ndarray, step: float) -> np.ndarray:
    """:meth:`~aamtrack.backends.Backend.jacobian` on the host: five ``backend._sample``
    textures per state, the rest in the result dtype (float32 products of ``K x m`` arrays:
    float64 ones cost more than the rest of a Levenberg-Marquardt step), the texture's mean and
    sd in float64. Returns ``J^T (N, 4 + k, m)``."""
    t = model.tables
    N, n, m, K = len(P), t.n_points, t.n_pixels, 4 + t.n_modes
    dt = np.dtype(backend.result_dtype)
    shifts = step * np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)[:, None, :]
    shapes = t.search.image_shapes(P, C)[:, None] + shifts  # (N, 5, n, 2)
    tex = np.asarray(backend._sample(model.warp, frame, shapes.reshape(-1, n, 2)).textures, dtype=dt).reshape(N, 5, m)
    half = dt.type(0.5 / step)
    Ix, Iy = (tex[:, 1] - tex[:, 2]) * half, (tex[:, 3] - tex[:, 4]) * half
    # the gradient turned into the reference frame: g = A(p)^T grad I, A = [[s, -b], [b, s]]
    s_, b_ = (1 + P[:, 0, None]).astype(dt), P[:, 1, None].astype(dt)
    gx, gy = s_ * Ix + b_ * Iy, s_ * Iy - b_ * Ix
    pos = t.reference_positions.astype(dt)  # (2, 1 + k, m)
    ref = pos[:, 0][:, None] + np.einsum("nk,dkm->dnm", C.astype(dt), pos[:, 1:])  # (2, N, m)
    Jt = np.empty((N, K, m), dt)
    Jt[:, 0] = gx * ref[0] + gy * ref[1]  # d(scale term a): A(p) ref
    Jt[:, 1] = gy * ref[0] - gx * ref[1]  # d(rotation term b): A(p) (-ref_y, ref_x)
    Jt[:, 2], Jt[:, 3] = gx, gy  # translation
    np.multiply(pos[0, 1:][None], gx[:, None], out=Jt[:, 4:])
    Jt[:, 4:] += pos[1, 1:][None] * gy[:, None]
    t0 = tex[:, 0].astype(np.float64)
    d0 = t0 - t0.mean(axis=1, keepdims=True)
    sd = np.sqrt(np.mean(d0 * d0, axis=1))
    for i in range(N):
        if sd[i] <= FLAT_TEXTURE_STD:
            Jt[i] = 0.0  # a flat texture standardises to zeros, whatever moves it
            continue
        tp = (d0[i] / sd[i]).astype(dt)
        Jt[i] -= Jt[i].mean(axis=1, keepdims=True)
        Jt[i] -= np.outer(Jt[i] @ tp * dt.type(1.0 / m), tp)
        Jt[i] *= dt.type(1.0 / sd[i])
    Jt[:, 4:] -= np.asarray(t.texture_basis.T, dtype=dt)
    return Jt
