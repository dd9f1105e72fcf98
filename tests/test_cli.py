import subprocess
import sys

import numpy as np
import pytest

from aamtrack.cli import main
from aamtrack.landmarks import read_pts, write_pts
from aamtrack.output import read_track
from aamtrack.shapes import normalised_error


@pytest.fixture(scope="module")
def trained(sequence_files, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "model.npz"
    assert main(["train", *sequence_files["images"], "-o", str(out), "--contour", "0-13:closed", "-q"]) == 0
    return out


def test_track_end_to_end(trained, sequence_files, sequence, tmp_path):
    out = tmp_path / "track.csv"
    rc = main(["track", sequence_files["video"], "-m", str(trained), "--init", sequence_files["init"],
               "--tracker", "aam", "-o", str(out), "--backend", "numpy", "-q"])
    assert rc == 0
    header = out.read_text().splitlines()[0]
    assert header == "frame,occluded," + ",".join(f"x{i},y{i}" for i in range(14))
    frames, occ, shapes = read_track(out)
    np.testing.assert_array_equal(frames, np.arange(sequence.n_frames))
    assert not occ.any()
    err = normalised_error(shapes, sequence.landmarks)
    assert np.all(err[:50] < 0.05)
    assert not list(tmp_path.glob(".*part*"))


def test_track_from_a_frame_directory(trained, sequence, sequence_files, tmp_path):
    import cv2
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(8):
        cv2.imwrite(str(d / f"frame{i}.png"), sequence.frames[i])
    (d / "notes.txt").write_text("not an image")
    out = tmp_path / "t.csv"
    assert main(["track", str(d), "-m", str(trained), "--init", sequence_files["init"], "-o", str(out), "--backend", "numpy", "--tracker", "aam", "-q"]) == 0
    frames, _, shapes = read_track(out)
    assert len(frames) == 8 and np.all(normalised_error(shapes, sequence.landmarks[:8]) < 0.05)


def test_fit_end_to_end(trained, sequence, tmp_path, capsys):
    import cv2
    img = tmp_path / "f.png"
    cv2.imwrite(str(img), sequence.frames[33])
    start = tmp_path / "start.pts"
    write_pts(start, sequence.landmarks[33] + [6.0, -4.0])
    out = tmp_path / "fit.pts"
    assert main(["fit", str(img), "-m", str(trained), "--init", str(start), "-o", str(out), "--backend", "numpy"]) == 0
    said = capsys.readouterr().out
    # E said with what it is and against what the fit check accepts
    assert "the squared texture residual summed over" in said and "passes the fit check" in said, said
    assert normalised_error(read_pts(out), sequence.landmarks[33]) < 0.05


def test_bad_inputs_exit_2_with_one_line(trained, sequence_files, tmp_path):
    bad_pts = tmp_path / "short.pts"
    write_pts(bad_pts, np.zeros((5, 2)) + 10)
    cases = [
        ["track", str(tmp_path / "missing.avi"), "-m", str(trained), "--init", sequence_files["init"], "-o", str(tmp_path / "a.csv")],
        ["track", sequence_files["video"], "-m", str(tmp_path / "missing.npz"), "--init", sequence_files["init"], "-o", str(tmp_path / "b.csv")],
        ["track", sequence_files["video"], "-m", str(trained), "--init", str(bad_pts), "-o", str(tmp_path / "c.csv")],
        ["fit", sequence_files["images"][0], "-m", str(trained), "--init", str(bad_pts), "-o", str(tmp_path / "e.pts")],
        ["train", sequence_files["images"][0], sequence_files["images"][1], "-o", str(tmp_path / "m.npz")],
    ]
    (tmp_path / "empty").mkdir()
    cases.append(["train", str(tmp_path / "empty"), "-o", str(tmp_path / "m2.npz")])
    for n in ("0", "-3"):
        cases.append(["track", sequence_files["video"], "-m", str(trained), "--init", sequence_files["init"], "--tracker",
                      "aam-pf", "--particles", n, "-o", str(tmp_path / f"p{n}.csv")])
    (tmp_path / "notvideo.avi").write_bytes(b"this is not a video")
    cases.append(["track", str(tmp_path / "notvideo.avi"), "-m", str(trained), "--init", sequence_files["init"], "-o", str(tmp_path / "f.csv")])
    for argv in cases:
        p = subprocess.run([sys.executable, "-m", "aamtrack", *argv, "--backend" if argv[0] != "train" else "-q",
                            *(["numpy"] if argv[0] != "train" else [])], capture_output=True, text=True)
        assert p.returncode == 2, (argv, p.stderr)
        lines = [l for l in p.stderr.splitlines() if l.strip()]
        assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
        assert lines[0].startswith("aamtrack: error:")
    assert not [f for f in tmp_path.iterdir() if f.suffix in (".csv", ".npz") or f.name.endswith(".pts") and f.name == "e.pts"]


def test_train_from_a_folder_of_annotated_images(sequence_files, tmp_path, capsys):
    import shutil
    from pathlib import Path

    folder = tmp_path / "train"
    folder.mkdir()
    for img in sequence_files["images"]:
        shutil.copy(img, folder)
        shutil.copy(Path(img).with_suffix(".pts"), folder)
    shutil.copy(sequence_files["images"][0], folder / "unannotated.png")  # no .pts beside it: skipped
    out = tmp_path / "m.npz"
    assert main(["train", str(folder), "-o", str(out), "--levels", "1", "--perturbations", "200"]) == 0
    assert f"trained on {len(sequence_files['images'])} images" in capsys.readouterr().out


def test_existing_output_needs_force(trained, sequence_files, tmp_path):
    out = tmp_path / "exists.csv"
    out.write_text("keep me")
    rc = main(["track", sequence_files["video"], "-m", str(trained), "--init", sequence_files["init"], "-o", str(out), "--backend", "numpy", "--tracker", "aam", "-q"])
    assert rc == 2 and out.read_text() == "keep me"


@pytest.mark.slow
def test_particle_filter_from_the_command_line_is_reproducible(trained, sequence_files, sequence, tmp_path):
    outs = []
    for name in ("a.csv", "b.csv"):
        out = tmp_path / name
        rc = main(["track", sequence_files["video"], "-m", str(trained), "--init", sequence_files["init"], "--tracker", "aam-pf",
                   "--particles", "300", "--seed", "7", "--resampler", "residual", "-o", str(out), "-q"])
        assert rc == 0
        outs.append(out.read_text())
    assert outs[0] == outs[1]
    frames, occ, shapes = read_track(tmp_path / "a.csv")
    assert len(frames) == sequence.n_frames and np.all(np.isfinite(shapes))
    assert occ[sequence.occluded_fraction > 0.9].all() and not occ[:40].any()


def test_option_errors_are_one_line_exit_2():
    track = ["track", "x.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv"]
    for argv in (track + ["--tracker", "nope"], ["track", "x.avi"], ["train", "a.png", "-o", "m.npz", "--variance", "lots"],
                 ["train", "a.png", "-o", "m.npz", "--variance", "0"], track + ["--max-iter", "-1"], track + ["--sigma-s", "0"],
                 track + ["--occlusion-threshold", "nan"], track + ["--seed", "-1"], track + ["--particles", "2.5"],
                 track + ["--samples-per-span", "0"], track + ["--normal-length", "inf"], track + ["--occlusion-fraction", "1.5"]):
        p = subprocess.run([sys.executable, "-m", "aamtrack", *argv], capture_output=True, text=True)
        lines = [l for l in p.stderr.splitlines() if l.strip()]
        assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("aamtrack: error:"), p.stderr


def test_a_misspelt_option_names_the_commands_help_and_the_nearest_flags(capsys):
    from aamtrack.cli import main
    track = ["track", "x.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv"]
    with pytest.raises(SystemExit) as e:
        main(track + ["--partcles", "5"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and len(err.splitlines()) == 1
    assert "did you mean --particles" in err and "'aamtrack track --help'" in err
    with pytest.raises(SystemExit):
        main(["train", "a.png", "-o", "m.npz", "--bogus"])
    err = capsys.readouterr().err
    assert "unrecognized arguments: --bogus" in err and "did you mean" not in err and "'aamtrack train --help'" in err
    # every flag of every command says what it is for
    from aamtrack.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if action.option_strings:
                assert action.help, (name, action.option_strings)


def test_train_with_a_given_triangulation(sequence_files, tmp_path):
    from aamtrack.modelfile import load_model
    tri = tmp_path / "mesh.txt"
    tri.write_text("# a fan from landmark 0\n" + "\n".join(f"0 {i} {i + 1}" for i in range(1, 13)) + "\n")
    out = tmp_path / "m.npz"
    assert main(["train", *sequence_files["images"], "-o", str(out), "--triangles", str(tri), "--perturbations", "100", "-q"]) == 0
    assert len(load_model(out).texture_table.triangles) == 12
    for text in ("0 1 2\n0 1 x\n", "0 1 2 3\n", "0 1 14\n", "", "0 0 1\n"):
        tri.write_text(text)
        p = subprocess.run([sys.executable, "-m", "aamtrack", "train", *sequence_files["images"], "-o", str(tmp_path / "m2.npz"),
                            "--triangles", str(tri)], capture_output=True, text=True)
        lines = [l for l in p.stderr.splitlines() if l.strip()]
        assert p.returncode == 2 and len(lines) == 1 and str(tri) in lines[0], (text, p.stderr)
    assert not (tmp_path / "m2.npz").exists()


def test_paper_flag_is_the_papers_options_and_flags_beside_it_still_apply(trained, sequence_files, tmp_path):
    base = ["track", sequence_files["video"], "-m", str(trained), "--init", sequence_files["init"], "--tracker", "aam-pf",
            "--particles", "100", "--seed", "3", "-q", "--backend", "opencl"]
    texts = {}
    for name, extra in (("paper", ["--paper"]),
                        ("spelt", ["--verify", "off", "--redetect-after", "0", "--refine", "0", "--recovery-updates", "0",
                                   "--occlusion-spread", "0", "--partial-weights", "off", "--score-subset", "1",
                                   "--light-field", "0", "--uniform-when-bad", "off", "--resume-early", "off",
                                   "--velocity", "off"]),
                        ("default", [])):
        out = tmp_path / f"{name}.csv"
        assert main(base + extra + ["-o", str(out)]) == 0
        texts[name] = out.read_text()
    assert texts["paper"] == texts["spelt"]
    assert texts["paper"] != texts["default"]


def test_switch_flags_take_on_and_off():
    track = ["track", "x.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv"]
    p = subprocess.run([sys.executable, "-m", "aamtrack", *track, "--verify", "maybe"], capture_output=True, text=True)
    assert p.returncode == 2 and "expected on or off" in p.stderr
    from aamtrack.options import parse_switch

    assert [parse_switch(t) for t in ("on", "Yes", "1", "off", "no", "FALSE")] == [True] * 3 + [False] * 3


def test_fit_and_track_with_init_auto(trained, sequence, sequence_files, tmp_path, caplog):
    import cv2
    img = tmp_path / "f.png"
    cv2.imwrite(str(img), sequence.frames[90])  # the object far from where it starts the video
    out = tmp_path / "fit.pts"
    assert main(["fit", str(img), "-m", str(trained), "--init", "auto", "-o", str(out), "--backend", "opencl", "-q"]) == 0
    assert normalised_error(read_pts(out), sequence.landmarks[90]) < 0.05
    # a frame without the object: the search still answers, with a warning that its fit fails the check
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((240, 320), 128, np.uint8))
    with caplog.at_level("WARNING", logger="aamtrack"):
        assert main(["fit", str(blank), "-m", str(trained), "--init", "auto", "-o", str(tmp_path / "b.pts"), "-q"]) == 0
    assert "fails the fit check" in caplog.text
    track = tmp_path / "t.csv"
    assert main(["track", sequence_files["video"], "-m", str(trained), "--init", "auto", "--tracker", "aam", "-o", str(track),
                 "-q"]) == 0
    _, _, shapes = read_track(track)
    assert normalised_error(shapes[0], sequence.landmarks[0]) < 0.05


def test_kernel_variant_and_autotune_flags():
    from conftest import opencl_devices

    from aamtrack import cli

    if not opencl_devices():
        pytest.skip("no OpenCL device")
    args = cli.build_parser().parse_args(["track", "v.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv",
                                          "--backend", "opencl", "--kernel-variant", "group"])
    be = cli._backend(args)
    assert be.variant.name == "group" and not be.autotune
    args = cli.build_parser().parse_args(["fit", "i.png", "-m", "m.npz", "--init", "i.pts", "-o", "o.pts",
                                          "--backend", "opencl", "--no-autotune"])
    assert not cli._backend(args).autotune
    with pytest.raises(SystemExit) as e:  # argparse's own refusal: one line, exit 2
        cli.main(["track", "v.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv", "--kernel-variant", "fast"])
    assert e.value.code == 2


def test_the_default_tracker_is_the_recommended_one():
    from aamtrack.cli import build_parser
    from aamtrack.trackers import DEFAULT_TRACKER
    p = build_parser()
    assert DEFAULT_TRACKER == "aam-pf"
    assert p.parse_args(["track", "v.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv"]).tracker == DEFAULT_TRACKER
    assert p.parse_args(["batch", "clips.csv", "-o", "out"]).tracker == DEFAULT_TRACKER
