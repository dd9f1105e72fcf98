"""One video tracked into files: what ``aamtrack track`` does, and each task of ``aamtrack batch``.

:func:`track_video` opens the video, starts the tracker (from a shape, or ``init="auto"``: the
global search of the first frame), writes the track CSV (atomically: a complete file or none)
and, if asked, the overlay video and the plot. The command line and the batch mode call the same
function, so a batch's CSV is byte-identical to ``aamtrack track``'s with the same options.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import AamtrackError, InputError, OutputError
from .trackers import DEFAULT_TRACKER

log = logging.getLogger("aamtrack")


@dataclass(frozen=True)
class TrackRun:
    """What one video gave: ``frames`` tracked, ``seconds`` of tracking (model and video opened
    before), ``occluded`` frames reported occluded, ``no_estimate`` frames without an estimate,
    ``reported_frames`` the frame count the container claims (``None`` where it does not say) and
    ``stopped_early`` where reading stopped before it (a corrupt or truncated file)."""

    output: Path
    frames: int
    seconds: float
    occluded: int
    no_estimate: int
    reported_frames: int | None
    stopped_early: bool

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


class TrackInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`track_video`: ``rows`` frames were written; ``kept`` is the file
    that holds them (``<stem>.incomplete.csv``), or ``None``."""

    def __init__(self, rows: int, kept: Path | None):
        super().__init__(f"interrupted after {rows} frames")
        self.rows, self.kept = rows, kept


def read_init(path, n_points: int) -> np.ndarray:
    """The first frame's landmarks ``(n, 2)`` from a ``.pts``/``.asf`` file, checked against the model."""
    from .checks import as_shape
    from .landmarks import read_landmarks

    pts = read_landmarks(path)
    if len(pts) != n_points:
        raise InputError(f"{path}: {len(pts)} points, but the model has {n_points}")
    return as_shape(pts, str(path), n_points)


def find_object(device, frame, what: str) -> np.ndarray:
    """``--init auto``: the object's shape ``(n, 2)`` on ``frame`` by the global search of
    ``device`` (a :class:`~aamtrack.device_model.DeviceModel`), logged (a warning where the fit
    fails the check: the track starts there anyway)."""
    from .detection import Detector
    from .fitting import Fitter

    det = Detector(Fitter(device)).detect(frame)
    v = det.verdict
    text = (f"--init auto: {what}: {det.n_hypotheses} hypotheses in {1e3 * det.seconds:.0f} ms; best fit at "
            f"({det.fit.shape[:, 0].mean():.1f}, {det.fit.shape[:, 1].mean():.1f}), E {v.error_ratio:.2f} of the "
            f"training perturbations', appearance {v.appearance_sd:.2f} sd")
    if v.good:
        log.info("%s", text)
    else:
        log.warning("%s: it fails the fit check (the object may not be in view); starting there anyway", text)
    return det.fit.shape


def track_video(video, model, init, output, tracker: str = DEFAULT_TRACKER, backend=None, *, options: dict | None = None,
                paper: bool = False, max_iter: int | None = None, overlay=None, plot=None, force: bool = False,
                progress: Callable[[int, int | None], None] | None = None) -> TrackRun:
    """Track ``video`` (a file OpenCV reads, or a folder of frames) with ``model`` (an
    :class:`~aamtrack.model.AppearanceModel`) from ``init`` (a ``.pts`` path, an ``(n, 2)``
    array of x, y pixels, or ``"auto"``) into ``output`` (the track CSV); ``overlay`` (.mp4/.avi)
    and ``plot`` (.png) are optional. ``options``: the tracker's option fields by name;
    ``progress(done, total)`` is called after each frame (``total``: the container's count or
    ``None``).

    ``model`` may also be a :class:`~aamtrack.device_model.DeviceModel` on ``backend`` (a
    batch worker's, prepared once for all its videos).

    Bad input raises :class:`~aamtrack.errors.InputError` (with the rows kept so far, marked
    incomplete); Ctrl-C raises :class:`TrackInterrupted`; nothing half-written is left under
    ``output``'s name.
    """
    from . import render
    from .device_model import DeviceModel
    from .output import TrackWriter, check_writable
    from .trackers import make_tracker
    from .video import FrameSource

    given = model
    model = given.model if isinstance(given, DeviceModel) else given

    for out in (output, overlay, plot):
        if out is not None:
            check_writable(out, force=force)
    auto = isinstance(init, str) and init == "auto"
    if auto:
        init_shape = None
    elif isinstance(init, (str, Path)):
        init_shape = read_init(init, model.n_points)
    else:
        from .checks import as_shape

        init_shape = as_shape(init, "initial shape", model.n_points)
    source = FrameSource.open(video)
    tracker_ = make_tracker(tracker, given, backend, max_iter=max_iter, paper=paper, **(options or {}))

    frames = iter(source)
    if auto:
        first = next(frames, None)
        if first is None:
            raise InputError(f"{video}: no frames to find the object in")
        # the tracker's model on its backend (the contour tracker alone has none: made here)
        device = getattr(tracker_, "device", None) or DeviceModel.of(given, tracker_.backend)
        init_shape = find_object(device, first[1], f"{video} frame 0")
        frames = itertools.chain([first], frames)

    writer = TrackWriter(output, model.n_points, force=force)
    over = render.OverlayWriter(overlay, fps=source.fps, force=force) if overlay else None
    shapes, flags = [], []
    t0 = time.perf_counter()
    try:
        for frame, res in tracker_.track_with_frames(frames, init_shape):
            writer.write(res.index, res.occluded, res.shape)
            if over is not None:
                over.write(render.annotate(frame, res.index, res.shape, res.occluded, closed=model.contour.closed,
                                           contour=res.info.get("contour"), title=tracker))
            shapes.append(res.shape)
            flags.append(res.occluded)
            if progress is not None:
                progress(res.index + 1, source.reported_count)
            log.debug("frame %d: occluded=%d E=%s %s", res.index, res.occluded, res.error, res.info)
    except BaseException as e:
        if over is not None:
            over.abandon()
        kept = writer.abandon(keep=not isinstance(e, OutputError))  # a full disk keeps nothing, not half a row
        if isinstance(e, KeyboardInterrupt):
            raise TrackInterrupted(writer.rows, kept) from None
        if isinstance(e, AamtrackError) and not isinstance(e, OutputError):
            where = f"the rows so far are in {kept}" if kept else "nothing was kept"
            raise InputError(f"{e} (stopped after {writer.rows} frames; {where})") from None
        raise
    seconds = time.perf_counter() - t0
    path = writer.commit()
    if over is not None:
        over.commit()
    if plot:
        render.write_image(plot, render.track_plot(shapes, np.array(flags)), force=force)
    no_estimate = sum(1 for s in shapes if s is None or not np.all(np.isfinite(np.asarray(s, dtype=np.float64))))
    return TrackRun(path, writer.rows, seconds, int(np.sum(flags)), no_estimate, source.reported_count,
                    bool(source.stopped_early))
