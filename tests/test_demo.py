import json

import cv2

from aamtrack.cli import main
from aamtrack.output import read_track


def frame_count(path):
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def test_demo_writes_every_output(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    for name in ("aam", "ac-aam", "aam-pf"):
        frames, occ, shapes = read_track(out / f"track_{name}.csv")
        assert len(frames) == 115
        assert frame_count(out / f"overlay_{name}.mp4") == 115
    for png in ("figure.png", "errors.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.size > 0
    fig = cv2.imread(str(out / "figure.png"))
    assert fig.shape[0] == 3 * 240 and fig.shape[1] == 6 * 320  # three trackers x the paper's six frames
    report = (out / "report.md").read_text()
    assert "| aam-pf |" in report and "figure.png" in report
    t = summary["trackers"]
    # the particle filter tracks after the occlusion; the deterministic tracker does not
    assert t["aam-pf"]["tracked_after"] >= 0.9 and t["aam"]["tracked_after"] < 0.2


def test_track_overlay_and_plot_and_fit_overlay(sequence_files, tmp_path):
    model = tmp_path / "m.npz"
    assert main(["train", *sequence_files["images"], "-o", str(model), "-q"]) == 0
    first = sorted(sequence_files["images"])[0]
    frames = tmp_path / "frames"
    frames.mkdir()
    cap = cv2.VideoCapture(sequence_files["video"])
    for i in range(12):
        ok, f = cap.read()
        cv2.imwrite(str(frames / f"{i:04d}.png"), f)
    ov, plot, csv = tmp_path / "o.mp4", tmp_path / "p.png", tmp_path / "t.csv"
    assert main(["track", str(frames), "-m", str(model), "--init", sequence_files["init"], "--tracker", "aam-pf",
                 "--particles", "100", "-o", str(csv), "--overlay", str(ov), "--plot", str(plot), "-q"]) == 0
    assert frame_count(ov) == 12 and cv2.imread(str(plot)) is not None
    fo = tmp_path / "fit.png"
    assert main(["fit", first, "-m", str(model), "--init", sequence_files["init"], "-o", str(tmp_path / "f.pts"),
                 "--overlay", str(fo)]) == 0
    assert cv2.imread(str(fo)) is not None


def test_devices_and_bench_commands(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "would be used" in out and "--device" in out
    assert main(["bench", "--particles", "20", "--pixels", "400", "--modes", "3", "--device", "0:0"]) == 0
    out = capsys.readouterr().out
    assert "vs numpy" in out and "opencl 0:0 runs" in out


def test_help_has_examples(capsys):
    import pytest
    for cmd in ("train", "track", "fit", "demo"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        assert "examples:" in capsys.readouterr().out
