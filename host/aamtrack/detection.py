"""Finding the object in a whole frame, and judging whether a fit is the object.

**Detection** (:class:`Detector`) is a global search, coarse to fine:

1. hypotheses of the mean shape (appearance ``c = 0``) on a grid over the frame: positions every
   ``stride`` object sizes, ``n_scales`` scales spread geometrically over ``scale_range`` around
   the expected scale (by default the training images' median), ``n_angles`` rotations within
   ``+-angle_range`` degrees; typically 10^4-10^5 of them;
2. every hypothesis is scored by the backend's fused ``score`` kernel (``E`` of eq. 4 against the
   mean texture) at the model's coarsest pyramid level, on the frame downsampled to it: the same
   kernel that scores the particles, so the OpenCL device makes this one call of a few tens of
   milliseconds; hierarchically, as the particle filter's cloud, on one in ``SCORE_SUBSET``
   pixels first and the best ``RESCORE`` fraction on every pixel;
3. the ``n_candidates`` best hypotheses, at least 0.3 object sizes apart, start a full
   coarse-to-fine AAM search (:meth:`~aamtrack.fitting.Fitter.fit_from_shape`); the fit of lowest
   ``E`` is the detection.

**Verification** (:class:`FitCheck`): a fit is taken for the object only where it explains the
texture as the training images are explained and its appearance is one the training set makes
plausible: ``E`` below ``accept_error`` (0.6) times ``E_ref`` (the median error of small
perturbations of the training images, the scale the particle filter's Lorentzian uses too), and
the RMS of its appearance parameters, in training standard deviations, at most
``accept_appearance``. On an occluder (or on another face) the search lowers ``E`` by pushing the
appearance to the edge of its range, which this second test sees (bench/real.py: fits on the
object stay below 0.12 of ``E_ref`` and about 1.6 sd, fits on occluders reach 2.6-5.4 times
``E_ref`` and 1.4-2.4 sd).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields

import numpy as np

from . import pyramid as levels
from . import shapes as sh
from .backends import Backend
from .device_model import rescore_rows
from .fitting import FitResult, Fitter
from .illumination import IlluminationField
from .model import AppearanceModel
from .options import AT_LEAST_ONE, COUNT, FRACTION, ITERATIONS, NON_NEGATIVE, ON_OFF, POSITIVE, check_fields, option


#: The field tests (of :class:`FitCheck`, and of aam-pf's particles) look at fits whose ``E`` is
#: below this many times ``E_ref``: a shadow edge across the object raised its true fit to
#: 1.3-1.6 and the best particles' to 1.9-2.4 (bench/light.py's face-shadow), fits on the wrong
#: place in clutter are at 3 or more, and a plain occluder (the built-in sequence's board), which
#: a smooth field would explain, at 3.2.
FIELD_CAP = 2.5

def verify_option():
    return option(True, "check every fit against the training set (its error and appearance); a frame whose fit "
                  "fails is reported occluded (off: the paper's occlusion test alone)", choices=ON_OFF)


def redetect_after_option():
    return option(5, "frames reported occluded before a global search for the object (0: never)", ITERATIONS,
                  metavar="FRAMES")


def redetect_every_option():
    return option(2, "while the object stays lost, a global search every this many frames", COUNT, metavar="FRAMES")


def accept_error_option():
    return option(0.6, "a fit is the object only where its E is below this fraction of the median E of small "
                  "perturbations of the training images", POSITIVE, metavar="F", flag="--accept-error")


def accept_appearance_option():
    return option(2.0, "... and the RMS of its appearance parameters is at most this many training standard "
                  "deviations", POSITIVE, metavar="SD", flag="--accept-appearance")


def accept_light_option():
    return option(1.0, "... or, where light, a shadow or blur raised it, below this fraction, where at most "
                  "--accept-outliers of its pixels are outliers (0: off)", NON_NEGATIVE, metavar="F",
                  flag="--accept-light")


def accept_field_option():
    return option(0.3, "... or, once a smooth illumination field is fitted to its residual (a shadow edge, a gain "
                  "varying over the object), below this fraction, where its E is below "
                  f"{FIELD_CAP:g} times the median E (0: off)", NON_NEGATIVE, metavar="F", flag="--accept-field")


def accept_outliers_option():
    return option(0.12, "the share of a fit's pixels that may be outliers (|r| > 1) for --accept-light",
                  FRACTION, metavar="F", flag="--accept-outliers")


#: A residual beyond this (standardised grey levels) is an outlier: about 2.5 times the spread of
#: a good fit's residuals (bench/light.py).
OUTLIER_RESIDUAL = 1.0


@dataclass(frozen=True)
class CheckOptions:
    """Limits of :class:`FitCheck`."""

    accept_error: float = accept_error_option()
    accept_appearance: float = accept_appearance_option()
    accept_light: float = accept_light_option()
    accept_outliers: float = accept_outliers_option()
    accept_field: float = accept_field_option()

    def __post_init__(self):
        check_fields(self)

    @classmethod
    def of(cls, options) -> "CheckOptions":
        """The limits a tracker's options (which hold these fields too) give."""
        return cls(**{f.name: getattr(options, f.name) for f in fields(cls)})


