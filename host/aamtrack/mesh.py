"""The reference frame: a triangulation of the mean shape and the texture-pixel table.

Every texture pixel ``j`` (an integer (x, y) position of the reference frame inside the mesh) has
a fixed triangle ``t_j`` and fixed barycentric coordinates ``w_j``, so that for any shape its
image position is ``sum_k w_jk * shape[triangles[t_j, k]]`` (the piecewise-affine warp).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import InputError


def delaunay(points: np.ndarray) -> np.ndarray:
    """Delaunay triangles ``(T, 3) int32`` (vertex indices, counter-clockwise) of ``(n, 2)`` points."""
    points = np.asarray(points, dtype=np.float64)
    lo = points.min(axis=0) - 10.0
    hi = points.max(axis=0) + 10.0
    subdiv = cv2.Subdiv2D((float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])))
    for x, y in points:
        subdiv.insert((float(x), float(y)))
    tris = []
    for t in subdiv.getTriangleList().reshape(-1, 3, 2):
        idx = []
        for v in t:
            d = np.sum((points - v) ** 2, axis=1)
            k = int(np.argmin(d))
            if d[k] > 1e-6:
                break
            idx.append(k)
        if len(idx) == 3 and len(set(idx)) == 3:
            tris.append(idx)
    tris = np.array(sorted({tuple(sorted(t)) for t in tris}), dtype=np.int32).reshape(-1, 3)
    return orient_counter_clockwise(points, tris)


def orient_counter_clockwise(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``triangles (T, 3)`` with each one's vertices reordered, where needed, so that its signed
    area over ``(n, 2)`` (x, y) points is positive (zero-area triangles are left as they are)."""
    tris = np.array(triangles, dtype=np.int32).reshape(-1, 3)
    flip = triangle_areas(points, tris) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return tris


def check_triangles(triangles, n_points: int, name: str = "triangles") -> np.ndarray:
    """``triangles`` as ``(T, 3) int32`` 0-based vertex indices, each in ``0..n_points-1`` and
    three distinct per triangle; :class:`InputError` naming ``name`` otherwise."""
    try:
        t = np.asarray(triangles, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name}: not a table of vertex indices") from None
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise InputError(f"{name} must have shape (T, 3) with T >= 1, got {t.shape}")
    if not np.all(np.isfinite(t)) or not np.all(t == np.round(t)):
        raise InputError(f"{name}: vertex indices must be whole numbers")
    t = t.astype(np.int64)
    bad = np.flatnonzero(np.any((t < 0) | (t >= n_points), axis=1))
    if bad.size:
        raise InputError(f"{name}: triangle {int(bad[0])} names vertex {t[bad[0]].tolist()} outside 0..{n_points - 1}")
    rep = np.flatnonzero((t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2]))
    if rep.size:
        raise InputError(f"{name}: triangle {int(rep[0])} ({t[rep[0]].tolist()}) names a vertex twice")
    return t.astype(np.int32)


def triangle_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Signed areas ``(T,)`` of ``triangles`` over ``(n, 2)`` points (positive when counter-clockwise)."""
    p = np.asarray(points, dtype=np.float64)[triangles]
    return 0.5 * ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1]))


#: A triangle whose area is below this fraction of the mesh's largest is degenerate: numerically
#: zero, so that its barycentric coordinates cannot be solved for. A thin sliver above it is
#: fine: it holds few texture pixels or none, and the warp samples it like any other.
DEGENERATE_AREA_FRACTION = 1e-9


def degenerate_triangles(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Indices ``(d,) int`` of the triangles whose area over ``(n, 2)`` points is below
    :data:`DEGENERATE_AREA_FRACTION` of the largest (all of them when every area is zero)."""
    areas = np.abs(triangle_areas(points, triangles))
    largest = areas.max(initial=0.0)
    return np.flatnonzero(areas < DEGENERATE_AREA_FRACTION * largest) if largest > 0 else np.arange(len(areas))


def warp_positions(shapes: np.ndarray, pixel_vertices: np.ndarray, pixel_weights: np.ndarray) -> np.ndarray:
    """The piecewise-affine warp: image positions ``(N, m, 2)`` (x, y) of every texture pixel
    for shapes ``(N, n, 2)`` (x, y), with each pixel's triangle vertices ``(m, 3) int`` and
    barycentric coordinates ``(m, 3)``. Computed in the shapes' floating dtype (float64 for
    integer input)."""
    shapes = np.asarray(shapes)
    if not np.issubdtype(shapes.dtype, np.floating):
        shapes = shapes.astype(np.float64)
    w = np.asarray(pixel_weights, dtype=shapes.dtype)
    return np.einsum("nmkd,mk->nmd", shapes[:, pixel_vertices, :], w)


