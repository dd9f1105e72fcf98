"""Do the tests catch a broken tracker? Named one-line changes ("mutants") that break the
method, each applied to a temporary copy of the package, with the tests that should fail.

A mutant is *caught* when one of its tests fails, *survives* when they all pass. A suite that
lets a mutant survive does not check what the mutant breaks: add the test that kills it (see
the mutation testing of mutmut and cosmic-ray; a few named mutants of the method's key lines
are enough here).

    python bench/mutants.py            # every mutant; prints "caught N/N" and the survivors
    python bench/mutants.py --list     # the mutants and their tests
    python bench/mutants.py NAME ...   # some of them

Each mutant runs ``pytest -x`` on its tests with the copy first on ``PYTHONPATH`` (the copy's
kernels are its own). Not run by CI: it runs parts of the suite once per mutant.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Mutant:
    """Replace ``old`` (found exactly once in ``path``, relative to the repository) by ``new``;
    ``tests``: the pytest node ids (or files) that must catch it."""

    name: str
    what: str
    path: str
    old: str
    new: str
    tests: tuple


MUTANTS = (
    Mutant("occlusion-criterion-off", "aam-pf never declares an occlusion by the paper's criterion",
           "host/aamtrack/trackers/aam_pf.py",
           "self.occluded = n_bad > len(meas.bad) / 2", "self.occluded = False",
           ("tests/test_paper.py::test_paper_aam_pf_estimates_every_frame_and_flags_the_occlusion",)),
    Mutant("redetection-never-due", "the trackers never search the whole frame again",
           "host/aamtrack/detection.py",
           "return after > 0 and lost_frames >= after and (lost_frames - after) % every == 0", "return False",
           ("tests/test_paper.py::test_aam_pf_redetects_an_object_that_moved_while_hidden",)),
    Mutant("fit-check-always-passes", "every fit is taken for the object",
           "host/aamtrack/detection.py",
           "good = plausible and ratio < self.opt.accept_error", "good = True",
           ("tests/test_particle_filter.py", "tests/test_detection.py")),
    Mutant("zeroed-update-matrices", "the AAM updates of eqs. 5 and 6 move nothing",
           "host/aamtrack/model.py",
           "return np.vstack([self.update_pose, self.update_appearance])",
           "return 0.0 * np.vstack([self.update_pose, self.update_appearance])",
           ("tests/test_model.py",)),
    Mutant("lorentzian-squared-error", "eq. 16's Lorentzian replaced by the scaled squared error",
           "host/aamtrack/texture.py",
           "return np.log1p(np.asarray(E, dtype=np.float64) / (2.0 * float(sigma_s) ** 2))",
           "return np.asarray(E, dtype=np.float64) / (2.0 * float(sigma_s) ** 2)",
           ("tests/test_kernels.py::test_score_matches_reference",)),
    Mutant("resampling-keeps-every-particle", "resampling returns the particles as they were",
           "host/aamtrack/particles.py",
           "return fn(np.asarray(w, dtype=np.float64), M, rng)", "return np.arange(len(w))",
           ("tests/test_particles.py",)),
    Mutant("pyramid-coarse-level-skipped", "a fit from a starting shape searches the finest level only",
           "host/aamtrack/fitting.py",
           "if pyramid and self.coarse is not None and frame.source is not None:", "if False:",
           ("tests/test_model.py::test_the_pyramid_search_reaches_further",)),
    Mutant("detector-prepares-its-own", "the detector prepares its search level again instead of sharing it",
           "host/aamtrack/detection.py",
           "self.search_device = levels_[-1]",
           "self.search_device = __import__('aamtrack.device_model').device_model.DeviceModel(levels_[-1].model, self.backend)",
           ("tests/test_device_model.py::test_a_track_prepares_each_level_and_subset_once",)),
    Mutant("paper-ac-aam-keeps-the-aam-on", "paper AC-AAM gives an estimate while the contour is occluded",
           "host/aamtrack/trackers/ac_aam.py",
           "if occluded:", "if False:",
           ("tests/test_paper.py::test_paper_ac_aam_switches_the_aam_off_under_occlusion",)),
    Mutant("aam-searches-every-frame", "the deterministic tracker searches the whole of every frame",
           "host/aamtrack/trackers/aam.py",
           "return self._result(self.fitter.fit(frame, self.pose, self.appearance))",
           "return self._result(__import__('aamtrack.detection').detection.Detector(self.fitter).detect(frame).fit)",
           ("tests/test_paper.py::test_the_aam_tracker_is_lost_after_the_occlusion",)),
    Mutant("light-check-ignores-outliers", "a fit raised above accept_error passes whatever its outliers",
           "host/aamtrack/detection.py",
           "good = outliers <= self.opt.accept_outliers", "good = True",
           ("tests/test_detection.py",)),
    Mutant("crossing-outline-taken", "a closed outline that crosses itself trains a model",
           "host/aamtrack/training.py",
           "if crossing is not None:", "if False:",
           ("tests/test_outline.py",)),
    Mutant("ibug-jaw-default-off", "68 landmarks with no contour take all points, closed",
           "host/aamtrack/model.py",
           "if n_points == IBUG68_POINTS:", "if False:",
           ("tests/test_outline.py",)),
    Mutant("partly-seen-taken-for-seen", "aam-pf reports an estimate that fails the fit check as the object",
           "host/aamtrack/trackers/aam_pf.py",
           "return Visibility.PARTLY_SEEN, (p, c, error)", "return Visibility.SEEN, (p, c, error)",
           ("tests/test_particle_filter.py::test_an_estimate_that_fails_the_fit_check_is_partly_seen",)),
    Mutant("contour-weighs-the-occluders-edges", "the contour filter keeps eq. 12's weights while it is occluded",
           "host/aamtrack/trackers/ac.py",
           "uniform = blind or (occluded and self.opt.uniform_when_occluded)", "uniform = blind",
           ("tests/test_paper.py::test_paper_ac_aam_with_uniform_weights_under_occlusion_tracks_after_it",)),
    Mutant("all-bad-weights-not-uniform", "aam-pf keeps eq. 17's weights when every particle fits badly",
           "host/aamtrack/trackers/aam_pf.py",
           "if np.all(meas.bad) and self.opt.uniform_when_bad:", "if False:",
           ("tests/test_paper.py::test_when_every_particle_fits_badly_the_weights_are_uniform_or_eq_17s",)),
    Mutant("eq-14-resumes-in-paper-mode", "aam-pf resumes eq. 14 under the occlusion flag whatever resume_early says",
           "host/aamtrack/trackers/aam_pf.py",
           "if not self.opt.resume_early:", "if False:",
           ("tests/test_paper.py::test_eq_14_resumes_under_the_occlusion_flag_only_with_resume_early",)),
    Mutant("field-test-always-passes", "a fit below the field cap passes whatever the illumination field leaves",
           "host/aamtrack/detection.py",
           "good = field < self.opt.accept_field", "good = True",
           ("tests/test_light.py",)),
    Mutant("prediction-ignores-velocity", "aam-pf's prediction starts from the last estimate whatever its motion",
           "host/aamtrack/trackers/aam_pf.py",
           "start[2:] += self.velocity", "pass",
           ("tests/test_particle_filter.py::test_fast_motion_is_followed_by_the_estimate_s_velocity",)),
    Mutant("frames-of-another-size-tracked", "a tracker steps on a frame of another size than the track's first",
           "host/aamtrack/trackers/base.py",
           "if size is not None and size != self.frame_size:", "if False:",
           ("tests/test_robustness.py::test_a_tracker_refuses_a_step_before_start_and_a_frame_of_another_size",)),
    Mutant("model-member-sizes-trusted", "a model file's arrays are read whatever size their headers claim",
           "host/aamtrack/modelfile.py",
           "if declared > info.file_size - offset:", "if False:",
           ("tests/test_io.py::test_an_array_that_claims_more_than_the_file_holds_is_refused_before_it_is_read",)),
    Mutant("exif-orientation-ignored", "image frames are read as stored, not turned as their EXIF says",
           "host/aamtrack/video.py",
           "cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR", "cv2.IMREAD_UNCHANGED",
           ("tests/test_io.py::test_a_jpeg_is_read_turned_as_its_exif_orientation_says",)),
    Mutant("no-frame-is-lit", "aam-pf never takes a frame where most particles fit badly for light",
           "host/aamtrack/trackers/aam_pf.py",
           "lit = field < self.opt.light_field", "lit = False",
           ("tests/test_light.py",)),
    Mutant("field-kernel-sums-the-wrong-product", "the runs field score sums q B where it should sum q g_model B",
           "kernels/aam_score.cl",
           "r->fqm[i] = qg * b[i] + r->fqm[i];", "r->fqm[i] = q * b[i] + r->fqm[i];",
           ("tests/test_kernels.py::test_field_score_on_lit_good_fits_and_flat_frames",)),
    Mutant("particles-weighed-by-the-lit-error", "aam-pf judges a lit frame by eq. 4's error, not the field's",
           "host/aamtrack/trackers/aam_pf.py",
           "sigma_s, field=True).field_E)", "sigma_s, field=True).E)",
           ("tests/test_light.py",)),
    Mutant("second-track-carries-the-first-s-randomness", "aam-pf's second track goes on with the first's random stream",
           "host/aamtrack/trackers/aam_pf.py",
           "        self.rng = np.random.default_rng(self.opt.seed)  # each track from the seed", "        pass  # ",
           ("tests/test_robustness.py::test_a_tracker_used_twice_gives_the_same_track",)),
    Mutant("contour-track-carries-the-last-s-randomness", "a contour tracker's new track goes on with the last one's random stream",
           "host/aamtrack/trackers/ac.py",
           "        if not keep_template:\n            self.rng = np.random.default_rng(self.opt.seed)", "",
           ("tests/test_robustness.py::test_a_tracker_used_twice_gives_the_same_track",)),
)


def copy_tree(dest: Path) -> None:
    """The package, its kernels, the tests and the benchmarks' modules some tests import, as the
    working tree has them."""
    for name in ("host", "kernels", "tests", "bench", "pyproject.toml"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "results"))
        else:
            shutil.copy2(src, dest / name)


def apply(m: Mutant, root: Path) -> None:
    f = root / m.path
    text = f.read_text()
    count = text.count(m.old)
    if count != 1:
        raise SystemExit(f"mutant {m.name}: {m.path} holds its line {count} times (expected once): {m.old!r}")
    f.write_text(text.replace(m.old, m.new))


def run(m: Mutant, timeout: float) -> tuple[str, float, str]:
    """``(verdict, seconds, last line of pytest)``; verdict ``caught``, ``survived`` or ``error``
    (the tests did not run, or the mutated code does not: a ``NameError`` catches nothing)."""
    with tempfile.TemporaryDirectory(prefix=f"mutant-{m.name}-") as tmp:
        root = Path(tmp)
        copy_tree(root)
        apply(m, root)
        env = {**os.environ, "PYTHONPATH": str(root / "host") + os.pathsep + os.environ.get("PYTHONPATH", "")}
        where = subprocess.run([sys.executable, "-c", "import aamtrack; print(aamtrack.__file__)"], cwd=root, env=env,
                               capture_output=True, text=True).stdout.strip()
        if not where.startswith(str(root)):
            return "error", 0.0, f"the copy is not what Python imports ({where or 'nothing'})"
        t0 = time.perf_counter()
        try:
            p = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *m.tests],
                               cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "error", time.perf_counter() - t0, f"timed out after {timeout:.0f} s"
        seconds = time.perf_counter() - t0
        lines = [ln for ln in p.stdout.strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else p.stderr.strip()[-200:]
        verdict = {0: "survived", 1: "caught"}.get(p.returncode, "error")
        broken = next((e for e in ("NameError", "SyntaxError", "ImportError", "IndentationError") if e in p.stdout), None)
        if verdict == "caught" and broken:  # the mutant itself does not run: it proves nothing
            return "error", seconds, f"the mutated code raises {broken}"
        return verdict, seconds, last


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--list", action="store_true", help="list the mutants and their tests")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant")
    args = ap.parse_args()
    known = {m.name: m for m in MUTANTS}
    unknown = [n for n in args.names if n not in known]
    if unknown:
        raise SystemExit(f"unknown mutant(s): {', '.join(unknown)}; known: {', '.join(known)}")
    chosen = [known[n] for n in args.names] if args.names else list(MUTANTS)
    if args.list:
        for m in chosen:
            print(f"{m.name}: {m.what}\n    {m.path}: {m.old!r} -> {m.new!r}\n    tests: {' '.join(m.tests)}")
        return
    results = []
    for m in chosen:
        verdict, seconds, last = run(m, args.timeout)
        results.append((m, verdict))
        print(f"{m.name:36s} {verdict:8s} {seconds:6.1f} s  {last}", flush=True)
    caught = sum(v == "caught" for _, v in results)
    print(f"caught {caught}/{len(results)}")
    for m, v in results:
        if v != "caught":
            print(f"  {v}: {m.name} ({m.what})")
    raise SystemExit(0 if caught == len(results) else 1)


if __name__ == "__main__":
    main()