@dataclass(frozen=True)
class Verdict:
    """A fit's verification: ``good``; ``error_ratio`` (``E / E_ref``), ``appearance_sd``
    (RMS of ``c / sd``), ``outliers`` (the share of its pixels with ``|r| >``
    :data:`OUTLIER_RESIDUAL`) and ``field_ratio`` (the error left by a smooth illumination field
    over ``E_ref``; :mod:`~aamtrack.illumination`); NaN where not looked at."""

    good: bool
    error_ratio: float
    appearance_sd: float
    outliers: float = float("nan")
    field_ratio: float = float("nan")

    def measures(self) -> dict:
        """What a frame's ``info`` reports of it: every field but ``good``."""
        return {"error_ratio": self.error_ratio, "appearance_sd": self.appearance_sd, "outliers": self.outliers,
                "field_ratio": self.field_ratio}


class FitCheck:
    """Whether a fit is the object; see the module docstring."""

    def __init__(self, model: AppearanceModel, options: CheckOptions | None = None):
        self.model = model
        self.opt = options or CheckOptions()
        self.e_ref = model.reference_error
        self.field = IlluminationField(model)

    def __call__(self, error: float, appearance: np.ndarray, residual: np.ndarray | None = None) -> Verdict:
        """The verdict of one fit: its ``E``, appearance ``(k,)`` and, where known, its residual
        ``(m,)``, which lets a fit whose ``E`` is above ``accept_error`` pass where (below
        ``accept_light``) few of its pixels are outliers: light, a shadow or blur raise the
        error of every pixel a little, an occluder that of its own pixels a lot; or where (below
        :data:`FIELD_CAP`) a smooth illumination field leaves less than ``accept_field``: a
        shadow edge is smooth and multiplicative, an occluder is not."""
        # :meth:`_check` of one fit, in scalars (a tracker checks a fit every frame)
        ratio = float(error) / self.e_ref
        app = float(np.sqrt(np.mean((np.asarray(appearance, dtype=np.float64) / self.model.appearance_sd) ** 2)))
        plausible = math.isfinite(ratio) and app <= self.opt.accept_appearance
        good = plausible and ratio < self.opt.accept_error
        outliers = float("nan")
        if plausible and not good and residual is not None and ratio < self.opt.accept_light:
            outliers = float(np.mean(np.abs(residual) > OUTLIER_RESIDUAL))
            good = outliers <= self.opt.accept_outliers
        field = float("nan")
        if plausible and not good and residual is not None and self.opt.accept_field > 0 and ratio < FIELD_CAP:
            field = float(self.field(residual, appearance)) / self.e_ref
            good = field < self.opt.accept_field
        return Verdict(bool(good), ratio, app, outliers, field)

    def passes(self, E: np.ndarray, C: np.ndarray) -> np.ndarray:
        """The check of many fits at once: ``E (K,)``, ``C (K, k)`` -> ``(K,) bool``."""
        return self._check(E, C)[0]

    def _check(self, E, C):
        """``(good, E / E_ref, RMS of c / sd)``, each ``(K,)``."""
        ratio = np.asarray(E, dtype=np.float64) / self.e_ref
        app = np.sqrt(np.mean((np.asarray(C, dtype=np.float64) / self.model.appearance_sd) ** 2, axis=-1))
        return np.isfinite(ratio) & (ratio < self.opt.accept_error) & (app <= self.opt.accept_appearance), ratio, app

    def fit(self, fit: FitResult) -> Verdict:
        return self(fit.error, fit.appearance, fit.residual)


