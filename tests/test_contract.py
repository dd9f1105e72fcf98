"""The library's contracts: options from one source, misspelt options refused, the README's API
example on both backends, training on any backend, the particle filter's measurement record."""

import dataclasses
import os
import re
from pathlib import Path

import numpy as np
import pytest

from aamtrack.backends import NumpyBackend, get_backend
from aamtrack.cli import build_parser
from aamtrack.errors import InputError
from aamtrack.options import describe_default, flag_of
from aamtrack.trackers import TRACKER_OPTIONS, AAMParticleFilter, ACAAMTracker, ACOptions, ACTracker, PFOptions, make_tracker
from aamtrack.training import TrainingOptions

from conftest import opencl_devices

README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.mark.parametrize("cls,kw", [(AAMParticleFilter, {"n_particle": 10}), (ACTracker, {"n_particle": 10}),
                                    (ACAAMTracker, {"normal_lenght": 4.0}), (AAMParticleFilter, {"max_iterations": 3})])
def test_misspelt_options_are_refused(model, cls, kw):
    with pytest.raises(TypeError, match=f"unknown option.*{next(iter(kw))}"):
        cls(model, NumpyBackend(), **kw)


def test_keyword_options_override_the_dataclass(model):
    t = AAMParticleFilter(model, NumpyBackend(), PFOptions(n_particles=50), seed=3)
    assert t.opt.n_particles == 50 and t.opt.seed == 3
    t = make_tracker("ac-aam", model, NumpyBackend(), max_iter=4, n_particles=20)
    assert t.ac.opt.n_particles == 20 and t.fitter.max_iter == 4
    with pytest.raises(TypeError, match="takes no options"):
        make_tracker("aam", model, NumpyBackend(), n_particles=20)


@pytest.mark.parametrize("cls,field,value", [(PFOptions, "n_particles", 0), (PFOptions, "n_particles", 2.5), (PFOptions, "sigma", -1.0),
                                             (PFOptions, "resampler", "nope"), (PFOptions, "occlusion_threshold", float("nan")),
                                             (ACOptions, "occlusion_fraction", 1.5), (ACOptions, "degree", 4),
                                             (ACOptions, "dynamics", "jump"), (TrainingOptions, "variance", 0.0),
                                             (TrainingOptions, "texture_scale", -1.0)])
def test_option_values_are_checked_where_they_are_set(cls, field, value):
    with pytest.raises(InputError) as e:
        cls(**{field: value})
    msg = str(e.value)
    assert msg.startswith(field) and "--" not in msg  # a library error names the field, not a flag


def test_command_line_defaults_and_help_come_from_the_dataclasses(capsys):
    parser = build_parser()
    track = next(a for a in parser._subparsers._actions if a.dest == "command").choices["track"]
    helps = {flag: a.help for a in track._actions for flag in a.option_strings}
    for name, cls in TRACKER_OPTIONS.items():
        for f in dataclasses.fields(cls):
            flag = flag_of(f)
            assert flag in helps, flag
            assert f.metadata["help"].replace("%", "%%") in helps[flag]
            assert describe_default(f).replace("%", "%%") in helps[flag], (flag, helps[flag])
    # shared flags whose defaults differ give each tracker's
    assert "0.02 for ac, ac-aam; 0.01 for aam-pf" in helps["--scale-noise"]
    assert "500 for ac, ac-aam; 1000 for aam-pf" in helps["--particles"]
    # every flag's parsed value reaches the options unchanged
    args = parser.parse_args(["track", "v.avi", "-m", "m.npz", "--init", "i.pts", "-o", "t.csv", "--tracker", "ac",
                              "--scale-noise", "0.03", "--spline-degree", "2", "--contour-sigma", "4"])
    from aamtrack.cli import _given_options
    assert _given_options(args, ACOptions) == {"scale_noise": 0.03, "degree": 2, "sigma": 4.0}
    train = next(a for a in parser._subparsers._actions if a.dest == "command").choices["train"]
    thelp = {flag: a.help for a in train._actions for flag in a.option_strings}
    for f in dataclasses.fields(TrainingOptions):
        assert describe_default(f) in thelp[flag_of(f)]


def test_flags_of_another_tracker_are_reported(model_file, sequence_files, tmp_path, caplog):
    from aamtrack.cli import main
    assert main(["track", sequence_files["video"], "-m", str(model_file), "--init", sequence_files["init"], "--tracker", "aam",
                 "--max-iter", "1", "--particles", "50", "--sigma-s", "3", "-o", str(tmp_path / "t.csv"), "--backend", "numpy"]) == 0
    assert "--particles, --sigma-s: not used by --tracker aam; ignored" in caplog.text


