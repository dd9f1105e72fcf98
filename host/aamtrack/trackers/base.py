"""What every tracker returns per frame, and the interface they share."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np

from ..options import AT_LEAST_ONE, COUNT, NON_NEGATIVE, SEED, option
from ..particles import RESAMPLERS


@dataclass
class FrameResult:
    """One frame's output.

    index : 0-based frame number.
    shape : ``(n, 2)`` (x, y) image pixels, or ``None`` when the tracker gives no estimate.
    occluded : whether the tracker declared occlusion on this frame.
    error : ``E`` (eq. 4) of the estimate, when there is one.
    pose, appearance : the AAM state of the estimate, when there is one.
    info : tracker-specific per-frame details (particle statistics, iterations, ...).
    """

    index: int
    shape: np.ndarray | None
    occluded: bool = False
    error: float | None = None
    pose: np.ndarray | None = None
    appearance: np.ndarray | None = None
    info: dict = field(default_factory=dict)


class Tracker(ABC):
    """A tracker consumes frames (grey ``(rows, cols)`` or BGR ``(rows, cols, 3)``, any real
    dtype) and yields one result per frame. :meth:`start` begins a track (again, where one was
    under way); :meth:`step` goes on with it, on frames of the first one's size."""

    name = "abstract"
    #: ``(rows, cols)`` of the track's first frame; ``None`` before :meth:`start`
    frame_size = None

    def start(self, frame: np.ndarray, init_shape: np.ndarray) -> FrameResult:
        """Initialise on the first frame from a starting shape ``(n, 2)``; returns frame 0's result."""
        size = _size_of(frame)
        result = self._start(frame, init_shape)
        self.frame_size = size
        return result

    def step(self, frame: np.ndarray) -> FrameResult:
        """Process the next frame; :class:`~aamtrack.errors.InputError` before :meth:`start`, or
        where the frame's size is not the first frame's (the poses would be in another image)."""
        from ..errors import InputError

        if self.frame_size is None:
            raise InputError(f"the {self.name} tracker has no track to go on with: start() it on a first frame")
        size = _size_of(frame)
        if size is not None and size != self.frame_size:
            raise InputError(f"frame of {size[1]} x {size[0]} pixels, but the track's first frame is "
                             f"{self.frame_size[1]} x {self.frame_size[0]}")
        return self._step(frame)

    @abstractmethod
    def _start(self, frame, init_shape) -> FrameResult:
        """:meth:`start`'s work."""

    @abstractmethod
    def _step(self, frame) -> FrameResult:
        """:meth:`step`'s work."""

    def track(self, frames: Iterable, init_shape: np.ndarray) -> Iterator[FrameResult]:
        """Track over ``frames`` (arrays, or ``(index, array)`` pairs) from ``init_shape`` on the first."""
        for _, res in self.track_with_frames(frames, init_shape):
            yield res

    def track_with_frames(self, frames: Iterable, init_shape: np.ndarray) -> Iterator[tuple[np.ndarray, FrameResult]]:
        """Like :meth:`track`, yielding ``(frame, result)`` so that callers that draw the frame
        (overlays) decode it only once."""
        first = True
        for item in frames:
            frame = item[1] if isinstance(item, tuple) else item
            if first:
                res = self.start(frame, init_shape)
                first = False
            else:
                res = self.step(frame)
            yield frame, res


# -- the option fields every particle tracker has: one declaration, so one flag and one help ----------
def particles_option(default: int):
    return option(default, "particles per frame", COUNT, flag="--particles", metavar="N")


def resampler_option():
    return option("systematic", "resampling scheme", choices=tuple(RESAMPLERS))


def translation_noise_option(default_text: str):
    return option(None, "process noise std of the translation, image pixels", NON_NEGATIVE, metavar="PX",
                  default_text=default_text)


def scale_noise_option(default: float):
    return option(default, "process noise std of the scale, relative", NON_NEGATIVE, metavar="REL")


def rotation_noise_option(default: float):
    return option(default, "process noise std of the rotation, radians", NON_NEGATIVE, metavar="RAD")


def seed_option():
    return option(0, "seed of the random generator (the same seed gives the same track)", SEED)


def occlusion_spread_option(default: float):
    return option(default, "while occluded, the process noise grows by this factor per occluded frame (0: the "
                  "paper's fixed noise)", NON_NEGATIVE)


def max_spread_option(default: float):
    return option(default, "the largest growth factor of the noise while occluded", AT_LEAST_ONE)


def _size_of(frame) -> tuple[int, int] | None:
    """``(rows, cols)`` of a frame: an array, or a backend's uploaded frame
    (:class:`~aamtrack.backends.UploadedImage`); ``None`` for anything else (which the
    tracker's backend refuses)."""
    if hasattr(frame, "width") and hasattr(frame, "height"):
        return int(frame.height), int(frame.width)
    shape = getattr(frame, "shape", None)
    if shape is None or len(shape) < 2:
        return None
    return int(shape[0]), int(shape[1])