@dataclass(frozen=True)
class DetectionOptions:
    """The grid of :class:`Detector`."""

    stride: float = option(0.1, "position step of the grid, in object sizes", POSITIVE, metavar="SIZES",
                           flag="--detect-stride")
    n_scales: int = option(5, "scales of the grid", COUNT, flag="--detect-scales", metavar="N")
    scale_range: float = option(1.6, "ratio of the largest to the smallest scale searched", AT_LEAST_ONE,
                                flag="--detect-scale-range", metavar="RATIO")
    n_angles: int = option(3, "rotations of the grid", COUNT, flag="--detect-angles", metavar="N")
    angle_range: float = option(20.0, "rotations searched, +- degrees", NON_NEGATIVE, flag="--detect-angle-range",
                                metavar="DEG")
    n_candidates: int = option(6, "best hypotheses refined by the AAM search", COUNT, flag="--detect-candidates",
                               metavar="N")

    def __post_init__(self):
        check_fields(self)


@dataclass
class Detection:
    """A detection: ``fit`` (the refined AAM fit of lowest ``E``), ``verdict`` (its
    :class:`Verdict`), ``n_hypotheses`` scored, ``seconds`` the whole search took, ``fits`` (every
    candidate's fit, best first)."""

    fit: FitResult
    verdict: Verdict
    n_hypotheses: int
    seconds: float
    fits: list


