"""The AAM-based particle filter (Hoffmann, Herbst and Hunter 2007, section 4; after Hamlaoui and
Davoine 2005), with occlusion detection.

State ``x = [p, c]`` (pose and appearance). Each frame:

- prediction, eq. 14: every particle starts at the previous estimate moved by one AAM update
  computed on the new frame (``[R_p; R_c] dg``, ``dg`` the residual of the estimate sampled in
  the new frame), plus process noise ``S u``; while occluded, eq. 15: each particle random-walks
  from its own previous state;
- measurement: the backend's fused ``score`` gives ``E`` (eq. 4) and the Lorentzian
  ``rho = log(1 + E / 2 sigma_s^2)`` (eq. 16) of every particle; log-weights ``-rho / sigma^2``
  (eq. 17); a particle with more than half its samples off the image is implausible (-inf);
- occlusion: declared when more than half of the particles have ``rho`` above the threshold;
  when all of them do, the frame carries no information about the object and the weights are
  uniform;
- estimate: the weighted mean (or the best particle), optionally refined by a short AAM search
  when not occluded; then resampling.

Noise is composed in the reference frame like the AAM update, with the translation given in
image pixels (converted by the estimate's scale), the scale relative, the rotation in radians
and each appearance parameter in units of its training standard deviation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .. import particles as pf
from .. import shapes as sh
from ..backends import Backend
from ..errors import InputError
from ..fitting import Fitter
from ..model import AppearanceModel, apply_update
from .base import FrameResult, Tracker


@dataclass(frozen=True)
class PFOptions:
    """Options of the AAM particle filter; ``None`` means the default derived from the model.

    n_particles : particles per frame.
    resampler : a name of :data:`aamtrack.particles.RESAMPLERS`.
    translation_noise : std of the translation noise, image pixels (default: 2% of the object's
        current size in the image).
    scale_noise : std of the relative scale noise (default 0.01).
    rotation_noise : std of the rotation noise, radians (default 0.01).
    appearance_noise : std of each appearance parameter's noise, in its training std (default 0.1).
    sigma_s : Lorentzian scale of eq. 16 (default ``sqrt(E_ref / 2)``, ``E_ref`` the median error
        of small perturbations of the training images, so ``rho = log 2`` there).
    sigma : weight temperature of eq. 17 (default 0.2: ``sigma^2 = 0.04``).
    occlusion_threshold : the ``rho`` above which a particle fits badly (default: ``rho`` at
        ``E = 0.8 m``, i.e. a normalised correlation of about 0.6 with the model texture).
    estimate : ``"mean"`` (weighted mean) or ``"best"`` (largest weight).
    refine_iterations : AAM search iterations refining the estimate when not occluded (default 3;
        0: the paper's plain filter). bench/tracking.py: it cuts the median error about 3x for
        about 20% of the frame rate.
    occlusion_spread : while occluded, the process noise grows by this much per occluded frame
        (factor ``1 + occlusion_spread * frames``, at most ``max_spread``), so that the cloud
        keeps covering where a hidden object may have moved (0: the paper's fixed eq. 15 noise).
    max_spread : the largest noise factor while occluded.
    recovery_updates : while occluded, this many of the best-fitting particles also take one AAM
        update step and replace the worst ones, so that particles near a reappearing object are
        pulled onto it (0: the paper's pure random walk).
    seed : seed of the tracker's random generator.
    """

    n_particles: int = 1000
    resampler: str = "systematic"
    translation_noise: float | None = None
    scale_noise: float | None = None
    rotation_noise: float | None = None
    appearance_noise: float | None = None
    sigma_s: float | None = None
    sigma: float | None = None
    occlusion_threshold: float | None = None
    estimate: str = "mean"
    refine_iterations: int = 3
    occlusion_spread: float = 0.25
    max_spread: float = 4.0
    recovery_updates: int = 20
    seed: int = 0


def resolve_options(model: AppearanceModel, opt: PFOptions) -> PFOptions:
    """Fill every ``None`` of ``opt`` with its model-derived default; check the values."""
    if opt.n_particles < 1:
        raise InputError(f"--particles must be at least 1, got {opt.n_particles}")
    if opt.resampler not in pf.RESAMPLERS:
        raise InputError(f"unknown resampler {opt.resampler!r}; choose one of {', '.join(pf.RESAMPLERS)}")
    if opt.estimate not in ("mean", "best"):
        raise InputError(f"estimate must be 'mean' or 'best', got {opt.estimate!r}")
    for name in ("sigma_s", "sigma", "occlusion_threshold"):
        v = getattr(opt, name)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise InputError(f"{name} must be a positive number, got {v}")
    for name in ("seed", "recovery_updates"):
        if getattr(opt, name) < 0:
            raise InputError(f"{name} must be non-negative, got {getattr(opt, name)}")
    m = model.n_pixels
    e_ref = float(model.stats.get("E_small_perturbation_median", 0.4 * m)) or 0.4 * m
    sigma_s = opt.sigma_s if opt.sigma_s is not None else float(np.sqrt(e_ref / 2))
    thr = opt.occlusion_threshold if opt.occlusion_threshold is not None else float(np.log1p(0.8 * m / (2 * sigma_s**2)))
    out = replace(
        opt,
        scale_noise=0.01 if opt.scale_noise is None else opt.scale_noise,
        rotation_noise=0.01 if opt.rotation_noise is None else opt.rotation_noise,
        appearance_noise=0.1 if opt.appearance_noise is None else opt.appearance_noise,
        sigma_s=sigma_s,
        sigma=0.2 if opt.sigma is None else opt.sigma,
        occlusion_threshold=thr,
    )
    for name in ("translation_noise", "scale_noise", "rotation_noise", "appearance_noise"):
        if getattr(out, name) is not None and not getattr(out, name) >= 0:
            raise InputError(f"{name} must be non-negative, got {getattr(out, name)}")
    return out


class AAMParticleFilter(Tracker):
    """The AAM-based particle filter; see the module docstring."""

    name = "aam-pf"

    def __init__(self, model: AppearanceModel, backend: Backend | None = None, options: PFOptions | None = None,
                 max_iter: int = 30, **kwargs):
        opt = options or PFOptions(**{k: v for k, v in kwargs.items() if k in PFOptions.__dataclass_fields__})
        self.model = model
        self.opt = resolve_options(model, opt)
        self.fitter = Fitter(model, backend, max_iter=max_iter)
        self.backend = self.fitter.backend
        self.R = model.update_matrix()
        self.rng = np.random.default_rng(self.opt.seed)
        self.index = -1
        self.occluded = False
        self.occluded_frames = 0
        self.estimate_fits = True

    # -- helpers ------------------------------------------------------------------------------------
    def _noise(self, n: int, pose_scale: np.ndarray, factor: float = 1.0):
        """Reference-frame pose steps ``(n, 4)`` and appearance steps ``(n, k)``.

        ``pose_scale`` (scalar or ``(n,)``): the scale of the poses the steps are composed with,
        which converts a translation in image pixels into reference-frame units."""
        o = self.opt
        u = self.rng.standard_normal((n, 4 + self.model.n_modes)) * factor
        ds = 1 + o.scale_noise * u[:, 0]
        da = o.rotation_noise * u[:, 1]
        if o.translation_noise is None:
            t = 0.02 * self.model.reference_size  # 2% of the object's size, whatever its scale
        else:
            t = o.translation_noise / np.maximum(pose_scale, 1e-6)
        dp = np.stack([ds * np.cos(da) - 1, ds * np.sin(da), t * u[:, 2], t * u[:, 3]], axis=1)
        dc = o.appearance_noise * self.model.appearance_sd * u[:, 4:]
        return dp, dc

    def _measure(self, fh, P, C):
        m = self.model
        C = m.clip_appearance(C)
        res = self.backend.score(fh, m.image_shape(P, C), C, self.opt.sigma_s)
        rho = np.asarray(res.rho, dtype=np.float64)
        off = res.n_outside > 0.5 * m.n_pixels
        bad = (rho > self.opt.occlusion_threshold) | off | ~np.isfinite(rho)
        logw = -rho / self.opt.sigma**2
        logw[off | ~np.isfinite(rho)] = -np.inf
        return C, rho, logw, bad, res

    def _estimate(self, P, C, w):
        x = np.hstack([P, C])
        est = pf.weighted_mean(x, w) if self.opt.estimate == "mean" else pf.best_particle(x, w)
        return est[:4], est[4:]

    def _damped_update(self, fh, P, C):
        """One AAM update of each state ``P (K, 4)``, ``C (K, k)`` with the damping schedule
        (the first step that lowers E is taken); all candidates sampled in one backend call."""
        m = self.model
        K = len(P)
        r, E, _ = self.fitter.residuals(fh, P, C)
        delta = r @ self.R.T  # (K, 4 + k)
        D = self.fitter.damping
        Pk, Ck = apply_update(np.repeat(P, len(D), axis=0), np.repeat(C, len(D), axis=0), np.tile(D, K)[:, None] * np.repeat(delta, len(D), axis=0))
        Ck = m.clip_appearance(Ck)
        _, Ek, _ = self.fitter.residuals(fh, Pk, Ck)
        Ek = Ek.reshape(K, len(D))
        better = Ek < E[:, None]
        first = np.where(better.any(axis=1), np.argmax(better, axis=1), -1)
        rows = np.arange(K) * len(D) + np.maximum(first, 0)
        keep = first >= 0
        return np.where(keep[:, None], Pk[rows], P), np.where(keep[:, None], Ck[rows], C)

    def _recover(self, fh, P, C, rho, logw, bad, res):
        """While occluded: the best particles take one AAM update and replace the worst."""
        K = min(self.opt.recovery_updates, len(P) // 2)
        if K <= 0:
            return P, C, rho, logw, bad, res
        order = np.argsort(rho)
        best, worst = order[:K], order[-K:]
        Pu, Cu = self._damped_update(fh, P[best], C[best])
        Cu, rho_u, logw_u, bad_u, res_u = self._measure(fh, Pu, Cu)
        # Only updates that reach a good fit replace particles: on an occluder the update steps
        # follow its texture, and letting them in would drag the cloud along with it.
        good = ~bad_u
        if not np.any(good):
            return P, C, rho, logw, bad, res
        Pu, Cu, rho_u, logw_u, bad_u = Pu[good], Cu[good], rho_u[good], logw_u[good], bad_u[good]
        worst = worst[: int(good.sum())]
        P, C, rho, logw, bad = P.copy(), C.copy(), rho.copy(), logw.copy(), bad.copy()
        P[worst], C[worst], rho[worst], logw[worst], bad[worst] = Pu, Cu, rho_u, logw_u, bad_u
        n_out = np.asarray(res.n_outside).copy()
        n_out[worst] = res_u.n_outside[good]
        return P, C, rho, logw, bad, type(res)(res.E, rho, n_out)

    def _finish(self, fh, P, C, rho, logw, bad, res) -> FrameResult:
        if self.occluded:
            P, C, rho, logw, bad, res = self._recover(fh, P, C, rho, logw, bad, res)
        if np.all(bad):
            # Every particle is an outlier: the frame says nothing about where the object is
            # (the differences in rho are the occluder's texture), so the weights stay uniform
            # and the cloud keeps random-walking around where the object was last seen.
            logw = np.where(np.isfinite(logw), 0.0, logw)
        weights = pf.normalise(logw)
        n_bad = int(np.sum(bad))
        self.occluded = n_bad > self.opt.n_particles / 2
        # The spread grows while nothing fits; once a particle fits again it restarts, so the
        # cloud gathers around the object and the next frame can end the occlusion.
        self.occluded_frames = self.occluded_frames + 1 if self.occluded and n_bad == len(bad) else 0
        p_est, c_est = self._estimate(P, C, weights.w)
        error = None
        if self.opt.refine_iterations > 0 and not self.occluded:
            fit = self.fitter.fit(fh, p_est, c_est, max_iter=self.opt.refine_iterations)
            p_est, c_est, error = fit.pose, fit.appearance, fit.error
        scale, _ = sh.pose_scale_angle(p_est)
        if not (np.all(np.isfinite(p_est)) and np.all(np.isfinite(c_est)) and scale > 1e-6):
            # every particle was implausible and the estimate degenerated: keep the last one
            p_est, c_est = self.p_est, self.c_est
        self.p_est, self.c_est = p_est, c_est
        # The next prediction uses the AAM update (eq. 14) when not occluded, and also while the
        # occlusion flag is still up but the estimate itself fits again (the object reappears).
        if self.occluded:
            est = self.backend.score(fh, self.model.image_shape(p_est, c_est)[None], c_est[None], self.opt.sigma_s)
            self.estimate_fits = bool(est.rho[0] <= self.opt.occlusion_threshold and est.n_outside[0] <= 0.5 * self.model.n_pixels)
        else:
            self.estimate_fits = True
        idx = pf.resample(weights.w, self.rng, self.opt.resampler)
        self.P, self.C = P[idx], C[idx]
        info = {"n_bad": n_bad, "ess": weights.ess, "degenerate": weights.degenerate, "min_rho": float(np.min(rho)),
                "median_rho": float(np.median(rho)), "n_outside_median": int(np.median(res.n_outside))}
        shape = self.model.image_shape(p_est, c_est)
        return FrameResult(self.index, shape, self.occluded, error, p_est, c_est, info)

    # -- the tracker ------------------------------------------------------------------------------
    def start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        fh = self.backend.upload(frame)
        fit = self.fitter.fit_from_shape(fh, init_shape)
        self.p_est, self.c_est = fit.pose, fit.appearance
        n = self.opt.n_particles
        dp, dc = self._noise(n, sh.pose_scale_angle(fit.pose)[0])
        P, C = apply_update(np.broadcast_to(fit.pose, (n, 4)), np.broadcast_to(fit.appearance, (n, self.model.n_modes)), np.hstack([dp, dc]))
        C, rho, logw, bad, res = self._measure(fh, P, C)
        return self._finish(fh, P, C, rho, logw, bad, res)

    def step(self, frame) -> FrameResult:
        self.index += 1
        fh = self.backend.upload(frame)
        n = self.opt.n_particles
        m = self.model
        if self.estimate_fits:
            # eq. 14: the previous estimate moved by one AAM update on the new frame, plus noise
            Pu, Cu = self._damped_update(fh, self.p_est[None], self.c_est[None])
            base_p, base_c = Pu[0], Cu[0]
            dp, dc = self._noise(n, sh.pose_scale_angle(base_p)[0])
            P, C = apply_update(np.broadcast_to(base_p, (n, 4)), np.broadcast_to(base_c, (n, m.n_modes)), np.hstack([dp, dc]))
        else:
            # eq. 15: a random walk of every particle, its spread growing while the object is hidden
            factor = min(1.0 + self.opt.occlusion_spread * self.occluded_frames, self.opt.max_spread)
            dp, dc = self._noise(n, sh.pose_scale_angle(self.P)[0], factor)
            P, C = apply_update(self.P, self.C, np.hstack([dp, dc]))
        C, rho, logw, bad, res = self._measure(fh, P, C)
        return self._finish(fh, P, C, rho, logw, bad, res)
