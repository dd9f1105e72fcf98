"""AC-AAM (Sung and Kim 2006; Hoffmann, Herbst and Hunter 2007, section 3.3).

Each frame the AC tracker's estimate ``x_e`` gives the contour ``Q_e = W x_e + Q0`` (eq. 13),
which initialises an AAM search (pose and shape from the contour by Procrustes and projection
onto the shape model, appearance from the texture sampled there); the AAM result is the output
and re-initialises the AC tracker. While the object is occluded the AAM result is not output:
the frame has no estimate (``shape`` is ``None``, ``occluded`` is set).

Who says the object is occluded:

- the paper (``verify=False``): the AC tracker's own test, most normals finding no edge. On real
  footage this fails both ways: a face's jaw has weak edges, so the test fires on visible frames
  and the contour random-walks away; a textured occluder is all edges, so it never fires;
- by default, the AAM fit itself (:class:`~aamtrack.detection.FitCheck`): a frame is occluded
  where no search reaches a fit that passes the check. The searches start from the AC estimate
  and, where that fails, from the last good fit; on the frames of an occlusion also from the
  ``restarts`` best places of a local search (:class:`~aamtrack.detection.Detector` restricted
  to a square around the last good fit, as wide as the contour's noise has grown). While
  occluded the contour random-walks blind (the edges are the occluder's), its noise growing by ``occlusion_spread``
  per frame up to ``max_spread``; after ``redetect_after`` occluded frames, every
  ``redetect_every``-th frame runs the global search (:class:`~aamtrack.detection.Detector`),
  and a detection that passes the check restarts the contour there.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .. import shapes as sh
from ..backends import Backend
from ..device_model import DeviceModel
from ..detection import (CheckOptions, FitCheck, accept_appearance_option, accept_error_option, accept_light_option,
                         accept_field_option, accept_outliers_option, redetect_after_option, redetect_every_option,
                         verify_option)
from ..fitting import DEFAULT_MAX_ITER, Fitter
from ..model import AppearanceModel
from ..options import ITERATIONS, option, with_overrides
from .ac import ACOptions, ACTracker
from .base import FrameResult, Tracker, max_spread_option, occlusion_spread_option
from .relocation import Relocator


#: Each frame's AAM search stops its regression phase at a relative step of 3% and finishes with
#: four Levenberg-Marquardt steps (the gradient Jacobian's steps converge further than the
#: regression's small ones), more precise and faster than the other trackers' 1e-4 and two
#: steps (bench/tracking.py --trackers ac-aam; docs/measurements.md).
SEARCH_TOL = 0.03
SEARCH_LM_STEPS = 4


@dataclass(frozen=True)
class ACAAMOptions(ACOptions):
    """The AC tracker's options (:class:`~aamtrack.trackers.ac.ACOptions`) and AC-AAM's own."""

    verify: bool = verify_option()
    accept_error: float = accept_error_option()
    accept_appearance: float = accept_appearance_option()
    accept_light: float = accept_light_option()
    accept_outliers: float = accept_outliers_option()
    accept_field: float = accept_field_option()
    restarts: int = option(2, "while occluded, the searches started each frame from the best places near where the "
                           "object was last seen (0: none; with --verify off: the best contour particles on the frame "
                           "an occlusion ends)", ITERATIONS, metavar="K")
    occlusion_spread: float = occlusion_spread_option(0.25)
    max_spread: float = max_spread_option(3.0)
    redetect_after: int = redetect_after_option()
    redetect_every: int = redetect_every_option()


class ACAAMTracker(Tracker):
    """AC-AAM; ``info["contour"]`` holds the AC contour of every frame for drawing.

    ``options`` (:class:`ACAAMOptions`, or the contour tracker's :class:`ACOptions`) and keyword
    ``overrides`` of its fields; ``max_iter``: the AAM search's iteration limit.
    """

    name = "ac-aam"

    def __init__(self, model: AppearanceModel | DeviceModel, backend: Backend | None = None,
                 options: ACAAMOptions | None = None, max_iter: int = DEFAULT_MAX_ITER, **overrides):
        if isinstance(options, ACOptions) and not isinstance(options, ACAAMOptions):
            # the contour tracker's options alone: AC-AAM's own take their defaults
            options = ACAAMOptions(**{f.name: getattr(options, f.name) for f in dataclasses.fields(ACOptions)})
        self.opt = with_overrides(options, ACAAMOptions, overrides)
        self.device = DeviceModel.of(model, backend)
        self.model = model = self.device.model
        # trackers search the finest level
        self.fitter = Fitter(self.device, max_iter=max_iter, tol=SEARCH_TOL, fine_tune_steps=SEARCH_LM_STEPS,
                             pyramid=False)
        self.backend = self.device.backend
        self.ac = ACTracker(model, self.backend, self.opt)
        self.check = FitCheck(model, CheckOptions.of(self.opt))
        self.index = -1
        self.was_occluded = False
        #: frames in a row without a good fit, the last good fit's scale, the global search
        self.relocator = Relocator(self.fitter, self.check, self.opt.redetect_after, self.opt.redetect_every)
        self.last_good = None  # the last fit that passed the check, (n, 2)

    @property
    def detector(self):
        """The global search (:attr:`relocator`'s, made on first use)."""
        return self.relocator.detector

    def _start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        self.was_occluded = False
        fit = self.fitter.fit_from_shape(frame, init_shape)
        self.ac.reset(fit.shape)
        self.last_good = fit.shape
        self.relocator.found(fit.pose)
        return FrameResult(0, fit.shape, False, fit.error, fit.pose, fit.appearance,
                           {"contour": self.ac.curve(self.ac.estimate), "iterations": fit.iterations})

    def _step(self, frame) -> FrameResult:
        self.index += 1
        if not self.opt.verify:
            return self._paper_step(frame)
        o = self.opt
        lost_frames = self.relocator.lost_frames
        hidden = lost_frames > 0
        spread = min(1.0 + o.occlusion_spread * lost_frames, o.max_spread) if hidden else 1.0
        X, ac_occluded, info = self.ac.advance(frame, spread=spread, blind=hidden)
        info["contour"] = self.ac.curve(X)
        info["contour_occluded"] = bool(ac_occluded)
        fh = self.backend.as_frame(frame)
        fit = self.fitter.fit_from_shape(fh, self.model.shape_from_contour(self.ac.contour(X)))
        verdict = self.check.fit(fit)
        if not verdict.good and self.last_good is not None:
            # the contour may have slipped (weak jaw edges, clutter): the last good fit, where the
            # object was, is the other start
            cand = self.fitter.fit_from_shape(fh, self.last_good)
            v = self.check.fit(cand)
            if v.good or cand.error < fit.error:
                fit, verdict = cand, v
        if not verdict.good and hidden and o.restarts > 0:
            # the object may be back near where it was hidden: a search of the neighbourhood
            # of the last good fit, as wide as the contour's noise has grown
            centre = self.last_good.mean(axis=0)
            radius = 0.5 * spread * float(sh.shape_size(self.last_good))
            det = self.relocator.search(fh, centre=centre, radius=radius, candidates=o.restarts)
            if det.verdict.good:
                fit, verdict = det.fit, det.verdict
        info.update(verdict.measures(), iterations=fit.iterations)
        if not verdict.good:
            self.relocator.missed()
            det = self.relocator.relocate(fh, info)
            if det is not None:
                fit, verdict = det.fit, det.verdict
        if not verdict.good:
            return FrameResult(self.index, None, True, None, None, None, info)
        self.last_good = fit.shape
        self.relocator.found(fit.pose)
        self.ac.reset(fit.shape, keep_template=True)
        return FrameResult(self.index, fit.shape, False, fit.error, fit.pose, fit.appearance, info)

    def _paper_step(self, frame) -> FrameResult:
        """The paper's AC-AAM: the AC tracker's occlusion test switches the AAM off; on the frame
        an occlusion ends the AAM also starts from the ``restarts`` best AC particles and the
        fit of lowest error is kept (after a random walk the cloud is wide)."""
        X, occluded, info = self.ac.advance(frame)
        contour = self.ac.contour(X)
        info["contour"] = self.ac.curve(X)
        if occluded:
            self.was_occluded = True
            return FrameResult(self.index, None, True, None, None, None, info)
        fh = self.backend.as_frame(frame)
        fit = self.fitter.fit_from_shape(fh, self.model.shape_from_contour(contour))
        if self.was_occluded and self.opt.restarts > 0:
            best = np.argsort(self.ac.last_weights)[::-1][: self.opt.restarts]
            for X_i in self.ac.last_particles[best]:
                cand = self.fitter.fit_from_shape(fh, self.model.shape_from_contour(self.ac.contour(X_i)))
                if cand.error < fit.error:
                    fit = cand
        self.was_occluded = False
        self.ac.reset(fit.shape, keep_template=True)
        info["iterations"] = fit.iterations
        return FrameResult(self.index, fit.shape, False, fit.error, fit.pose, fit.appearance, info)
