"""Photometric normalisation of textures and the Lorentzian of the texture error.

A texture is a vector of ``m`` grey levels sampled at the model's texture pixels. It is
standardised over its pixels (zero mean, unit population variance); a texture whose standard
deviation is at most :data:`FLAT_TEXTURE_STD` grey levels is *flat* and standardises to all
zeros, a defined case rather than a division by zero. The model's mean texture and modes live in
that standardised space (Cootes, Edwards, Taylor 1998; Hoffmann, Herbst, Hunter 2007, eq. 3).

The OpenCL kernels compute the same functions (``kernels/aam_common.h``: ``AAM_FLAT_STD``).
"""

from __future__ import annotations

import numpy as np

#: A texture whose standard deviation (grey levels, 0..255 scale) is at most this is flat.
FLAT_TEXTURE_STD = 1e-3


def standardise(textures: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Zero-mean, unit-variance textures over the last axis (population std); flat ones -> 0.

    ``textures (..., m)`` any real dtype; returns ``(..., m)`` of ``dtype``: float64, or
    float32 for the many textures of a search's Jacobian, where a float64 copy of each costs
    more than the rest of the step. In float32 the mean is a pairwise sum and the variance
    a sum with several SIMD accumulators (relative error about 4e-7 at m = 5000, against 2e-7
    for sums in float64 and half the time); the values differ from float64 by about 1e-6.
    """
    if np.dtype(dtype) == np.float32:
        t = np.asarray(textures, dtype=np.float32)
        d = t - t[..., :1]  # shifted by a sample first (exact for nearby values): a large offset cancels here
        d -= d.mean(axis=-1, keepdims=True)
        sd = np.sqrt(np.einsum("...j,...j->...", d, d).astype(np.float64) / t.shape[-1])[..., None]
        flat = sd <= FLAT_TEXTURE_STD
        d *= np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, sd)).astype(np.float32)
        return d
    t = np.asarray(textures, dtype=np.float64)
    mu = t.mean(axis=-1, keepdims=True)
    d = t - mu
    sd = np.sqrt(np.mean(d * d, axis=-1, keepdims=True))
    flat = sd <= FLAT_TEXTURE_STD
    return np.where(flat, 0.0, d / np.where(flat, 1.0, sd))


def lorentzian(E: np.ndarray, sigma_s: float) -> np.ndarray:
    """Eq. 16 of Hoffmann et al. 2007: ``rho = log(1 + E / (2 sigma_s^2))``, float64."""
    return np.log1p(np.asarray(E, dtype=np.float64) / (2.0 * float(sigma_s) ** 2))


def robust_error(r: np.ndarray, sigma_p: float) -> np.ndarray:
    """The per-pixel robust error of residuals ``r (..., m)`` (Gross, Matthews and Baker, "Active
    Appearance Models with Occlusion", 2006), with the Geman-McClure function:
    ``sum_j r_j^2 / (1 + r_j^2 / sigma_p^2)``: about ``r^2`` where a pixel fits, at most
    ``sigma_p^2`` where it does not, so an occluded pixel counts once, not by how far off it is.
    Returns ``(...,)`` float64."""
    rr = np.square(np.asarray(r, dtype=np.float64))
    return np.sum(rr / (1.0 + rr / float(sigma_p) ** 2), axis=-1)


def residuals(textures: np.ndarray, model_textures: np.ndarray, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """``r = standardise(textures) - model_textures`` and ``E = sum(r * r)`` per row, computed in
    place with few temporaries (the search's hot path).

    ``textures (K, m)`` raw grey levels, any real dtype; ``model_textures (K, m)`` (it is only
    read). ``dtype`` float64: the same operations in the same order as the plain expression, so
    the same float64 bits. float32 (a search on float32 samples): :func:`standardise`'s float32
    path and a float32 sum of squares (values within about 1e-6 of float64's, ``E`` within a
    relative 1e-6), at about half the time. Returns ``r (K, m)`` of ``dtype`` and ``E (K,)``
    float64.
    """
    if np.dtype(dtype) == np.float32:
        t = standardise(textures, np.float32)
        t -= model_textures
        return t, np.einsum("ij,ij->i", t, t).astype(np.float64)
    t = np.array(textures, dtype=np.float64)
    t -= t.mean(axis=-1, keepdims=True)
    sd = np.sqrt(np.mean(t * t, axis=-1, keepdims=True))
    flat = sd <= FLAT_TEXTURE_STD
    t /= np.where(flat, 1.0, sd)
    t[flat[:, 0]] = 0.0
    t -= model_textures
    return t, np.sum(t * t, axis=1)
