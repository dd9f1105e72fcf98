"""The deterministic AAM tracker (Stegmann 2001): the AAM search on each frame, started from the
previous frame's result, at the model's finest pyramid level as every tracker searches. No
occlusion detection: it is the baseline that fails under occlusion (Hoffmann et al. 2007,
Fig. 1)."""

from __future__ import annotations

from ..backends import Backend
from ..device_model import DeviceModel
from ..fitting import DEFAULT_MAX_ITER, TRACKING_TOL, Fitter
from ..model import AppearanceModel
from .base import FrameResult, Tracker


class AAMTracker(Tracker):
    """Deterministic AAM tracker. ``max_iter``: search iterations per frame."""

    name = "aam"

    def __init__(self, model: AppearanceModel | DeviceModel, backend: Backend | None = None,
                 max_iter: int = DEFAULT_MAX_ITER):
        self.device = DeviceModel.of(model, backend)
        self.model = self.device.model
        # trackers search the finest level
        self.fitter = Fitter(self.device, max_iter=max_iter, tol=TRACKING_TOL, pyramid=False)
        self.backend = self.device.backend
        self.index = -1
        self.pose = None
        self.appearance = None

    def _result(self, fit) -> FrameResult:
        self.pose, self.appearance = fit.pose, fit.appearance
        return FrameResult(self.index, fit.shape, False, fit.error, fit.pose, fit.appearance,
                           {"iterations": fit.iterations, "n_outside": fit.n_outside})

    def _start(self, frame, init_shape) -> FrameResult:
        self.index = 0
        return self._result(self.fitter.fit_from_shape(frame, init_shape))

    def _step(self, frame) -> FrameResult:
        self.index += 1
        return self._result(self.fitter.fit(frame, self.pose, self.appearance))
