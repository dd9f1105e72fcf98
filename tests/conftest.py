import numpy as np
import pytest
from hypothesis import settings

# Property-based tests draw the same examples on every run, so that a green run stays green.
settings.register_profile("aamtrack", derandomize=True)
settings.load_profile("aamtrack")

from aamtrack import synthetic
from aamtrack.training import train


def bench_module(name: str):
    """A module of ``bench/`` (the benchmarks' own code, not part of the installed package), by name."""
    import importlib.util
    import sys
    from pathlib import Path

    if name in sys.modules:
        return sys.modules[name]
    path = Path(__file__).resolve().parent.parent / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def sequence():
    return synthetic.make_sequence(seed=0)


@pytest.fixture(scope="session")
def model(sequence):
    idx = sequence.training_frames
    return train([sequence.frames[i] for i in idx], [sequence.landmarks[i] for i in idx], contour=sequence.contour)


@pytest.fixture(scope="session")
def model_file(model, tmp_path_factory):
    from aamtrack.modelfile import save_model

    p = tmp_path_factory.mktemp("m") / "model.npz"
    save_model(model, p)
    return p


@pytest.fixture(scope="session")
def sequence_files(sequence, tmp_path_factory):
    return sequence.write(tmp_path_factory.mktemp("sequence"))


def similarity_jitter(points, rng, translation=0.1, scale=0.1, rotation_deg=10.0):
    """Displace a shape by a random similarity: up to `translation` of its size, `scale`, `rotation_deg`."""
    from aamtrack.shapes import shape_size

    size = shape_size(points)
    c = points.mean(axis=0)
    a = np.deg2rad(rng.uniform(-rotation_deg, rotation_deg))
    s = 1 + rng.uniform(-scale, scale)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (points - c) @ rot.T * s + c + rng.uniform(-translation, translation, 2) * size


def opencl_devices() -> list[str]:
    """``"P:D"`` of every OpenCL device found; none (not an error) without pyopencl or a platform."""
    try:
        from aamtrack.backends.opencl import list_devices
        from aamtrack.errors import BackendUnavailable
    except ImportError:
        return []
    try:
        return [f"{pi}:{di}" for pi, di, _, _ in list_devices()]
    except BackendUnavailable:
        return []
