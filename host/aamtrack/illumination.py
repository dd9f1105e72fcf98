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

from .texture import FLAT_TEXTURE_STD

#: The least mean gain over the object a field may have (relative to the standardised
#: texture's): a shadow darkens, it does not erase. On bench/light.py's face-shadow the frames
#: a shadow edge crosses have 0.25-0.37 (the offset field carries much of the step, and the
#: standardisation divides by the step's spread), a flat frame 0; below it the field explains
#: nothing
MIN_GAIN = 0.1

#: Tikhonov regularisation of the 12 x 12 normal equations (relative to their trace): the
#: monomials are well conditioned on any mesh, this only guards a degenerate texture
RIDGE = 1e-9


#: The numbers per particle of the OpenCL field score's record (``aam_score_runs_field``,
#: passed to the kernels as ``AAM_FIELD_SUMS``): eq. 4's five sums, the mean and sd estimate's
#: sd, and two sums per monomial (:meth:`FieldMoments.error`)
FIELD_SUMS = 18


def field_coords(xy: np.ndarray) -> np.ndarray:
    """Reference-frame pixel coordinates ``xy (m, 2)`` (x, y) centred and scaled to [-1, 1]
    (each axis by its largest distance from the mean): the field's coordinates ``(m, 2)``
    float64, (u, v)."""
    xy = np.asarray(xy, dtype=np.float64)
    u = xy - xy.mean(axis=0)
    return u / np.maximum(np.abs(u).max(axis=0), 1e-9)


def monomials(uv: np.ndarray) -> np.ndarray:
    """The six quadratic monomials ``1, u, v, u^2, uv, v^2`` of field coordinates ``uv (m, 2)``
    (:func:`field_coords`): ``(m, 6)`` float64."""
    uv = np.asarray(uv, dtype=np.float64)
    u, v = uv[:, 0], uv[:, 1]
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)


def field_basis(xy: np.ndarray) -> np.ndarray:
    """The six quadratic monomials ``1, x, y, x^2, xy, y^2`` of reference-frame pixel
    coordinates ``xy (m, 2)`` (x, y), centred and scaled to [-1, 1]: ``(m, 6)`` float64."""
    return monomials(field_coords(xy))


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
    b = np.hstack([(r * t) @ basis, r @ basis])
    x = _solve(G, b)
    rr = np.sum(r * r, axis=1)
    # the residual left, formed (not ||r||^2 - x.b, which cancels where the field explains most)
    left = np.sum((r - t * (x[:, :k] @ basis.T) - x[:, k:] @ basis.T) ** 2, axis=1)
    # the texture's gain is 1 + B a: where the field would switch the texture off (a flat
    # frame, explained as "the object at gain 0" plus an offset), it explains nothing
    gain = 1.0 + x[:, :k] @ basis.mean(axis=0)
    left = np.where(gain >= MIN_GAIN, left, rr)
    return left[0] if one else left


