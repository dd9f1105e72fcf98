"""The README's shell blocks, pasted in order as a newcomer would, run: the demo, training,
tracking, a fit, batch on a local cluster and on a scheduler started by hand. The set-up block
(the install), the test command, the annotation page (a server that waits for a person) and the
benchmarks are left out: CI runs the first two, the others have tests of their own."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
#: blocks holding these are not pasted here (see the module docstring)
LEFT_OUT = ("pip install", "pytest", "aamtrack annotate", "bench/")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def readme_blocks() -> list[str]:
    return [b for b in re.findall(r"```sh\n(.*?)```", README.read_text(), re.S) if not any(k in b for k in LEFT_OUT)]


def test_the_readme_has_the_blocks_this_test_pastes():
    blocks = readme_blocks()
    assert len(blocks) >= 3
    assert any("aamtrack train" in b for b in blocks) and any("--scheduler" in b for b in blocks)


@pytest.mark.slow
def test_the_readme_blocks_run_in_order(tmp_path):
    bindir = str(Path(sys.executable).parent) + "/"
    scheduler, dashboard = free_port(), free_port()
    script = "\n".join(readme_blocks()).replace(".venv/bin/", bindir)
    script = script.replace("8786", str(scheduler)).replace("8787", str(dashboard))
    p = subprocess.run(["bash", "-euo", "pipefail", "-c", script], cwd=tmp_path, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-2000:])
    for out in ("track.csv", "fitted.pts", "fit.png", "tracks/sequence.csv", "tracks2/sequence.csv",
                "tracks3/sequence.csv", "tracks/summary.csv"):
        assert (tmp_path / out).is_file(), out
    # the same video with the same seed, through track and through batch: the same rows
    assert (tmp_path / "tracks2" / "sequence.csv").read_bytes() == (tmp_path / "tracks3" / "sequence.csv").read_bytes()