@dataclass(frozen=True)
class HypothesisGrid:
    """The hypotheses of a global search without their shapes made: hypothesis ``h`` is the
    base shape ``base[h // P]`` (the mean shape at one scale and angle, centred on the
    origin, ``(B, n, 2)``) moved to position ``offsets[h % P]`` (``(P, 2)``, x, y pixels of the
    finest level). Tens of thousands of 68-point shapes are 50 MB of float64: a search makes
    them a chunk at a time for scoring and the few candidates' at the end."""

    base: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.base) * len(self.offsets)

    def shapes(self, idx, level: int = 0) -> np.ndarray:
        """Shapes ``(len(idx), n, 2)`` float64 of hypotheses ``idx`` at pyramid ``level`` (0 the
        finest; coarser levels halve the coordinates, as :func:`aamtrack.pyramid.to_coarser`)."""
        idx = np.asarray(idx, dtype=np.int64)
        P = len(self.offsets)
        f = 0.5 ** int(level)  # a power of two: (a + b) f == a f + b f exactly
        return (self.base * f)[idx // P] + (self.offsets * f)[idx % P][:, None, :]

    def chunks(self, size: int, level: int = 0):
        """``(first, shapes)``: every hypothesis in order, ``size`` at a time, as ``(c, n, 2)``
        float32 at pyramid ``level`` (the float64 shapes of :meth:`shapes` rounded once). The
        array is one buffer, refilled for the next chunk: use it before asking for the next
        (a score copies it to the device). Filled base by base with broadcast sums into one
        buffer, each shape a row of ``2n`` values (x, y interleaved) and the offsets tiled to
        match, half the time of x and y written apart into the trailing axis
        (docs/measurements.md)."""
        f = 0.5 ** int(level)
        base, off = self.base * f, self.offsets * f
        n_base, n = base.shape[:2]
        P, total = len(off), len(self)
        rows = base.reshape(n_base, 2 * n)
        off_rows = np.tile(off, (1, n))  # (P, 2n): each offset's x, y once per point
        buf = np.empty((max(min(int(size), total), 0),) + base.shape[1:], np.float32)
        flat = buf.reshape(len(buf), 2 * n)
        first = 0
        while first < total:
            m = min(int(size), total - first)
            done = 0
            while done < m:
                b, p = divmod(first + done, P)
                cnt = min(P - p, m - done)
                np.add(rows[b], off_rows[p:p + cnt], out=flat[done:done + cnt])  # rounded on store
                done += cnt
            yield first, buf[:m]
            first += m

    def centres(self, idx=None) -> np.ndarray:
        """Mean points ``(len(idx), 2)`` of hypotheses ``idx`` (every one where ``None``)."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx, dtype=np.int64)
        P = len(self.offsets)
        return self.base.mean(axis=1)[idx // P] + self.offsets[idx % P]


class Detector:
    """The global search; see the module docstring.

    ``fitter``: the :class:`~aamtrack.fitting.Fitter` that refines the candidates (its backend
    scores the hypotheses; a fitter with pyramid levels searches them coarse to fine).
    ``scale``: the expected pose scale (the training images' median when ``None``).
    """

    #: Hypotheses scored per backend call (bounds the memory of one call).
    CHUNK = 16384
    #: A hypothesis with more than this fraction of its samples off the image is not considered.
    MAX_OUTSIDE = 0.25
    #: Hierarchical scoring of the grid: every hypothesis on one in this many of the search
    #: level's pixels (:meth:`aamtrack.backends.ModelTables.subset`), then the best
    #: :attr:`RESCORE` fraction by that on every pixel (1: every pixel for every hypothesis).
    #: One in 8 and a twentieth find what one in 4 and a tenth found on the real sequences (the
    #: same fits, verdicts and tracks) in 0.8 the time.
    SCORE_SUBSET = 8
    RESCORE = 0.05
    #: The best hypotheses the candidates are chosen among first (:meth:`_candidates`).
    CANDIDATE_PREFIX = 4096

    def __init__(self, fitter: Fitter, options: DetectionOptions | None = None, check: FitCheck | None = None,
                 scale: float | None = None):
        self.fitter = fitter
        self.model = fitter.model
        self.backend: Backend = fitter.backend
        self.opt = options or DetectionOptions()
        self.check = check or FitCheck(self.model)
        levels_ = fitter.device.levels
        #: the coarsest level on the backend (the fitter's own: nothing is prepared here)
        self.search_device = levels_[-1]
        self.search_model = self.search_device.model
        self.search_level = len(levels_) - 1
        #: hierarchical scoring's pixel step at the search level (1: every pixel)
        self.score_subset = self.SCORE_SUBSET
        if scale is None:
            poses = np.asarray(self.model.stats.get("training_poses", [[0.0, 0.0, 0.0, 0.0]]), dtype=np.float64)
            scale = float(np.median(sh.pose_scale(poses)))
        self.scale = float(scale)

    def _grid(self, w: int, h: int, scale: float, centre=None, radius=None) -> HypothesisGrid:
        """The grid's hypotheses (mean shape, c = 0) at the finest level."""
        o = self.opt
        mean = self.model.mean_shape
        ratio = np.sqrt(o.scale_range)
        scales = scale * np.geomspace(1 / ratio, ratio, o.n_scales) if o.n_scales > 1 else np.array([scale])
        angles = np.deg2rad(np.linspace(-o.angle_range, o.angle_range, o.n_angles)) if o.n_angles > 1 else np.zeros(1)
        size = self.model.reference_size * scale
        step = max(o.stride * size, 1.0)
        if centre is None:
            xs, ys = np.arange(0.0, w, step), np.arange(0.0, h, step)
        else:
            r = float(radius)
            xs = centre[0] + np.arange(-r, r + step / 2, step)
            ys = centre[1] + np.arange(-r, r + step / 2, step)
        mid = (mean.min(axis=0) + mean.max(axis=0)) / 2
        base = []
        for s in scales:
            for a in angles:
                R = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                base.append((mean - mid) @ R.T)
        base = np.array(base)  # (S*A, n, 2) centred on the box centre
        gx, gy = np.meshgrid(xs, ys)
        offsets = np.stack([gx.ravel(), gy.ravel()], axis=1)  # (P, 2)
        return HypothesisGrid(base, offsets)

    def detect(self, frame, scale: float | None = None, centre=None, radius: float | None = None,
               candidates: int | None = None) -> Detection:
        """Search ``frame`` (a grey or colour array) for the object; ``scale`` overrides the
        expected pose scale; ``centre (x, y)`` and ``radius`` (pixels) restrict the positions to a
        square around a point; ``candidates`` overrides ``n_candidates``. Returns the best
        :class:`Detection` (check ``verdict.good``)."""
        t0 = time.perf_counter()
        fine = self.backend.as_frame(frame)
        if fine.source is None:
            raise ValueError("detection needs the frame as an array (an uploaded handle without its source)")
        source = fine.source
        h, w = source.shape[:2]
        grid = self._grid(w, h, self.scale if scale is None else float(scale), centre, radius)
        # score at the coarsest level: the frame and the shapes halved once per level
        coarse_frame = source
        for _ in range(self.search_level):
            coarse_frame = levels.downsample(coarse_frame)
        handle = self.backend.as_frame(coarse_frame)
        k = self.search_model.n_modes
        n_hyp = len(grid)
        E = np.empty(n_hyp)
        sigma_s = float(np.sqrt(self.check.e_ref / 2))

        dev = self.search_device
        c0 = np.zeros((min(n_hyp, self.CHUNK), k), np.float32)
        m_sub = dev.subset(self.score_subset)[1] if self.score_subset > 1 else dev.n_pixels

        def whole(E, n_outside, m):
            """``E`` scaled to the whole texture, ``inf`` where too much is off the image."""
            E[(np.asarray(n_outside) > self.MAX_OUTSIDE * m) | ~np.isfinite(E)] = np.inf
            return E

        for i, part in grid.chunks(self.CHUNK, self.search_level):
            if self.score_subset > 1:
                sub = dev.subset_score(handle, part, c0[:len(part)], sigma_s, None, self.score_subset)
                E[i:i + len(part)] = whole(sub.E, sub.n_outside, m_sub)
            else:
                res = dev.score(handle, part, c0[:len(part)], sigma_s)
                E[i:i + len(part)] = whole(np.asarray(res.E, dtype=np.float64), res.n_outside, dev.n_pixels)
        if self.score_subset > 1:
            # the best fraction by the subset's estimate scored again on every pixel (the exact E
            # replaces the estimate, as for the particle filter's cloud)
            best = rescore_rows(E, self.RESCORE)
            for i in range(0, len(best), self.CHUNK):
                rows = best[i:i + self.CHUNK]
                res = dev.score(handle, grid.shapes(rows, self.search_level).astype(np.float32), c0[:len(rows)], sigma_s)
                E[rows] = whole(np.asarray(res.E, dtype=np.float64), res.n_outside, dev.n_pixels)
        starts = self._candidates(grid, E, self.opt.n_candidates if candidates is None else int(candidates))
        fits = sorted((self.fitter.fit_from_shape(fine, s) for s in starts), key=lambda f: f.error)
        if not fits:  # every hypothesis was off the image
            fit = self.fitter.fit_from_shape(fine, grid.shapes([n_hyp // 2])[0])
            fits = [fit]
        best = fits[0]
        return Detection(best, self.check.fit(best), n_hyp, time.perf_counter() - t0, fits)

    def _candidates(self, grid: HypothesisGrid, E: np.ndarray, n: int) -> list:
        """The shapes of the ``n`` best hypotheses by ``E`` (finite only), each at least 0.3
        object sizes from those before it (greedy in order of ``E``, ties by index: each next one
        is the best of those far enough from all chosen).

        The greedy choice looks at the hypotheses in order only until it has ``n``, so it runs
        first on those of ``E`` up to the :attr:`CANDIDATE_PREFIX`-th smallest (a partition:
        sorting and measuring the distances of all 24,300 of a re-detection took 3.8 of its 43
        ms), and on all of them only where that prefix holds fewer than ``n`` far enough apart;
        the choice is the same."""
        finite = np.flatnonzero(np.isfinite(E))
        size = float(sh.shape_size(grid.base[0]))
        prefix = self.CANDIDATE_PREFIX
        while True:
            if prefix < len(finite):
                limit = np.partition(E[finite], prefix - 1)[prefix - 1]
                rows = finite[E[finite] <= limit]  # every tie of the limit: the order below is the full one's start
            else:
                rows = finite
            order = rows[np.argsort(E[rows], kind="stable")]
            centres = grid.centres(order)
            free = np.ones(len(order), bool)
            chosen = []
            while len(chosen) < n:
                left = np.flatnonzero(free)
                if left.size == 0:
                    break
                j = left[0]
                chosen.append(order[j])
                free &= np.linalg.norm(centres - centres[j], axis=1) > 0.3 * size
            if len(chosen) == n or len(rows) == len(finite):
                break
            prefix = len(finite)
        return list(grid.shapes(chosen)) if chosen else []


def redetection_due(lost_frames: int, after: int, every: int) -> bool:
    """Whether a tracker that has reported ``lost_frames`` occluded frames in a row searches the
    whole frame now: from the ``after``-th such frame on (0: never), every ``every``-th."""
    return after > 0 and lost_frames >= after and (lost_frames - after) % every == 0


#: The grid of a re-detection while tracking: the object's scale is known from its last good
#: fit, so fewer scales over a narrower range and fewer candidates (about a third of the
#: first frame's search).
TRACKING_SEARCH = DetectionOptions(n_scales=3, scale_range=1.3, n_candidates=3)


def tracking_detector(fitter: Fitter, check: FitCheck) -> Detector:
    """The detector a tracker re-detects with: its own fitter's model, backend and iteration
    limit, searched coarse to fine, on the :data:`TRACKING_SEARCH` grid."""
    return Detector(Fitter(fitter.device, max_iter=fitter.max_iter, tol=fitter.tol), TRACKING_SEARCH, check)

