"""aamtrack: occlusion-robust Active Appearance Model tracking.

The three trackers of Hoffmann, Herbst and Hunter, "Occlusions and Active Appearance Models"
(VISAPP 2007): the deterministic AAM tracker, AC-AAM and the AAM-based particle filter, with the
per-particle work in OpenCL kernels and a NumPy reference.

>>> import aamtrack
>>> seq = aamtrack.synthetic.make_sequence()
>>> model = aamtrack.train([seq.frames[i] for i in seq.training_frames],
...                        [seq.landmarks[i] for i in seq.training_frames])  # doctest: +SKIP
"""

__version__ = "0.1.0"

from . import synthetic
from .detection import Detector, FitCheck
from .errors import AamtrackError, BackendUnavailable, InputError, ModelFormatError
from .fitting import Fitter, FitResult
from .landmarks import read_asf, read_landmarks, read_pts, write_asf, write_pts
from .model import AppearanceModel, ContourSpec
from .modelfile import load_model, save_model
from .training import TrainingOptions, train

__all__ = [
    "AamtrackError", "AppearanceModel", "BackendUnavailable", "ContourSpec", "Detector", "FitCheck", "FitResult", "Fitter",
    "InputError",
    "ModelFormatError", "TrainingOptions", "load_model", "read_asf", "read_landmarks", "read_pts", "save_model",
    "synthetic", "train", "write_asf", "write_pts", "__version__",
]
