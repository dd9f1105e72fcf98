"""The texture pixels grouped by triangle, in the layout the runs kernels read (frozen records)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..base import ModelTables, WarpTables, group_by_triangle


#: Pixels per vector of the runs kernels, passed to every build as ``AAM_VEC`` (the kernels' lane macros spell out 8).
RUNS_VECTOR = 8


@dataclass(frozen=True)
class TriangleRuns:
    """The texture pixels grouped by triangle for the runs kernels (``aam_score_runs``,
    ``aam_sample_runs``), each group (run) padded to a multiple of the vector width.

    tri_vert ``(T, 3) int32``: each run's triangle; tri_run ``(T, 2) int32``: (first pixel,
    pixel count); run_ab ``(2, M) float32``: barycentric coordinates 1 and 2 of each run pixel;
    run_mean ``(M,)`` and run_basis ``(k, M)``: the model texture per run pixel (0 in padding;
    ``None`` for the runs of a warp alone); order ``(m,)``: the texture pixel of each run pixel
    that is not padding, in run order; run_dst ``(M,) int32``: the texture pixel of each run
    pixel (-1 in the padding), where the sample kernel stores it; run_uv ``(2, M) float32``: the
    illumination field's coordinates (u, v) of each run pixel (0 in padding; ``None`` where the
    tables have no ``field_coords``).
    """

    tri_vert: np.ndarray
    tri_run: np.ndarray
    run_ab: np.ndarray
    run_mean: np.ndarray | None
    run_basis: np.ndarray | None
    order: np.ndarray
    run_dst: np.ndarray
    run_uv: np.ndarray | None = None

    @property
    def n_run_pixels(self) -> int:
        return int(self.run_ab.shape[1])

    def run_model(self, vec: int = RUNS_VECTOR) -> np.ndarray:
        """``aam_score_runs``'s model table ``(M / vec, k + 1, vec) float32``: per vector of run
        pixels, the mean texture then the k basis columns, side by side (one stream in the
        kernel's loop where separate rows are k + 1)."""
        rows = np.concatenate([self.run_mean[None], self.run_basis], axis=0)  # (k + 1, M)
        return np.ascontiguousarray(rows.reshape(len(rows), -1, vec).transpose(1, 0, 2), dtype=np.float32)


    def run_columns(self, rows: np.ndarray, vec: int = RUNS_VECTOR) -> np.ndarray:
        """Per-pixel rows ``(P, m)`` (texture order) as a runs kernel reads them: ``(M / vec, P,
        vec) float32``, per vector of run pixels each row's values side by side, 0 in the
        padding (``aam_search_runs``' update matrix)."""
        rows = np.asarray(rows)
        out = np.zeros((len(rows), self.n_run_pixels), np.float32)
        pixels = self.run_dst >= 0
        out[:, pixels] = rows[:, self.run_dst[pixels]]
        return np.ascontiguousarray(out.reshape(len(rows), -1, vec).transpose(1, 0, 2))


def triangle_runs(tables: ModelTables | WarpTables, vec: int = RUNS_VECTOR) -> TriangleRuns:
    """Group a model's (or a warp's) texture pixels by triangle (see :class:`TriangleRuns`)."""
    vec = max(int(vec), 1)
    verts = np.asarray(tables.pixel_vertices, dtype=np.int64)
    wsum = np.asarray(tables.pixel_weights, dtype=np.float64).sum(axis=1)
    if not np.allclose(wsum, 1.0, atol=1e-6):
        # the kernel computes positions as v0 + w1 (v1 - v0) + w2 (v2 - v0)
        raise ValueError(f"barycentric weights must sum to 1 (worst: {wsum[np.argmax(np.abs(wsum - 1))]:.6g})")
    tris, order, counts = group_by_triangle(verts)
    padded = -(-counts // vec) * vec
    starts = np.concatenate([[0], np.cumsum(padded)[:-1]])
    M = int(padded.sum())
    dest = np.concatenate([starts[t] + np.arange(counts[t]) for t in range(len(tris))])
    run_dst = np.full(M, -1, np.int32)
    run_dst[dest] = order
    run_ab = np.zeros((2, M), np.float32)
    run_ab[:, dest] = np.asarray(tables.pixel_weights, dtype=np.float64)[order, 1:].T
    run_mean = run_basis = run_uv = None
    if isinstance(tables, ModelTables):
        run_mean = np.zeros(M, np.float32)
        run_mean[dest] = tables.mean_texture[order]
        run_basis = np.zeros((tables.n_modes, M), np.float32)
        run_basis[:, dest] = np.asarray(tables.texture_basis)[order].T
        if tables.field_coords is not None:
            run_uv = np.zeros((2, M), np.float32)
            run_uv[:, dest] = np.asarray(tables.field_coords, dtype=np.float64)[order].T
    return TriangleRuns(tris.astype(np.int32), np.stack([starts, counts], axis=1).astype(np.int32), run_ab, run_mean,
                        run_basis, order, run_dst, run_uv)


#: The most runs whose middle vector estimates a particle's mean and sd in ``aam_score_runs``
#: (its pass 1, a shift and scale that keep the float32 sums of a good fit small): sixteen
#: vectors where the texture has 128 or more, down to four for a small one, so that the estimate
#: costs at most an eighth of the pass over the texture. A pixel subset's pass (78 vectors of a
#: 68-point model at 1 in 8, 20 at its coarse level) spent 14 and 10 vectors on it with sixteen.
ESTIMATE_RUNS = 16


def estimate_runs(runs: TriangleRuns) -> int:
    """The runs of pass 1 of ``aam_score_runs`` for a table of ``runs``: :data:`ESTIMATE_RUNS`,
    but at most an eighth of its vectors (at least 4)."""
    vectors = runs.n_run_pixels // RUNS_VECTOR
    return int(min(ESTIMATE_RUNS, max(4, vectors // 8)))


def runs_sizes(runs: TriangleRuns) -> tuple:
    """The runs kernels' size arguments: ``(n_tris, run_vectors)``, the triangles with a run and
    the run pixels over :data:`RUNS_VECTOR`, as ``int32``."""
    return np.int32(len(runs.tri_vert)), np.int32(runs.n_run_pixels // RUNS_VECTOR)

