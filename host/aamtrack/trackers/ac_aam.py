"""AC-AAM (Sung and Kim 2006; Hoffmann, Herbst and Hunter 2007, section 3.3).

Each frame the AC tracker's estimate ``x_e`` gives the contour ``Q_e = W x_e + Q0`` (eq. 13),
which initialises an AAM search (pose and shape from the contour by Procrustes and projection
onto the shape model, appearance from the texture sampled there); the AAM result is the output
and re-initialises the AC tracker. While the AC tracker declares occlusion the AAM is switched
off: the frame has no estimate (``shape`` is ``None``, ``occluded`` is set), and the AC tracker
goes on by itself until the occlusion ends. On the frame it ends, the AAM is started from the
AC estimate and from the ``restarts`` best AC particles, and the fit of lowest error is kept:
after a random walk under occlusion the cloud is wide and its mean alone can miss the object.
"""

from __future__ import annotations

import numpy as np

from ..backends import Backend
from ..fitting import DEFAULT_MAX_ITER, Fitter
from ..model import AppearanceModel
from .ac import ACOptions, ACTracker
from .base import FrameResult, Tracker


class ACAAMTracker(Tracker):
    """AC-AAM; ``info["contour"]`` holds the AC contour of every frame for drawing.

    ``options`` (:class:`ACOptions`) and keyword ``overrides`` of its fields go to the contour
    tracker; ``max_iter``: the AAM search's iteration limit; ``restarts``: the AC particles
    that also start a search on the frame an occlusion ends.
    """

    name = "ac-aam"

    def __init__(self, model: AppearanceModel, backend: Backend | None = None, options: ACOptions | None = None,
                 max_iter: int = DEFAULT_MAX_ITER, restarts: int = 5, **overrides):
        self.model = model
        self.fitter = Fitter(model, backend, max_iter=max_iter, pyramid=False)  # trackers search the finest level
        self.backend = self.fitter.backend
        self.ac = ACTracker(model, self.backend, options, **overrides)
        self.restarts = int(restarts)
        self.index = -1
        self.was_occluded = False

    def start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        fit = self.fitter.fit_from_shape(frame, init_shape)
        self.ac.reset(fit.shape)
        return FrameResult(0, fit.shape, False, fit.error, fit.pose, fit.appearance,
                           {"contour": self.ac.curve(self.ac.estimate), "iterations": fit.iterations})

    def step(self, frame) -> FrameResult:
        self.index += 1
        X, occluded, info = self.ac.advance(frame)
        contour = self.ac.contour(X)
        info["contour"] = self.ac.curve(X)
        if occluded:
            self.was_occluded = True
            return FrameResult(self.index, None, True, None, None, None, info)
        fh = self.backend.as_frame(frame)
        fit = self.fitter.fit_from_shape(fh, self.model.shape_from_contour(contour))
        if self.was_occluded and self.restarts > 0:
            best = np.argsort(self.ac.last_weights)[::-1][: self.restarts]
            for X_i in self.ac.last_particles[best]:
                cand = self.fitter.fit_from_shape(fh, self.model.shape_from_contour(self.ac.contour(X_i)))
                if cand.error < fit.error:
                    fit = cand
        self.was_occluded = False
        self.ac.reset(fit.shape, keep_template=True)
        info["iterations"] = fit.iterations
        return FrameResult(self.index, fit.shape, False, fit.error, fit.pose, fit.appearance, info)
