"""The outline a model is trained with: a 68-point face takes the iBUG jaw where none is named,
and a closed outline that crosses itself is refused, through the API and the command line."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from aamtrack.cli import main as aamtrack
from aamtrack.errors import InputError
from aamtrack.landmarks import read_pts, write_pts
from aamtrack.mesh import outline_crossing
from aamtrack.model import IBUG68_OUTLINE, ContourSpec
from aamtrack.training import TrainingOptions, train

DATA = Path(__file__).parent / "data"
OPTIONS = TrainingOptions(n_perturbations=40, n_levels=1)


@pytest.fixture(scope="module")
def faces():
    """Four copies of the real 68-point face, each turned, scaled and shifted a little."""
    img = cv2.imread(str(DATA / "face.jpg"), cv2.IMREAD_GRAYSCALE)
    pts = read_pts(DATA / "face.pts")
    h, w = img.shape
    rng = np.random.default_rng(7)
    images, shapes = [], []
    for _ in range(4):
        M = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-6, 6), rng.uniform(0.95, 1.05))
        M[:, 2] += rng.uniform(-3, 3, 2)
        images.append(cv2.warpAffine(img, M, (w, h), borderMode=cv2.BORDER_REFLECT))
        shapes.append(pts @ M[:, :2].T + M[:, 2])
    return images, shapes


def same_model(a, b):
    assert str(a.contour) == str(b.contour)
    np.testing.assert_array_equal(a.texture_table.triangles, b.texture_table.triangles)
    np.testing.assert_array_equal(a.mean_texture, b.mean_texture)
    np.testing.assert_array_equal(a.update_matrix(), b.update_matrix())


def test_68_points_without_a_contour_take_the_ibug_jaw_and_say_so(faces, caplog):
    images, shapes = faces
    with caplog.at_level(logging.WARNING):
        default = train(images, shapes, OPTIONS)
    assert IBUG68_OUTLINE in caplog.text
    assert str(default.contour) == str(ContourSpec.parse("0-16:open", 68)) and not default.contour.closed
    same_model(default, train(images, shapes, OPTIONS, contour="0-16:open"))
    # all 68 in index order, closed, is what it used to take: a polygon through jaw, brows,
    # nose, eyes and mouth that crosses itself, now refused
    with pytest.raises(InputError, match=r"crosses itself.*0-16:open"):
        train(images, shapes, OPTIONS, contour="0-67:closed")


def test_the_command_line_takes_the_same_default_and_refuses_a_crossing_outline(faces, tmp_path, capsys):
    images, shapes = faces
    files = []
    for i, (img, pts) in enumerate(zip(images, shapes)):
        f = tmp_path / f"face{i}.png"
        cv2.imwrite(str(f), img)
        write_pts(f.with_suffix(".pts"), pts)
        files.append(str(f))
    flags = ["--perturbations", "40", "--levels", "1", "-q"]
    assert aamtrack(["train", *files, "-o", str(tmp_path / "default.npz"), *flags]) == 0
    assert aamtrack(["train", *files, "-o", str(tmp_path / "jaw.npz"), "--contour", "0-16:open", *flags]) == 0
    a, b = np.load(tmp_path / "default.npz"), np.load(tmp_path / "jaw.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    capsys.readouterr()
    assert aamtrack(["train", *files, "-o", str(tmp_path / "bad.npz"), "--contour", "0-67:closed", *flags]) == 2
    assert "crosses itself" in capsys.readouterr().err and not (tmp_path / "bad.npz").exists()


def test_outline_crossing_finds_the_edges_that_cross():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert outline_crossing(square, [0, 1, 2, 3]) is None
    assert outline_crossing(square, [0, 2, 1, 3]) == (0, 2, 1, 3)  # the bow tie's diagonals
    assert outline_crossing(square, [3, 2, 1, 0]) is None  # either orientation
    rng = np.random.default_rng()
    angles = np.sort(rng.uniform(0, 2 * np.pi, 12))
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) * rng.uniform(0.5, 1.0, (12, 1))
    assert outline_crossing(ring, range(12)) is None  # a star-shaped polygon in angle order is simple
    order = list(range(12))
    order[3], order[8] = order[8], order[3]
    assert outline_crossing(ring, order) is not None
    touching = np.array([[0, 0], [2, 0], [1, 0], [1, 1]], float)  # the third corner on the first edge
    assert outline_crossing(touching, [0, 1, 2, 3]) is not None


def test_annotate_takes_the_same_default_for_68_points(sequence_files, tmp_path, caplog):
    from aamtrack.annotate import Annotation
    with caplog.at_level(logging.WARNING):
        ann = Annotation.create(tmp_path / "ann", sequence_files["video"], 2, n_points=68)
    assert str(ann.contour) == str(ContourSpec.parse(IBUG68_OUTLINE, 68)) and IBUG68_OUTLINE in caplog.text
    assert Annotation.create(tmp_path / "ann14", sequence_files["video"], 2, n_points=14).contour.closed
