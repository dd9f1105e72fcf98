"""A model on a device: made once per (model, backend), and what every consumer takes.

:class:`DeviceModel` holds every pyramid level's tables prepared on the backend (and, at their
first use, each level's pixel subsets for hierarchical scoring), the kernel variant decided when
it is made (by the rule, the tuning cache or a measurement; never changed afterwards), and the
reference error the trackers and the fit check read. The :class:`~aamtrack.fitting.Fitter`, the
:class:`~aamtrack.detection.Detector` and the trackers take one instead of preparing their own,
so a whole track prepares each table once. Compare menpofit, where
``aam.build_fitter_interfaces(sampling)`` makes one interface per scale and every algorithm is
given one (``menpofit/aam/fitter.py``).

Hierarchical scoring (:meth:`DeviceModel.hierarchical_score`, after the stratified pixel
subsets of :meth:`aamtrack.backends.ModelTables.subset`): every hypothesis is scored on about
one in ``step`` of the texture pixels, then the best of them again on every pixel
(:func:`rescore_rows`); the particle filter's cloud and the detector's grid both score this way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .backends import Backend, NumpyBackend, PreparedModel


@dataclass(frozen=True)
class SubsetScores:
    """Scores of ``N`` shapes on a pixel subset, scaled to the whole texture: ``E (N,)``
    float64 (the subset's ``E`` times ``ratio``, an estimate of the whole texture's), ``rho
    (N,)`` float64 (eq. 16 of that estimate: the subset scored with ``sigma_s`` over
    ``sqrt(ratio)``), ``n_outside (N,) int32`` the subset's samples off the image, and ``ratio``
    (texture pixels over subset pixels)."""

    E: np.ndarray
    rho: np.ndarray
    n_outside: np.ndarray
    ratio: float

    @property
    def whole_outside(self) -> np.ndarray:
        """``n_outside`` scaled to the whole texture, rounded: ``(N,) int32``."""
        return np.rint(self.ratio * np.asarray(self.n_outside)).astype(np.int32)


def rescore_rows(key: np.ndarray, fraction: float, limit: int = 0) -> np.ndarray:
    """The rows of hierarchical scoring's second pass: the ``ceil(fraction N)`` smallest of
    ``key (N,)`` (at least one; at most ``limit`` where ``limit > 0``), by a partition (a full
    sort of 10^5 particles costs more than their weights); every row where that is all of them."""
    n = len(key)
    k = max(1, int(np.ceil(fraction * n)))
    if limit > 0:
        k = min(k, int(limit))
    return np.argpartition(key, k - 1)[:k] if k < n else np.arange(n)


class DeviceModel:
    """``model`` (an :class:`~aamtrack.model.AppearanceModel`) prepared on ``backend`` (the
    NumPy reference where ``None``), with its coarser pyramid levels (:attr:`coarser`, each a
    DeviceModel sharing the backend and the variant). Made once and not changed afterwards: its
    variant (``variant`` as :meth:`aamtrack.backends.opencl.OpenCLBackend.decide_variant` gives
    it, else decided here for the finest level and kept for every level and subset), its prepared
    tables (:attr:`prepared`), each pixel subset prepared once at its first use (:meth:`subset`)."""

    def __init__(self, model, backend: Backend | None = None, *, variant=None):
        self.model = model
        self.backend: Backend = backend if backend is not None else NumpyBackend()
        if not isinstance(self.backend, Backend):
            raise TypeError(f"backend must be a Backend (aamtrack.backends.get_backend), got {type(backend).__name__}")
        tables = model.backend_tables()
        decide = getattr(self.backend, "decide_variant", None)
        #: the kernel variant of every level and subset (``None`` on a backend with one)
        self.variant = variant if variant is not None or decide is None else decide(tables)
        #: the finest level's prepared tables
        self.prepared: PreparedModel = self.backend.prepare(tables, variant=self.variant)
        #: the next coarser level, or ``None``
        self.coarser = (DeviceModel(model.coarser, self.backend, variant=self.variant)
                        if model.coarser is not None else None)
        #: eq. 4's ``E`` of small perturbations of the training images (:attr:`aamtrack.model.AppearanceModel.reference_error`)
        self.reference_error = model.reference_error
        self._subsets: dict = {}

    def __repr__(self):
        v = getattr(self.variant, "name", None)
        return (f"DeviceModel({self.model.n_points} points, {self.model.n_pixels} pixels, {self.model.n_modes} modes, "
                f"{len(self.levels)} levels, on {self.backend!r}" + (f", variant {v}" if v else "") + ")")

    @classmethod
    def of(cls, model, backend: Backend | None = None) -> "DeviceModel":
        """``model`` itself where it is a DeviceModel (on ``backend``, where one is given), else a
        new one of ``model`` on ``backend``."""
        if isinstance(model, DeviceModel):
            if backend is not None and backend is not model.backend:
                raise ValueError(f"this DeviceModel is on {model.backend!r}, not on {backend!r}")
            return model
        return cls(model, backend)

    @property
    def levels(self) -> list["DeviceModel"]:
        """The pyramid, finest (this one) first."""
        out, d = [], self
        while d is not None:
            out.append(d)
            d = d.coarser
        return out

    @property
    def n_pixels(self) -> int:
        return self.model.n_pixels

    def subset(self, step: int) -> tuple[PreparedModel, int]:
        """About one in ``step`` of the texture pixels (:meth:`aamtrack.backends.ModelTables.subset`)
        prepared: ``(handle, pixels)``, made at the first call for ``step`` and kept."""
        step = int(step)
        got = self._subsets.get(step)
        if got is None:
            tables, pixels = self.model.backend_tables().subset(step)
            got = self._subsets[step] = (self.backend.prepare(tables, variant=self.variant), len(pixels))
        return got

    # -- scoring -----------------------------------------------------------------------------
    def score(self, frame, shapes, c, sigma_s: float, robust_scale: float | None = None, field: bool = False):
        """:meth:`aamtrack.backends.Backend.score` on every pixel (``field``: with the error each
        particle's illumination field leaves, :attr:`~aamtrack.backends.ScoreResult.field_E`)."""
        return self.backend.score(self.prepared, frame, shapes, c, sigma_s, robust_scale, field=field)

    def subset_score(self, frame, shapes, c, sigma_s: float, robust_scale: float | None, step: int) -> SubsetScores:
        """Scores of ``(N, n, 2)`` shapes on one in ``step`` of the pixels (:meth:`subset`),
        scaled to the whole texture (:class:`SubsetScores`)."""
        handle, m_sub = self.subset(step)
        ratio = self.model.n_pixels / m_sub
        sub = self.backend.score(handle, frame, shapes, c, sigma_s / np.sqrt(ratio), robust_scale)
        return SubsetScores(ratio * np.asarray(sub.E, dtype=np.float64), np.asarray(sub.rho, dtype=np.float64),
                            np.asarray(sub.n_outside, np.int32), ratio)

    def hierarchical_score(self, frame, shapes, c, sigma_s: float, robust_scale: float | None, step: int,
                           fraction: float, limit: int = 0):
        """``E``, ``rho`` (float64) and ``n_outside`` (int32), each ``(N,)``, of ``(N, n, 2)``
        shapes: on one in ``step`` pixels scaled to the whole texture (:meth:`subset_score`),
        then the best ``fraction`` by that (:func:`rescore_rows`, at most ``limit``) on every
        pixel, whose exact scores replace the estimates. ``robust_scale``: the robust error's
        ``sigma_p`` (its ``E`` then), or ``None`` for eq. 4's."""
        sub = self.subset_score(frame, shapes, c, sigma_s, robust_scale, step)
        E, rho, n_outside = sub.E, sub.rho, sub.whole_outside
        best = rescore_rows(np.where(np.isfinite(rho), rho, np.inf), fraction, limit)
        # np.take: a row gather 1.5-8x as fast as fancy indexing of these short rows
        full = self.score(frame, np.take(shapes, best, axis=0), np.take(c, best, axis=0), sigma_s, robust_scale)
        E[best] = full.E
        rho[best] = full.rho
        n_outside[best] = full.n_outside
        return E, rho, n_outside
