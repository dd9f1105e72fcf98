"""B-spline contours and shape spaces (Hoffmann et al. 2007, section 3.1; Blake and Isard 1998).

A contour is a uniform B-spline of degree 2 or 3 (eq. 9), ``r(s) = sum_i beta_d(s - i) Q_i``,
with ``beta_d`` the centred cardinal B-spline and control points ``Q (N_B, 2)`` (x, y pixels).
A closed contour wraps around (``s`` in ``[0, N_B)``); an open one extends its control polygon
by linear extrapolation at both ends, so that it ends at its end points. The curve *through* a
set of points (the model's contour landmarks) has the control points that interpolate them at
``s = 0, 1, ..., N_B - 1``.

A shape space (eq. 10) is ``Q = Q0 + W X``: Euclidean similarity (``X = (tx, ty, a, b)``, about
the template's centroid, 4 dimensions) or planar affine (6). Shape vectors stack ``[Qx; Qy]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .errors import InputError


def cardinal_bspline(t: np.ndarray, degree: int) -> np.ndarray:
    """Centred cardinal B-spline ``beta_d(t)`` (support ``|t| < (d + 1) / 2``), degree 0..3."""
    t = np.abs(np.asarray(t, dtype=np.float64))
    if degree == 0:
        return (t < 0.5).astype(np.float64)
    if degree == 1:
        return np.maximum(1 - t, 0.0)
    if degree == 2:
        return np.where(t < 0.5, 0.75 - t**2, np.where(t < 1.5, 0.5 * (1.5 - t) ** 2, 0.0))
    if degree == 3:
        return np.where(t < 1, 2 / 3 - t**2 + 0.5 * t**3, np.where(t < 2, (2 - t) ** 3 / 6, 0.0))
    raise ValueError(f"degree must be 0..3, got {degree}")


def cardinal_bspline_derivative(t: np.ndarray, degree: int) -> np.ndarray:
    """``d beta_d / dt = beta_{d-1}(t + 1/2) - beta_{d-1}(t - 1/2)``."""
    t = np.asarray(t, dtype=np.float64)
    return cardinal_bspline(t + 0.5, degree - 1) - cardinal_bspline(t - 0.5, degree - 1)


def unit_normals(tangents: np.ndarray) -> np.ndarray:
    """Unit normals ``(..., 2)`` (x, y) of tangents ``(..., 2)``: each turned by +90 degrees,
    ``(-ty, tx)``, and scaled to length 1 (a zero tangent gives a zero normal)."""
    t = np.asarray(tangents, dtype=np.float64)
    tx, ty = t[..., 0], t[..., 1]
    # x and y as planes: operations along a trailing axis of 2 ran 7x slower (500 x 28 points:
    # 0.70 against 0.09 ms a frame), with the same values
    length = np.maximum(np.sqrt(ty * ty + tx * tx), 1e-12)
    out = np.empty(t.shape)
    np.divide(-ty, length, out=out[..., 0])
    np.divide(tx, length, out=out[..., 1])
    return out


@dataclass(frozen=True)
class BSpline:
    """A uniform B-spline contour over ``n_control`` control points."""

    n_control: int
    degree: int = 3
    closed: bool = True

    def __post_init__(self):
        if self.degree not in (2, 3):
            raise InputError(f"B-spline degree must be 2 (quadratic) or 3 (cubic), got {self.degree}")
        if self.n_control < 3:
            raise InputError(f"a B-spline contour needs at least 3 control points, got {self.n_control}")

    @property
    def length(self) -> float:
        """Parameter range: ``[0, n)`` closed, ``[0, n - 1]`` open."""
        return float(self.n_control if self.closed else self.n_control - 1)

    def _matrix(self, s, fn) -> np.ndarray:
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        n, d = self.n_control, self.degree
        reach = (d + 1) // 2 + 1
        idx = np.arange(-reach, n + reach)
        vals = fn(s[:, None] - idx[None, :], d)  # (len(s), n + 2 reach)
        M = np.zeros((len(s), n))
        for col, i in enumerate(idx):
            if self.closed:
                M[:, i % n] += vals[:, col]
            elif i < 0:  # Q_i = Q_0 + i (Q_1 - Q_0)
                M[:, 0] += vals[:, col] * (1 - i)
                M[:, 1] += vals[:, col] * i
            elif i >= n:  # Q_i = Q_{n-1} + (i - n + 1) (Q_{n-1} - Q_{n-2})
                k = i - n + 1
                M[:, n - 1] += vals[:, col] * (1 + k)
                M[:, n - 2] -= vals[:, col] * k
            else:
                M[:, i] += vals[:, col]
        return M

    def basis(self, s) -> np.ndarray:
        """``(len(s), n_control)`` weights: ``points = basis(s) @ Q``."""
        return self._matrix(s, cardinal_bspline)

    def basis_derivative(self, s) -> np.ndarray:
        """``(len(s), n_control)`` weights of the tangent ``dr/ds``."""
        return self._matrix(s, cardinal_bspline_derivative)

    def points(self, Q: np.ndarray, s) -> np.ndarray:
        """Curve points ``(..., len(s), 2)`` of control points ``Q (..., n, 2)``."""
        return np.einsum("sn,...nd->...sd", self.basis(s), Q)

    def normals(self, Q: np.ndarray, s) -> np.ndarray:
        """Unit normals ``(..., len(s), 2)`` (see :func:`unit_normals`)."""
        return unit_normals(np.einsum("sn,...nd->...sd", self.basis_derivative(s), Q))

    @cached_property
    def _knot_basis(self) -> np.ndarray:
        return self.basis(np.arange(self.n_control))

    @cached_property
    def _interpolation(self) -> np.ndarray:
        return np.linalg.inv(self._knot_basis)

    @cached_property
    def _sample_bases(self) -> dict:
        return {}

    def control_points_through(self, points: np.ndarray) -> np.ndarray:
        """Control points ``(..., n, 2)`` whose curve passes through ``points`` at s = 0, 1, ..."""
        return np.einsum("ij,...jd->...id", self._interpolation, points)

    def knot_points(self, Q: np.ndarray) -> np.ndarray:
        """The curve at s = 0, 1, ..., n - 1: the points it was made through (the basis made
        once: a tracker asks for them every frame)."""
        return np.einsum("sn,...nd->...sd", self._knot_basis, Q)

    def sample_points(self, Q: np.ndarray, per_span: int) -> np.ndarray:
        """:meth:`points` at :meth:`sample_parameters` ``(per_span)``, the basis made once per
        ``per_span`` (the drawn contour of every frame)."""
        basis = self._sample_bases.get(per_span)
        if basis is None:
            basis = self._sample_bases[per_span] = self.basis(self.sample_parameters(per_span))
        return np.einsum("sn,...nd->...sd", basis, Q)

    def sample_parameters(self, per_span: int) -> np.ndarray:
        """``per_span`` evenly spaced parameters per span (the knots among them)."""
        n_spans = self.n_control if self.closed else self.n_control - 1
        s = np.arange(n_spans * per_span) / per_span
        return s if self.closed else np.append(s, self.length)


@dataclass(frozen=True)
class ShapeSpace:
    """``Q = Q0 + W X`` (eq. 10) over a template ``Q0 (n, 2)``.

    kind : ``"similarity"`` (X = tx, ty, a, b; 4 dims) or ``"affine"`` (6 dims); both about the
    template's centroid, so ``X = 0`` is the template.
    """

    template: np.ndarray
    kind: str = "similarity"

    def __post_init__(self):
        if self.kind not in ("similarity", "affine"):
            raise InputError(f"shape space must be 'similarity' or 'affine', got {self.kind!r}")

    @cached_property
    def W(self) -> np.ndarray:
        """``(2n, N_X)`` with rows ``[Qx; Qy]``."""
        q = np.asarray(self.template, dtype=np.float64)
        c = q - q.mean(axis=0)
        n = len(q)
        one, zero = np.ones(n), np.zeros(n)
        if self.kind == "similarity":
            cols = [np.r_[one, zero], np.r_[zero, one], np.r_[c[:, 0], c[:, 1]], np.r_[-c[:, 1], c[:, 0]]]
        else:
            cols = [np.r_[one, zero], np.r_[zero, one], np.r_[c[:, 0], zero], np.r_[zero, c[:, 1]],
                    np.r_[c[:, 1], zero], np.r_[zero, c[:, 0]]]
        return np.stack(cols, axis=1)

    @property
    def dim(self) -> int:
        return self.W.shape[1]

    @cached_property
    def _pinv(self) -> np.ndarray:
        return np.linalg.pinv(self.W)

    def to_control_points(self, X: np.ndarray) -> np.ndarray:
        """States ``(..., N_X)`` -> control points ``(..., n, 2)``."""
        v = np.asarray(X, dtype=np.float64) @ self.W.T
        n = len(self.template)
        return np.asarray(self.template) + np.stack([v[..., :n], v[..., n:]], axis=-1)

    def from_control_points(self, Q: np.ndarray) -> np.ndarray:
        """Least-squares states ``(..., N_X)`` of control points ``(..., n, 2)``."""
        d = np.asarray(Q, dtype=np.float64) - np.asarray(self.template)
        v = np.concatenate([d[..., 0], d[..., 1]], axis=-1)
        return v @ self._pinv.T
