"""Faults found through the command line: each is bad input with a clear message, or an output
written as any program writes it."""

import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from aamtrack.cli import main
from aamtrack.landmarks import write_pts


def run_cli(*argv, env=None):
    return subprocess.run([sys.executable, "-m", "aamtrack", *argv], capture_output=True, text=True, env=env)


def one_error_line(p):
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    return len(lines) == 1 and lines[0].startswith("aamtrack: error:") and "Traceback" not in p.stderr


@pytest.mark.parametrize("command", ["track", "fit"])
def test_an_initial_shape_collapsed_to_one_point_is_bad_input(model_file, sequence_files, tmp_path, command):
    init = tmp_path / "collapsed.pts"
    write_pts(init, np.full((14, 2), 50.0))
    out = tmp_path / ("t.csv" if command == "track" else "f.pts")
    src = sequence_files["video"] if command == "track" else sequence_files["images"][0]
    p = run_cli(command, src, "-m", str(model_file), "--init", str(init), "-o", str(out), "--backend", "numpy")
    assert p.returncode == 2 and one_error_line(p), p.stderr
    assert "collapsed.pts" in p.stderr and "one place" in p.stderr
    assert "Warning" not in p.stderr and not out.exists()


def test_the_library_refuses_a_collapsed_initial_shape_too(model, sequence):
    from aamtrack import Fitter, InputError
    with pytest.raises(InputError, match="one place"):
        Fitter(model).fit_from_shape(sequence.frames[0], np.full((14, 2), 50.0))


@pytest.mark.parametrize("tracker", ["aam-pf", "ac-aam"])
def test_more_particles_than_memory_is_bad_input_before_allocating(model_file, sequence_files, tmp_path, tracker):
    out = tmp_path / "t.csv"
    p = run_cli("track", sequence_files["video"], "-m", str(model_file), "--init", sequence_files["init"], "--tracker", tracker,
                "--particles", "2000000000", "-o", str(out), "--backend", "numpy")
    assert p.returncode == 2 and one_error_line(p), p.stderr
    assert "2000000000 particles needs about" in p.stderr and "GiB" in p.stderr and "available" in p.stderr
    assert "MemoryError" not in p.stderr and not out.exists()


def test_training_with_more_perturbations_than_memory_is_bad_input(sequence_files, tmp_path):
    out = tmp_path / "m.npz"
    p = run_cli("train", *sequence_files["images"], "-o", str(out), "--perturbations", "2000000000")
    assert p.returncode == 2 and one_error_line(p) and "needs about" in p.stderr, p.stderr
    assert not out.exists()


def test_outputs_honour_the_umask(model_file, sequence_files, tmp_path):
    """CSV, overlay, plot, model and landmark files get 0666 less the umask, like any new file."""
    d = tmp_path / "out"
    d.mkdir()
    old = os.umask(0o022)
    try:
        assert main(["track", sequence_files["video"], "-m", str(model_file), "--init", sequence_files["init"], "-o", str(d / "t.csv"),
                     "--overlay", str(d / "o.avi"), "--plot", str(d / "p.png"), "--backend", "numpy", "--max-iter", "2", "-q",
                     "--tracker", "aam"]) == 0
        assert main(["train", *sequence_files["images"], "-o", str(d / "m.npz"), "--perturbations", "60", "--levels", "1", "-q"]) == 0
        assert main(["fit", sequence_files["images"][0], "-m", str(model_file), "--init", sequence_files["init"], "-o",
                     str(d / "f.pts"), "--overlay", str(d / "f.png"), "--backend", "numpy"]) == 0
        os.umask(0o077)
        assert main(["fit", sequence_files["images"][0], "-m", str(model_file), "--init", sequence_files["init"], "-o",
                     str(d / "private.pts"), "--backend", "numpy"]) == 0
    finally:
        os.umask(old)
    for name in ("t.csv", "o.avi", "p.png", "m.npz", "f.pts", "f.png"):
        assert stat.S_IMODE((d / name).stat().st_mode) == 0o644, name
    assert stat.S_IMODE((d / "private.pts").stat().st_mode) == 0o600


@pytest.fixture
def full_disk(tmp_path):
    """A 256 KiB tmpfs mounted for the test (root only); skips where mounting is not allowed."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_full_disk_names_the_file_and_leaves_nothing(model_file, sequence_files, full_disk):
    (full_disk / "filler").write_bytes(b"\0" * (256 * 1024 - 8192))  # leave a few KiB
    for argv, out in (
        (["track", sequence_files["video"], "-m", str(model_file), "--init", sequence_files["init"], "--backend", "numpy",
          "--tracker", "aam", "--max-iter", "1", "-o"], full_disk / "track.csv"),
        (["train", *sequence_files["images"], "--perturbations", "60", "--levels", "1", "-o"], full_disk / "model.npz"),
    ):
        p = run_cli(*argv, str(out), "-q")
        assert p.returncode == 1 and one_error_line(p), p.stderr
        assert str(out) in p.stderr and "disk is full" in p.stderr and "internal error" not in p.stderr
        assert sorted(f.name for f in full_disk.iterdir()) == ["filler"]  # nothing left behind


def test_disk_full_errors_name_the_file_on_real_writes(tmp_path):
    """Writes to /dev/full fail with ENOSPC for real: the error names the output."""
    from aamtrack.errors import OutputError
    from aamtrack.output import reporting_disk_full
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    with pytest.raises(OutputError, match="out.csv: the disk is full"):
        with reporting_disk_full(tmp_path / "out.csv"), open("/dev/full", "w") as fh:
            fh.write("x" * 100000)
            fh.flush()
