"""A smooth illumination field, fitted to a residual before it is judged.

A shadow edge or a gain that varies over the object multiplies the texture by a field that is
smooth over the reference frame; a global gain and offset (the standardisation of eq. 4) cannot
remove it, so a lit but unoccluded object can score as badly as an occluded one. An occluder's
texture is not a multiple of the model's, so a smooth field removes little of its error.

The field is the simplest illumination subspace (Hager and Belhumeur 1998, "Efficient region
tracking with parametric models of geometry and illumination"): the sampled texture ``g`` is
modelled as ``(sum_j a_j B_j) t + sum_j b_j B_j``, with ``t`` the model texture and ``B`` the
six monomials of degree <= 2 of the reference frame's coordinates (scaled to [-1, 1]); the 12
coefficients are fitted by least squares, in closed form. Since ``r = g - t``, the same fit on
``r`` leaves the same error. ``python bench/light.py`` measures it (docs/light.md): at the true
shape a shadow edge's error falls from 0.44-0.55 to 0.02-0.03 per pixel, an occluder's stays
at 0.23 or more.
"""

from __future__ import annotations

import numpy as np

#: The least mean gain over the object a field may have (relative to the standardised
#: texture's): a shadow darkens, it does not erase. On bench/light.py's face-shadow the frames
#: a shadow edge crosses have 0.25-0.37 (the offset field carries much of the step, and the
#: standardisation divides by the step's spread), a flat frame 0; below it the field explains
#: nothing
MIN_GAIN = 0.1

#: Tikhonov regularisation of the 12 x 12 normal equations (relative to their trace): the
#: monomials are well conditioned on any mesh, this only guards a degenerate texture
RIDGE = 1e-9


def field_basis(xy: np.ndarray) -> np.ndarray:
    """The six quadratic monomials ``1, x, y, x^2, xy, y^2`` of reference-frame pixel
    coordinates ``xy (m, 2)`` (x, y), centred and scaled to [-1, 1]: ``(m, 6)`` float64."""
    xy = np.asarray(xy, dtype=np.float64)
    u = xy - xy.mean(axis=0)
    u = u / np.maximum(np.abs(u).max(axis=0), 1e-9)
    x, y = u[:, 0], u[:, 1]
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=1)


def basis_products(basis: np.ndarray) -> np.ndarray:
    """The outer products of the basis rows, ``(m, 36)``: the constant half of the normal
    equations (:func:`field_error`), made once per model."""
    k = basis.shape[1]
    return (basis[:, :, None] * basis[:, None, :]).reshape(len(basis), k * k)


def field_error(residual: np.ndarray, model_texture: np.ndarray, basis: np.ndarray,
                products: np.ndarray | None = None) -> np.ndarray:
    """The error ``||r - A x||^2`` left after the least-squares field ``A x``, ``A = [B t, B]``,
    or ``||r||^2`` where the field's gain ``1 + B x[:6]``, averaged over the pixels, is below
    :data:`MIN_GAIN`.

    ``residual`` and ``model_texture``: ``(m,)`` or ``(K, m)``, the standardised residual
    ``g - t`` and the model texture ``t`` of ``K`` states; ``basis`` ``(m, 6)``
    (:func:`field_basis`), ``products`` its :func:`basis_products` where already made.
    Returns ``(K,)`` float64 (``()`` for one state), in the units of eq. 4's ``E``; non-finite
    where the residual is."""
    r = np.asarray(residual, dtype=np.float64)
    t = np.asarray(model_texture, dtype=np.float64)
    one = r.ndim == 1
    r, t = np.atleast_2d(r), np.broadcast_to(np.atleast_2d(t), np.atleast_2d(r).shape)
    k = basis.shape[1]
    # the blocks of the normal equations A^T A, A = [B t, B], by 2-D products with the
    # constant outer products of B's rows (every state's A is never formed)
    outer = basis_products(basis) if products is None else products
    G = np.empty((len(r), 2 * k, 2 * k))
    G[:, :k, :k] = ((t * t) @ outer).reshape(-1, k, k)
    G[:, :k, k:] = (t @ outer).reshape(-1, k, k)
    G[:, k:, :k] = G[:, :k, k:].transpose(0, 2, 1)
    G[:, k:, k:] = outer.sum(axis=0).reshape(k, k)
    G += RIDGE * np.trace(G, axis1=1, axis2=2)[:, None, None] * np.eye(2 * k)
    b = np.hstack([(r * t) @ basis, r @ basis])
    x = np.linalg.solve(G, b[..., None])[..., 0]
    rr = np.sum(r * r, axis=1)
    # the residual left, formed (not ||r||^2 - x.b, which cancels where the field explains most)
    left = np.sum((r - t * (x[:, :k] @ basis.T) - x[:, k:] @ basis.T) ** 2, axis=1)
    # the texture's gain is 1 + B a: where the field would switch the texture off (a flat
    # frame, explained as "the object at gain 0" plus an offset), it explains nothing
    gain = 1.0 + x[:, :k] @ basis.mean(axis=0)
    left = np.where(gain >= MIN_GAIN, left, rr)
    return left[0] if one else left


class IlluminationField:
    """:func:`field_error` for one model: ``field(residual, C)`` with the states'
    appearance ``C`` (``(k,)`` or ``(K, k)``) giving their model textures."""

    def __init__(self, model):
        self.model = model
        self.basis = field_basis(model.texture_table.pixel_xy)
        self.products = basis_products(self.basis)

    def __call__(self, residual: np.ndarray, C: np.ndarray) -> np.ndarray:
        return field_error(residual, self.model.model_texture(C), self.basis, self.products)
