import json

import cv2
import numpy as np
import pytest

from aamtrack.errors import InputError, ModelFormatError
from aamtrack.landmarks import parse_asf, parse_pts, read_asf, read_landmarks, read_pts, write_asf, write_pts
from aamtrack.modelfile import load_model, save_model


def test_pts_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 300, size=(17, 2))
    write_pts(tmp_path / "a.pts", pts)
    np.testing.assert_allclose(read_pts(tmp_path / "a.pts"), pts, atol=1e-6)


def test_pts_files_of_other_tools(tmp_path):
    """A byte-order mark (Windows editors), an 8-bit comment (Latin-1), tabs and exponents, and
    comments after the closing brace read as the points they hold; a binary file is named so."""
    body = "\tversion: 1\nn_points: 2\n{\n1.5e+01\t2E1\n3 4\n}\n# done\n"
    (tmp_path / "bom.pts").write_bytes(b"\xef\xbb\xbf" + body.encode())
    (tmp_path / "latin1.pts").write_bytes("# annot\xe9 \xe0 la main\n".encode("latin-1") + body.encode())
    for name in ("bom.pts", "latin1.pts"):
        np.testing.assert_allclose(read_pts(tmp_path / name), [[14, 19], [2, 3]])
    (tmp_path / "bin.pts").write_bytes(b"version: 1\0\x01\x02")
    with pytest.raises(InputError, match="not a text file"):
        read_pts(tmp_path / "bin.pts")


def test_pts_hand_written_file_is_one_based(tmp_path):
    text = "version: 1\r\nn_points:  3\r\n{\r\n1 1\r\n10.5 20   \r\n  100 200\r\n}\r\n\r\n"
    (tmp_path / "h.pts").write_bytes(text.encode())
    np.testing.assert_allclose(read_pts(tmp_path / "h.pts"), [[0, 0], [9.5, 19], [99, 199]])
    commented = "# annotated by hand\nversion: 1\nn_points: 2\n{\n// first\n5 6\n7 8\n}\n"
    np.testing.assert_allclose(parse_pts(commented), [[4, 5], [6, 7]])


@pytest.mark.parametrize("text,match", [
    ("version: 1\nn_points: 3\n{\n1 1\n2 2\n", "truncated"),
    ("version: 1\nn_points: 3\n{\n1 1\n2 2\n}\n", "3 but 2"),
    ("version: 1\nn_points: 2\n{\n1 x\n2 2\n}\n", "not a number"),
    ("version: 1\nn_points: 2\n{\n1 nan\n2 2\n}\n", "not finite"),
    ("version: 1\nn_points: 2\n{\n1 inf\n2 2\n}\n", "not finite"),
    ("version: 1\n{\n1 1\n}\n", "n_points"),
    ("", "no '\\{'"),
    ("version: 1\nn_points: 2\n{\n1 1\n2 2\n}\n{\n3 3\n4 4\n}\n", "line 7: text after"),
    ("version: 1\nn_points: 2\n{\n1 1\n2 2\n} 5 5\n", "line 6: text after"),
])
def test_pts_errors(tmp_path, text, match):
    p = tmp_path / "bad.pts"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        read_pts(p)
    assert str(p) in str(e.value)


ASF = """######################################################################
#
#    AAM Shape File  -  written: Monday May 08 - 2000 [15:22]
#
######################################################################

#
# number of model points
#
3

#
# model points
#
# format: <path#> <type> <x rel.> <y rel.> <point#> <connects from> <connects to>
#
0	0	0.25	0.5	0	2	1
0	0	0.5	0.25	1	0	2
0	0	0.75	0.75	2	1	0   

#
# host image
#
01-1m.bmp
"""


