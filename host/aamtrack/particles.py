"""Particle machinery: log-weights, effective sample size, resampling, estimates.

Weights are kept as log-weights throughout: the Lorentzian term ``rho / sigma^2`` (Hoffmann et
al. 2007, eq. 17) and the contour term ``d^2 / sigma^2`` (eq. 12) reach hundreds, where ``exp``
underflows to zero for every particle. :func:`normalise` works by log-sum-exp and reports the
case where every particle is implausible (all log-weights ``-inf`` or NaN) instead of producing NaN.

All resampling schemes share one vectorised inverse CDF (``np.searchsorted``) and differ only in
the sorted uniforms they feed it; ``RESAMPLERS`` maps the ``--resampler`` names to them.

References
----------
Isard and Blake, "CONDENSATION", IJCV 1998. Kitagawa, "Monte Carlo filter and smoother", JCGS 1996
(systematic, stratified). Liu and Chen, "Sequential Monte Carlo methods for dynamic systems",
JASA 1998 (residual). Douc, Cappe, Moulines, "Comparison of resampling schemes", ISPA 2005.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Weights:
    """Normalised weights ``w (N,)`` (>= 0, sum to 1), ``log_norm`` (log of the sum of the raw
    weights, ``-inf`` when degenerate) and ``degenerate``: every particle had log-weight ``-inf``
    or NaN, so the weights were reset to uniform."""

    w: np.ndarray
    log_norm: float
    degenerate: bool

    @property
    def ess(self) -> float:
        return effective_sample_size(self.w)


def normalise(log_weights: np.ndarray) -> Weights:
    """Normalise log-weights ``(N,)`` by log-sum-exp; NaN counts as ``-inf``."""
    lw = np.asarray(log_weights, dtype=np.float64).copy()
    lw[np.isnan(lw)] = -np.inf
    if lw.size == 0:
        raise ValueError("no particles")
    top = np.max(lw)
    if not np.isfinite(top):
        if top == np.inf:  # +inf weights: share the mass among them
            w = (lw == np.inf).astype(np.float64)
            return Weights(w / w.sum(), np.inf, False)
        return Weights(np.full(lw.size, 1.0 / lw.size), -np.inf, True)
    e = np.exp(lw - top)
    s = e.sum()
    return Weights(e / s, float(top + np.log(s)), False)


def effective_sample_size(w: np.ndarray) -> float:
    """``1 / sum w_i^2`` of normalised weights ``(N,)``: between 1 and N."""
    w = np.asarray(w, dtype=np.float64)
    return float(1.0 / np.sum(w * w))


def inverse_cdf(sorted_uniforms: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Indices ``(M,) int`` such that uniform ``u`` picks the first ``i`` with ``cumsum(w)[i] > u``."""
    cdf = np.cumsum(w)
    cdf[-1] = 1.0  # guard against round-off: every uniform < 1 finds an index
    return np.minimum(np.searchsorted(cdf, sorted_uniforms, side="right"), len(w) - 1)


RESAMPLERS: dict = {}

_DOC = """{summary}

    Parameters
    ----------
    w : (N,) ndarray
        Normalised weights (>= 0, sum to one).
    M : int
        Number of indices to draw (default N).
    rng : numpy.random.Generator

    Returns
    -------
    (M,) ndarray of int, indices into the particles, in non-decreasing order.
    """


def _resampler(name: str, summary: str):
    def deco(fn):
        fn.__doc__ = _DOC.format(summary=summary)
        RESAMPLERS[name] = fn
        return fn
    return deco


@_resampler("systematic", "Systematic resampling: one uniform, shifted by 1/M (Kitagawa 1996).")
def systematic(w, M=None, rng=None):
    M = len(w) if M is None else M
    u = (rng.uniform() + np.arange(M)) / M
    return inverse_cdf(u, w)


@_resampler("stratified", "Stratified resampling: one uniform per stratum [i/M, (i+1)/M).")
def stratified(w, M=None, rng=None):
    M = len(w) if M is None else M
    u = (rng.uniform(size=M) + np.arange(M)) / M
    return inverse_cdf(u, w)


@_resampler("multinomial", "Multinomial resampling: M independent draws (sorted uniforms).")
def multinomial(w, M=None, rng=None):
    M = len(w) if M is None else M
    u = np.sort(rng.uniform(size=M))
    return inverse_cdf(u, w)


@_resampler("residual", "Residual resampling: floor(M w_i) copies, the rest multinomially (Liu and Chen 1998).")
def residual(w, M=None, rng=None):
    w = np.asarray(w, dtype=np.float64)
    M = len(w) if M is None else M
    counts = np.floor(M * w).astype(np.int64)
    det = np.repeat(np.arange(len(w)), counts)
    rest = M - det.size
    if rest == 0:
        return det
    r = M * w - counts
    extra = inverse_cdf(np.sort(rng.uniform(size=rest)), r / r.sum())
    return np.sort(np.concatenate([det, extra]))


def resample(w: np.ndarray, rng: np.random.Generator, scheme: str = "systematic", M: int | None = None) -> np.ndarray:
    """Indices drawn by the named scheme (see ``RESAMPLERS``)."""
    try:
        fn = RESAMPLERS[scheme]
    except KeyError:
        from .errors import InputError

        raise InputError(f"unknown resampler {scheme!r}; choose one of {', '.join(RESAMPLERS)}") from None
    return fn(np.asarray(w, dtype=np.float64), M, rng)


def weighted_mean(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted mean of particles ``x (N, d)`` with normalised weights ``w (N,)``: ``(d,)``."""
    return np.asarray(w, dtype=np.float64) @ np.asarray(x, dtype=np.float64)


def best_particle(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The particle of largest weight: ``(d,)``."""
    return np.asarray(x, dtype=np.float64)[int(np.argmax(w))]
