"""The backend contract (DESIGN 2.1): the per-shape work of a whole frame at once.

A backend samples textures of many shapes (``sample``) and scores many particles in one fused
pass (``score``: sample, normalise, synthesise the model texture, error ``E`` of eq. 4 and the
Lorentzian ``rho`` of eq. 16 of Hoffmann et al. 2007). The trackers never loop over particles.

The one out-of-image rule, shared by every backend: a sample position (x, y) is clamped to
``[0, W-1] x [0, H-1]`` (replicate border) and sampled bilinearly there; a position outside that
box, or not a number, is counted as *outside* (a NaN coordinate is sampled at 0). Photometric
normalisation standardises a texture over its ``m`` pixels; a texture whose standard deviation
is at most :data:`FLAT_TEXTURE_STD` (grey levels) normalises to all zeros.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

#: A texture whose standard deviation (grey levels, 0..255 scale) is at most this is flat.
FLAT_TEXTURE_STD = 1e-3


@dataclass(frozen=True)
class SampleResult:
    """Textures of ``N`` shapes: ``textures (N, m)`` raw grey levels, ``n_outside (N,) int32``."""

    textures: np.ndarray
    n_outside: np.ndarray


@dataclass(frozen=True)
class ScoreResult:
    """Per particle: ``E (N,)`` (eq. 4), ``rho (N,)`` (eq. 16), ``n_outside (N,) int32``."""

    E: np.ndarray
    rho: np.ndarray
    n_outside: np.ndarray


@dataclass(frozen=True)
class EdgeResult:
    """Per particle and point: ``dist (N, M) float32`` (steps to the nearest edge, ``length``
    where none) and ``found (N, M) bool``."""

    dist: np.ndarray
    found: np.ndarray


@dataclass(frozen=True)
class ModelTables:
    """What a backend needs of a model, in the layouts the kernels read.

    Attributes
    ----------
    pixel_vertices : ``(m, 3) int32``  vertex indices of each texture pixel's triangle.
    pixel_weights : ``(m, 3) float64``  its barycentric coordinates.
    mean_texture : ``(m,) float64``  ``g_bar`` in the standardised texture space.
    texture_basis : ``(m, k) float64``  ``Phi_g Phi_c,g`` (eq. 3), so ``g_model = g_bar + basis @ c``.
    n_points : int  landmarks per shape.
    """

    pixel_vertices: np.ndarray
    pixel_weights: np.ndarray
    mean_texture: np.ndarray
    texture_basis: np.ndarray
    n_points: int

    @property
    def n_pixels(self) -> int:
        return int(self.mean_texture.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.texture_basis.shape[1])


class Backend(ABC):
    """Compute backend: ``prepare`` once per model, ``upload`` once per frame."""

    name = "abstract"

    @abstractmethod
    def prepare(self, tables: ModelTables) -> None:
        """Take a model's constant tables (upload them once)."""

    @abstractmethod
    def upload(self, frame: np.ndarray):
        """Take one grey ``(rows, cols) float32`` frame; returns a handle for ``sample``/``score``."""

    @abstractmethod
    def sample(self, frame, shapes: np.ndarray) -> SampleResult:
        """Textures of ``(N, n, 2)`` shapes (x, y image pixels) on an uploaded frame."""

    @abstractmethod
    def score(self, frame, shapes: np.ndarray, c: np.ndarray, sigma_s: float) -> ScoreResult:
        """Fused per-particle score of ``(N, n, 2)`` shapes with appearance ``c (N, k)``."""

    @abstractmethod
    def upload_edges(self, edges: np.ndarray):
        """Take one binary edge map ``(rows, cols)`` (non-zero: edge); returns a handle."""

    @abstractmethod
    def edge_search(self, edges, points: np.ndarray, normals: np.ndarray, length: int) -> "EdgeResult":
        """For ``(N, M, 2)`` points and unit normals (x, y), the nearest edge along each normal,
        both ways, within ``length`` one-pixel steps."""


def standardise(textures: np.ndarray) -> np.ndarray:
    """Zero-mean, unit-variance textures over the last axis (population std); flat ones -> 0."""
    t = np.asarray(textures, dtype=np.float64)
    mu = t.mean(axis=-1, keepdims=True)
    d = t - mu
    sd = np.sqrt(np.mean(d * d, axis=-1, keepdims=True))
    flat = sd <= FLAT_TEXTURE_STD
    return np.where(flat, 0.0, d / np.where(flat, 1.0, sd))


def lorentzian(E: np.ndarray, sigma_s: float) -> np.ndarray:
    """Eq. 16: ``rho = log(1 + E / (2 sigma_s^2))``."""
    return np.log1p(np.asarray(E, dtype=np.float64) / (2.0 * float(sigma_s) ** 2))