def test_asf_hand_written_file(tmp_path):
    p = tmp_path / "a.asf"
    p.write_bytes(ASF.replace("\n", "\r\n").encode())
    s = read_asf(p)
    np.testing.assert_allclose(s.absolute(200, 100), [[50, 50], [100, 25], [150, 75]])
    assert s.host_image == "01-1m.bmp"
    np.testing.assert_array_equal(s.connects_to, [1, 2, 0])
    np.testing.assert_allclose(read_landmarks(p, (200, 100)), [[50, 50], [100, 25], [150, 75]])


def test_asf_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 100, size=(9, 2))
    write_asf(tmp_path / "b.asf", pts, 160, 120, "img.png")
    np.testing.assert_allclose(read_landmarks(tmp_path / "b.asf", (160, 120)), pts, atol=1e-5)
    assert read_asf(tmp_path / "b.asf").host_image == "img.png"


def test_asf_errors(tmp_path):
    with pytest.raises(InputError, match="truncated"):
        parse_asf("3\n0 0 0.1 0.1 0 2 1\n")
    with pytest.raises(InputError, match="7 fields"):
        parse_asf("1\n0 0 0.1\n")
    with pytest.raises(InputError, match="not a number"):
        parse_asf("1\n0 0 zz 0.1 0 0 0\n")
    with pytest.raises(InputError, match="no such file"):
        read_asf(tmp_path / "missing.asf")


def test_model_round_trip(model, tmp_path):
    save_model(model, tmp_path / "m.npz")
    m2 = load_model(tmp_path / "m.npz")
    for a in ("mean_shape", "shape_modes", "mean_texture", "texture_modes", "combined_modes", "update_pose", "update_appearance"):
        np.testing.assert_array_equal(getattr(m2, a), getattr(model, a))
    np.testing.assert_array_equal(m2.texture_table.pixel_vertices, model.texture_table.pixel_vertices)
    assert m2.contour == model.contour and m2.shape_weight == model.shape_weight
    assert m2.stats["E_truth_mean"] == model.stats["E_truth_mean"]
    assert len(m2.levels) == len(model.levels) == 2  # the pyramid's coarser level too
    for a in ("mean_shape", "mean_texture", "update_pose", "update_appearance"):
        np.testing.assert_array_equal(getattr(m2.coarser, a), getattr(model.coarser, a))
    assert m2.coarser.n_pixels == model.coarser.n_pixels < model.n_pixels


def test_format_1_files_still_load(model, tmp_path):
    """A file of format 1 (one level, no level headers) loads as a one-level model."""
    good = tmp_path / "m.npz"
    save_model(model, good)
    with np.load(good, allow_pickle=False) as z:
        h = json.loads(str(z["header"][()]))
        coarse = [k for k in z.files if k.startswith("level1_")]
    h["format_version"] = 1
    del h["levels"]
    _rewrite(good, tmp_path / "v1.npz", drop=coarse, header=h)
    m1 = load_model(tmp_path / "v1.npz")
    assert m1.coarser is None and m1.n_pixels == model.n_pixels
    np.testing.assert_array_equal(m1.update_pose, model.update_pose)


def _rewrite(src, dst, drop=(), replace=None, header=None):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    if replace:
        arrays.update(replace)
    if header is not None:
        arrays["header"] = np.array(json.dumps(header))
    np.savez(dst, **arrays)


def test_model_file_errors(model, tmp_path):
    good = tmp_path / "m.npz"
    save_model(model, good)
    with pytest.raises(ModelFormatError, match="no such"):
        load_model(tmp_path / "none.npz")
    trunc = tmp_path / "t.npz"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ModelFormatError, match="truncated"):
        load_model(trunc)
    _rewrite(good, tmp_path / "miss.npz", drop=("update_pose",))
    with pytest.raises(ModelFormatError, match="update_pose"):
        load_model(tmp_path / "miss.npz")
    with np.load(good, allow_pickle=False) as z:
        h = json.loads(str(z["header"][()]))
    h["format_version"] = 99
    _rewrite(good, tmp_path / "v.npz", header=h)
    with pytest.raises(ModelFormatError, match="99"):
        load_model(tmp_path / "v.npz")
    _rewrite(good, tmp_path / "shape.npz", replace={"mean_texture": np.zeros(7)})
    with pytest.raises(ModelFormatError, match="shape"):
        load_model(tmp_path / "shape.npz")
    _rewrite(good, tmp_path / "level.npz", replace={"level1_update_pose": np.zeros((4, 3))})
    with pytest.raises(ModelFormatError, match="level 1: array update_pose has shape"):
        load_model(tmp_path / "level.npz")
    _rewrite(good, tmp_path / "nolevel.npz", drop=("level1_mean_texture",))
    with pytest.raises(ModelFormatError, match="level1_mean_texture"):
        load_model(tmp_path / "nolevel.npz")


