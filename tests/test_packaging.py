"""The kernels are found from the editable install and from an installed wheel."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from aamtrack.backends.opencl import KERNEL_FILES, KERNEL_HEADERS, kernel_dir

ROOT = Path(__file__).resolve().parent.parent


def test_kernels_found_from_the_source_tree():
    d = kernel_dir()
    for f in (*KERNEL_FILES, *KERNEL_HEADERS):
        assert (d / f).is_file()


def test_wheel_ships_the_kernels_and_runs_them(tmp_path):
    pytest.importorskip("hatchling")
    out = tmp_path / "wheel"
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    wheel = next(out.glob("aamtrack-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for f in (*KERNEL_FILES, *KERNEL_HEADERS):
        assert f"aamtrack/kernels/{f}" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = (
        "import aamtrack, numpy as np; from pathlib import Path;"
        "from aamtrack.backends.opencl import kernel_dir, OpenCLBackend;"
        f"assert Path(aamtrack.__file__).resolve().is_relative_to(Path({str(site)!r}).resolve()), aamtrack.__file__;"
        f"assert kernel_dir().resolve().is_relative_to(Path({str(site)!r}).resolve()), kernel_dir();"
        "from aamtrack.backends import ModelTables, WarpTables;"
        "t = ModelTables(WarpTables(np.zeros((3, 3), np.int32) + [0, 1, 2], np.full((3, 3), 1 / 3), 3), np.zeros(3), np.zeros((3, 1)));"
        "be = OpenCLBackend(); h = be.prepare(t);"
        "r = be.score(h, np.ones((4, 4), np.float32), np.array([[[0, 0], [2, 0], [0, 2]]], np.float32), np.zeros((1, 1), np.float32), 1.0);"
        "print('ok', float(r.E[0]))"
    )
    env = dict(os.environ, PYTHONPATH=str(site))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr
