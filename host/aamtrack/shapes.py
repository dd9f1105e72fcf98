"""Point sets, similarity poses and generalised Procrustes analysis.

Points are ``(n, 2)`` arrays of (x, y) pixel coordinates. A shape *vector* stacks them as
``[x1..xn, y1..yn]`` (Cootes et al. 1998). A pose ``p = (a, b, tx, ty)`` (Cootes' similarity parameters,
``a = s cos(theta) - 1``, ``b = s sin(theta)``) maps the model's reference frame to the image::

    x' = (1 + a) x - b y + tx
    y' = b x + (1 + a) y + ty

References
----------
Cootes, Edwards, Taylor, "Active Appearance Models", ECCV 1998 / PAMI 2001.
Gower, "Generalized Procrustes analysis", Psychometrika 40, 1975.
"""

from __future__ import annotations

import numpy as np


def to_vector(points: np.ndarray) -> np.ndarray:
    """``(..., n, 2)`` points -> ``(..., 2n)`` vectors ``[x1..xn, y1..yn]``."""
    points = np.asarray(points)
    return np.concatenate([points[..., 0], points[..., 1]], axis=-1)


def to_points(vector: np.ndarray) -> np.ndarray:
    """``(..., 2n)`` vectors ``[x1..xn, y1..yn]`` -> ``(..., n, 2)`` points."""
    vector = np.asarray(vector)
    n = vector.shape[-1] // 2
    return np.stack([vector[..., :n], vector[..., n:]], axis=-1)