@pytest.mark.parametrize("key, value, match", [
    ("texture_image_size", [-1, 10], "texture_image_size"), ("texture_image_size", [2, 2], "texture_image_size"),
    ("texture_image_size", "wide", "texture_image_size"), ("shape_weight", -1.0, "shape_weight"),
    ("shape_weight", "x", "shape_weight"), ("shape_weight", float("inf"), "shape_weight"),
    ("stats", [], "tables"), ("options", "x", "tables"),
    ("stats", {"E_small_perturbation_median": -1}, "E_small_perturbation_median"),
    ("stats", {"E_small_perturbation_median": "big"}, "E_small_perturbation_median"),
    ("n_pixels", 7, "7 texture pixels"), ("levels", [{}], "level 1"),
])
def test_every_header_value_is_checked(model, tmp_path, key, value, match):
    good = tmp_path / "m.npz"
    save_model(model, good)
    with np.load(good, allow_pickle=False) as z:
        h = json.loads(str(z["header"][()]))
    h[key] = value
    _rewrite(good, tmp_path / "bad.npz", header=h)
    with pytest.raises(ModelFormatError, match=match):
        load_model(tmp_path / "bad.npz")


def test_an_array_that_claims_more_than_the_file_holds_is_refused_before_it_is_read(model, tmp_path):
    """A member's .npy header can claim terabytes in a few bytes: refused from the headers,
    before anything is allocated (np.load would ask for 7 TiB)."""
    import io
    import zipfile

    good = tmp_path / "m.npz"
    save_model(model, good)
    with np.load(good, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.pop("mean_texture")
    np.savez(tmp_path / "huge.npz", **arrays)
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    with zipfile.ZipFile(tmp_path / "huge.npz", "a") as zf:
        zf.writestr("mean_texture.npy", head.getvalue() + b"\0" * 64)
    with pytest.raises(ModelFormatError, match="mean_texture declares 8000000000000 bytes but holds 64"):
        load_model(tmp_path / "huge.npz")


def test_model_file_with_pickle_is_refused(model, tmp_path):
    good = tmp_path / "m.npz"
    save_model(model, good)
    with np.load(good, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    arrays["update_pose"] = np.array([Evil()], dtype=object)
    np.savez(tmp_path / "evil.npz", **arrays)
    with pytest.raises(ModelFormatError, match="pickle"):
        load_model(tmp_path / "evil.npz")
    assert not marker.exists()


def test_files_that_are_not_models_are_named_so(model, tmp_path):
    pts = tmp_path / "init.pts"
    pts.write_text("version: 1\nn_points: 1\n{\n1 2\n}\n")
    with pytest.raises(ModelFormatError, match="not an aamtrack model"):
        load_model(pts)
    raw = tmp_path / "raw.pkl"
    import pickle
    raw.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ModelFormatError, match="pickle"):
        load_model(raw)


# -- frames ----------------------------------------------------------------------------------------
def _reader_threads():
    import threading

    return [t for t in threading.enumerate() if t.name == "aamtrack-frame-reader"]


def test_frames_read_ahead_are_the_frames_read_in_turn(sequence_files):
    from aamtrack.video import FrameSource

    ahead = FrameSource.open(sequence_files["video"])
    inline = FrameSource.open(sequence_files["video"])
    inline.read_ahead = 0
    a, b = list(ahead), list(inline)
    assert len(a) == len(b) == ahead.n_read == inline.n_read == 115
    assert [i for i, _ in a] == list(range(115))
    for (i, fa), (j, fb) in zip(a, b):
        assert i == j and fa.dtype == np.float32 and fa.flags.c_contiguous and np.array_equal(fa, fb)
    assert not ahead.stopped_early and not _reader_threads()


def test_a_caller_that_stops_early_stops_the_reader(sequence_files):
    from aamtrack.video import FrameSource

    src = FrameSource.open(sequence_files["video"])
    for i, _ in src:
        if i == 3:
            break
    assert src.n_read == 4 and not _reader_threads()
    it = iter(src)
    next(it)
    assert _reader_threads()
    it.close()
    assert not _reader_threads()


def test_a_bad_frame_is_raised_in_its_place_after_the_frames_before_it(tmp_path):
    from aamtrack.video import FrameSource

    for k in range(5):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), np.full((20, 30), 10 * k, np.uint8))
    (tmp_path / "f3.png").write_bytes(b"not an image")
    seen = []
    with pytest.raises(InputError, match="f3.png"):
        for i, frame in FrameSource.open(tmp_path):
            seen.append((i, float(frame[0, 0])))
    assert seen == [(0, 0.0), (1, 10.0), (2, 20.0)] and not _reader_threads()