def _solve(G: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The field coefficients ``x (K, 12)`` of normal equations ``G (K, 12, 12)``, ``b (K, 12)``
    (:data:`RIDGE`-regularised)."""
    G = G + RIDGE * np.trace(G, axis1=1, axis2=2)[:, None, None] * np.eye(G.shape[1])
    return np.linalg.solve(G, b[..., None])[..., 0]


class FieldMoments:
    """The field's normal equations for one texture model, from a field score's per-particle
    sums (:data:`FIELD_SUMS`, the OpenCL kernels' ``aam_score_*_field``): the same error as
    :func:`field_error` of the particles' residuals, without the residuals.

    The model texture ``t = g_bar + Phi c`` of ``k`` appearance parameters is linear in
    ``c~ = (1, c)``, so every sum of ``t`` or ``t^2`` times a product of monomials is a linear or
    quadratic form in ``c~`` whose coefficients are sums over the pixels, made here once (``T1
    (k+1, 36)``, ``T2 ((k+1)^2, 36)`` and ``T0 (36,)``); a kernel adds the two sums that need the
    image. ``mean_texture (m,)``, ``texture_basis (m, k)``: :class:`~aamtrack.backends.ModelTables`'
    (standardised texture space); ``coords (m, 2)`` the pixels' field coordinates
    (:func:`field_coords`). Float64 throughout."""

    def __init__(self, mean_texture: np.ndarray, texture_basis: np.ndarray, coords: np.ndarray):
        B = monomials(coords)  # (m, 6)
        M = np.vstack([np.asarray(mean_texture, np.float64)[None], np.asarray(texture_basis, np.float64).T])  # (k+1, m)
        outer = basis_products(B)  # (m, 36)
        self.n_pixels = int(B.shape[0])
        self.n_basis = int(B.shape[1])  # the monomials, 6
        self.T0 = outer.sum(axis=0)
        self.T1 = M @ outer
        # sum_j M_a M_b B_i B_l: one product of M's rows weighed by each of the 36 columns
        self.T2 = np.stack([(M * outer[:, p]) @ M.T for p in range(outer.shape[1])], axis=-1).reshape(len(M) ** 2, -1)
        self.basis_mean = B.mean(axis=0)

    def error(self, sums: np.ndarray, c: np.ndarray) -> np.ndarray:
        """The error left after each particle's least-squares field, as :func:`field_error`:
        ``sums (N, FIELD_SUMS)`` a field score's records, ``c (N, k)`` the particles' appearance.
        Returns ``(N,)`` float64."""
        S = np.asarray(sums, dtype=np.float64)
        c = np.asarray(c, dtype=np.float64)
        n, nb, m = len(S), self.n_basis, float(self.n_pixels)
        s_q, s_qq, s_m, s_mm, s_qm, se = S[:, :6].T
        Q1, Q2 = S[:, 6:6 + nb], S[:, 6 + nb:6 + 2 * nb]
        # the texture's exact moments and eq. 4's error from the kernel's sums (aam_finish_E_est,
        # in float64): g_norm = (h - delta) / sd, h = g - mean_est, q = se t - h
        delta = (se * s_m - s_q) / m
        var = (se * se * s_mm - 2 * se * s_qm + s_qq) / m - delta * delta
        sd = np.sqrt(np.maximum(var, 0.0))
        flat = ~(sd > FLAT_TEXTURE_STD)
        sd_ = np.where(flat, 1.0, sd)
        ratio = 1 - se / sd_
        rr = ratio * ratio * s_mm + 2 * ratio * (s_qm + delta * s_m) / sd_ + (s_qq + 2 * delta * s_q + m * delta * delta) / sd_**2
        rr = np.where(flat, s_mm, np.maximum(rr, 0.0))
        ct = np.hstack([np.ones((n, 1)), c])  # c~ = (1, c)
        lin = ct @ self.T1  # (N, 36): sum t B_i B_l
        quad = (ct[:, :, None] * ct[:, None, :]).reshape(n, -1) @ self.T2  # (N, 36): sum t^2 B_i B_l
        M1, M2 = lin[:, ::nb], quad[:, ::nb]  # sum t B_i, sum t^2 B_i (B_0 = 1)
        # r = g_norm - t = ((se - sd) t - q - delta) / sd; a flat texture's g_norm is 0, r = -t
        b1 = np.where(flat[:, None], -M1, ((se - sd_)[:, None] * M1 - Q1 - delta[:, None] * self.T0[::nb]) / sd_[:, None])
        bt = np.where(flat[:, None], -M2, ((se - sd_)[:, None] * M2 - Q2 - delta[:, None] * M1) / sd_[:, None])
        G = np.empty((n, 2 * nb, 2 * nb))
        G[:, :nb, :nb] = quad.reshape(n, nb, nb)
        G[:, :nb, nb:] = lin.reshape(n, nb, nb)
        G[:, nb:, :nb] = G[:, :nb, nb:].transpose(0, 2, 1)
        G[:, nb:, nb:] = self.T0.reshape(nb, nb)
        b = np.hstack([bt, b1])
        x = _solve(G, b)
        left = np.maximum(rr - np.sum(x * b, axis=1), 0.0)
        gain = 1.0 + x[:, :nb] @ self.basis_mean
        return np.where(gain >= MIN_GAIN, left, rr)


class IlluminationField:
    """:func:`field_error` for one model: ``field(residual, C)`` with the states'
    appearance ``C`` (``(k,)`` or ``(K, k)``) giving their model textures."""

    def __init__(self, model):
        self.model = model
        self.basis = field_basis(model.texture_table.pixel_xy)
        self.products = basis_products(self.basis)

    def __call__(self, residual: np.ndarray, C: np.ndarray) -> np.ndarray:
        return field_error(residual, self.model.model_texture(C), self.basis, self.products)
