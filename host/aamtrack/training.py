"""Building an appearance model and its update matrices from images and landmarks.

Steps (Cootes, Edwards, Taylor 1998; Hoffmann et al. 2007, section 2): generalised Procrustes
alignment with each image's pose; shape PCA; the reference frame (the mean shape at the texture
scale, Delaunay-triangulated or as given, triangles outside a closed outline dropped) and its
texture-pixel table; sampling and photometric normalisation of
every training texture; texture PCA; the combined PCA with shape weight ``r``; and the linear
updates ``R_p``, ``R_c`` (eqs. 5, 6) regressed on known perturbations.

Perturbations (documented ranges, relative to the object's size): each sample displaces every
parameter at once, each by ``U(-1, 1) * range * u`` with one ``u ~ U(0.1, 1)`` per sample so that
small and large displacements are both present. Ranges: translation 15% of the object size on
each axis, scale 15%, rotation 15 degrees, each appearance parameter 1 training standard
deviation. That covers the search's 10%/10%/10 degree starts and a particle filter's spread.
The regression is ridge regression in its dual form, its penalty chosen by leave-one-image-out
cross-validation, so held-out images, not the fitted perturbations, decide it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from . import edgemap, pyramid
from . import shapes as sh
from .backends import Backend, NumpyBackend, WarpTables
from .checks import as_frame, as_points, check_memory
from .errors import InputError
from .mesh import (build_texture_table, check_triangles, delaunay, drop_outside, orient_counter_clockwise,
                   outline_crossing)
from .model import AppearanceModel, ContourSpec
from .options import COUNT, FRACTION, NON_NEGATIVE, POSITIVE, SEED, check_fields, option
from .texture import standardise

log = logging.getLogger(__name__)

MIN_TRAINING_IMAGES = 3


@dataclass(frozen=True)
class TrainingOptions:
    """Training options; each field's help says what it is, values are checked when made.

    ``texture_scale``: the reference frame's scale relative to the mean object size in the
    training images (1.0 = the same pixel density); ``None`` picks 1.0, capped so that the
    texture has at most ``max_texture_pixels``. The perturbation ranges are relative to the
    object's size (see the module docstring).
    """

    variance: float = option(0.98, "fraction of variance kept by each PCA (shape, texture, combined)", FRACTION)
    n_shape_modes: int | None = option(None, "shape modes (instead of choosing them by variance)", COUNT, flag="--shape-modes",
                                       default_text="by variance")
    n_texture_modes: int | None = option(None, "texture modes (instead of choosing them by variance)", COUNT, flag="--texture-modes",
                                         default_text="by variance")
    n_modes: int | None = option(None, "combined modes (instead of choosing them by variance)", COUNT, flag="--modes",
                                 default_text="by variance")
    texture_scale: float | None = option(None, "texture resolution relative to the training images", POSITIVE,
                                         default_text="1, capped at max_texture_pixels")
    max_texture_pixels: int = option(5000, "cap of the default texture scale, pixels", COUNT)
    n_perturbations: int = option(1500, "regression samples for the update matrices", COUNT, flag="--perturbations")
    translation_range: float = option(0.15, "perturbation range of the translation, fraction of the object size",
                                      NON_NEGATIVE)
    scale_range: float = option(0.15, "perturbation range of the scale, relative", NON_NEGATIVE)
    rotation_range_deg: float = option(15.0, "perturbation range of the rotation, degrees", NON_NEGATIVE,
                                       flag="--rotation-range")
    appearance_range_sd: float = option(1.0, "perturbation range of each appearance parameter, training stds",
                                        NON_NEGATIVE, flag="--appearance-range")
    n_levels: int = option(2, "levels of the coarse-to-fine pyramid, each coarser one at half the resolution, with "
                           "wider perturbation ranges and a quarter of the texture pixels (1: a single level)", COUNT,
                           flag="--levels")
    seed: int = option(0, "seed of the perturbation draws", SEED)

    def __post_init__(self):
        check_fields(self)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def pca(data: np.ndarray, variance: float, n_modes: int | None = None, centre: bool = True):
    """PCA of ``data (l, d)``: returns ``mean (d,)``, ``modes (d, k)`` (orthonormal), ``variances (k,)``.

    Keeps the fewest modes whose variance reaches ``variance`` of the total (or ``n_modes``);
    modes of (numerically) zero variance are never kept.
    """
    mean = data.mean(axis=0) if centre else np.zeros(data.shape[1])
    x = data - mean
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    var = s**2 / max(len(data) - 1, 1)
    total = var.sum()
    nonzero = int(np.sum(var > 1e-12 * max(total, 1e-300)))
    if n_modes is not None:
        k = min(int(n_modes), nonzero)
    else:
        k = int(np.searchsorted(np.cumsum(var) / total, variance - 1e-12) + 1) if total > 0 else 0
        k = min(k, nonzero)
    k = max(k, 1)
    return mean, vt[:k].T.copy(), var[:k].copy()


def _check_training_set(images, landmarks, names):
    if len(images) != len(landmarks):
        raise InputError(f"{len(images)} images but {len(landmarks)} landmark sets")
    if len(images) < MIN_TRAINING_IMAGES:
        raise InputError(f"training needs at least {MIN_TRAINING_IMAGES} annotated images, got {len(images)}")
    frames, pts = [], []
    n = None
    for img, lm, name in zip(images, landmarks, names):
        f = as_frame(img, name=name)
        p = as_points(lm, name=f"landmarks of {name}")
        if n is None:
            n = p.shape[0]
        elif p.shape[0] != n:
            raise InputError(f"{name}: {p.shape[0]} landmarks, but {names[0]} has {n}; every training image needs the same points")
        if n < 3:
            raise InputError(f"{name}: a model needs at least 3 landmarks, got {n}")
        h, w = f.shape
        off = np.flatnonzero((p[:, 0] < 0) | (p[:, 0] > w - 1) | (p[:, 1] < 0) | (p[:, 1] > h - 1))
        if off.size:
            raise InputError(f"{name}: landmark(s) {off.tolist()} lie outside the {w} x {h} image")
        # Landmarks that coincide (a closed mouth's inner lips) or lie on a line (a straight jaw)
        # are normal: a triangle that collapses in one image samples that image along a line.
        # Only a shape with no extent in two dimensions places no model.
        centred = p - p.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[1] < 1e-6 * max(sv[0], 1e-12):
            raise InputError(f"{name}: the landmarks are collinear")
        frames.append(f)
        pts.append(p)
    return frames, np.stack(pts)


def _ridge_dual_cv(A: np.ndarray, X: np.ndarray, groups: np.ndarray, grid=(1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)):
    """Ridge regression ``X ~ A R^T`` (``A (M, m)``, ``X (M, K)``); penalty by leave-one-group-out CV
    over ``grid`` (relative to the mean of ``diag(A A^T)``; a one-value grid is used as it is).

    Returns ``R (K, m)`` and the chosen relative penalty.
    """
    xs = X.std(axis=0) + 1e-12
    G = A @ A.T
    scale = np.trace(G) / len(G)
    best = grid[0]
    uniq = np.unique(groups)
    if len(uniq) >= 2 and len(grid) > 1:
        errs = np.zeros(len(grid))
        for gval in uniq:
            tr, va = groups != gval, groups == gval
            d, v = np.linalg.eigh(G[np.ix_(tr, tr)])
            vx = v.T @ X[tr]
            cross = G[np.ix_(va, tr)] @ v
            for gi, lam in enumerate(grid):
                pred = cross @ (vx / (d + lam * scale)[:, None])
                errs[gi] += np.sum(((pred - X[va]) / xs) ** 2)
        gi = int(np.argmin(errs))
        best = grid[gi]
    coef = np.linalg.solve(G + best * scale * np.eye(len(G)), X)  # (M, K)
    return coef.T @ A, best


def train(images, landmarks, options: TrainingOptions | None = None, contour: str | ContourSpec | None = None,
          names: list[str] | None = None, progress=None, backend: Backend | None = None,
          triangles: np.ndarray | None = None) -> AppearanceModel:
    """Train an appearance model, with ``options.n_levels`` pyramid levels (``model.coarser``:
    the next coarser level's model, trained on the images at half the resolution with the
    perturbation ranges of :mod:`aamtrack.pyramid`; fewer where the object gets too small).

    Parameters
    ----------
    images : sequence of ``(rows, cols)`` grey or ``(rows, cols, 3)`` BGR images.
    landmarks : sequence of ``(n, 2)`` (x, y) 0-based pixel landmarks, one per image.
    options : :class:`TrainingOptions`.
    contour : outline spec (``"0-13:closed"``) or :class:`ContourSpec`; default all points, closed
        (68 points: the iBUG jaw, :data:`aamtrack.model.IBUG68_OUTLINE`). A closed outline that
        crosses itself on the mean shape is an :class:`~aamtrack.errors.InputError`.
    names : names of the images for error messages.
    progress : optional callable ``progress(done, total)`` for the perturbation stage.
    backend : the backend that samples the training textures (default: the NumPy reference,
        so that a model does not depend on the device it was trained on).
    triangles : ``(T, 3)`` 0-based landmark indices of a given triangulation, used as it is
        (oriented on the mean shape); default: the Delaunay triangulation of the mean shape,
        less the triangles outside a closed outline.
    """
    opt = options or TrainingOptions()
    names = names or [f"image {i}" for i in range(len(images))]
    frames, pts = _check_training_set(images, landmarks, names)
    n = pts.shape[1]
    spec = contour if isinstance(contour, ContourSpec) else ContourSpec.parse(contour, n)
    if max(spec.indices) >= n:
        raise InputError(f"contour names point {max(spec.indices)} but the landmarks have {n} points")
    given = None if triangles is None else check_triangles(triangles, n)
    backend = backend or NumpyBackend()
    model = _train_level(frames, pts, opt, spec, given, backend, progress)
    # the side of the contour the grey levels rise to, per contour landmark: the contour
    # tracker's oriented edges match it (aamtrack.edgemap.contour_polarity)
    model.stats["contour_polarity"] = edgemap.contour_polarity(frames, pts, spec.indices, spec.closed).tolist()
    finer = model
    for level in range(1, opt.n_levels):
        frames = [pyramid.downsample(f) for f in frames]
        pts = pyramid.to_coarser(pts)
        if float(np.mean(sh.shape_size(pts))) < pyramid.MIN_LEVEL_OBJECT_SIZE:
            log.info("pyramid: %d level(s); the object is under %g pixels at level %d", level, pyramid.MIN_LEVEL_OBJECT_SIZE, level)
            break
        f_t, f_sr = pyramid.COARSER_TRANSLATION_RANGE ** level, pyramid.COARSER_SCALE_ROTATION_RANGE ** level
        lo = replace(opt, n_levels=1, texture_scale=None, max_texture_pixels=max(16, opt.max_texture_pixels // 4 ** level),
                     translation_range=opt.translation_range * f_t, scale_range=opt.scale_range * f_sr,
                     rotation_range_deg=opt.rotation_range_deg * f_sr)
        # the coarser level takes the finest's cross-validated ridge penalty (it is relative, and
        # cross-validation is half of a level's training time)
        finer.coarser = _train_level(frames, pts, lo, spec, given, backend, None, ridge=model.stats["ridge_penalty"])
        finer = finer.coarser
    return model


def _train_level(frames, pts, opt: TrainingOptions, spec: ContourSpec, given, backend: Backend, progress,
                 ridge: float | None = None) -> AppearanceModel:
    """One level: the model of ``frames`` (grey float32) and their landmarks ``pts (l, n, 2)``;
    ``ridge``: the relative ridge penalty, instead of choosing it by cross-validation."""
    n = pts.shape[1]

    aligned, mean_unit, poses_unit = sh.generalised_procrustes(pts)
    unit_size = float(sh.shape_size(mean_unit))
    mean_size = float(np.mean(sh.shape_size(pts)))

    def reference(scale):
        mean_shape = aligned.mean(axis=0) * scale
        if given is not None:
            tris = orient_counter_clockwise(mean_shape, given)
        else:
            tris = delaunay(mean_shape)
            if spec.closed:
                crossing = outline_crossing(mean_shape, spec.indices)
                if crossing is not None:
                    a, b, c, d = crossing
                    raise InputError(f"the closed outline {spec} crosses itself on the mean training shape (its "
                                     f"edges {a}-{b} and {c}-{d}): name the outline's landmarks in order around the "
                                     "object with --contour / contour= (\"0-13:closed\"; an iBUG face's jaw: "
                                     "\"0-16:open\")")
                tris = drop_outside(mean_shape, tris, np.array(spec.indices))
        if len(tris) == 0:
            raise InputError("the outline leaves no triangle of the mesh: check the landmark order and the contour spec")
        return mean_shape, tris, build_texture_table(mean_shape, tris)

    if opt.texture_scale is not None:
        scale = opt.texture_scale * mean_size / unit_size
        mean_shape, tris, table = reference(scale)
    else:
        scale = mean_size / unit_size
        mean_shape, tris, table = reference(scale)
        if table.n_pixels > opt.max_texture_pixels:
            scale *= np.sqrt(opt.max_texture_pixels / table.n_pixels)
            mean_shape, tris, table = reference(scale)

    ref_shapes = aligned * scale  # (l, n, 2) reference frame
    to_unit = np.array([1.0 / scale - 1.0, 0.0, 0.0, 0.0])
    poses = sh.compose_poses(poses_unit, to_unit)  # reference frame -> image

    shape_vecs = sh.to_vector(ref_shapes)
    s_mean, s_modes, s_var = pca(shape_vecs, opt.variance, opt.n_shape_modes)
    # Keep the mean of the aligned shapes as the model's mean shape (it is the triangulated one).
    mean_shape = sh.to_points(s_mean)

    warp = backend.prepare_warp(WarpTables(table.pixel_vertices, table.pixel_weights, n))
    textures = np.stack([backend.sample(warp, f, p[None]).textures[0] for f, p in zip(frames, pts)])
    g_std = standardise(textures)
    g_mean, g_modes, g_var = pca(g_std, opt.variance, opt.n_texture_modes)

    b_s = (shape_vecs - s_mean) @ s_modes
    b_g = (g_std - g_mean) @ g_modes
    r = float(np.sqrt(g_var.sum() / max(s_var.sum(), 1e-300)))
    b = np.hstack([r * b_s, b_g])
    _, c_modes, c_var = pca(b, opt.variance, opt.n_modes, centre=False)
    c_true = b @ c_modes

    model = AppearanceModel(
        mean_shape=mean_shape, shape_modes=s_modes, shape_variances=s_var, texture_table=table,
        mean_texture=g_mean, texture_modes=g_modes, texture_variances=g_var, shape_weight=r,
        combined_modes=c_modes, combined_variances=c_var,
        update_pose=np.zeros((4, table.n_pixels)), update_appearance=np.zeros((c_modes.shape[1], table.n_pixels)),
        contour=spec, options=opt.to_dict(),
    )

    # -- regression of the updates on known perturbations -----------------------------------------
    rng = np.random.default_rng(opt.seed)
    k = model.n_modes
    per_image = max(20, opt.n_perturbations // len(frames))
    n_rows = per_image * len(frames)
    # the residuals (rows x m) twice over, and the dual ridge's rows x rows Gram matrix twice
    check_memory(8.0 * (2 * n_rows * model.n_pixels + 2 * n_rows * n_rows), f"training with {opt.n_perturbations} perturbations")
    ref_size = model.reference_size
    rows_A, rows_X, groups, E_pert, mag = [], [], [], [], []
    E_truth = []
    for i, f in enumerate(frames):
        fh = backend.upload(f)  # once per image: every sample below reads it
        u = rng.uniform(0.1, 1.0, size=(per_image, 1))
        z = rng.uniform(-1, 1, size=(per_image, 4 + k)) * u
        dscale = 1 + z[:, 0] * opt.scale_range
        dang = np.deg2rad(opt.rotation_range_deg) * z[:, 1]
        dt = z[:, 2:4] * opt.translation_range * ref_size
        dp = np.stack([dscale * np.cos(dang) - 1, dscale * np.sin(dang), dt[:, 0], dt[:, 1]], axis=1)
        dc = z[:, 4:] * opt.appearance_range_sd * model.appearance_sd
        p_pert = sh.compose_poses(poses[i], dp)
        c_pert = c_true[i] + dc
        tex = backend.sample(warp, fh, model.image_shape(p_pert, c_pert)).textures
        resid = standardise(tex) - model.model_texture(c_pert)
        target = np.hstack([sh.invert_pose(dp), -dc])
        rows_A.append(resid)
        rows_X.append(target)
        groups.append(np.full(per_image, i))
        E_pert.append(np.sum(resid**2, axis=1))
        mag.append(u[:, 0])
        t0 = backend.sample(warp, fh, model.image_shape(poses[i], c_true[i])[None]).textures
        E_truth.append(float(np.sum((standardise(t0) - model.model_texture(c_true[i])) ** 2)))
        if progress:
            progress(i + 1, len(frames))
    A = np.vstack(rows_A)
    X = np.vstack(rows_X)
    R, lam = _ridge_dual_cv(A, X, np.concatenate(groups), *(() if ridge is None else ((ridge,),)))
    model.update_pose = R[:4].copy()
    model.update_appearance = R[4:].copy()
    E_pert = np.concatenate(E_pert)
    mag = np.concatenate(mag)
    model.stats = {
        "n_training_images": len(frames),
        "mean_object_size_px": mean_size,
        "reference_scale": float(scale),
        "ridge_penalty": float(lam),
        "E_truth_mean": float(np.mean(E_truth)),
        "E_truth_max": float(np.max(E_truth)),
        "E_small_perturbation_median": float(np.median(E_pert[mag < 0.3])) if np.any(mag < 0.3) else float(np.median(E_pert)),
        "E_perturbation_median": float(np.median(E_pert)),
        "training_poses": poses.tolist(),
        "training_appearance": c_true.tolist(),
    }
    log.info("trained: %d points, %d texture pixels, %d modes, ridge %.0e", n, model.n_pixels, k, lam)
    return model
