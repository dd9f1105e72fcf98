"""A model on a device: prepared once for a whole track, its variant fixed before the first
launch, and a track that does not depend on the tuning."""

import hashlib

import numpy as np
import pytest

from aamtrack.backends import NumpyBackend, get_backend
from aamtrack.device_model import DeviceModel, rescore_rows
from aamtrack.errors import BackendUnavailable
from aamtrack.fitting import Fitter
from aamtrack.runner import track_video


def opencl_or_skip():
    try:
        return get_backend("opencl")
    except BackendUnavailable as e:
        pytest.skip(f"no OpenCL device: {e}")


def tables_key(tables):
    """What a prepared table is, by content: two preparations of the same pixels are one key."""
    h = hashlib.sha256(np.ascontiguousarray(tables.pixel_vertices).tobytes())
    h.update(np.ascontiguousarray(tables.mean_texture).tobytes())
    return tables.n_points, tables.n_pixels, h.hexdigest()


class CountingPrepare:
    """Wraps a backend's ``prepare`` and counts each table's preparations."""

    def __init__(self, backend, monkeypatch):
        self.counts: dict = {}
        original = backend.prepare

        def prepare(tables, variant=None):
            key = tables_key(tables)
            self.counts[key] = self.counts.get(key, 0) + 1
            return original(tables, variant=variant)

        monkeypatch.setattr(backend, "prepare", prepare)


@pytest.mark.parametrize("tracker, init", [("aam-pf", "pts"), ("ac-aam", "pts"), ("aam-pf", "auto"), ("aam", "pts")])
def test_a_track_prepares_each_level_and_subset_once(model, sequence_files, tmp_path, monkeypatch, tracker, init):
    """One ``track_video`` (re-detections, the first frame's global search and the coarse
    levels included) prepares every table it uses exactly once: the finest and the coarse
    level, and each pixel subset."""
    be = get_backend("auto")  # the OpenCL kernels where found: the same prepares, 5x faster
    counter = CountingPrepare(be, monkeypatch)
    init_arg = "auto" if init == "auto" else sequence_files["init"]
    opts = {"n_particles": 200} if tracker != "aam" else {}
    track_video(sequence_files["video"], model, init_arg, tmp_path / "t.csv", tracker, be, options=opts)
    assert counter.counts, "nothing was prepared"
    assert max(counter.counts.values()) == 1, counter.counts
    n_levels = len(model.levels)
    # the levels, the finest level's subset (aam-pf's hierarchical scoring) and the search
    # level's (the detector's); never more
    assert n_levels <= len(counter.counts) <= n_levels + 2
    assert len(counter.counts) >= (n_levels + 1 if tracker == "aam-pf" else n_levels)


def test_the_sequence_redetects_so_the_count_covers_it(model, sequence_files, tmp_path):
    """The count above covers a re-detection: the built-in sequence's long occlusion makes
    aam-pf search the whole frame (else the detector's tables would go uncounted)."""
    from aamtrack.trackers import make_tracker
    from aamtrack.video import FrameSource

    from aamtrack.runner import read_init

    tracker = make_tracker("aam-pf", model, get_backend("auto"), n_particles=200)
    init = read_init(sequence_files["init"], model.n_points)
    found = [res.info.get("redetected") for res in tracker.track(FrameSource.open(sequence_files["video"]), init)]
    assert any(r is not None for r in found)


def test_one_device_model_serves_every_fitter_and_level(model):
    """A Fitter of a DeviceModel, its coarser fitters and a detector share its prepared tables."""
    from aamtrack.detection import Detector, tracking_detector, FitCheck

    dev = DeviceModel(model, NumpyBackend())
    fitter = Fitter(dev)
    assert fitter.device is dev and fitter.prepared is dev.prepared
    assert fitter.coarse is not None and fitter.coarse.prepared is dev.coarser.prepared
    det = Detector(fitter)
    assert det.search_device is dev.levels[-1]
    assert tracking_detector(fitter, FitCheck(model)).fitter.device is dev
    assert dev.subset(8) is dev.subset(8)
    assert len(dev.levels) == len(model.levels) and dev.reference_error == model.reference_error
    with pytest.raises(ValueError, match="not on"):
        Fitter(dev, NumpyBackend())
    with pytest.raises(TypeError, match="Backend"):
        DeviceModel(model, "opencl")
    assert "levels" in repr(dev) and len(repr(dev)) < 300


def test_the_variant_is_decided_before_the_first_launch_and_kept(model, tmp_path, monkeypatch):
    """On the OpenCL backend every level and subset of a DeviceModel runs the variant decided
    when it was made, and nothing changes it afterwards (a score, a search)."""
    monkeypatch.setenv("AAMTRACK_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("AAMTRACK_AUTOTUNE", raising=False)
    be = opencl_or_skip()
    dev = DeviceModel(model, be)
    handles = [d.prepared for d in dev.levels] + [dev.subset(8)[0], dev.levels[-1].subset(8)[0]]
    assert all(h.data.variant is dev.variant for h in handles)
    frame = np.random.default_rng(0).uniform(0, 255, (120, 160)).astype(np.float32)
    fitter = Fitter(dev)
    fitter.fit_from_shape(frame, model.mean_shape + [60.0, 40.0])
    shapes = model.image_shape(np.array([[0.0, 0.0, 60.0, 40.0]] * 5), np.zeros((5, model.n_modes)))
    dev.hierarchical_score(frame, shapes, np.zeros((5, model.n_modes)), 10.0, None, 8, 0.2)
    assert all(h.data.variant is dev.variant for h in handles)


@pytest.mark.slow
@pytest.mark.parametrize("tracker", ["aam-pf", "aam"])
def test_a_track_is_the_same_whatever_the_tuning(model, sequence_files, tmp_path, monkeypatch, tracker):
    """A track's CSV is the same byte for byte with an empty tuning cache (it measures), a warm
    one (it reads the choice) and the tuning off (the rule decides)."""
    opencl_or_skip()
    cache = tmp_path / "cache"
    monkeypatch.setenv("AAMTRACK_CACHE", str(cache))
    opts = {"n_particles": 300} if tracker == "aam-pf" else {}
    out = {}
    for run, autotune in (("empty", "1"), ("warm", "1"), ("off", "0")):
        monkeypatch.setenv("AAMTRACK_AUTOTUNE", autotune)
        be = get_backend("opencl")
        csv = tmp_path / f"{run}.csv"
        track_video(sequence_files["video"], model, sequence_files["init"], csv, tracker, be, options=opts)
        out[run] = csv.read_bytes()
        if run == "empty" and be.autotune:
            assert be.tuning is not None and be.tuning["source"] == "measured"
        if run == "warm" and be.autotune:
            assert be.tuning["source"] == "cache"
    assert out["empty"] == out["warm"] == out["off"]


def test_rescore_rows():
    key = np.array([5.0, 1.0, np.inf, 3.0, 2.0, 4.0, 0.5, 7.0, 6.0, 8.0])
    assert sorted(rescore_rows(key, 0.3)) == [1, 4, 6]
    assert sorted(rescore_rows(key, 0.3, limit=2)) == [1, 6]
    assert sorted(rescore_rows(key, 0.01)) == [6]  # at least one
    assert sorted(rescore_rows(key, 1.0)) == list(range(10))