def outline_crossing(points: np.ndarray, outline) -> tuple[int, int, int, int] | None:
    """Where the closed polygon through ``points (n, 2)`` at the ``outline`` indices, in order,
    crosses itself: the landmark indices ``(a, b, c, d)`` of the first two of its edges ``a-b``
    and ``c-d`` that cross or touch, or ``None`` where it is a simple polygon (edges that share
    a corner do not count)."""
    idx = list(outline)
    p = np.asarray(points, dtype=np.float64)[idx]
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)  # edge i runs from a[i] to b[i]

    def orient(u, v, w):
        return np.sign((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))

    def on_segment(u, v, w):  # w, collinear with u-v, within its box
        return np.all((np.minimum(u, v) <= w) & (w <= np.maximum(u, v)), axis=-1)

    for i in range(n - 2):
        js = np.arange(i + 2, n if i > 0 else n - 1)  # not the edges beside edge i
        if js.size == 0:
            continue
        ai, bi, aj, bj = a[i], b[i], a[js], b[js]
        o1, o2, o3, o4 = orient(ai, bi, aj), orient(ai, bi, bj), orient(aj, bj, ai), orient(aj, bj, bi)
        hit = (o1 * o2 < 0) & (o3 * o4 < 0)
        hit |= ((o1 == 0) & on_segment(ai, bi, aj)) | ((o2 == 0) & on_segment(ai, bi, bj))
        hit |= ((o3 == 0) & on_segment(aj, bj, ai)) | ((o4 == 0) & on_segment(aj, bj, bi))
        if hit.any():
            j = int(js[np.argmax(hit)])
            return idx[i], idx[(i + 1) % n], idx[j], idx[(j + 1) % n]
    return None


def drop_outside(points: np.ndarray, triangles: np.ndarray, outline: np.ndarray) -> np.ndarray:
    """Keep the triangles whose centroid lies inside the closed polygon through ``outline`` indices."""
    poly = np.asarray(points, dtype=np.float32)[outline].reshape(-1, 1, 2)
    cent = np.asarray(points, dtype=np.float64)[triangles].mean(axis=1)
    keep = [cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in cent]
    return triangles[np.array(keep, dtype=bool)]


@dataclass(frozen=True)
class TextureTable:
    """Which reference-frame pixels form the texture and how each follows the mesh.

    Attributes
    ----------
    triangles : ``(T, 3) int32``
        Vertex indices of each triangle.
    pixel_triangle : ``(m,) int32``
        Triangle of each texture pixel.
    pixel_vertices : ``(m, 3) int32``
        The three vertex indices of each pixel's triangle (``triangles[pixel_triangle]``).
    pixel_weights : ``(m, 3) float64``
        Barycentric coordinates of each pixel in its triangle (they sum to 1).
    pixel_xy : ``(m, 2) int32``
        The pixel's (x, y) position in the texture image (0-based, column then row).
    image_size : ``(width, height)``
        Size of the texture image that ``pixel_xy`` indexes.
    """

    triangles: np.ndarray
    pixel_triangle: np.ndarray
    pixel_vertices: np.ndarray
    pixel_weights: np.ndarray
    pixel_xy: np.ndarray
    image_size: tuple[int, int]

    @property
    def n_pixels(self) -> int:
        return int(self.pixel_triangle.shape[0])

    def positions(self, shapes: np.ndarray) -> np.ndarray:
        """Warp every texture pixel through ``(N, n, 2)`` shapes: ``(N, m, 2)`` (x, y) float64."""
        return warp_positions(np.asarray(shapes, dtype=np.float64), self.pixel_vertices, self.pixel_weights)

    def to_image(self, texture: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Paint a texture vector ``(m,)`` into its ``(height, width)`` texture image."""
        w, h = self.image_size
        img = np.full((h, w), fill, dtype=np.float64)
        img[self.pixel_xy[:, 1], self.pixel_xy[:, 0]] = texture
        return img


def build_texture_table(ref_points: np.ndarray, triangles: np.ndarray) -> TextureTable:
    """Rasterise the reference shape ``(n, 2)`` (pixels) over ``triangles``.

    A pixel centre on an edge shared by two triangles goes to the first of them; barycentric
    coordinates are computed in float64. A degenerate triangle (:func:`degenerate_triangles`:
    no area, as where landmarks coincide) holds no pixel and costs nothing; only a mesh that is
    degenerate everywhere is an :class:`InputError`.
    """
    ref = np.asarray(ref_points, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int32).reshape(-1, 3)
    bad = degenerate_triangles(ref, triangles)
    if bad.size == len(triangles):
        raise InputError("every triangle of the mean shape is degenerate (no area): check for collinear landmarks")
    skip = np.zeros(len(triangles), bool)
    skip[bad] = True
    lo = np.floor(ref.min(axis=0)).astype(int)
    hi = np.ceil(ref.max(axis=0)).astype(int)
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    owner = np.full(len(grid), -1, dtype=np.int64)
    weights = np.zeros((len(grid), 3))
    eps = 1e-9
    for t, (i, j, k) in enumerate(triangles):
        if skip[t]:
            continue
        a, b, c = ref[i], ref[j], ref[k]
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        uv = np.linalg.solve(m, (grid - a).T).T
        w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)
        inside = np.all(w >= -eps, axis=1) & (owner < 0)
        owner[inside] = t
        weights[inside] = w[inside]
    sel = owner >= 0
    if not np.any(sel):
        raise InputError("the reference frame contains no texture pixel: the texture scale is too small")
    pix = (grid[sel] - lo).astype(np.int32)
    tri_of = owner[sel].astype(np.int32)
    return TextureTable(
        triangles=np.ascontiguousarray(triangles, dtype=np.int32),
        pixel_triangle=tri_of,
        pixel_vertices=np.ascontiguousarray(triangles[tri_of], dtype=np.int32),
        pixel_weights=np.clip(weights[sel], 0.0, 1.0) / np.clip(weights[sel], 0.0, 1.0).sum(axis=1, keepdims=True),
        pixel_xy=pix,
        image_size=(int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)),
    )
