import json

import cv2
import numpy as np
import pytest

from aamtrack import synthetic
from aamtrack.cli import main
from aamtrack.evaluation import score_track
from aamtrack.output import read_track
from aamtrack.render import COLOURS

from conftest import opencl_devices


def frame_count(path):
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


@pytest.mark.slow
def test_demo_writes_every_output(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "--paper", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    truth = synthetic.make_sequence(seed=0)
    report = (out / "report.md").read_text()
    fig = cv2.imread(str(out / "figure.png"))
    # the three trackers' defaults and the paper's ac-aam and aam-pf x the paper's six frames
    assert fig.shape[0] == 5 * 240 and fig.shape[1] == 6 * 320
    for row, name in enumerate(("aam", "ac-aam", "aam-pf", "ac-aam --paper", "aam-pf --paper")):
        stem = name.replace(" --", "-")
        frames, occ, shapes = read_track(out / f"track_{stem}.csv")
        assert len(frames) == 115 and frame_count(out / f"overlay_{stem}.mp4") == 115
        # the summary's numbers are those of the CSV against the ground truth, computed again here
        s = score_track(shapes, occ, truth.landmarks, truth.occluded()).summary()
        for key in ("tracked_before", "tracked_outside", "tracked_after", "estimated_fraction"):
            assert summary["trackers"][name][key] == pytest.approx(s[key], abs=1e-12), (name, key)
        assert summary["trackers"][name]["median_error"] == pytest.approx(s["median_error"], rel=1e-9)
        # and the report's table shows them
        line = next(l for l in report.splitlines() if l.startswith(f"| {name} |"))
        assert f"| {s['median_error']:.3f} |" in line and f"| {s['tracked_after']:.3f} |" in line
        # each tracker's row of the figure has its estimate drawn in its colour on the frames with one
        tile_row = fig[240 * row:240 * (row + 1)]
        drawn = np.all(np.abs(tile_row.astype(int) - COLOURS[name]) <= 2, axis=2)
        assert drawn.sum() > 200, name
    for png in ("figure.png", "errors.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.std() > 10  # a picture, not a blank
    assert "figure.png" in report
    t = summary["trackers"]
    # the particle filter tracks after the occlusion; the deterministic tracker does not
    assert t["aam-pf"]["tracked_after"] >= 0.9 and t["aam"]["tracked_after"] < 0.2
    # the paper's aam-pf flags the occlusion; the paper's ac-aam has no estimate under it
    assert t["aam-pf --paper"]["occlusion_recall"] >= 0.9 and t["aam-pf --paper"]["estimated_fraction"] == 1.0
    assert t["ac-aam --paper"]["estimated_fraction"] < 1.0
    assert "Rows marked --paper" in report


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
    from aamtrack.backends.opencl import choose_variant, list_devices
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "would be used" in out and "--device" in out
    devices = opencl_devices()
    if not devices:
        assert "no OpenCL device" in out
        return
    for (pi, di, _, d), spec in zip(list_devices(), devices):
        assert f"{spec}  {d.name}" in out and f"variant {choose_variant(d).name}" in out
    spec = devices[0]
    default = choose_variant(list_devices()[0][3]).name  # whatever the device is: a CPU or not
    assert main(["bench", "--particles", "20", "--pixels", "400", "--modes", "3", "--device", spec]) == 0
    out = capsys.readouterr().out
    rows = {}
    for line in out.splitlines():
        if line.startswith(("opencl ", "numpy ", "cv2.")):
            name = line[:34].strip()
            rows[name] = [float(v.rstrip("x%")) for v in line[34:].split()]
    assert f"opencl {spec} {default} (default)" in rows and f"opencl {spec} group" in rows
    for name, values in rows.items():
        assert values[0] > 0, name  # ms per frame
        if name.startswith("opencl"):
            ms, vs_numpy, vs_remap, ceiling = values
            base = rows["numpy float32 reimpl."][0]
            # the table rounds: ms to 0.01, the ratio to 0.1x, the share of the ceiling to 1%
            lo, hi = (base - 0.005) / (ms + 0.005), (base + 0.005) / max(ms - 0.005, 1e-9)
            assert lo - 0.05 <= vs_numpy <= hi + 0.05 and 0 <= ceiling <= 100, (name, values, base)


def test_help_has_examples(capsys):
    import pytest
    for cmd in ("train", "track", "fit", "demo"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        assert "examples:" in capsys.readouterr().out


def test_plot_ticks_are_round_numbers():
    from aamtrack.render import axis_ticks
    for v_max, want in ((198.3, [0, 50, 100, 150]), (0.1, [0, 0.02, 0.04, 0.06, 0.08, 0.1]), (114, [0, 25, 50, 75, 100]),
                        (0.117, [0, 0.025, 0.05, 0.075, 0.1]), (1199, [0, 250, 500, 750, 1000])):
        np.testing.assert_allclose(axis_ticks(v_max), want)
    rng = np.random.default_rng()
    for v_max in 10.0 ** rng.uniform(-3, 4, 50):
        t = axis_ticks(v_max)
        step = t[1] - t[0]
        mantissa = step / 10 ** np.floor(np.log10(step))
        assert 2 <= len(t) <= 6 and t[0] == 0 and t[-1] <= v_max * (1 + 1e-9)
        assert any(np.isclose(mantissa, m) for m in (1, 2, 2.5, 5)), (v_max, t)
    assert list(axis_ticks(float("nan"))) == [0.0]
    for n in range(1, 300):  # a frame axis: whole frames, from 0 as in the CSV
        t = axis_ticks(n, 11, whole=True)
        assert t[0] == 0 and np.all(t == np.round(t)) and len(t) <= 11 and t[-1] <= n


def test_the_error_plot_shows_every_tracker_where_their_curves_coincide():
    """Curves a few thousandths apart under one that is lost: on the log axis each is drawn,
    each thinner than the one before, so every tracker's colour shows."""
    from aamtrack.render import error_plot, log_ticks

    assert list(log_ticks(1e-3, 1.0)) == pytest.approx([1e-3, 1e-2, 1e-1, 1.0])
    T = 115
    rng = np.random.default_rng()
    base = rng.uniform(0.002, 0.01, T)
    errors = {"aam": np.r_[base[:60], np.ones(T - 60)], "ac-aam": base * 1.05, "aam-pf": base}
    img = error_plot(errors, np.zeros(T, bool), y_max=1.0, log_from=1e-3)
    for name in errors:
        drawn = np.all(np.abs(img.astype(int) - COLOURS[name]) <= 2, axis=2)
        assert drawn.sum() > 100, name


def test_the_readme_figure_has_the_demo_figure_layout():
    """docs/demo-figure.jpg is the demo's figure at half size (bench/pictures.py draws it): one
    row of 240-px tiles per default tracker, one 320-px column per frame of the paper's figures.
    Where the demo's layout changes, run bench/pictures.py."""
    from pathlib import Path

    from aamtrack.demo import DEMO_TRACKERS, FIGURE_FRAMES

    fig = cv2.imread(str(Path(__file__).resolve().parent.parent / "docs" / "demo-figure.jpg"))
    assert fig is not None
    assert fig.shape[:2] == (len(DEMO_TRACKERS) * 240 // 2, len(FIGURE_FRAMES) * 320 // 2), \
        "docs/demo-figure.jpg is not the demo's figure layout: run python bench/pictures.py"