def apply_pose(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map reference-frame points ``(..., n, 2)`` into the image by poses ``(..., 4)``.

    Leading dimensions broadcast, so ``(N, 4)`` poses and ``(N, n, 2)`` shapes give ``(N, n, 2)``.
    """
    pose = np.asarray(pose, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    # one matrix product per pose: [x y] @ [[1 + a, b], [-b, 1 + a]] + [tx, ty] (a search maps
    # a few shapes at a time, where the cost is the number of NumPy calls, not their size)
    A = np.empty(pose.shape[:-1] + (2, 2))
    A[..., 0, 0] = A[..., 1, 1] = 1 + pose[..., 0]
    A[..., 0, 1] = pose[..., 1]
    A[..., 1, 0] = -pose[..., 1]
    out = points @ A
    out += pose[..., None, 2:]
    return out


def compose_poses(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """Pose of ``T_outer o T_inner`` (apply ``inner`` first); both ``(..., 4)``, broadcasting."""
    outer = np.asarray(outer, dtype=np.float64)
    inner = np.asarray(inner, dtype=np.float64)
    s1, b1 = 1 + outer[..., 0], outer[..., 1]
    s2, b2 = 1 + inner[..., 0], inner[..., 1]
    out = np.empty(np.broadcast_shapes(outer.shape, inner.shape))
    out[..., 0] = s1 * s2 - b1 * b2 - 1
    out[..., 1] = b1 * s2 + s1 * b2
    out[..., 2] = s1 * inner[..., 2] - b1 * inner[..., 3] + outer[..., 2]
    out[..., 3] = b1 * inner[..., 2] + s1 * inner[..., 3] + outer[..., 3]
    return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Pose of ``T^-1`` for ``(..., 4)`` poses (scale must be non-zero)."""
    pose = np.asarray(pose, dtype=np.float64)
    s = 1 + pose[..., 0]
    b = pose[..., 1]
    d = s * s + b * b
    si, bi = s / d, -b / d
    tx = -(si * pose[..., 2] - bi * pose[..., 3])
    ty = -(bi * pose[..., 2] + si * pose[..., 3])
    return np.stack([si - 1, bi, tx, ty], axis=-1)


def pose_from_similarity(scale: float, angle: float, tx: float, ty: float) -> np.ndarray:
    """Pose from a scale factor, a rotation (radians, counter-clockwise in (x, y)) and a translation."""
    return np.array([scale * np.cos(angle) - 1, scale * np.sin(angle), tx, ty])


def pose_scale(pose: np.ndarray) -> np.ndarray:
    """Scale factor of ``(..., 4)`` poses (:func:`pose_scale_angle`'s first, without the angle)."""
    pose = np.asarray(pose, dtype=np.float64)
    return np.hypot(1 + pose[..., 0], pose[..., 1])


def pose_scale_angle(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale factor (:func:`pose_scale`) and rotation angle (radians) of ``(..., 4)`` poses."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose_scale(pose), np.arctan2(pose[..., 1], 1 + pose[..., 0])


def fit_pose(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares pose mapping ``source`` points ``(n, 2)`` onto ``target`` points ``(n, 2)``."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - cs, target - ct
    den = np.sum(xs * xs)
    if den <= 0:
        raise ValueError("cannot fit a pose to a source shape whose points all coincide")
    sa = np.sum(xs * xt) / den  # s cos(theta)
    sb = np.sum(xs[:, 0] * xt[:, 1] - xs[:, 1] * xt[:, 0]) / den  # s sin(theta)
    tx = ct[0] - (sa * cs[0] - sb * cs[1])
    ty = ct[1] - (sb * cs[0] + sa * cs[1])
    return np.array([sa - 1, sb, tx, ty])


def shape_size(points: np.ndarray) -> np.ndarray:
    """Object size: square root of the (x, y) bounding-box area of ``(..., n, 2)`` points (pixels)."""
    points = np.asarray(points, dtype=np.float64)
    ext = points.max(axis=-2) - points.min(axis=-2)
    return np.sqrt(np.maximum(ext[..., 0] * ext[..., 1], 0.0))


def normalised_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """RMS point error over the square root of the ground-truth bounding-box area.

    ``estimate`` and ``truth`` are ``(..., n, 2)``; the result has the leading shape. NaN where the
    estimate is missing (NaN).
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    rms = np.sqrt(np.mean(np.sum((estimate - truth) ** 2, axis=-1), axis=-1))
    return rms / shape_size(truth)


def generalised_procrustes(shapes: np.ndarray, max_iter: int = 100, tol: float = 1e-12):
    """Align shapes to their mean by similarity transforms (generalised Procrustes analysis).

    Parameters
    ----------
    shapes : ``(l, n, 2)`` float
        Landmarks (x, y) of ``l`` images, in pixels.

    Returns
    -------
    aligned : ``(l, n, 2)`` float64
        The shapes in a unit frame: centred at the origin, the mean of unit Frobenius norm.
    mean : ``(n, 2)`` float64
        Their mean, of unit Frobenius norm, rotated so that the mean rotation from it to the
        input shapes is zero (the frame is as upright as the images).
    poses : ``(l, 4)`` float64
        Pose of each image: ``apply_pose(poses[i], aligned[i]) == shapes[i]`` exactly.
    """
    shapes = np.asarray(shapes, dtype=np.float64)
    centred = shapes - shapes.mean(axis=1, keepdims=True)
    norms = np.sqrt(np.sum(centred**2, axis=(1, 2)))
    if np.any(norms <= 0):
        raise ValueError("a shape whose points all coincide cannot be aligned")
    unit = centred / norms[:, None, None]
    mean = unit[0].copy()
    aligned = unit.copy()
    for _ in range(max_iter):
        for i in range(len(unit)):
            aligned[i] = apply_pose(fit_pose(unit[i], mean), unit[i])
        new_mean = aligned.mean(axis=0)
        new_mean /= np.sqrt(np.sum(new_mean**2))
        new_mean = apply_pose(fit_pose(new_mean, mean), new_mean)
        new_mean /= np.sqrt(np.sum(new_mean**2))
        done = np.sum((new_mean - mean) ** 2) < tol
        mean = new_mean
        if done:
            break
    # Fix the gauge: rotate the frame so the mean rotation from the mean to the inputs is zero.
    angles = np.array([pose_scale_angle(fit_pose(mean, s))[1] for s in shapes])
    turn = np.arctan2(np.mean(np.sin(angles)), np.mean(np.cos(angles)))
    rot = pose_from_similarity(1.0, turn, 0.0, 0.0)
    mean = apply_pose(rot, mean)
    aligned = np.stack([apply_pose(fit_pose(u, mean), u) for u in unit])
    poses = np.stack([fit_pose(aligned[i], shapes[i]) for i in range(len(shapes))])
    return aligned, mean, poses