def readme_api_example() -> str:
    text = README.read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_the_readme_api_example_runs_on_both_backends(backend, tmp_path, capsys, monkeypatch):
    if backend == "opencl" and not opencl_devices():
        pytest.skip("no OpenCL device")
    code = readme_api_example()
    assert 'get_backend("auto")' in code
    code = code.replace('get_backend("auto")', f'get_backend("{backend}")')
    if backend == "numpy":  # the reference is slow: fewer particles and no refinement, the same code
        code = code.replace("n_particles=1000", "n_particles=30, refine_iterations=0")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(README), "exec"), {})
    out = capsys.readouterr().out.splitlines()
    assert (tmp_path / "model.npz").is_file()
    rows = [line for line in out if re.match(r"^\d+ (True|False) ", line)]
    assert len(rows) == 115 and rows[0].startswith("0 False")
    assert any(line.startswith("fit:") for line in out)


def test_training_takes_a_backend(sequence):
    """The OpenCL sample kernel serves training too: the same model to float32 rounding."""
    from aamtrack.training import train
    if not opencl_devices():
        pytest.skip("no OpenCL device")
    idx = sequence.training_frames
    frames, lms = [sequence.frames[i] for i in idx], [sequence.landmarks[i] for i in idx]
    opt = TrainingOptions(n_perturbations=120, n_levels=1)
    ref = train(frames, lms, opt, contour=sequence.contour)
    got = train(frames, lms, opt, contour=sequence.contour, backend=get_backend("opencl"))
    assert got.n_modes == ref.n_modes and got.n_pixels == ref.n_pixels
    np.testing.assert_allclose(got.mean_texture, ref.mean_texture, atol=1e-4)
    np.testing.assert_allclose(np.abs(got.update_pose), np.abs(ref.update_pose), rtol=0.05, atol=1e-3 * np.abs(ref.update_pose).max())


def test_recovered_particles_carry_their_own_error(model, sequence):
    """While occluded, particles replaced by the recovery step carry the E, rho and count of
    their new state (the record is replaced row by row, nothing stale)."""
    tracker = AAMParticleFilter(model, NumpyBackend(), PFOptions(n_particles=60, seed=0))
    frame = sequence.frames[0].astype(np.float32)
    tracker.start(frame, sequence.landmarks[0])
    P, C = tracker._predict(frame)
    meas = tracker._measure(frame, P, C)
    worst = np.argsort(meas.rho)[-20:]
    # make the worst particles truly bad (far off), so that recovery replaces them
    P2 = meas.P.copy()
    P2[worst, 2:] += 3000
    bad = tracker._measure(frame, P2, meas.C)
    rec = tracker._recover(frame, bad)
    changed = np.flatnonzero(np.any(rec.P != bad.P, axis=1))
    assert changed.size > 0
    fresh = tracker._measure(frame, rec.P[changed], rec.C[changed])
    np.testing.assert_allclose(rec.E[changed], fresh.E)
    np.testing.assert_allclose(rec.rho[changed], fresh.rho)
    np.testing.assert_array_equal(rec.n_outside[changed], fresh.n_outside)
    assert not np.any(rec.bad[changed])


def test_no_module_level_program_cache():
    """Programs live with their backend's context: no module dict keyed by pointers."""
    folder = Path(__file__).resolve().parent.parent / "host" / "aamtrack" / "backends" / "opencl"
    sources = sorted(folder.glob("*.py"))
    assert len(sources) >= 5
    for f in sources:
        src = f.read_text()
        assert "int_ptr" not in src and "_PROGRAMS" not in src, f.name


def test_environment_device_choice_is_pyopencls(monkeypatch):
    devices = opencl_devices()
    if not devices:
        pytest.skip("no OpenCL device")
    monkeypatch.setenv("PYOPENCL_CTX", devices[-1])
    from aamtrack.backends.opencl import OpenCLBackend, list_devices
    assert OpenCLBackend().device.int_ptr == list_devices()[-1][3].int_ptr
    assert os.environ["PYOPENCL_CTX"] == devices[-1]


@pytest.mark.parametrize("name", ["numpy", "opencl"])
def test_handles_print_what_they_are_not_their_arrays(model, sequence, name):
    be = get_backend(name)
    h = be.prepare(model.backend_tables())
    for handle in (h, h.warp, be.upload(sequence.frames[0])):
        text = repr(handle)
        assert len(text) < 250 and "array" not in text and repr(be) in text, text
    assert f"{model.n_pixels} pixels" in repr(h) and f"{model.n_modes} modes" in repr(h)