def test_an_error_in_the_items_reaches_the_caller_with_its_traceback():
    from aamtrack.video import read_ahead

    def items():
        yield 1
        yield 2
        raise RuntimeError("decoder failed")

    got = []
    with pytest.raises(RuntimeError, match="decoder failed") as e:
        for x in read_ahead(items(), 1):
            got.append(x)
    assert got == [1, 2] and any(f.name == "items" for f in e.traceback)


def test_eight_bit_and_float_frames_convert_alike():
    from aamtrack.checks import as_frame

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    assert np.array_equal(as_frame(img), grey.astype(np.float32))
    assert np.array_equal(as_frame(grey), grey.astype(np.float32))
    assert np.array_equal(as_frame(grey.astype(np.float64)), grey.astype(np.float32))
    bad = grey.astype(np.float64)
    bad[3, 4] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        as_frame(bad)


def test_a_jpeg_is_read_turned_as_its_exif_orientation_says(tmp_path):
    """A phone's JPEG stored sideways with an EXIF orientation: read as viewers show it (the
    way landmarks placed in other tools see it), and so are 16-bit and BGRA PNGs, as they are."""
    import struct

    import cv2

    from aamtrack.video import read_image

    img = np.zeros((40, 80), np.uint8)
    img[:, :10] = 255  # a bright bar along the left edge as stored
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    tiff = b"II*\x00" + struct.pack("<IH", 8, 1) + struct.pack("<HHII", 0x0112, 3, 1, 6) + struct.pack("<I", 0)
    app1 = b"Exif\x00\x00" + tiff  # orientation 6: turn 90 degrees clockwise to display
    (tmp_path / "phone.jpg").write_bytes(jpg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpg[2:])
    frame = read_image(tmp_path / "phone.jpg")
    assert frame.shape == (80, 40)
    assert frame[:10].mean() > 200 and frame[20:].mean() < 50  # the bar is now along the top
    deep = (np.arange(30 * 20).reshape(30, 20) * 100).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    np.testing.assert_allclose(read_image(tmp_path / "deep.png"), deep / 257.0, atol=0.01)
    bgra = np.dstack([np.full((5, 7), v, np.uint8) for v in (10, 20, 30, 255)])
    cv2.imwrite(str(tmp_path / "alpha.png"), bgra)
    assert read_image(tmp_path / "alpha.png").shape == (5, 7)
