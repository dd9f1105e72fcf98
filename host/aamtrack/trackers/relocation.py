"""Finding a lost object again: what aam-pf and AC-AAM keep between frames for it.

A tracker tells its :class:`Relocator` each frame whether the object was seen (:meth:`found`,
with the pose it was seen at) or not (:meth:`missed`). After ``redetect_after`` frames in a row
without it, every ``redetect_every``-th frame is due for a global search of the frame
(:meth:`relocate`, :class:`~aamtrack.detection.Detector` on the
:data:`~aamtrack.detection.TRACKING_SEARCH` grid, around the scale the object was last seen
at: the estimate may have wandered onto an occluder meanwhile).
"""

from __future__ import annotations

from .. import shapes as sh
from ..detection import Detection, Detector, FitCheck, redetection_due, tracking_detector
from ..fitting import Fitter


class Relocator:
    """The lost-frame count, the last good scale, the global search (made on first use) and
    when to run it, for a tracker searching with ``fitter`` and judging fits with ``check``."""

    def __init__(self, fitter: Fitter, check: FitCheck, redetect_after: int, redetect_every: int):
        self.fitter, self.check = fitter, check
        self.redetect_after, self.redetect_every = int(redetect_after), int(redetect_every)
        #: frames in a row on which the object was not seen
        self.lost_frames = 0
        #: the pose scale at which the object was last seen (``None`` before the first frame)
        self.last_scale: float | None = None
        self._detector: Detector | None = None

    @property
    def detector(self) -> Detector:
        """The global search (made on first use: most tracks never need it)."""
        if self._detector is None:
            self._detector = tracking_detector(self.fitter, self.check)
        return self._detector

    def found(self, pose) -> None:
        """The object was seen at ``pose (4,)``: the count restarts, the scale is remembered."""
        self.lost_frames = 0
        self.last_scale = float(sh.pose_scale(pose))

    def missed(self) -> None:
        """The object was not seen on this frame."""
        self.lost_frames += 1

    @property
    def due(self) -> bool:
        """Whether this frame runs the global search (:func:`~aamtrack.detection.redetection_due`)."""
        return redetection_due(self.lost_frames, self.redetect_after, self.redetect_every)

    def search(self, frame, **where) -> Detection:
        """The detector's search of ``frame`` around the last good scale (``where``: a
        neighbourhood, :meth:`~aamtrack.detection.Detector.detect`'s ``centre``, ``radius``,
        ``candidates``)."""
        return self.detector.detect(frame, scale=self.last_scale, **where)

    def relocate(self, frame, info: dict) -> Detection | None:
        """Where due, the global search of ``frame``: its detection where the fit passes the
        check, else ``None`` (``info`` gets ``redetected`` and ``detection_ms``)."""
        if not self.due:
            return None
        det = self.search(frame)
        info.update(redetected=bool(det.verdict.good), detection_ms=1e3 * det.seconds)
        return det if det.verdict.good else None
