"""Bad input, faults and numerical edge cases: clear errors, nothing lost, nothing wrong in silence."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aamtrack.backends import NumpyBackend, get_backend
from aamtrack.cli import main
from aamtrack.errors import InputError, ModelFormatError
from aamtrack.landmarks import parse_asf, parse_pts
from aamtrack.modelfile import load_model
from aamtrack.output import read_track
from aamtrack.trackers import AAMParticleFilter, AAMTracker, ACAAMTracker, ACOptions, PFOptions

from tolerances import E_RTOL, OUTSIDE_ATOL


def cli(*argv, timeout=300):
    return subprocess.run([sys.executable, "-m", "aamtrack", *map(str, argv)], capture_output=True, text=True, timeout=timeout)


def one_line_error(p):
    lines = [l for l in p.stderr.splitlines() if l.strip()]
    return p.returncode == 2 and len(lines) == 1 and lines[0].startswith("aamtrack: error:") and "Traceback" not in p.stderr


# -- inputs ------------------------------------------------------------------------------------------
def test_empty_video_is_an_input_error(model_file, sequence_files, tmp_path):
    empty = tmp_path / "empty.avi"
    empty.write_bytes(b"")
    p = cli("track", empty, "-m", model_file, "--init", sequence_files["init"], "-o", tmp_path / "t.csv", "--backend", "numpy", "--tracker", "aam")
    assert one_line_error(p) and "empty.avi" in p.stderr
    assert not (tmp_path / "t.csv").exists()


def test_truncated_video_keeps_the_track_so_far(model_file, sequence_files, tmp_path):
    data = Path(sequence_files["video"]).read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 3])
    out = tmp_path / "t.csv"
    p = cli("track", cut, "-m", model_file, "--init", sequence_files["init"], "-o", out, "--backend", "numpy", "--tracker", "aam", "-q",
            "--tracker", "aam")
    assert p.returncode == 0, p.stderr
    frames, _, shapes = read_track(out)
    assert 0 < len(frames) < 115 and np.all(np.isfinite(shapes))
    assert f"after {len(frames)} of 115 frames" in p.stderr


def test_frames_that_change_size_stop_with_the_rows_so_far(model_file, sequence, sequence_files, tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(6):
        f = sequence.frames[i]
        cv2.imwrite(str(d / f"{i:03d}.png"), f if i < 4 else cv2.resize(f, (200, 150)))
    out = tmp_path / "t.csv"
    p = cli("track", d, "-m", model_file, "--init", sequence_files["init"], "-o", out, "--backend", "numpy", "--tracker", "aam",
            "--tracker", "aam")
    assert one_line_error(p) and "frame 4" in p.stderr and "4 frames" in p.stderr
    assert not out.exists()
    frames, _, _ = read_track(tmp_path / "t.incomplete.csv")
    assert len(frames) == 4


def test_grey_colour_and_16_bit_frames(model_file, sequence, sequence_files, tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(6):
        f = sequence.frames[i]
        img = [f, cv2.cvtColor(f, cv2.COLOR_GRAY2BGR), f.astype(np.uint16) * 257][i % 3]
        cv2.imwrite(str(d / f"{i:03d}.png"), img)
    (d / "readme.txt").write_text("not a frame")
    out = tmp_path / "t.csv"
    assert main(["track", str(d), "-m", str(model_file), "--init", sequence_files["init"], "-o", str(out), "--backend", "numpy", "--tracker", "aam", "-q"]) == 0
    from aamtrack.shapes import normalised_error
    _, _, shapes = read_track(out)
    assert np.all(normalised_error(shapes, sequence.landmarks[:6]) < 0.05)


@pytest.mark.parametrize("content,match", [
    ("version: 1\nn_points: 14\n{\n1 2\n", "truncated"),
    ("version: 1\nn_points: 2\n{\n1 a\n3 4\n}\n", "not a number"),
    ("version: 1\nn_points: 2\n{\n1 nan\n3 4\n}\n", "not finite"),
])
def test_bad_init_files_on_the_command_line(model_file, sequence_files, tmp_path, content, match):
    bad = tmp_path / "bad.pts"
    bad.write_text(content)
    p = cli("track", sequence_files["video"], "-m", model_file, "--init", bad, "-o", tmp_path / "t.csv", "--backend", "numpy", "--tracker", "aam")
    assert one_line_error(p) and match in p.stderr and "bad.pts" in p.stderr


def test_training_landmarks_on_the_command_line(sequence, tmp_path):
    """A landmark that coincides with another in one image is normal (a closed mouth) and
    trains; landmarks off the image are bad input naming the image."""
    from aamtrack.landmarks import write_pts
    imgs = []
    for k, t in enumerate(sequence.training_frames[:3]):
        img = tmp_path / f"t{k}.png"
        cv2.imwrite(str(img), sequence.frames[t])
        lm = sequence.landmarks[t].copy()
        if k == 1:
            lm[5] = lm[6]  # coincident landmarks
        write_pts(img.with_suffix(".pts"), lm)
        imgs.append(img)
    p = cli("train", *imgs, "-o", tmp_path / "m.npz", "--perturbations", "100", "-q")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "m.npz").exists()
    lm = sequence.landmarks[sequence.training_frames[2]].copy()
    lm[3] = [-40.0, 10.0]
    write_pts(imgs[2].with_suffix(".pts"), lm)
    p = cli("train", *imgs, "-o", tmp_path / "m2.npz")
    assert one_line_error(p) and "t2.png" in p.stderr and "outside" in p.stderr
    assert not (tmp_path / "m2.npz").exists()


def test_model_file_that_is_not_a_model(tmp_path, sequence_files):
    p = tmp_path / "x.npz"
    np.save(tmp_path / "x.npy", np.zeros(3))
    os.replace(tmp_path / "x.npy", p)
    with pytest.raises(ModelFormatError, match="single .npy"):
        load_model(p)
    r = cli("track", sequence_files["video"], "-m", p, "--init", sequence_files["init"], "-o", tmp_path / "t.csv")
    assert one_line_error(r)


# -- numerics ----------------------------------------------------------------------------------------
def test_trackers_survive_a_constant_frame_and_recover(model, sequence):
    frames = sequence.frames[:30].astype(np.float32).copy()
    frames[12:15] = 128.0  # a constant frame: zero texture variance
    for tracker in (AAMParticleFilter(model, get_backend("opencl"), PFOptions(n_particles=300, seed=1)),
                    ACAAMTracker(model, get_backend("opencl"), ACOptions(n_particles=200, seed=1)),
                    AAMTracker(model, get_backend("opencl"))):
        res = list(tracker.track(frames, sequence.landmarks[0]))
        for r in res:
            assert r.shape is None or np.all(np.isfinite(r.shape))
        if not isinstance(tracker, AAMTracker):
            assert all(r.occluded for r in res[12:15]), tracker.name
            from aamtrack.shapes import normalised_error
            assert normalised_error(res[-1].shape, sequence.landmarks[29]) < 0.05, tracker.name


def test_extreme_poses_stay_finite(model, sequence):
    from aamtrack.fitting import Fitter
    fitter = Fitter(model, get_backend("opencl"))
    fh = fitter.backend.upload(sequence.frames[0].astype(np.float32))
    c = np.zeros(model.n_modes)
    for p in ([-0.999999, 0.0, 100.0, 100.0], [0.0, 0.0, 1e9, -1e9], [1e4, 0, 0, 0], [-1.0, 0.0, 50.0, 50.0]):
        res = fitter.fit(fh, np.array(p, float), c)
        assert np.all(np.isfinite(res.shape)) and np.isfinite(res.error)


finite_coords = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False, width=32)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_backends_agree_on_arbitrary_particles(model, sequence, data):
    """Random and degenerate particles (collapsed, huge, off the image, NaN): outputs finite and
    the kernel agrees with the reference."""
    n = data.draw(st.integers(1, 9))
    kind = data.draw(st.sampled_from(["jitter", "collapsed", "far", "nan", "huge-scale"]))
    base = sequence.landmarks[0]
    if kind == "jitter":
        shapes = base + np.array(data.draw(st.lists(st.tuples(finite_coords, finite_coords), min_size=n, max_size=n))).reshape(n, 1, 2) * 1e-3
    elif kind == "collapsed":
        shapes = np.broadcast_to(base.mean(axis=0), (n, 14, 2)).copy()
    elif kind == "far":
        shapes = base + np.array(data.draw(st.tuples(finite_coords, finite_coords)))
        shapes = np.broadcast_to(shapes, (n, 14, 2)).copy()
    elif kind == "nan":
        shapes = np.broadcast_to(base, (n, 14, 2)).copy()
        shapes[0, data.draw(st.integers(0, 13))] = np.nan
    else:
        shapes = (base - base.mean(0)) * data.draw(st.floats(1e-6, 1e3)) + base.mean(0)
        shapes = np.broadcast_to(shapes, (n, 14, 2)).copy()
    shapes = shapes.astype(np.float32)
    c = np.array(data.draw(st.lists(st.floats(-3, 3, width=32), min_size=n * model.n_modes, max_size=n * model.n_modes)),
                 dtype=np.float32).reshape(n, model.n_modes)
    frame = sequence.frames[0].astype(np.float32)
    cl_be = get_backend("opencl")
    ref = NumpyBackend()
    got = cl_be.score(cl_be.prepare(model.backend_tables()), frame, shapes, c, 20.0)
    exp = ref.score(ref.prepare(model.backend_tables()), frame, shapes.astype(np.float64), c.astype(np.float64), 20.0)
    assert np.all(np.isfinite(got.E)) and np.all(np.isfinite(got.rho)) and np.all(np.isfinite(exp.E))
    finite = np.all(np.isfinite(shapes.reshape(n, -1)), axis=1)
    rel = np.abs(got.E - exp.E) / np.maximum(exp.E, 1e-6)
    # a shape with a NaN point: the samples that touch it are NaN-positioned, both sides sample 0
    assert np.all(rel[finite] < 10 * E_RTOL), (kind, rel)
    assert np.all(np.abs(got.n_outside - exp.n_outside)[finite] <= OUTSIDE_ATOL)


# -- output safety -----------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigint_keeps_the_rows_so_far(model_file, sequence_files, tmp_path):
    out = tmp_path / "t.csv"
    proc = subprocess.Popen([sys.executable, "-m", "aamtrack", "track", sequence_files["video"], "-m", str(model_file),
                             "--init", sequence_files["init"], "--tracker", "aam-pf", "--particles", "3000", "-o", str(out),
                             "--backend", "numpy", "-v"], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    seen = 0
    while time.time() < deadline:  # wait for a few frames (the -v log) before interrupting
        line = proc.stderr.readline()
        if line.startswith("aamtrack: frame"):
            seen += 1
            if seen >= 3:
                break
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert not out.exists()
    frames, _, _ = read_track(tmp_path / "t.incomplete.csv")
    assert len(frames) >= 3 and "incomplete" in err


# -- fuzzing -----------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_landmark_parsers_raise_only_input_errors(blob):
    text = blob.decode("latin-1")
    for parse in (parse_pts, parse_asf):
        try:
            parse(text)
        except InputError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="0123456789 .-+e{}:\nnaifversion_pt#\r\t", max_size=300))
def test_landmark_parsers_on_near_valid_text(text):
    for parse in (parse_pts, parse_asf):
        try:
            pts = parse(text)
        except InputError:
            continue
        arr = pts if isinstance(pts, np.ndarray) else pts.relative
        assert np.all(np.isfinite(arr))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=2000), st.integers(0, 3))
def test_model_loader_raises_only_model_format_errors(model_file, tmp_path, blob, mode):
    p = tmp_path / "fuzz.npz"
    good = model_file.read_bytes()
    if mode == 0:
        data = blob
    elif mode == 1:  # a valid zip prefix with garbage after it
        data = good[: len(blob) * 50] + blob
    elif mode == 2:  # bytes flipped inside a real model
        arr = bytearray(good)
        for i, b in enumerate(blob[:64]):
            arr[(i * 7919 + b * 31) % len(arr)] ^= b or 1
        data = bytes(arr)
    else:
        data = b"\x93NUMPY" + blob
    p.write_bytes(data)
    try:
        load_model(p)
    except ModelFormatError:
        pass


def test_corrupt_frame_in_the_middle(model_file, sequence_files, tmp_path):
    data = bytearray(Path(sequence_files["video"]).read_bytes())
    mid = len(data) // 2
    data[mid:mid + 3000] = np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes()
    bad = tmp_path / "corrupt.avi"
    bad.write_bytes(bytes(data))
    out = tmp_path / "t.csv"
    p = cli("track", bad, "-m", model_file, "--init", sequence_files["init"], "--tracker", "aam-pf", "--particles", "200",
            "-o", out, "-q")
    assert p.returncode == 0 and "Traceback" not in p.stderr
    frames, _, shapes = read_track(out)
    # the decoder either returns the damaged frame (every row is there) or stops, and then says where
    assert len(frames) == 115 or f"after {len(frames)} of 115" in p.stderr
    assert np.all(np.isfinite(shapes))


@pytest.mark.parametrize("name", ["aam", "ac", "ac-aam", "aam-pf"])
def test_a_tracker_refuses_a_step_before_start_and_a_frame_of_another_size(name, model, sequence):
    """Through the Python API: a step with no track begun, or on a frame of another size than
    the first (whose poses would be read in another image), is an InputError naming it; the
    track goes on afterwards, and start() begins a new one."""
    from aamtrack.trackers import make_tracker

    opts = {} if name == "aam" else {"n_particles": 50, "seed": 0}
    tr = make_tracker(name, model, get_backend("auto"), **opts)
    frames = sequence.frames
    with pytest.raises(InputError, match="start"):
        tr.step(frames[1])
    tr.start(frames[0], sequence.landmarks[0])
    with pytest.raises(InputError, match="160 x 120 pixels, but the track's first frame is 320 x 240"):
        tr.step(frames[1][:120, :160])
    assert tr.step(frames[1]).index == 1
    assert tr.start(frames[2], sequence.landmarks[2]).index == 0
    assert tr.step(frames[3]).index == 1
    if name in ("ac", "ac-aam"):  # the contour trackers' edge maps take frame arrays only
        return
    # frames the backend uploaded are sized too
    up = [tr.backend.as_frame(f) for f in (frames[4], frames[5], frames[6][:120, :160])]
    assert tr.start(up[0], sequence.landmarks[4]).index == 0 and tr.step(up[1]).index == 1
    with pytest.raises(InputError, match="160 x 120 pixels"):
        tr.step(up[2])


@pytest.mark.parametrize("name", ["ac", "ac-aam", "aam-pf"])
def test_a_tracker_used_twice_gives_the_same_track(name, model, sequence):
    """One tracker object, the same frames twice: the second track is the first (each start
    begins from the tracker's seed), not the first's random stream carried on."""
    from aamtrack.trackers import make_tracker

    tr = make_tracker(name, model, get_backend("auto"), n_particles=60, seed=3)
    frames = sequence.frames[:8]
    first = [r.shape for r in tr.track(frames, sequence.landmarks[0])]
    again = [r.shape for r in tr.track(frames, sequence.landmarks[0])]
    np.testing.assert_array_equal(np.array(first), np.array(again))


@pytest.mark.parametrize("bad", ["x", [[1, 2], [3]], {"a": 1}, [["1", "b"]] * 14])
def test_an_initial_shape_that_is_not_numbers_is_an_input_error(bad, model, sequence):
    from aamtrack.trackers import make_tracker

    with pytest.raises(InputError, match="initial shape"):
        make_tracker("aam", model, get_backend("numpy")).start(sequence.frames[0], bad)


def test_paths_in_another_encoding(model_file, sequence_files, tmp_path):
    """File names that are not UTF-8 (a Linux name in Latin-1) read and write through every
    OpenCV call (whose bindings crash the process on such a name) and the rest: video, frames
    folder, init, CSV, overlay and plot, the demo's folder."""
    import shutil

    base = os.fsencode(tmp_path)
    video = base + b"/vid\xe9o.avi"
    short = tmp_path / "short.avi"  # the sequence's first 12 frames, renamed after writing
    cap, writer = cv2.VideoCapture(sequence_files["video"]), None
    for _ in range(12):
        ok, img = cap.read()
        writer = writer or cv2.VideoWriter(str(short), cv2.VideoWriter_fourcc(*"MJPG"), 25, img.shape[1::-1], True)
        writer.write(img)
    writer.release()
    cap.release()
    os.rename(short, video)
    init = base + b"/d\xe9but.pts"
    shutil.copy(sequence_files["init"], init)
    out = [base + b"/piste\xe9.csv", base + b"/\xe9.mp4", base + b"/\xe9.png"]
    argv = [os.fsdecode(a) for a in (video, b"-m", os.fsencode(model_file), b"--init", init, b"-o", out[0],
                                     b"--overlay", out[1], b"--plot", out[2], b"-q", b"--max-iter", b"2")]
    assert main(["track", *argv[:1], *argv[1:], "--tracker", "aam"]) == 0
    assert all(os.path.getsize(o) > 0 for o in out)
    frames, _, _ = read_track(os.fsdecode(out[0]))
    assert len(frames) == 12
    # an image folder of such names, and a file that is not a video, named so
    folder = base + b"/images\xe9"
    os.mkdir(folder)
    for k, name in enumerate(sorted(p for p in os.listdir(os.fsencode(Path(sequence_files["images"][0]).parent))
                                    if p.endswith(b".png"))[:3]):
        shutil.copy(os.path.join(os.fsencode(Path(sequence_files["images"][0]).parent), name), folder + b"/f\xe9%d.png" % k)
    assert main(["track", os.fsdecode(folder), "-m", str(model_file), "--init", os.fsdecode(init), "-o",
                 os.fsdecode(base + b"/f.csv"), "-q", "--tracker", "aam", "--max-iter", "2"]) == 0
    bad = base + b"/caf\xe9.avi"
    with open(bad, "wb") as f:
        f.write(b"not a video")
    assert main(["track", os.fsdecode(bad), "-m", str(model_file), "--init", os.fsdecode(init), "-o",
                 os.fsdecode(base + b"/g.csv"), "-q"]) == 2
