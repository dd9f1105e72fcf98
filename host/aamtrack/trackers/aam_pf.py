"""The AAM-based particle filter (Hoffmann, Herbst and Hunter 2007, section 4; after Hamlaoui and
Davoine 2005), with occlusion detection.

State ``x = [p, c]`` (pose and appearance). Each frame:

- prediction, eq. 14: every particle starts at the previous estimate moved by one AAM update
  computed on the new frame (``[R_p; R_c] dg``, ``dg`` the residual of the estimate sampled in
  the new frame), plus process noise ``S u``; while occluded, eq. 15: each particle random-walks
  from its own previous state;
- measurement: the backend's fused ``score`` gives ``E`` (eq. 4; or, with ``error="robust"``,
  the per-pixel robust error of Gross, Matthews and Baker 2006, which the AAM updates and the
  refinement then minimise too) and the Lorentzian
  ``rho = log(1 + E / 2 sigma_s^2)`` (eq. 16) of every particle; log-weights ``-rho / sigma^2``
  (eq. 17); a particle with more than half its samples off the image is implausible (-inf);
- occlusion: declared when more than half of the particles have ``rho`` above the threshold;
  when all of them do, the frame carries no information about the object and the weights are
  uniform;
- estimate: the weighted mean (or the best particle), optionally refined by a short AAM search
  when not occluded; then resampling.

Beyond the paper (each can be turned off, and ``--paper`` turns them all off):

- verification: the estimate is checked against what the training set makes plausible
  (:class:`~aamtrack.detection.FitCheck`: its error against the training images' small
  perturbations, its appearance in training standard deviations). A frame whose estimate fails
  is reported occluded even where most particles still fit (a partial occlusion, or the filter
  drawn onto an occluder that the appearance modes can half explain), and the next prediction
  random-walks (eq. 15) instead of following the AAM update onto it. The other way round, while
  most particles fit badly, an estimate (or else the best particle) that passes the check after
  the short search ends the occlusion: as an occluder leaves, the cloud lags on its edge and
  only the few recovered particles are on the object;
- re-detection: after ``redetect_after`` frames reported occluded, every ``redetect_every``-th
  frame runs the global search of :class:`~aamtrack.detection.Detector` over the whole frame,
  at scales around that of the last estimate reported as the object (not the current one,
  which may have followed an occluder of another size); where its fit passes the check, the
  filter restarts there (the object came back somewhere the random walk did not reach);
- partial-occlusion weights: when every particle fits badly by its total error, but the best of
  them still has under 70% of its pixels as outliers by the robust error (a partial occluder),
  the particles are weighed by the robust error instead of uniformly (scored hierarchically
  like the total error, where ``score_subset`` is on), so that the visible part of the object
  keeps the cloud on it; not after 3 frames in a row with nothing
  of it seen (a full occlusion) until the next good estimate.

Noise is composed in the reference frame like the AAM update, with the translation given in
image pixels (converted by the estimate's scale), the scale relative, the rotation in radians
and each appearance parameter in units of its training standard deviation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from .. import particles as pf
from .. import shapes as sh
from ..backends import Backend
from ..checks import check_memory
from ..device_model import DeviceModel
from ..detection import (FIELD_CAP, CheckOptions, FitCheck, accept_appearance_option, accept_error_option,
                         accept_light_option, accept_field_option, accept_outliers_option, redetect_after_option,
                         redetect_every_option, verify_option)
from ..fitting import DEFAULT_MAX_ITER, TRACKING_TOL, Fitter
from ..model import AppearanceModel, apply_update
from ..options import COUNT, FRACTION, ITERATIONS, NON_NEGATIVE, ON_OFF, POSITIVE, check_fields, option, with_overrides
from .base import (FrameResult, Tracker, max_spread_option, occlusion_spread_option, particles_option, resampler_option,
                   rotation_noise_option, scale_noise_option, seed_option, translation_noise_option)
from .relocation import Relocator


class Visibility(Enum):
    """What aam-pf makes of a frame (:meth:`AAMParticleFilter.state`; decided in one place,
    ``AAMParticleFilter._judge``).

    - ``SEEN``: most particles fit and the estimate passes the fit check (without
      verification: most particles fit), or, while most fit badly, the estimate or the best
      particle passes it after the short search (the occluder is leaving);
    - ``PARTLY_SEEN``: most particles fit but the estimate fails the check (a partial occluder,
      or the cloud half on an occluder): reported occluded, the next prediction random-walks;
    - ``OCCLUDED``: most particles fit badly (the paper's criterion) and nothing passes;
    - ``LOST``: reported occluded for ``redetect_after`` frames in a row or more: the frames on
      which the global search is due run it.

    Every state but ``SEEN`` is reported occluded.
    """

    SEEN = "seen"
    PARTLY_SEEN = "partly seen"
    OCCLUDED = "occluded"
    LOST = "lost"


@dataclass(frozen=True)
class PFOptions:
    """Options of the AAM particle filter; ``None`` means the default derived from the model.

    The defaults of ``sigma_s`` and ``occlusion_threshold``: ``sigma_s = sqrt(E_ref / 2)``, with
    ``E_ref`` the median error of small perturbations of the training images (so ``rho = log 2``
    there); the threshold is ``rho`` at ``E = 0.8 m``, a normalised correlation of about 0.6
    with the model texture. ``refine_iterations``, ``score_subset``, ``rescore`` and
    ``rescore_limit`` were chosen where they track bench/real.py's sequences as the slower
    settings do (docs/measurements.md). Each field's help says the rest; values are checked
    when the options are made.
    """

    n_particles: int = particles_option(1000)
    resampler: str = resampler_option()
    translation_noise: float | None = translation_noise_option("2% of the object size")
    scale_noise: float = scale_noise_option(0.01)
    rotation_noise: float = rotation_noise_option(0.01)
    appearance_noise: float = option(0.1, "process noise std of each appearance parameter, in its training std",
                                     NON_NEGATIVE, metavar="SD")
    error: str = option("total", "each particle's texture error: total (eq. 4, the paper's) or robust (per pixel, "
                        "Gross, Matthews and Baker 2006: an occluded pixel counts once)", choices=("total", "robust"))
    robust_scale: float | None = option(None, "sigma_p of the robust error, in standardised grey levels", POSITIVE,
                                        default_text="the RMS per-pixel residual of small perturbations of the "
                                        "training images")
    sigma_s: float | None = option(None, "Lorentzian scale sigma_s of eq. 16", POSITIVE,
                                   default_text="from the training residuals")
    sigma: float = option(0.2, "weight temperature sigma of eq. 17", POSITIVE)
    score_subset: int = option(8, "hierarchical scoring: score every particle on one in N texture pixels (groups of "
                               "8 shared out by triangle size) first, then the best --rescore fraction on every "
                               "pixel (1: every pixel for every particle, the paper's)", COUNT, metavar="N")
    rescore: float = option(0.2, "with --score-subset, the fraction of the particles (the best by the subset's score) "
                            "scored again on every pixel", FRACTION)
    rescore_limit: int = option(2000, "with --score-subset, at most this many particles scored again on every pixel "
                                "(0: no limit)", ITERATIONS, metavar="N")
    occlusion_threshold: float | None = option(None, "rho above which a particle fits badly; occlusion when more "
                                               "than half do", POSITIVE, metavar="RHO", default_text="rho at E = 0.8 m")
    estimate: str = option("mean", "the estimate: the weighted mean or the best particle", choices=("mean", "best"))
    refine_iterations: int = option(1, "AAM search iterations refining the estimate when not occluded, each "
                                    "refinement ending with the search's 2 Levenberg-Marquardt steps (0: off)",
                                    ITERATIONS, flag="--refine", metavar="ITER")
    occlusion_spread: float = occlusion_spread_option(0.25)
    max_spread: float = max_spread_option(4.0)
    recovery_updates: int = option(20, "while occluded, this many of the best particles take an AAM update step "
                                   "and replace the worst (0: the paper's pure random walk)", ITERATIONS, metavar="K")
    verify: bool = verify_option()
    accept_error: float = accept_error_option()
    accept_appearance: float = accept_appearance_option()
    accept_light: float = accept_light_option()
    accept_outliers: float = accept_outliers_option()
    accept_field: float = accept_field_option()
    partial_weights: bool = option(True, "when every particle fits badly, weigh them by the robust error where the "
                                   "best still has most of its pixels fitting (a partial occlusion; off: uniform "
                                   "weights, the paper's)", choices=ON_OFF)
    light_field: float = option(0.3, "where most particles fit badly, the best few are judged again once a smooth "
                                "illumination field is fitted to their residual: where one of them is then below "
                                "this fraction of the median E, the frame is lit (a shadow edge, a gain varying over "
                                "the object), not occluded (0: off, the paper's test alone)", NON_NEGATIVE,
                                metavar="F")
    velocity: bool = option(True, "the prediction starts from the last estimate moved as it moved over the frame "
                            "before, when both were seen (a constant velocity), then takes eq. 14's AAM update "
                            "(off: from the last estimate, the paper's)", choices=ON_OFF)
    uniform_when_bad: bool = option(True, "when every particle fits badly, they weigh the same and random-walk: the "
                                    "differences in rho are then the occluder's texture (off: eq. 17's weights on "
                                    "every frame, the paper's)", choices=ON_OFF)
    resume_early: bool = option(True, "while the occlusion flag is up, the prediction follows the AAM update (eq. 14) "
                                "again as soon as the estimate itself fits (off: the random walk of eq. 15 until "
                                "no more than half the particles fit badly, the paper's)", choices=ON_OFF)
    redetect_after: int = redetect_after_option()
    redetect_every: int = redetect_every_option()
    seed: int = seed_option()

    def __post_init__(self):
        check_fields(self)


def resolve_options(model: AppearanceModel, opt: PFOptions) -> PFOptions:
    """``opt`` with ``sigma_s``, ``occlusion_threshold`` (and, for the robust error,
    ``robust_scale``) filled from the model where ``None``.

    For the robust error the same choices are carried over: ``sigma_p^2 = E_ref / m`` (the
    training perturbations' mean square per pixel); ``E_ref`` and ``0.8 m`` become the robust
    errors of textures whose every pixel has that mean square (``m g(E_ref / m)`` and
    ``m g(0.8)``, ``g(x) = x / (1 + x / sigma_p^2)``)."""
    m = model.n_pixels
    e_ref = model.reference_error
    e_bad = 0.8 * m
    sp = opt.robust_scale
    if opt.error == "robust":
        sp = sp if sp is not None else float(np.sqrt(e_ref / m))
        g = lambda x: x / (1.0 + x / sp**2)  # noqa: E731
        e_ref, e_bad = m * g(e_ref / m), m * g(0.8)
    sigma_s = opt.sigma_s if opt.sigma_s is not None else float(np.sqrt(e_ref / 2))
    thr = opt.occlusion_threshold if opt.occlusion_threshold is not None else float(np.log1p(e_bad / (2 * sigma_s**2)))
    return replace(opt, sigma_s=sigma_s, occlusion_threshold=thr, robust_scale=sp)


@dataclass(frozen=True)
class Measurement:
    """The particles of one frame as measured.

    P ``(N, 4)`` poses and C ``(N, k)`` appearance (clipped to the training range); E ``(N,)``
    (eq. 4) and rho ``(N,)`` (eq. 16), float64; logw ``(N,)`` log-weights (eq. 17; ``-inf`` for
    a particle mostly off the image or not finite); bad ``(N,) bool``: the particle fits badly
    (rho above the threshold), is mostly off the image or not finite; n_outside ``(N,) int32``.
    """

    P: np.ndarray
    C: np.ndarray
    E: np.ndarray
    rho: np.ndarray
    logw: np.ndarray
    bad: np.ndarray
    n_outside: np.ndarray

    def with_rows(self, rows: np.ndarray, other: "Measurement") -> "Measurement":
        """A copy whose particles ``rows`` are replaced by all of ``other``'s, in order."""
        out = {}
        for name in ("P", "C", "E", "rho", "logw", "bad", "n_outside"):
            a = getattr(self, name).copy()
            a[rows] = getattr(other, name)
            out[name] = a
        return Measurement(**out)

    def take(self, rows) -> "Measurement":
        return Measurement(*(getattr(self, name)[rows] for name in ("P", "C", "E", "rho", "logw", "bad", "n_outside")))


def median(a: np.ndarray) -> float:
    """``float(np.median(a))`` of a 1-D array (NaN where it holds one), by one partition: for a
    frame's hundred particles 3 us where ``np.median``'s general path takes 19."""
    a = np.asarray(a)
    n = a.size
    mid = [n // 2] if n % 2 else [n // 2 - 1, n // 2]
    inexact = np.issubdtype(a.dtype, np.inexact)
    part = np.partition(a, mid + [-1] if inexact else mid)  # a NaN sorts last
    if inexact and np.isnan(part[-1]):
        return float("nan")
    return float(part[mid[0]]) if n % 2 else (float(part[mid[0]]) + float(part[mid[1]])) / 2


def bytes_per_particle(model: AppearanceModel) -> int:
    """Host memory a particle costs per frame (its state and noise in a few float64 copies, its
    shape in float64 and float32, its scores), for the check before a run."""
    return 8 * (8 * model.n_params + 5 * 2 * model.n_points + 16)


class AAMParticleFilter(Tracker):
    """The AAM-based particle filter; see the module docstring.

    ``options`` (:class:`PFOptions`) and keyword ``overrides`` of its fields; an unknown name
    is a ``TypeError``. ``max_iter``: the AAM search's iteration limit (the first frame's fit).
    """

    name = "aam-pf"
    #: Particles (the best by the total error) whose robust error decides whether a frame where
    #: every particle fits badly still shows part of the object.
    PARTIAL_PROBE = 64
    #: Frames in a row with nothing of the object seen after which the partial-occlusion
    #: weights wait for the next good estimate.
    UNSEEN_LIMIT = 3
    #: the best particles (by rho) judged again with an illumination field where most fit badly
    FIELD_PROBE = 4
    #: on a lit frame, the best particles (by rho) weighed by the error the field leaves
    FIELD_RESCORE = 24
    #: The robust error, in units of ``m sigma_p^2``, below which part of the object is seen.
    PARTIAL_LIMIT = 0.7

    def __init__(self, model: AppearanceModel | DeviceModel, backend: Backend | None = None,
                 options: PFOptions | None = None, max_iter: int = DEFAULT_MAX_ITER, **overrides):
        #: the model on the backend, prepared once for the whole track (its subsets too)
        self.device = DeviceModel.of(model, backend)
        self.model = model = self.device.model
        self.opt = resolve_options(model, with_overrides(options, PFOptions, overrides))
        check_memory(self.opt.n_particles * bytes_per_particle(model), f"a particle filter of {self.opt.n_particles} particles")
        # trackers search the finest level; with the robust error the refinement and the AAM
        # updates minimise it too
        self.fitter = Fitter(self.device, max_iter=max_iter, tol=TRACKING_TOL, pyramid=False,
                             robust_scale=self.opt.robust_scale if self.opt.error == "robust" else None)
        self.backend = self.device.backend
        self.rng = np.random.default_rng(self.opt.seed)
        self.index = -1
        #: the particles after resampling, ``(N, 4)`` and ``(N, k)``; set by :meth:`start`
        self.P: np.ndarray | None = None
        self.C: np.ndarray | None = None
        #: the last estimate, ``(4,)`` and ``(k,)``
        self.p_est: np.ndarray | None = None
        self.c_est: np.ndarray | None = None
        self.occluded = False
        #: frames in a row on which no particle fitted (the random walk widens with it)
        self.occluded_frames = 0
        #: whether the last estimate fits the frame (then the next prediction uses eq. 14)
        self.estimate_fits = True
        self.check = FitCheck(model, CheckOptions.of(self.opt))
        #: frames reported occluded in a row, the last scale reported as the object, the global search
        self.relocator = Relocator(self.fitter, self.check, self.opt.redetect_after, self.opt.redetect_every)
        #: what the last frame was made of (:class:`Visibility`)
        self.state = Visibility.SEEN
        #: frames in a row, since the last good estimate, on which nothing of the object was
        #: seen (the partial-occlusion weights stop at ``UNSEEN_LIMIT``)
        self.unseen = 0
        #: the estimate's last translation from one seen frame to the next, x, y image pixels
        self.velocity = np.zeros(2)

    @property
    def prepared(self):
        """The finest level's prepared tables (:attr:`device`'s)."""
        return self.device.prepared

    @property
    def subset(self):
        """Hierarchical scoring's pixel subset ``(handle, pixels)`` on :attr:`device` (prepared
        at its first use), or ``None`` where every pixel is scored."""
        return self.device.subset(self.opt.score_subset) if self.opt.score_subset > 1 else None

    # -- prediction -------------------------------------------------------------------------------
    def _noise(self, n: int, poses: np.ndarray, factor: float = 1.0) -> np.ndarray:
        """State steps ``(n, 4 + k)``: reference-frame pose steps, then appearance steps.

        ``poses`` (``(4,)`` or ``(n, 4)``): the poses the steps are composed with; a translation
        noise given in image pixels is converted into reference-frame units by their scale (the
        default, a share of the object's size, needs none). Written into one array (no stacking
        of the parts: at 10^4 particles the stacks cost a quarter as much as drawing the
        numbers)."""
        o = self.opt
        k = self.model.n_modes
        u = self.rng.standard_normal((n, 4 + k))
        if factor != 1.0:
            u *= factor
        ds = 1 + o.scale_noise * u[:, 0]
        da = o.rotation_noise * u[:, 1]
        if o.translation_noise is None:
            t = 0.02 * self.model.reference_size  # 2% of the object's size, whatever its scale
        else:
            t = o.translation_noise / np.maximum(sh.pose_scale(poses), 1e-6)
        step = np.empty((n, 4 + k))
        step[:, 0] = ds * np.cos(da) - 1
        step[:, 1] = ds * np.sin(da)
        step[:, 2] = t * u[:, 2]
        step[:, 3] = t * u[:, 3]
        np.multiply(o.appearance_noise * self.model.appearance_sd, u[:, 4:], out=step[:, 4:])
        return step

    def _around(self, p: np.ndarray, c: np.ndarray, factor: float = 1.0):
        """``N`` particles: the state ``p (4,)``, ``c (k,)`` plus process noise (the state
        broadcasts against the steps)."""
        return apply_update(p, c, self._noise(self.opt.n_particles, p, factor))

    def _predict(self, frame):
        if self.estimate_fits:
            # eq. 14: the previous estimate moved by one AAM update on the new frame, plus noise;
            # moved first by its last frame's translation, where known: an update step reaches a
            # few pixels, an object in fast motion moves 10-15 a frame
            start = self.p_est.copy()
            if self.opt.velocity:
                start[2:] += self.velocity
            step = self.fitter.damped_step(frame, start[None], self.c_est[None])
            return self._around(step.P[0], step.C[0])
        # eq. 15: a random walk of every particle, its spread growing while the object is hidden
        factor = min(1.0 + self.opt.occlusion_spread * self.occluded_frames, self.opt.max_spread)
        return apply_update(self.P, self.C, self._noise(self.opt.n_particles, self.P, factor))

    # -- measurement ------------------------------------------------------------------------------
    def _measure(self, frame, P, C, cloud: bool = False) -> Measurement:
        """The particles ``P``, ``C`` scored; ``cloud``: they are the whole cloud of a frame,
        which hierarchical scoring (``score_subset``) serves; the few states of the recovery
        updates and the checks are always scored on every pixel."""
        m = self.model
        C = m.clip_appearance(C)
        robust = self.opt.robust_scale if self.opt.error == "robust" else None
        shapes = m.image_shape(P, C)
        if self.opt.score_subset > 1 and cloud:
            E, rho, n_outside = self._hierarchical_scores(frame, shapes, C, robust)
        else:
            res = self.device.score(frame, shapes, C, self.opt.sigma_s, robust)
            E, rho, n_outside = (np.asarray(res.E, dtype=np.float64), np.asarray(res.rho, dtype=np.float64),
                                 np.asarray(res.n_outside, np.int32))
        implausible = (n_outside > 0.5 * m.n_pixels) | ~np.isfinite(rho)
        logw = np.where(implausible, -np.inf, -rho / self.opt.sigma**2)
        bad = implausible | (rho > self.opt.occlusion_threshold)
        return Measurement(np.asarray(P, dtype=np.float64), C, E, rho, logw, bad, n_outside)

    def _hierarchical_scores(self, frame, shapes, C, robust):
        """``E``, ``rho`` (float64) and ``n_outside`` (int32) of every particle by hierarchical
        scoring (:meth:`~aamtrack.device_model.DeviceModel.hierarchical_score`): on one in
        ``score_subset`` pixels, then the best ``rescore`` fraction (at most ``rescore_limit``)
        on every pixel. ``robust``: the robust error's ``sigma_p``, or ``None`` for eq. 4's."""
        o = self.opt
        return self.device.hierarchical_score(frame, shapes, C, o.sigma_s, robust, o.score_subset, o.rescore,
                                              o.rescore_limit)

    def _recover(self, frame, meas: Measurement) -> Measurement:
        """While occluded: the best particles take one AAM update and replace the worst."""
        K = min(self.opt.recovery_updates, len(meas.P) // 2)
        if K <= 0:
            return meas
        order = np.argsort(meas.rho)
        best, worst = order[:K], order[-K:]
        step = self.fitter.damped_step(frame, meas.P[best], meas.C[best])
        updated = self._measure(frame, step.P, step.C)
        # Only updates that reach a good fit replace particles: on an occluder the update steps
        # follow its texture, and letting them in would drag the cloud along with it. With the
        # fit check on, "good" is the check's (stricter: a face passing over the face fits the
        # model half well).
        ok = ~updated.bad
        if self.opt.verify:
            # the check judges E of eq. 4; with the robust error the measurement's E is the robust one
            ok &= self.check.passes(updated.E if self.opt.error == "total" else step.res.E, updated.C)
        good = np.flatnonzero(ok)
        if good.size == 0:
            return meas
        return meas.with_rows(worst[:good.size], updated.take(good))

    def _weights(self, meas: Measurement, frame=None) -> pf.Weights:
        if np.all(meas.bad) and self.opt.partial_weights and self.unseen < self.UNSEEN_LIMIT and frame is not None:
            # Every particle fits badly by its total error, but a partial occluder leaves part of
            # the object to see: the robust error counts each covered pixel once, and where the
            # best particle has under PARTIAL_LIMIT of its pixels as outliers, it still says
            # where the object is. Only from a tracked state on: once nothing has been seen for a few
            # frames (a full occlusion), an occluder's own texture could pass for the object
            # half seen as it leaves.
            robust = self._robust_scores(frame, meas)
            self.unseen = 0 if robust is not None else self.unseen + 1
            if robust is not None:
                return pf.normalise(np.where(np.isfinite(meas.logw), -robust / self.opt.sigma**2, -np.inf))
        if np.all(meas.bad) and self.opt.uniform_when_bad:
            # Every particle is an outlier: the frame says nothing about where the object is
            # (the differences in rho are the occluder's texture), so the weights stay uniform
            # and the cloud keeps random-walking around where the object was last seen.
            return pf.normalise(np.where(np.isfinite(meas.logw), 0.0, meas.logw))
        return pf.normalise(meas.logw)

    def _robust_scores(self, frame, meas: Measurement):
        """The particles' Lorentzian of the robust error, or ``None`` where even the best of them
        has ``PARTIAL_LIMIT`` of its pixels or more as outliers (too little of the object left
        to see)."""
        m = self.model
        # half the training perturbations' RMS per pixel: a covered pixel then saturates, so the
        # error counts the covered share of the object (a full cover by a smooth occluder
        # would otherwise pass for a half-seen object)
        sp2 = 0.25 * m.reference_error / m.n_pixels
        sp = float(np.sqrt(sp2))
        limit = self.PARTIAL_LIMIT * m.n_pixels * sp2

        def robust(rows, cloud=False):
            shapes = m.image_shape(meas.P[rows], meas.C[rows])
            if cloud and self.opt.score_subset > 1:  # hierarchical, as the cloud's total error
                return self._hierarchical_scores(frame, shapes, meas.C[rows], sp)[0]
            res = self.device.score(frame, shapes, meas.C[rows], self.opt.sigma_s, sp)
            return np.asarray(res.E, dtype=np.float64)

        # the best few by the total error first: under a full occluder (the long case) none of
        # them passes, and the whole cloud need not be scored again
        few = np.argsort(meas.rho)[:self.PARTIAL_PROBE]
        if not np.nanmin(robust(few)) < limit:
            return None
        E = robust(slice(None), cloud=True)
        if not np.nanmin(E) < limit:
            return None
        # 2 sigma_s^2 = E_ref carried over to the robust error: m g(sigma_p^2) = m sigma_p^2 / 2
        # (as resolve_options does for --error robust)
        return np.log1p(E / (0.5 * m.n_pixels * sp2))

    def _field_ratio(self, frame, meas: Measurement) -> float:
        """Where most particles fit badly: the least error a smooth illumination field leaves
        of the best :attr:`FIELD_PROBE` plausible ones whose ``E`` is below
        :data:`~aamtrack.detection.FIELD_CAP` times ``E_ref``, over ``E_ref``
        (:mod:`~aamtrack.illumination`); NaN where not looked at."""
        if self.opt.light_field <= 0 or np.count_nonzero(meas.bad) <= len(meas.bad) / 2:
            return float("nan")
        few = np.argsort(meas.rho)[:self.FIELD_PROBE]
        # plausible, and not so far off that a field would explain an occluder's flat texture
        few = few[np.isfinite(meas.logw[few]) & (meas.E[few] < FIELD_CAP * self.model.reference_error)]
        if len(few) == 0:
            return float("nan")
        return float(np.nanmin(self._field_errors(frame, meas, few), initial=np.inf)) / self.model.reference_error

    def _field_errors(self, frame, meas: Measurement, rows) -> np.ndarray:
        """The error eq. 4 leaves of particles ``rows`` once each is fitted a smooth illumination
        field, on every pixel, by the field score (:meth:`~aamtrack.backends.Backend.score`
        with ``field=True``): ``(len(rows),)`` float64."""
        shapes = self.model.image_shape(meas.P[rows], meas.C[rows])
        return np.asarray(self.device.score(frame, shapes, meas.C[rows], self.opt.sigma_s, field=True).field_E)

    def _lit_weights(self, frame, meas: Measurement) -> pf.Weights:
        """The weights of a lit frame: the best :attr:`FIELD_RESCORE` particles by rho weighed by
        the Lorentzian (eq. 16, 17) of the error a smooth illumination field leaves of theirs, the
        others none. The shadow's error, which eq. 4 counts, would rank the particles by how much
        of the shadow they cover rather than by how well they fit."""
        few = np.argsort(meas.rho)[:self.FIELD_RESCORE]
        few = few[np.isfinite(meas.logw[few])]
        E = self._field_errors(frame, meas, few)
        logw = np.full(len(meas.rho), -np.inf)
        logw[few] = -np.log1p(E / (2.0 * self.opt.sigma_s**2)) / self.opt.sigma**2
        return pf.normalise(logw)

    def _update_occlusion(self, meas: Measurement) -> None:
        n_bad = int(np.count_nonzero(meas.bad))
        self.occluded = n_bad > len(meas.bad) / 2
        # The spread grows while nothing fits; once a particle fits again it restarts, so the
        # cloud gathers around the object and the next frame can end the occlusion.
        self.occluded_frames = self.occluded_frames + 1 if self.occluded and n_bad == len(meas.bad) else 0

    # -- estimate -----------------------------------------------------------------------------------
    def _estimate(self, frame, meas: Measurement, w: np.ndarray):
        """The weighted mean (or best particle), refined by a short search when not occluded;
        ``(p, c, E or None, residual (m,) or None)`` (E and the residual where it was refined)."""
        x = np.hstack([meas.P, meas.C])
        est = pf.weighted_mean(x, w) if self.opt.estimate == "mean" else pf.best_particle(x, w)
        p, c = est[:4], est[4:]
        error = residual = None
        if self.opt.refine_iterations > 0 and not self.occluded:
            fit = self.fitter.fit(frame, p, c, max_iter=self.opt.refine_iterations)
            p, c, error, residual = fit.pose, fit.appearance, fit.error, fit.residual
        scale = sh.pose_scale(p)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(c)) and scale > 1e-6) and self.p_est is not None:
            # every particle was implausible and the estimate degenerated: keep the last one
            p, c, error, residual = self.p_est, self.c_est, None, None
        return p, c, error, residual

    def _estimate_fits(self, frame, p, c) -> bool:
        """Whether the estimate fits the frame; the next prediction uses the AAM update (eq. 14)
        when not occluded, and also while the occlusion flag is still up but the estimate itself
        fits again (the object reappears)."""
        if not self.occluded:
            return True
        if not self.opt.resume_early:
            return False
        est = self._measure(frame, p[None], c[None])
        return not bool(est.bad[0])

    def _found_while_occluded(self, frame, meas: Measurement, p, c, info: dict):
        """While most particles fit badly: the estimate ``p, c`` (or, where it does not fit, the
        best particle), refined by the short search, where it passes the fit check:
        ``(p, c, E)``; else ``None`` (the check's verdict goes into ``info``). As an occluder
        leaves, the cloud lags on its edge and only the few recovered particles fit, but they
        can be the object again."""
        if not self.estimate_fits:
            best = int(np.argmin(meas.rho))
            if meas.bad[best]:
                return None
            p, c = meas.P[best], meas.C[best]
        if self.opt.refine_iterations > 0:
            fit = self.fitter.fit(frame, p, c, max_iter=self.opt.refine_iterations)
            p, c, error, residual = fit.pose, fit.appearance, fit.error, fit.residual
        else:
            error, residual = self._error_of(frame, p, c)
        verdict = self.check(error, c, residual)
        info.update(verdict.measures())
        return (p, c, error) if verdict.good else None

    def _finish(self, frame, meas: Measurement) -> FrameResult:
        if self.occluded:
            meas = self._recover(frame, meas)
        field = self._field_ratio(frame, meas)
        lit = field < self.opt.light_field
        if lit:
            # the best particles fit once the light is allowed for: only the implausible are bad
            meas = replace(meas, bad=~np.isfinite(meas.logw))
        weights = self._lit_weights(frame, meas) if lit else self._weights(meas, frame)
        self._update_occlusion(meas)
        p_est, c_est, error, residual = self._estimate(frame, meas, weights.w)
        self.estimate_fits = self._estimate_fits(frame, p_est, c_est)
        info = {"n_bad": int(np.count_nonzero(meas.bad)), "ess": weights.ess, "degenerate": weights.degenerate,
                "min_rho": float(meas.rho.min()), "median_rho": median(meas.rho),
                "n_outside_median": int(median(meas.n_outside)), "particle_field": field}
        state, (p_est, c_est, error) = self._judge(frame, meas, p_est, c_est, error, residual, info)
        seen_twice = state is Visibility.SEEN and self.state is Visibility.SEEN and self.p_est is not None
        self.velocity = p_est[2:] - self.p_est[2:] if seen_twice else np.zeros(2)
        self._enter(state, p_est)
        self.p_est, self.c_est = p_est, c_est
        idx = pf.resample(weights.w, self.rng, self.opt.resampler)
        self.P, self.C = np.take(meas.P, idx, axis=0), np.take(meas.C, idx, axis=0)  # 8x fancy indexing's speed
        info["state"] = self.state.value
        return FrameResult(self.index, self.model.image_shape(p_est, c_est), self.state is not Visibility.SEEN, error,
                           p_est, c_est, info)

    def _judge(self, frame, meas: Measurement, p, c, error, residual, info: dict):
        """The frame's :class:`Visibility` (before ``LOST``, which :meth:`_enter` tells) and the
        estimate ``(p, c, E or None)`` to report with it (``error``, ``residual``: the refined
        estimate's, where it was refined)."""
        if self.occluded:
            found = self._found_while_occluded(frame, meas, p, c, info) if self.opt.verify else None
            # the object as trained is seen again: the occlusion is over
            return (Visibility.OCCLUDED, (p, c, error)) if found is None else (Visibility.SEEN, found)
        if self.opt.verify:
            checked, residual = (error, residual) if error is not None else self._error_of(frame, p, c)
            verdict = self.check(checked, c, residual)
            info.update(verdict.measures())
            if not verdict.good:
                # most particles fit, but the estimate is not the object as trained
                return Visibility.PARTLY_SEEN, (p, c, error)
        return Visibility.SEEN, (p, c, error)

    def _enter(self, state: Visibility, p) -> None:
        """The transitions: what a frame judged ``state``, its estimate's pose ``p``, changes."""
        if state is Visibility.SEEN:
            # the next prediction follows the AAM update (eq. 14)
            self.estimate_fits = True
            if not self.occluded:
                self.unseen = 0  # a good estimate: a partial occlusion from here is followed
            self.relocator.found(p)
        else:
            if state is Visibility.PARTLY_SEEN:
                # random-walk next rather than follow the AAM update onto the occluder
                self.estimate_fits = False
            self.relocator.missed()
            if 0 < self.opt.redetect_after <= self.relocator.lost_frames:
                state = Visibility.LOST
        self.state = state

    def _restart(self, fit) -> None:
        """Put the cloud around a fit (the first frame's, or one a search found) and end any
        occlusion."""
        self.p_est, self.c_est = fit.pose, fit.appearance
        self.P, self.C = self._around(fit.pose, fit.appearance)
        self.occluded, self.occluded_frames, self.estimate_fits, self.state = False, 0, True, Visibility.SEEN
        self.unseen = 0
        self.velocity = np.zeros(2)
        self.relocator.found(fit.pose)

    def _error_of(self, frame, p, c) -> tuple[float, np.ndarray]:
        """``E`` and the residual ``(m,)`` of one state."""
        res = self.fitter.residuals(frame, p[None], c[None])
        return float(res.E[0]), res.r[0]

    # -- re-detection ---------------------------------------------------------------------------------
    @property
    def detector(self):
        """The global search (:attr:`relocator`'s, made on first use)."""
        return self.relocator.detector

    def _redetect(self, frame, res: FrameResult) -> FrameResult:
        """Where due, search the whole frame; where the object is found, restart the filter on it."""
        det = self.relocator.relocate(frame, res.info)
        if det is None:
            return res
        fit = det.fit
        self._restart(fit)
        res.info["state"] = self.state.value
        return FrameResult(self.index, fit.shape, False, fit.error, fit.pose, fit.appearance, res.info)

    # -- the tracker ------------------------------------------------------------------------------
    def _start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        self.rng = np.random.default_rng(self.opt.seed)  # each track from the seed: the same video, the same track
        fh = self.backend.as_frame(frame)
        self._restart(self.fitter.fit_from_shape(fh, init_shape))
        return self._finish(fh, self._measure(fh, self.P, self.C, cloud=True))

    def _step(self, frame) -> FrameResult:
        self.index += 1
        fh = self.backend.as_frame(frame)
        P, C = self._predict(fh)
        return self._redetect(fh, self._finish(fh, self._measure(fh, P, C, cloud=True)))
